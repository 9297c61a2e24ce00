"""The closed loop: sense -> estimate -> command, one function for every plant.

Each control step the plant (``control.plants``) shows its tactile frame and the measured gripper pose; the
tactile front-end (``perception.frontend``) turns the frame into a tactile measurement, using the
estimator's prediction to pick a symmetric twin; the estimator-controller absorbs it and re-plans; the
plan's first step, relative to the estimated gripper pose and clipped to per-step motion limits
(:func:`next_command`; held while the estimate is at the goal, :func:`estimate_at_goal`; a roll about the
floor contact instead where the floor cannot turn the object the way the goal needs, ``pivot.pivot_command``),
moved along the floor normal where it would lift the estimated contact (``contact.pressed_command``), goes to
the plant.
:func:`run_episodes` runs a batch of episodes, ``vmap``-ed: as one ``lax.scan`` per episode where the
plant allows (``Plant.scan``), else stepped from the host with two jitted calls per control step (the MJX
plant: one scan holding physics and estimator compiles for minutes).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.control.contact import ContactKeeping, floor_clearance, pressed_command
from texterity_jax.control.hypotheses import HypothesesState, MultiHypothesis
from texterity_jax.control.pivot import pivot_command, steady_estimate
from texterity_jax.control.plants import Plant
from texterity_jax.estimation.estimator import Estimate, EstimatorController, EstimatorState, Goal, goal_twin
from texterity_jax.estimation.solver import SolveStatus
from texterity_jax.geometry import Floor, between, relative, to_se2, to_xyt, wrap_angle
from texterity_jax.metrics import error_summary
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.frontend import FrontendState, TactileFrontend
from texterity_jax.perception.measurement import TactileMeasurement
from texterity_jax.sharding import Devices, batch_mesh, padded_size, replicate, shard_batch

__all__ = [
    "Episode",
    "empty_state",
    "update",
    "online_update",
    "control_step",
    "run_episodes",
    "next_command",
    "TOL_TRN",
    "TOL_ROT",
    "HOLD_FRACTION",
    "goal_errors",
    "estimate_at_goal",
    "goal_reached",
    "episode_summary",
]


class Episode(NamedTuple):
    """Closed-loop episodes, ``(B, T, ...)`` leaves (``(T, ...)`` for one; poses in W, relative poses in
    the gripper frame).

    gripper / object / contact: true states at each observation, ``(T, 3) / (T, 3) / (T, 2)``; in_contact:
    ``(T,)`` the object touches the floor; estimate: ``(T, 3)`` continuous relative-pose estimate;
    discrete: ``(T, 3)`` discrete MAP; single_shot: ``(T, 3)`` single-shot MAP cell; estimate_object:
    ``(T, 3)`` estimated object pose in W; params: ``(T, 2)`` estimated ``[F_max/M_max, mu]``; status /
    plan_status: the estimation and planning solves' statuses (``(T,)`` leaves); pressing: ``(T,)`` the
    command pressed back onto the floor instead of the plan's (``contact.ContactKeeping``); leader: ``(T,)``
    int32 the hypothesis planned on (``hypotheses.MultiHypothesis``; 0 without); pivoting: ``(T,)`` the command
    rolled the grasp about the floor contact instead of the plan's step (``pivot.pivot_command``);
    final_params_log_std: ``(2,)`` (no time axis) the posterior std of ``log params`` after the last step
    (``EstimatorController.friction_log_std`` of the leader's window: once per episode, it costs a
    linearisation). These four ``None`` in records built by hand, and the last in each step's record of
    :func:`control_step`.
    """

    gripper: jax.Array
    object: jax.Array
    contact: jax.Array
    in_contact: jax.Array
    estimate: jax.Array
    discrete: jax.Array
    single_shot: jax.Array
    estimate_object: jax.Array
    params: jax.Array
    status: SolveStatus
    plan_status: SolveStatus
    pressing: jax.Array | None = None
    leader: jax.Array | None = None
    pivoting: jax.Array | None = None
    final_params_log_std: jax.Array | None = None


def empty_state(
    ctrl: EstimatorController, hypotheses: MultiHypothesis | None = None, keeping: ContactKeeping | None = None
):
    """The estimator's state before an episode: ``ctrl.empty_state()``, or the tracker's of ``hypotheses``;
    with ``keeping`` paired with contact keeping's (``ContactKeeping.empty_state``), as :func:`control_step`
    takes it."""
    state = ctrl.empty_state() if hypotheses is None else hypotheses.empty_state(ctrl)
    return state if keeping is None else (state, keeping.empty_state())


def update(
    frontend: TactileFrontend,
    ctrl: EstimatorController,
    fstate: FrontendState,
    state: EstimatorState,
    gripper_pose: jax.Array,
    evidence: jax.Array,
    goal: Goal,
    mask: jax.Array | None = None,
    plan: bool = True,
    hypotheses: MultiHypothesis | None = None,
) -> tuple[FrontendState, EstimatorState | HypothesesState, TactileMeasurement, Estimate]:
    """One online update: the front-end measures the frame (``(S,)`` evidence, optional ``(rows, cols)``
    mask) with the estimator's prediction for the measured ``(3,)`` gripper pose, then the estimator
    absorbs the measurement and re-plans toward ``goal`` (``plan``: static bool). With ``hypotheses``,
    ``state`` is its tracker's (:func:`empty_state`) and the update is ``MultiHypothesis.update``: the
    measurement and estimate returned are the leader's."""
    if hypotheses is not None:
        return hypotheses.update(frontend, ctrl, fstate, state, gripper_pose, evidence, goal, mask, plan)
    predicted = ctrl.predict(state, gripper_pose)
    fstate, measurement = frontend.step(fstate, gripper_pose, evidence, mask, predicted)
    state, estimate = ctrl.step(state, gripper_pose, measurement, goal, plan)
    return fstate, state, measurement, estimate


