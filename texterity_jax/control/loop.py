"""Closed loop on the friction-model plant: the estimator-controller drives a simulated gripper.

The plant is ``friction.step`` with its own (true) parameters, which differ from the estimator's prior.
Each step the plan's first step is commanded (``next_command``: relative to the estimated gripper pose,
clipped to a per-step motion limit; held still while the estimate is within half the success tolerances
of the goal, ``estimate_at_goal``), the plant moves the object, the sensor renders the contact mask of
the true relative pose (with pixel flips as noise), the single-shot model turns it into evidence, and the
estimator absorbs the noisy gripper pose and the evidence. The whole episode is one ``lax.scan``: jit it,
vmap it over episodes.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.estimation.estimator import Estimate, EstimatorController, Goal, goal_twin
from texterity_jax.estimation.solver import SolveStatus
from texterity_jax.friction.model import FrictionParams
from texterity_jax.friction.model import step as plant_step
from texterity_jax.geometry import Floor, between, compose, lowest_point, relative, to_se2, to_xyt, wrap_angle
from texterity_jax.metrics import error_summary
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.single_shot import SingleShotModel, log_likelihood
from texterity_jax.sensing.sensor import SensorModel, render_mask

__all__ = [
    "PlantNoise",
    "Episode",
    "resting_start",
    "next_command",
    "run_episode",
    "run_batch",
    "perturbed_params",
    "TOL_TRN",
    "TOL_ROT",
    "HOLD_FRACTION",
    "goal_errors",
    "estimate_at_goal",
    "goal_reached",
    "episode_summary",
]


class PlantNoise(NamedTuple):
    """Measurement noise: gripper pose std ``(3,)`` (m, m, rad) and mask pixel flip probability."""

    gripper: jax.Array = jnp.array([1e-4, 1e-4, 1e-3])
    flip: float = 0.01


class Episode(NamedTuple):
    """A closed-loop episode, ``T`` steps (poses in W; relative poses in the gripper frame).

    gripper / object / contact: true states ``(T, 3) / (T, 3) / (T, 2)``; estimate: ``(T, 3)`` continuous
    relative-pose estimate; discrete: ``(T, 3)`` discrete-filter MAP; single_shot: ``(T, 3)`` single-shot
    MAP; estimate_object: ``(T, 3)`` estimated object pose in W; params: ``(T, 2)`` estimated
    ``[F_max/M_max, mu]``; status / plan_status: the estimation and planning solves' statuses (``(T,)``
    leaves).
    """

    gripper: jax.Array
    object: jax.Array
    contact: jax.Array
    estimate: jax.Array
    discrete: jax.Array
    single_shot: jax.Array
    estimate_object: jax.Array
    params: jax.Array
    status: SolveStatus
    plan_status: SolveStatus


def resting_start(obj: ObjectModel, floor: Floor, gripper_pose: jax.Array, X: jax.Array):
    """Shift the gripper along the floor normal so the object at relative pose ``X`` rests on the floor.

    Returns ``(g0, o0, c0)``: gripper pose, object pose (``(3,)`` in W) and contact point ``(2,)``.
    """
    o = compose(gripper_pose, X)
    d, _ = lowest_point(o, obj.hull, floor)
    shift = jnp.concatenate([-d * floor.normal(), jnp.zeros(1)])
    g0, o0 = gripper_pose + shift, o + shift
    return g0, o0, lowest_point(o0, obj.hull, floor)[1]


def next_command(
    g: jax.Array, estimate: Estimate, max_trn: float, max_rot: float, hold: jax.Array | bool = False
) -> jax.Array:
    """The gripper pose to command next, ``(3,)`` in W; ``g`` itself while ``hold`` (e.g.
    :func:`estimate_at_goal`: pushing on would slide the object on past the goal).

    The plan's first step is taken as a motion relative to the estimated current gripper pose
    (``log(g_est^-1 plan[0])``, in the gripper frame), clipped to the per-step limits (the whole twist
    scaled) and applied to the gripper's actual pose ``g`` (the last command, which a position-controlled
    arm holds). Relative, so the proprioceptive noise in ``g_est`` does not enter the motion: the plan
    pushes into the floor by a few hundredths of a millimetre per step, below that noise, and an
    absolute command lifted the object off the floor on about half the steps.
    """
    d = between(estimate.gripper, estimate.plan[0])
    scale = jnp.minimum(max_trn / (jnp.linalg.norm(d[:2]) + 1e-12), max_rot / (jnp.abs(d[2]) + 1e-12))
    scale = jnp.minimum(1.0, scale)
    return jnp.where(hold, g, to_xyt(to_se2(g) @ type(to_se2(g)).exp(d * scale)))


TOL_TRN = 2e-3
"""Success tolerance (m) on the relative position and the contact location."""
TOL_ROT = float(np.deg2rad(3.0))
"""Success tolerance (rad) on the relative and the world angle."""
HOLD_FRACTION = 0.5
"""The controller holds still once the *estimate* is within this fraction of the success tolerances."""


def goal_errors(
    gripper: jax.Array, obj: jax.Array, contact: jax.Array, goal: Goal, floor: Floor, symmetries: jax.Array | None
) -> dict:
    """Errors of a state (gripper and object poses ``(3,)`` and contact ``(2,)`` in W) against ``goal``, on
    its active components (m, rad; 0 for the others): ``relative_trn`` (position offset ``[dx, dy]`` in
    the goal pose's frame), ``relative_rot``, ``orientation`` (world angle), ``contact`` (along the floor).
    With the object's ``(M, 3)`` ``symmetries`` the goal's twin nearest the state counts
    (``estimator.goal_twin``)."""
    if symmetries is not None:
        goal = goal_twin(goal, jnp.asarray(symmetries, jnp.float32), gripper, obj)
    d = relative(goal.relative, relative(gripper, obj))  # the relative pose in the goal's frame
    return {
        "relative_trn": jnp.linalg.norm(d[:2] * goal.relative_mask[:2]),
        "relative_rot": jnp.abs(d[2]) * goal.relative_mask[2],
        "orientation": jnp.abs(wrap_angle(obj[2] - goal.orientation)) * goal.use_orientation,
        "contact": jnp.abs(floor.tangent() @ (contact - goal.contact)) * goal.use_contact,
    }


def _within(errors: dict, tol_trn, tol_rot) -> jax.Array:
    return (
        (errors["relative_trn"] <= tol_trn)
        & (errors["relative_rot"] <= tol_rot)
        & (errors["orientation"] <= tol_rot)
        & (errors["contact"] <= tol_trn)
    )


def estimate_at_goal(
    estimate: Estimate, goal: Goal, floor: Floor, symmetries: jax.Array | None, fraction: float = HOLD_FRACTION
) -> jax.Array:
    """Whether the estimated state is within ``fraction`` of the success tolerances of ``goal`` (bool)."""
    errors = goal_errors(estimate.gripper, estimate.object, estimate.contact, goal, floor, symmetries)
    return _within(errors, fraction * TOL_TRN, fraction * TOL_ROT)


def run_episode(
    ctrl: EstimatorController,
    single_shot: SingleShotModel,
    sensor: SensorModel,
    obj: ObjectModel,
    plant: FrictionParams,
    goal: Goal,
    g0: jax.Array,
    X0: jax.Array,
    steps: int,
    key: jax.Array,
    noise: PlantNoise = PlantNoise(),  # noqa: B008 - immutable
    max_trn: float = 1e-3,
    max_rot: float = 0.035,
) -> Episode:
    """Run ``steps`` closed-loop steps from the object at relative pose ``X0`` resting on the floor below
    gripper pose ``g0`` (only its x and angle matter: its height is solved)."""
    floor = ctrl.floor
    g, o, c = resting_start(obj, floor, g0, X0)

    def observe(g_true, o_true, k):
        k_g, k_m = jax.random.split(k)
        mask = render_mask(sensor, obj, relative(g_true, o_true))
        mask = mask ^ (jax.random.uniform(k_m, mask.shape) < noise.flip)
        g_meas = g_true + jax.random.normal(k_g, (3,)) * noise.gripper
        return g_meas, log_likelihood(single_shot, mask), mask

    cells = ctrl.discrete.poses

    def body(carry, k):
        g, o, c, est_state = carry
        g_meas, ev, mask = observe(g, o, k)
        est_state, est = ctrl.step(est_state, g_meas, ev, goal, mask=mask)
        out = (
            g,
            o,
            c,
            est.relative,
            est.discrete,
            cells[jnp.argmax(ev)],
            est.object,
            jnp.stack([est.params.ratio, est.params.mu]),
            est.status,
            est.plan_status,
        )
        g_cmd = next_command(g, est, max_trn, max_rot, estimate_at_goal(est, goal, floor, ctrl.symmetries))
        res = plant_step(g, o, c, g_cmd, plant, obj.hull, floor)
        return (g_cmd, res.o_next, res.c_next, est_state), out

    _, out = jax.lax.scan(body, (g, o, c, ctrl.empty_state()), jax.random.split(key, steps))
    return Episode(*out)


def goal_reached(
    ep: Episode,
    goal: Goal,
    floor: Floor,
    tol_trn: float = TOL_TRN,
    tol_rot: float = TOL_ROT,
    symmetries: jax.Array | None = None,
) -> dict:
    """Success test on the final true state: relative pose within 2 mm / 3 deg of the goal, world angle
    within 3 deg and contact within 2 mm along the floor where the goal has them (:func:`goal_errors`).
    Returns the flag and the errors (m, rad; 0 for components the goal does not have)."""
    errors = goal_errors(ep.gripper[-1], ep.object[-1], ep.contact[-1], goal, floor, symmetries)
    return {"success": _within(errors, tol_trn, tol_rot), **errors}


def episode_summary(ep: Episode, goal: Goal, obj: ObjectModel, floor: Floor) -> dict:
    """Host-side record of one (unbatched) episode: success and final errors of :func:`goal_reached`
    (mm, deg), the mean normalized error of the continuous, discrete and single-shot relative-pose
    estimates against the truth (nearest symmetric twin, ``metrics.error_summary``), the final
    continuous-estimate error, and the solver's statuses (counts per ``solver.Status`` code)."""
    truth = relative(ep.gripper, ep.object)
    reached = goal_reached(ep, goal, floor, symmetries=obj.symmetries)
    l_obj = float(obj.l_obj)
    errors = {
        name: error_summary(est, truth, l_obj, symmetries=obj.symmetries)
        for name, est in (("continuous", ep.estimate), ("discrete", ep.discrete), ("single_shot", ep.single_shot))
    }
    final = error_summary(ep.estimate[-1:], truth[-1:], l_obj, symmetries=obj.symmetries)
    codes = np.asarray(ep.status.status)
    return {
        "success": bool(reached["success"]),
        "final_relative_trn_mm": 1e3 * float(reached["relative_trn"]),
        "final_relative_rot_deg": float(np.rad2deg(reached["relative_rot"])),
        "final_orientation_deg": float(np.rad2deg(reached["orientation"])),
        "final_contact_mm": 1e3 * float(reached["contact"]),
        "errors": errors,
        "final_estimate_error": final,
        "steps": int(codes.shape[0]),
        "solver_status_counts": {str(c): int((codes == c).sum()) for c in range(3)},
        "finite": bool(np.all(np.isfinite(np.asarray(ep.estimate)))),
    }


@functools.partial(jax.jit, static_argnames=("steps",))
def run_batch(
    ctrl: EstimatorController,
    single_shot: SingleShotModel,
    sensor: SensorModel,
    obj: ObjectModel,
    plants: FrictionParams,
    goals: Goal,
    g0s: jax.Array,
    X0s: jax.Array,
    steps: int,
    keys: jax.Array,
    noise: PlantNoise = PlantNoise(),  # noqa: B008 - immutable
    max_trn: float = 1e-3,
    max_rot: float = 0.035,
) -> Episode:
    """:func:`run_episode` vmapped over ``B`` episodes of one object: ``plants`` and ``goals`` with
    ``(B, ...)`` leaves, ``g0s`` / ``X0s`` ``(B, 3)``, ``keys`` ``(B, 2)``; returns ``(B, T, ...)`` leaves.
    One compilation per (object, sensor, grid, ``B``, ``steps``)."""
    one = lambda p, goal, g0, X0, k: run_episode(  # noqa: E731
        ctrl, single_shot, sensor, obj, p, goal, g0, X0, steps, k, noise, max_trn, max_rot
    )
    return jax.vmap(one)(plants, goals, g0s, X0s, keys)


def perturbed_params(prior: FrictionParams, key: jax.Array, spread: float = 0.3) -> FrictionParams:
    """Plant parameters off the prior: each of ``ratio`` and ``mu`` times an independent factor drawn
    uniformly in ``[1 - spread, 1 + spread]`` (scalar leaves; vmap the key for a batch)."""
    f = jax.random.uniform(key, (2,), minval=1.0 - spread, maxval=1.0 + spread)
    return FrictionParams(ratio=prior.ratio * f[0], mu=prior.mu * f[1])
