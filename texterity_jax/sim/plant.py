"""MuJoCo MJX as the closed loop's plant: physics the estimator did not write.

Each control step the MJX scene (``sim.scene``) advances ``SceneParams.substeps`` physics steps while the
gripper moves to the commanded pose (``sim.rollout.control_step``); the episode's conditions
(``sim.tasks.EpisodeParams``: floor friction, grasp limits, floor offset, sensor noise) are applied to the
shared MJX model per episode, so a batch of randomised episodes is one ``vmap``. A start places the object
resting on the episode's true floor and lets it settle for one control step with the gripper held still.
"""

from __future__ import annotations

import jax
import jax_dataclasses as jdc

from texterity_jax.control.plants import Observation, Truth, noisy_observation, resting_start
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sim.rollout import control_step, floor_record
from texterity_jax.sim.scene import GRIPPER_DOFS, Scene, mjx, qpos_from_poses
from texterity_jax.sim.tasks import EpisodeParams, randomized_model, true_floor

__all__ = ["MjxPlant"]


@jdc.pytree_dataclass
class MjxPlant:
    """The MJX scene of ``obj`` as a :class:`~texterity_jax.control.plants.Plant` (conditions:
    :class:`~texterity_jax.sim.tasks.EpisodeParams`; state: ``mjx.Data``). Build with :meth:`create`."""

    model: mjx.Model
    floor_height: jax.Array
    obj: ObjectModel
    sensor: SensorModel
    floor_geom: jdc.Static[int]
    substeps: jdc.Static[int]
    scan: jdc.Static[bool] = False

    @staticmethod
    def create(scene: Scene, obj: ObjectModel, sensor: SensorModel) -> MjxPlant:
        """The plant of a compiled scene (``sim.scene.build_scene(obj)``) and the tactile sensor."""
        return MjxPlant(
            model=scene.model,
            floor_height=jax.numpy.asarray(scene.params.floor_height, jax.numpy.float32),
            obj=obj,
            sensor=sensor,
            floor_geom=int(scene.mj_model.geom("floor").id),
            substeps=int(scene.params.substeps),
        )

    def _model(self, p: EpisodeParams) -> mjx.Model:
        return randomized_model(self.model, self.floor_geom, self.floor_height, p)

    def start(self, conditions: EpisodeParams, g0: jax.Array, X0: jax.Array) -> mjx.Data:
        """The MJX state with the object at relative pose ``X0`` resting on the episode's true floor below
        gripper pose ``g0`` (``(3,)`` in W; its height is solved), settled for one control step."""
        model = self._model(conditions)
        g, _, _ = resting_start(self.obj, true_floor(self.floor_height, conditions), g0, X0)
        d = mjx.make_data(model).replace(qpos=qpos_from_poses(g, X0))
        return self.advance(conditions, d, d.qpos[GRIPPER_DOFS])

    def truth(self, conditions: EpisodeParams, state: mjx.Data) -> Truth:
        """The true gripper, object and contact of ``state`` against the episode's true floor."""
        g, o, X, contact, touching, _ = floor_record(state, self.obj.hull, true_floor(self.floor_height, conditions))
        return Truth(g, o, contact, X, touching)

    def observe(self, conditions: EpisodeParams, state: mjx.Data, key: jax.Array) -> Observation:
        """The rendered contact mask and measured gripper pose, with the episode's sensor noise."""
        truth = self.truth(conditions, state)
        return noisy_observation(self.sensor, self.obj, truth, key, conditions.gripper_noise, conditions.flip)

    def advance(self, conditions: EpisodeParams, state: mjx.Data, g_cmd: jax.Array) -> mjx.Data:
        """One control step of MJX physics (``substeps`` steps) moving the gripper to ``g_cmd``
        (``(3,)`` in W)."""
        return control_step(self._model(conditions), state, state.qpos[GRIPPER_DOFS], g_cmd, self.substeps)