def online_update(
    frontend: TactileFrontend, ctrl: EstimatorController, plan: bool = True, hypotheses: MultiHypothesis | None = None
):
    """:func:`update` jitted with the front-end, the controller and ``hypotheses`` compiled in (behind an
    optimization barrier, so it computes exactly as with them as arguments): a
    ``(fstate, state, gripper_pose, evidence, goal, mask=None) -> (fstate, state, measurement, estimate)``
    for an online loop, where each call then passes only what changes. Build it once and reuse it."""

    def bound(fstate, state, gripper_pose, evidence, goal, mask=None):
        fe, c, h = jax.lax.optimization_barrier((frontend, ctrl, hypotheses))
        return update(fe, c, fstate, state, gripper_pose, evidence, goal, mask, plan, h)

    return jax.jit(bound)


def control_step(
    plant: Plant,
    frontend: TactileFrontend,
    ctrl: EstimatorController,
    goal: Goal,
    conditions: Any,
    plant_state: Any,
    fstate: FrontendState,
    state: EstimatorState,
    key: jax.Array,
    max_trn,
    max_rot,
    hypotheses: MultiHypothesis | None = None,
    keeping: ContactKeeping | None = None,
) -> tuple[FrontendState, EstimatorState | HypothesesState, Episode, jax.Array]:
    """Sense, estimate and command for one episode: ``(front-end state, estimator state, this step's
    record (an :class:`Episode` of scalars), (3,) gripper command)``. ``hypotheses``: track several
    (:func:`update`); ``keeping``: press back onto the floor where the contact opened
    (``contact.ContactKeeping``) instead of the plan's step (``state`` then :func:`empty_state`'s pair)."""
    truth = plant.truth(conditions, plant_state)
    obs = plant.observe(conditions, plant_state, key)
    evidence = frontend.raw_evidence(obs.mask)
    if keeping is not None:
        state, kept = state
    fstate, state, meas, est = update(
        frontend, ctrl, fstate, state, obs.gripper, evidence, goal, obs.mask, hypotheses=hypotheses
    )
    window = _planned_window(state, hypotheses)
    hold = estimate_at_goal(est, goal, ctrl.floor, ctrl.symmetries)
    g_cmd = next_command(truth.gripper, est, max_trn, max_rot, hold)
    g_cmd, pivoting = pivot_command(
        truth.gripper,
        g_cmd,
        est,
        goal,
        ctrl.floor,
        ctrl.symmetries,
        max_rot,
        HOLD_FRACTION * TOL_ROT,
        ctrl.config.pivot_margin,
        steady_estimate(window, est.relative, ctrl.config.pivot_steady),
    )
    pressed = pressed_command(truth.gripper, g_cmd, est.gripper, est.contact, ctrl.floor, ctrl.config.cm_epsilon)
    g_cmd = jnp.where(hold, g_cmd, pressed)
    leader = jnp.int32(0) if hypotheses is None else state.leader
    pressing = jnp.asarray(False)
    if keeping is not None:
        clearance = floor_clearance(ctrl.hull, ctrl.floor, obs.gripper, meas)
        kept, _, press = keeping.update(kept, clearance, obs.gripper, ctrl.floor, max_trn)
        g_cmd = keeping.command(truth.gripper, g_cmd, press, ctrl.floor)
        pressing = press > 0
        state = (state, kept)
    record = Episode(
        gripper=truth.gripper,
        object=truth.object,
        contact=truth.contact,
        in_contact=truth.in_contact,
        estimate=est.relative,
        discrete=meas.discrete,
        single_shot=frontend.discrete.poses[jnp.argmax(evidence)],
        estimate_object=est.object,
        params=jnp.stack([est.params.ratio, est.params.mu]),
        status=est.status,
        plan_status=est.plan_status,
        pressing=pressing,
        leader=leader,
        pivoting=pivoting,
    )
    return fstate, state, record, g_cmd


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


