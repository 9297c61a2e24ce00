"""Pivoting before turning: when the floor cannot turn the object the way the goal needs, roll the grasp about
the floor contact until it can.

Pressed into the floor, the object slips in the grasp with the moment of the floor's push about the pad
centre (the gripper origin): ``cross(r, n)`` for the contact's offset ``r`` from the pad centre and the floor
normal ``n``. Turning it the other way needs the floor's friction to outweigh that moment, a friction
coefficient above ``tan(alpha)`` (``alpha``: the contact's tilt off straight below the pad centre) with the
grasp's own force limit on top; on a slippery floor pressing then turns the object the wrong way, however
the plan moves. A rigid roll of gripper and object about the contact costs no moment and changes
``alpha``. So while the turn the goal needs is against the push, and ``tan(alpha)`` exceeds the estimated
friction over a margin (``EstimatorConfig.pivot_margin``), the gripper rolls about the estimated contact
instead of taking the plan's step (:func:`pivot_command`); then the plan turns the object with friction to
spare. Only on a steady estimate (:func:`steady_estimate`): a roll about a look-alike's contact lifts the
object off the floor, and the estimator, which holds it on the floor, cannot see the lift.

Only for goals without a world angle (``Goal.use_orientation`` 0): the roll changes the object's angle in W.
Poses ``[x, y, theta]`` in W (m, rad).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from texterity_jax.control.contact import contact_at
from texterity_jax.estimation.estimator import Estimate, EstimatorState, Goal, goal_twin
from texterity_jax.geometry import Floor, rotate, wrap_angle

__all__ = ["STEADY_ROT", "pivot_command", "steady_estimate"]

STEADY_ROT = 0.17
"""rad (about 10 deg): the registrations of a steady estimate agree with it this closely; a look-alike of the
sensed part is several times farther."""


def steady_estimate(window: EstimatorState, relative: jax.Array, slots) -> jax.Array:
    """``()`` bool: the latest ``slots`` slots of the estimator's ``window`` are filled and registered the
    object within :data:`STEADY_ROT` of the estimated ``(3,)`` relative pose's angle."""
    P = window.X_reg.shape[0]
    recent = jnp.arange(P) >= P - slots
    agree = window.filled & (jnp.abs(wrap_angle(window.X_reg[:, 2] - relative[2])) <= STEADY_ROT)
    return jnp.all(agree | ~recent)


def pivot_command(
    g: jax.Array,
    g_cmd: jax.Array,
    estimate: Estimate,
    goal: Goal,
    floor: Floor,
    symmetries: jax.Array | None,
    max_rot,
    tol_rot,
    margin,
    steady=True,
) -> tuple[jax.Array, jax.Array]:
    """``((3,) command, () bool pivoting)``: the plan's command ``g_cmd``, or, where the goal's turn is against
    the floor's push and needs more friction than ``estimate.params.mu / margin``, the actual ``(3,)`` gripper
    pose ``g`` rolled about the estimated contact by at most ``max_rot`` (rad) toward ``tan(alpha) = mu /
    margin`` (``EstimatorConfig.pivot_margin``; 0: never roll). No roll once the estimated relative angle is
    within ``tol_rot`` (rad) of the goal's; with the object's ``(M, 3)`` ``symmetries``, of the goal's twin
    nearest the estimate (``estimator.goal_twin``), the one the plan heads for. ``steady``: ``()`` bool, no
    roll unless true (:func:`steady_estimate`)."""
    if symmetries is not None:
        goal = goal_twin(goal, jnp.asarray(symmetries, jnp.float32), estimate.gripper, estimate.object)
    n = floor.normal()
    r = estimate.contact - estimate.gripper[:2]  # the contact from the pad centre, in W
    push = r[0] * n[1] - r[1] * n[0]  # cross(r, n): the sign the floor's push turns the object in the grasp
    below = -jnp.dot(r, n)
    turn = wrap_angle(goal.relative[2] - estimate.relative[2]) * goal.relative_mask[2]
    tilt = jnp.arctan2(jnp.abs(push), below)
    target = jnp.arctan2(estimate.params.mu, margin)
    against = (turn * push < 0) & (below > 0) & (jnp.abs(turn) > tol_rot) & (goal.use_orientation == 0)
    pivoting = against & (tilt > target) & steady
    # rolling by phi turns r by phi; toward straight below: against the sign of the push
    phi = -jnp.sign(push) * jnp.minimum(tilt - target, max_rot)
    c = contact_at(g, estimate.gripper, estimate.contact)
    rolled = jnp.concatenate([c + rotate(phi, g[:2] - c), (g[2] + phi)[None]])
    return jnp.where(pivoting, rolled, g_cmd), pivoting
