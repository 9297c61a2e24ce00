"""Keeping the floor contact: commands that do not lift it (:func:`pressed_command`, every step), and
detecting that it opened, to press back along the floor normal before pushing on (:class:`ContactKeeping`,
opt-in).

Every plan assumes the object rests on the floor; once it is off (a plan that lifted it, a floor lower
than the prior), the pushes it commands move the object rigidly with the gripper and achieve nothing. The
estimator cannot see it: its contact factors pull the estimated contact onto the floor. Touch and
proprioception can: the object pose they give together, the measured gripper pose composed with the
tactile measurement's relative pose, has its lowest point above the floor by its clearance
(:func:`floor_clearance`). That clearance carries the tactile pose's error along the grasp (an elongated
imprint fixes its position along itself poorly) and the floor prior's, steady over an episode, plus
frame-to-frame noise. So:

- the clearance is low-pass filtered (``smoothing``) and taken against a baseline, the lowest filtered
  value so far, which rises by ``leak`` per step (the lowest of noisy values drifts down over an episode,
  and a baseline that never rose would read later steps as lifted);
- over ``lift_threshold`` above the baseline the contact has opened: the gripper, instead of the plan's
  step, moves back toward the floor by the clearance's rise in all, at most ``max_trn`` per step, keeping
  its angle; then the baseline is reset to the current clearance (an object that was off the floor has
  come down with the gripper, one that was on it, a false alarm, has slid along the grasp, and pressing on
  would push it further);
- a step of the clearance larger than ``jump`` beyond the measured gripper's own rise along the floor
  normal is no motion but a change of the measurement (the tactile pose moving to another symmetric twin,
  or into the right basin): filter and baseline move with it.

Poses ``[x, y, theta]`` in W (m, rad).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc

from texterity_jax.geometry import Floor, compose, lowest_point, rotate
from texterity_jax.perception.measurement import TactileMeasurement

__all__ = ["ContactKeeping", "KeepingState", "contact_at", "floor_clearance", "pressed_command"]


def contact_at(g: jax.Array, g_est: jax.Array, c_est: jax.Array) -> jax.Array:
    """``(2,)`` the estimated contact ``c_est`` (in W, at the estimated ``(3,)`` gripper pose ``g_est``) moved
    with the gripper to its actual ``(3,)`` pose ``g``: where the relative command (``loop.next_command``)
    acts on it."""
    return g[:2] + rotate(g[2] - g_est[2], c_est - g_est[:2])


def pressed_command(
    g: jax.Array, g_cmd: jax.Array, g_est: jax.Array, c_est: jax.Array, floor: Floor, epsilon
) -> jax.Array:
    """``(3,)`` the command ``g_cmd`` moved along the floor normal, as little as needed, so that it carries the
    estimated contact at least ``epsilon`` (m) into the floor.

    The estimated ``(2,)`` contact ``c_est`` (in W, at the estimated ``(3,)`` gripper pose ``g_est``) is placed
    at the actual ``(3,)`` gripper pose ``g``, as the relative command (``loop.next_command``) places the plan's
    step, and carried rigidly by the motion ``g -> g_cmd``. The plan asks the same of itself (F_cm), but as a
    soft factor it trades a lift for predicted progress toward the goal; a lift the estimator cannot see
    (an imprint that does not fix the position along the grasp reads it as a slide) then compounds."""
    c = contact_at(g, g_est, c_est)
    carried = g_cmd[:2] + rotate(g_cmd[2] - g[2], c - g[:2])
    n = floor.normal()
    lift = jnp.maximum(jnp.dot(n, carried - c) + epsilon, 0.0)
    return g_cmd - jnp.concatenate([lift * n, jnp.zeros(1)])


def floor_clearance(hull: jax.Array, floor: Floor, gripper_pose: jax.Array, measurement: TactileMeasurement):
    """``()`` height (m) above ``floor`` of the lowest ``(H, 2)`` hull point of the object at the measured
    ``(3,)`` gripper pose and the measurement's relative pose (``X_reg``: the registered pose, the MAP
    where the mask did not register); negative when penetrating."""
    return lowest_point(compose(gripper_pose, measurement.X_reg), hull, floor)[0]


class KeepingState(NamedTuple):
    """Contact keeping's state, ``()`` leaves (m)."""

    clearance: jax.Array
    """the last floor clearance."""
    gripper_height: jax.Array
    """the last measured gripper height along the floor normal."""
    filtered: jax.Array
    """the low-pass filtered floor clearance."""
    baseline: jax.Array
    """the lowest filtered clearance so far, risen by ``leak`` per step since (``inf`` before the first)."""
    budget: jax.Array
    """press-back distance left; positive while the contact counts as open."""