def _final_log_std(ctrl: EstimatorController, state, hypotheses: MultiHypothesis | None, keeping) -> jax.Array:
    """``(2,)`` ``EstimatorController.friction_log_std`` of the window the controller plans on in ``state``
    (:func:`control_step`'s: paired with contact keeping's where ``keeping``, the tracker's where
    ``hypotheses``)."""
    return ctrl.friction_log_std(_planned_window(state[0] if keeping is not None else state, hypotheses))


def _planned_window(state, hypotheses: MultiHypothesis | None) -> EstimatorState:
    """The estimator window the controller plans on: ``state`` itself, or the tracker's leader's where
    ``hypotheses``."""
    return state if hypotheses is None else jax.tree.map(lambda a: a[state.leader], state.estimator)


def _episode_scan(
    plant, frontend, ctrl, goal, conditions, g0, X0, key, max_trn, max_rot, hypotheses, keeping, *, steps: int
) -> Episode:
    """One whole episode as a ``lax.scan`` (plants with ``scan``)."""

    def body(carry, k):
        plant_state, fstate, state = carry
        args = (plant, frontend, ctrl, goal, conditions, plant_state, fstate, state, k, max_trn, max_rot)
        fstate, state, record, g_cmd = control_step(*args, hypotheses, keeping)
        return (plant.advance(conditions, plant_state, g_cmd), fstate, state), record

    init = (plant.start(conditions, g0, X0), frontend.empty_state(), empty_state(ctrl, hypotheses, keeping))
    (_, _, state), records = jax.lax.scan(body, init, jax.random.split(key, steps))
    return records._replace(final_params_log_std=_final_log_std(ctrl, state, hypotheses, keeping))


@functools.partial(jax.jit, static_argnames=("steps",))
def _scan_batch(plant, frontend, ctrl, goals, conditions, g0s, X0s, keys, max_trn, max_rot, hyp, keeping, *, steps):
    one = functools.partial(_episode_scan, steps=steps)
    axes = (None, None, None, 0, 0, 0, 0, 0, None, None, None, None)
    args = (plant, frontend, ctrl, goals, conditions, g0s, X0s, keys, max_trn, max_rot, hyp, keeping)
    return jax.vmap(one, in_axes=axes)(*args)


@jax.jit
def _start_batch(plant, conditions, g0s, X0s):
    return jax.vmap(plant.start)(conditions, g0s, X0s)


@jax.jit
def _step_batch(plant, frontend, ctrl, goals, conditions, plant_state, fstate, state, keys, max_trn, max_rot, hyp, kp):
    axes = (None, None, None, 0, 0, 0, 0, 0, 0, None, None, None, None)
    return jax.vmap(control_step, in_axes=axes)(
        plant, frontend, ctrl, goals, conditions, plant_state, fstate, state, keys, max_trn, max_rot, hyp, kp
    )


@jax.jit
def _final_log_std_batch(ctrl, state, hyp, keeping):
    return jax.vmap(_final_log_std, in_axes=(None, 0, None, None))(ctrl, state, hyp, keeping)


@jax.jit
def _advance_batch(plant, conditions, plant_state, g_cmd):
    return jax.vmap(plant.advance)(conditions, plant_state, g_cmd)


