"""Keeping the floor contact: detect that it opened and press back along the floor normal before pushing on.

Every plan assumes the object rests on the floor; once it is off (a plan that lifted it, a floor lower
than the prior), the pushes it commands move the object rigidly with the gripper and achieve nothing. The
estimator cannot see it: its contact factors pull the estimated contact onto the floor. Touch and
proprioception can: the object pose they give together, the measured gripper pose composed with the
tactile measurement's relative pose (registered where the mask registered), has its lowest point above
the floor by its clearance. Over ``lift_threshold`` (above the floor's, the gripper's and the
registration's errors) the contact counts as open, and the gripper, instead of the plan's step, moves
back toward the floor by the clearance (at most the per-step limit), keeping its angle.

Poses ``[x, y, theta]`` in W (m, rad).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc

from texterity_jax.geometry import Floor, compose, lowest_point
from texterity_jax.perception.measurement import TactileMeasurement

__all__ = ["ContactKeeping", "floor_clearance"]


def floor_clearance(hull: jax.Array, floor: Floor, gripper_pose: jax.Array, measurement: TactileMeasurement):
    """``()`` height (m) above ``floor`` of the lowest ``(H, 2)`` hull point of the object at the measured
    ``(3,)`` gripper pose and the measurement's relative pose (``X_reg``: the registered pose, the MAP
    where the mask did not register); negative when penetrating."""
    return lowest_point(compose(gripper_pose, measurement.X_reg), hull, floor)[0]


@jdc.pytree_dataclass
class ContactKeeping:
    """Settings of contact keeping (traced).

    Attributes:
        lift_threshold: the contact counts as open when the floor clearance exceeds this (m): above the
            MJX floor's randomised offset (0.5 mm) plus the registration's and proprioception's errors.
    """

    lift_threshold: jax.Array | float = 1e-3

    def lost(self, clearance: jax.Array) -> jax.Array:
        """``()`` bool: the floor contact is open at a step of :func:`floor_clearance` ``clearance`` (m)."""
        return clearance > self.lift_threshold

    def command(
        self, g: jax.Array, g_plan: jax.Array, clearance: jax.Array, floor: Floor, max_trn: jax.Array | float
    ) -> tuple[jax.Array, jax.Array]:
        """``((3,) command, () bool lost)``: the plan's command ``g_plan`` while the contact holds, else the
        gripper pose ``g`` moved back along the floor normal by ``clearance`` (m), at most ``max_trn``, its
        angle held."""
        lost = self.lost(clearance)
        down = jnp.minimum(clearance, max_trn) * floor.normal()
        return jnp.where(lost, g - jnp.concatenate([down, jnp.zeros(1)]), g_plan), lost