@jdc.pytree_dataclass
class ContactKeeping:
    """Settings of contact keeping (traced).

    Attributes:
        lift_threshold: the contact counts as open when the filtered clearance exceeds the baseline by this
            (m): above the frame-to-frame error of the tactile pose along the grasp and of proprioception.
        release: an open contact counts as closed again once the rise is within this (m).
        smoothing: weight of the newest clearance in the filter (1: no filter).
        leak: how fast the baseline rises toward the filtered clearance (m per step).
        jump: a step of the clearance larger than this (m) beyond the gripper's rise moves filter and baseline
            with it.
    """

    lift_threshold: jax.Array | float = 1.5e-3
    release: jax.Array | float = 3e-4
    smoothing: jax.Array | float = 0.5
    leak: jax.Array | float = 2e-5
    jump: jax.Array | float = 2.5e-3

    @staticmethod
    def empty_state() -> KeepingState:
        """Before an episode: no clearance seen, the contact closed."""
        f32 = jnp.float32
        return KeepingState(f32(0.0), f32(0.0), f32(0.0), f32(jnp.inf), f32(0.0))

    def update(
        self, state: KeepingState, clearance: jax.Array, gripper_pose: jax.Array, floor: Floor, max_trn
    ) -> tuple[KeepingState, jax.Array, jax.Array]:
        """``(state, () rise, () press)`` at a step of :func:`floor_clearance` ``clearance`` (m) and the measured
        ``(3,)`` gripper pose in W: the filtered clearance's rise over the baseline, and how far to press back
        toward the floor this step (0 while the contact is closed; at most ``max_trn``)."""
        first = jnp.isinf(state.baseline)
        height = jnp.dot(floor.normal(), gripper_pose[:2])
        step = (clearance - state.clearance) - (height - state.gripper_height)
        shift = jnp.where(jnp.abs(step) > self.jump, step, 0.0)
        last = state.filtered + shift
        filtered = jnp.where(first, clearance, last + self.smoothing * (clearance - last))
        baseline = jnp.where(first, filtered, jnp.minimum(state.baseline + shift + self.leak, filtered))
        rise = filtered - baseline
        was_open = state.budget > 0
        # the press: the clearance's own rise, which the filter's lag would understate
        budget = jnp.where(
            ~was_open & (rise > self.lift_threshold), jnp.maximum(rise, clearance - baseline), state.budget
        )
        opened = budget > 0
        budget = jnp.where(rise <= self.release, 0.0, budget)
        press = jnp.clip(jnp.minimum(rise, max_trn), 0.0, budget)
        left = budget - press
        baseline = jnp.where(opened & (left <= 0), filtered, baseline)  # an open contact closes: re-baseline
        return KeepingState(clearance, height, filtered, baseline, jnp.maximum(left, 0.0)), rise, press

    @staticmethod
    def command(g: jax.Array, g_plan: jax.Array, press: jax.Array, floor: Floor) -> jax.Array:
        """``(3,)`` the plan's command ``g_plan`` where ``press`` is 0, else the gripper pose ``g`` moved back
        along the floor normal by ``press`` (m), its angle held."""
        down = press * floor.normal()
        return jnp.where(press > 0, g - jnp.concatenate([down, jnp.zeros(1)]), g_plan)