def run_episodes(
    plant: Plant,
    frontend: TactileFrontend,
    ctrl: EstimatorController,
    goals: Goal,
    conditions: Any,
    g0s: jax.Array,
    X0s: jax.Array,
    steps: int,
    keys: jax.Array,
    *,
    max_trn: float = 1e-3,
    max_rot: float = 0.035,
    batch_size: int | None = None,
    devices: Devices = None,
    hypotheses: MultiHypothesis | None = None,
    keeping: ContactKeeping | None = None,
) -> Episode:
    """Run ``B`` closed-loop episodes on ``plant``, vmapped over episodes.

    Args:
        plant: the plant (``control.plants.FrictionPlant``, ``sim.plant.MjxPlant``, ...).
        frontend: the tactile front-end of the object and sensor.
        ctrl: the estimator-controller (its floor is the estimator's prior).
        goals: a :class:`Goal` with ``(B, ...)`` leaves.
        conditions: the plant's per-episode conditions, ``(B, ...)`` leaves.
        g0s: ``(B, 3)`` gripper poses in W before the start; only x and angle matter (the height is solved so
            the object at ``X0`` rests on the floor).
        X0s: ``(B, 3)`` initial relative poses.
        steps: control steps ``T``.
        keys: ``(B, 2)`` PRNG keys (measurement noise).
        max_trn, max_rot: per-step gripper motion limits (m, rad).
        batch_size: episodes vmapped together (default all ``B``); the rest run chunk after chunk, each
            padded to the same size (no recompilation).
        devices: each chunk is split over these (``sharding.Devices``; default every local device).
        hypotheses: track several hypotheses (``hypotheses.MultiHypothesis``; default one window).
        keeping: press back onto the floor where the contact opened (``contact.ContactKeeping``; default
            off).

    Returns:
        An :class:`Episode` with ``(B, T, ...)`` leaves (``final_params_log_std`` ``(B, 2)``).
    """
    g0s, X0s = jnp.asarray(g0s, jnp.float32), jnp.asarray(X0s, jnp.float32)
    B = g0s.shape[0] if g0s.ndim == 2 else -1
    if g0s.shape != (B, 3) or X0s.shape != (B, 3) or keys.shape[0] != B:
        raise ValueError(
            f"run_episodes: expected g0s, X0s (B, 3) and keys (B, 2), got {g0s.shape}, {X0s.shape}, {keys.shape}"
        )
    if steps < 1:
        raise ValueError(f"run_episodes steps: expected >= 1, got {steps}")
    mesh = batch_mesh(devices)
    size = padded_size(B if batch_size is None else max(1, min(int(batch_size), B)), mesh.size)
    limits = (jnp.float32(max_trn), jnp.float32(max_rot))
    plant, frontend, ctrl, hypotheses, keeping = replicate((plant, frontend, ctrl, hypotheses, keeping), mesh)
    options = (hypotheses, keeping)
    chunks = []
    for lo in range(0, B, size):
        # the last chunk is padded with copies of its last episode (same shapes: no recompilation)
        idx = jnp.minimum(jnp.arange(lo, lo + size), B - 1)
        take = lambda a, idx=idx: a[idx]  # noqa: E731
        (goal_c, cond_c, key_c, g0_c, X0_c), _ = shard_batch(
            tuple(jax.tree.map(take, t) for t in (goals, conditions, keys, g0s, X0s)), mesh
        )
        if plant.scan:
            args = (plant, frontend, ctrl, goal_c, cond_c, g0_c, X0_c, key_c, *limits, *options)
            records = _scan_batch(*args, steps=steps)
        else:
            args = (plant, frontend, ctrl, goal_c, cond_c, g0_c, X0_c, key_c, limits, options, steps, size, mesh)
            records = _host_loop(*args)
        keep = min(size, B - lo)
        chunks.append(jax.tree.map(lambda a, keep=keep: a[:keep], records))
    return jax.tree.map(lambda *a: jnp.concatenate(a), *chunks)


def _host_loop(plant, frontend, ctrl, goals, conditions, g0s, X0s, keys, limits, options, steps, size, mesh) -> Episode:
    """A chunk of episodes stepped from the host: per control step one jitted sense + estimate + plan and
    one jitted plant advance (compiled apart, a new ``steps`` costs no compilation)."""
    batched = lambda tree: jax.tree.map(lambda a: jnp.broadcast_to(a, (size, *a.shape)), tree)  # noqa: E731
    empty = (batched(frontend.empty_state()), batched(empty_state(ctrl, *options)))
    (fstate, state), _ = shard_batch(empty, mesh)
    plant_state = _start_batch(plant, conditions, g0s, X0s)
    step_keys = jax.vmap(lambda k: jax.random.split(k, steps), out_axes=1)(keys)  # (T, size, 2)
    records = []
    for t in range(steps):
        fstate, state, record, g_cmd = _step_batch(
            plant, frontend, ctrl, goals, conditions, plant_state, fstate, state, step_keys[t], *limits, *options
        )
        plant_state = _advance_batch(plant, conditions, plant_state, g_cmd)
        records.append(record)
    episodes = jax.tree.map(lambda *a: jnp.stack(a, axis=1), *records)
    return episodes._replace(final_params_log_std=_final_log_std_batch(ctrl, state, *options))
