"""Keeping the floor contact: detect that it opened and press back along the floor normal before pushing on.

Every plan assumes the object rests on the floor; once it is off (a plan that lifted it, a floor lower
than the prior), the pushes it commands move the object rigidly with the gripper and achieve nothing. The
estimator cannot see it: its contact factors pull the estimated contact onto the floor. Touch and
proprioception can: the object pose they give together, the measured gripper pose composed with the
tactile measurement's relative pose, has its lowest point above the floor by its clearance
(:func:`floor_clearance`). That clearance carries the tactile pose's error along the grasp (an elongated
imprint fixes its position along itself poorly) and the floor prior's, both steady over an episode, so
it is taken against its lowest value so far (the episode starts resting on the floor): over
``lift_threshold`` above it the object has risen off the floor, and the gripper, instead of the plan's
step, moves back toward the floor by that rise (at most the per-step limit), keeping its angle, until the
rise is within ``release`` (hysteresis: a rise just under the threshold is not left open).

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
        lift_threshold: the contact counts as open when the floor clearance exceeds its lowest value so far
            by this (m): above the frame-to-frame error of the tactile pose along the grasp and of
            proprioception.
        release: once open, the contact counts as open until the rise is within this (m).
    """

    lift_threshold: jax.Array | float = 1.5e-3
    release: jax.Array | float = 3e-4

    @staticmethod
    def empty_state() -> tuple[jax.Array, jax.Array]:
        """Before an episode: the lowest clearance seen (none, ``inf``) and whether the contact is open."""
        return jnp.float32(jnp.inf), jnp.asarray(False)

    def lost(self, state: tuple[jax.Array, jax.Array], clearance: jax.Array):
        """``(state, () bool lost, () rise)`` at a step of :func:`floor_clearance` ``clearance`` (m): the rise
        above the lowest clearance so far; lost over ``lift_threshold``, or over ``release`` while lost."""
        lowest, was_lost = state
        lowest = jnp.minimum(lowest, clearance)
        rise = clearance - lowest
        lost = (rise > self.lift_threshold) | (was_lost & (rise > self.release))
        return (lowest, lost), lost, rise

    def command(
        self, g: jax.Array, g_plan: jax.Array, lost: jax.Array, rise: jax.Array, floor: Floor, max_trn
    ) -> jax.Array:
        """``(3,)`` the plan's command ``g_plan`` unless ``lost``, else the gripper pose ``g`` moved back along
        the floor normal by ``rise`` (m), at most ``max_trn``, its angle held."""
        down = jnp.minimum(rise, max_trn) * floor.normal()
        return jnp.where(lost, g - jnp.concatenate([down, jnp.zeros(1)]), g_plan)
