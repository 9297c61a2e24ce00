"""Everything the tactile stages share for one object, sensor and floor, built once (host-side, seconds):
the pose grid, the single-shot model with its temperature calibrated on simulated frames, and the discrete
model; and the tactile front-end built from them. While a disk cache is on (``cache.enabled``, as the
``texterity`` command runs) they are read back from it when nothing they depend on changed."""

from __future__ import annotations

from typing import Literal, NamedTuple

import jax
import numpy as np

from texterity_jax.cache import memoize
from texterity_jax.discrete import DiscreteConfig, DiscreteModel
from texterity_jax.geometry import Floor
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.frontend import FrontendConfig, TactileFrontend
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.registration import Imprint
from texterity_jax.perception.single_shot import SingleShotModel, calibrate_temperature, simulate_observations
from texterity_jax.sensing.sensor import SensorModel

__all__ = ["Prepared", "prepare"]


class Prepared(NamedTuple):
    """What the estimation stages share for one object, sensor and floor."""

    obj: ObjectModel
    sensor: SensorModel
    floor: Floor
    grid: PoseGrid
    single_shot: SingleShotModel
    discrete: DiscreteModel
    calibration: dict

    def frontend(self, config: FrontendConfig | None = None) -> TactileFrontend:
        """The tactile front-end of this object and sensor (single shot, discrete model, imprint, symmetries)."""
        return TactileFrontend.create(
            self.discrete, self.obj.symmetries, self.single_shot, Imprint.create(self.obj, self.sensor), config
        )


def prepare(
    obj: ObjectModel,
    sensor: SensorModel,
    floor: Floor,
    *,
    key: jax.Array | None = None,
    trans_res: float = 5e-3,
    rot_res: float = np.deg2rad(10.0),
    calibration_frames: int = 200,
    config: DiscreteConfig | None = None,
    subcells: Literal["mixture", "occupancy"] = "mixture",
) -> Prepared:
    """Build the grid (``trans_res`` m, ``rot_res`` rad), the calibrated single-shot model and the discrete
    model.

    ``subcells`` picks the single-shot model (``single_shot`` module docstring): the sub-cell mixture
    (default, more accurate) or the 9x cheaper occupancy template (for tight online budgets on a CPU).

    While ``cache.enabled``, the grid, models and calibration report come from the disk cache when an earlier
    call had the same object model (its arrays: the mesh's content), sensor, floor, key and settings
    (``cache.memoize``; the library's and JAX's versions are part of the key too).
    """
    key = jax.random.PRNGKey(0) if key is None else key

    def build():
        grid = PoseGrid.build(obj, sensor, trans_res=trans_res, rot_res=rot_res)
        single_shot = SingleShotModel.build(grid, obj, sensor, subcells=subcells)
        _, cells, masks = simulate_observations(grid, obj, sensor, key, calibration_frames)
        single_shot, report = calibrate_temperature(single_shot, masks, cells)
        return grid, single_shot, DiscreteModel.from_grid(grid, obj, floor, config), report

    settings = (trans_res, rot_res, calibration_frames, config, subcells)
    grid, single_shot, discrete, report = memoize("prepared", (obj, sensor, floor, key, settings), build)
    return Prepared(obj, sensor, floor, grid, single_shot, discrete, report)
