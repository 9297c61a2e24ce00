"""Closed-loop episodes on the MJX plant: the estimator-controller drives the simulated gripper.

The loop of :func:`texterity_jax.control.loop.run_episode` with MuJoCo MJX (:mod:`texterity_jax.sim.scene`)
as the plant instead of the estimator's own friction model. Each control step ``t``:

1. the true state is read from MJX (gripper ``g_t``, object ``o_t``, relative pose ``X_t = g_t^-1 o_t``,
   floor contact ``c_t``; poses ``[x, y, theta]`` in W, relative poses in the gripper frame);
2. the sensor renders the contact mask of ``X_t`` (``tactile.sensor.render_mask``) with pixel flips of
   probability ``flip``, the single-shot model turns it into evidence ``(S,)`` over the grid cells, and
   the gripper pose is measured with Gaussian noise;
3. the estimator absorbs the noisy gripper pose and the evidence and re-plans
   (``EstimatorController.step``);
4. its first planned step, relative to the estimated gripper pose and clipped to the per-step motion
   limits (``closed_loop.next_command``; held while the estimate is at the goal,
   ``closed_loop.estimate_at_goal``), is commanded, and MJX advances ``SceneParams.substeps``
   physics steps toward it (:func:`texterity_jax.sim.rollout.control_step`).

Before step 0 the gripper holds still for one control step so the object, placed resting on the floor
(``closed_loop.resting_start``), settles. A batch of episodes is ``vmap``-ed; each control step is two
jitted calls (see :func:`run_episodes` for why not one ``lax.scan``).

Domain randomisation (:class:`Randomization`, drawn per episode as :class:`EpisodeParams`): floor
friction ``mu``, the grasp's force and moment limits (``F_max``, ``M_max``: the joint friction losses,
hence also the limit-surface ratio), the floor's true height against the estimator's floor prior (the
estimator always assumes the nominal floor; MJX's floor plane is moved), and the sensor noise (gripper
pose std and mask pixel flips).

Insertion after a regrasp (:func:`insertion_errors`, the paper's Table II): once the goal step is over the
robot inserts the object's tip (the hull vertex touching the floor at the end) into a hole of total
clearance ``c`` and depth ``depth``, placing the tip and aligning the object's axis (centroid -> tip)
using the *estimated* object pose. It succeeds when the true tip's offset across the axis is at most
``c / 2`` and the axis' angle error at most ``atan(c / depth)`` (a peg tilted by more than that wedges
over the insertion depth).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from texterity_jax.control.loop import PlantNoise, estimate_at_goal, next_command, resting_start
from texterity_jax.estimation.estimator import EstimatorController, Goal
from texterity_jax.estimation.solver import SolveStatus
from texterity_jax.geometry import Floor, compose, lowest_point, relative, transform_points, wrap_angle
from texterity_jax.metrics import nearest_twin
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.single_shot import SingleShotModel, log_likelihood
from texterity_jax.sensing.sensor import SensorModel, render_mask
from texterity_jax.sharding import Devices, batch_mesh, padded_size, replicate, shard_batch
from texterity_jax.sim.rollout import GRASP_CENTRE, _record, control_step, validation_starts
from texterity_jax.sim.scene import GRIPPER_DOFS, OBJECT_DOFS, Scene, SceneParams, qpos_from_poses

__all__ = [
    "EpisodeParams",
    "Randomization",
    "SimEpisode",
    "randomized_model",
    "run_episodes",
    "regrasp_tasks",
    "InsertionTask",
    "insertion_errors",
    "insertion_success",
]


class EpisodeParams(NamedTuple):
    """The physical and sensing conditions of one episode (scalar leaves; ``(B,)`` / ``(B, 3)`` for a batch).

    floor_mu: floor friction coefficient. F_max: grasp force limit (N). M_max: grasp moment limit (N m).
    floor_offset: true floor height minus the estimator's floor prior (m). gripper_noise: ``(3,)`` std of
    the measured gripper pose (m, m, rad). flip: probability of a mask pixel flip.
    """

    floor_mu: jax.Array
    F_max: jax.Array
    M_max: jax.Array
    floor_offset: jax.Array
    gripper_noise: jax.Array
    flip: jax.Array

    @staticmethod
    def nominal(params: SceneParams, noise: PlantNoise = PlantNoise()) -> EpisodeParams:  # noqa: B008 - immutable
        """The scene's own parameters, no floor error, ``noise`` as given."""
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return EpisodeParams(f(params.mu), f(params.F_max), f(params.M_max), f(0.0), f(noise.gripper), f(noise.flip))


@dataclasses.dataclass(frozen=True)
class Randomization:
    """Ranges ``(lo, hi)`` of the per-episode domain randomisation (uniform draws).

    Attributes:
        floor_mu: floor friction coefficient.
        grasp_scale: factor on each of ``SceneParams.F_max`` and ``M_max`` (drawn independently, so the
            limit-surface ratio ``F_max / M_max`` varies too).
        floor_offset: true floor height minus the estimator's floor prior (m).
        noise_scale: factor on ``PlantNoise().gripper`` (1e-4 m, 1e-4 m, 1e-3 rad).
        flip: mask pixel flip probability.
    """

    floor_mu: tuple[float, float] = (0.5, 1.0)
    grasp_scale: tuple[float, float] = (0.7, 1.3)
    floor_offset: tuple[float, float] = (-5e-4, 5e-4)
    noise_scale: tuple[float, float] = (0.5, 2.0)
    flip: tuple[float, float] = (0.0, 0.02)

    def sample(self, key: jax.Array, n: int, params: SceneParams) -> EpisodeParams:
        """``n`` episodes' conditions around the scene's ``params`` (leaves ``(n,)``, ``gripper_noise (n, 3)``)."""
        keys = jax.random.split(key, 6)
        u = lambda k, rng: jax.random.uniform(k, (n,), minval=rng[0], maxval=rng[1])  # noqa: E731
        base = jnp.asarray(PlantNoise().gripper, jnp.float32)
        return EpisodeParams(
            floor_mu=u(keys[0], self.floor_mu),
            F_max=params.F_max * u(keys[1], self.grasp_scale),
            M_max=params.M_max * u(keys[2], self.grasp_scale),
            floor_offset=u(keys[3], self.floor_offset),
            gripper_noise=u(keys[4], self.noise_scale)[:, None] * base,
            flip=u(keys[5], self.flip),
        )


class SimEpisode(NamedTuple):
    """A batch of closed-loop MJX episodes (``(B, T, ...)`` leaves; ``(T, ...)`` for one), the fields of
    ``closed_loop.Episode`` that its ``goal_reached`` reads plus the MJX contact record.

    gripper / object / contact: true states at each observation, ``(B, T, 3) / (B, T, 3) / (B, T, 2)`` in
    W. estimate: ``(B, T, 3)`` continuous relative-pose estimate; discrete: discrete-filter MAP;
    single_shot: single-shot MAP cell (gripper frame). estimate_object: ``(B, T, 3)`` estimated object pose
    in W. params: ``(B, T, 2)`` estimated ``[F_max/M_max, mu]``. status: the estimator's solve statuses
    (``(B, T)`` leaves). in_contact: ``(B, T)`` object touching the floor. normal_force: ``(B, T)`` floor
    normal force (N). floor_height: ``(B,)`` the true floor height (m) of each episode.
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
    in_contact: jax.Array
    normal_force: jax.Array
    floor_height: jax.Array


def randomized_model(model: mjx.Model, floor_geom: int, floor_height: jax.Array, p: EpisodeParams) -> mjx.Model:
    """The scene's MJX model with episode conditions ``p``: friction of every geom (the floor and the
    contact spheres) ``floor_mu``, grasp joint friction losses ``[M_max, F_max, F_max]`` and the floor plane
    at ``floor_height + floor_offset`` (traceable: vmap it with ``p``)."""
    return model.replace(
        geom_friction=model.geom_friction.at[:, 0].set(p.floor_mu),
        dof_frictionloss=model.dof_frictionloss.at[OBJECT_DOFS].set(jnp.stack([p.M_max, p.F_max, p.F_max])),
        geom_pos=model.geom_pos.at[floor_geom, 2].set(floor_height + p.floor_offset),
    )


def _true_floor(floor_height: jax.Array, p: EpisodeParams) -> Floor:
    return Floor(height=floor_height + p.floor_offset)  # level, like the scene's


def _start(model, floor_height, obj: ObjectModel, g0, X0, p: EpisodeParams, *, floor_geom: int):
    """MJX state of one episode: the object at rest at ``X0``, resting on the episode's floor."""
    model = randomized_model(model, floor_geom, floor_height, p)
    g, _, _ = resting_start(obj, _true_floor(floor_height, p), g0, X0)
    return mjx.make_data(model).replace(qpos=qpos_from_poses(g, X0))


def _sense_and_plan(
    ctrl: EstimatorController,
    single_shot: SingleShotModel,
    sensor: SensorModel,
    obj: ObjectModel,
    floor_height,
    goal: Goal,
    p: EpisodeParams,
    d,
    s,
    key,
    max_trn,
    max_rot,
):
    """Steps 1-3 of the module docstring for one episode: ``(estimator state, record tuple, (3,) command)``."""
    g_true, o_true, X_true, c_true, touching, force = _record(d, obj.hull, _true_floor(floor_height, p))
    k_g, k_m = jax.random.split(key)
    mask = render_mask(sensor, obj, X_true)
    mask = mask ^ (jax.random.uniform(k_m, mask.shape) < p.flip)
    evidence = log_likelihood(single_shot, mask)
    g_meas = g_true + jax.random.normal(k_g, (3,)) * p.gripper_noise
    s, est = ctrl.step(s, g_meas, evidence, goal, mask=mask)
    g_cmd = next_command(g_true, est, max_trn, max_rot, estimate_at_goal(est, goal, ctrl.floor, ctrl.symmetries))
    record = (
        g_true,
        o_true,
        c_true,
        est.relative,
        est.discrete,
        ctrl.discrete.poses[jnp.argmax(evidence)],
        est.object,
        jnp.stack([est.params.ratio, est.params.mu]),
        est.status,
        touching,
        force,
    )
    return s, record, g_cmd


def _advance(model, floor_height, p: EpisodeParams, d, g_cmd, *, floor_geom: int, substeps: int):
    """Step 4 for one episode: MJX moves the gripper from its current pose to ``g_cmd`` (``None``: hold)."""
    model = randomized_model(model, floor_geom, floor_height, p)
    g = d.qpos[GRIPPER_DOFS]
    return control_step(model, d, g, g if g_cmd is None else g_cmd, substeps)


@functools.partial(jax.jit, static_argnames=("floor_geom",))
def _start_batch(model, floor_height, obj, g0s, X0s, params, *, floor_geom):
    one = functools.partial(_start, floor_geom=floor_geom)
    return jax.vmap(one, in_axes=(None, None, None, 0, 0, 0))(model, floor_height, obj, g0s, X0s, params)


_sense_and_plan_batch = jax.jit(
    jax.vmap(_sense_and_plan, in_axes=(None, None, None, None, None, 0, 0, 0, 0, 0, None, None))
)


@functools.partial(jax.jit, static_argnames=("floor_geom", "substeps"))
def _advance_batch(model, floor_height, params, d, g_cmd, *, floor_geom, substeps):
    one = functools.partial(_advance, floor_geom=floor_geom, substeps=substeps)
    return jax.vmap(one, in_axes=(None, None, 0, 0, 0))(model, floor_height, params, d, g_cmd)


def run_episodes(
    scene: Scene,
    ctrl: EstimatorController,
    single_shot: SingleShotModel,
    sensor: SensorModel,
    obj: ObjectModel,
    goals: Goal,
    g0s: jax.Array,
    X0s: jax.Array,
    params: EpisodeParams,
    steps: int,
    keys: jax.Array,
    max_trn: float = 1e-3,
    max_rot: float = 0.035,
    batch_size: int | None = None,
    devices: Devices = None,
) -> SimEpisode:
    """Run ``B`` closed-loop episodes of one object on the MJX plant, vmapped over episodes.

    Each control step is two jitted, vmapped calls (sense + estimate + plan, then the MJX substeps), driven
    from a host loop over the ``T`` steps: compiled apart, a new ``T`` costs no compilation, and a step's
    dispatch costs microseconds against its tens of milliseconds of work (one ``lax.scan`` holding both
    took as long to compile: 4.6 min for a batch of 2 on a loaded 2-core CPU). The compilations are
    cached per scene structure, grid and chunk size ``batch_size``.

    Args:
        scene: the compiled scene of ``obj`` (:func:`texterity_jax.sim.scene.build_scene`).
        ctrl: the estimator-controller (its floor is the estimator's prior, the nominal floor).
        single_shot: the single-shot model of ``ctrl``'s grid (evidence of the rendered masks).
        sensor: the tactile sensor.
        obj: the object.
        goals: a :class:`Goal` with ``(B, ...)`` leaves.
        g0s: ``(B, 3)`` gripper poses in W before the start; only x and angle matter (the height is solved
            so the object at ``X0`` rests on the episode's true floor).
        X0s: ``(B, 3)`` initial relative poses (gripper frame).
        params: :class:`EpisodeParams` with ``(B,)`` leaves (``gripper_noise (B, 3)``), e.g.
            :meth:`Randomization.sample`.
        steps: control steps T.
        keys: ``(B, 2)`` PRNG keys (measurement noise).
        max_trn, max_rot: per-step gripper motion limits (m, rad), as in ``closed_loop.run_episode``.
        batch_size: episodes vmapped together (default all ``B``); the rest run chunk after chunk. On a
            CPU small chunks compile faster (the vmapped LM solver compiled in 1.6 min for 1 episode
            and 3.3 min for 2 on a loaded 2-core CPU) and run as fast; on a GPU take them large.
        devices: each chunk is split over these (``sharding.Devices``; default every local device); the
            chunk size is rounded up to a multiple of their number.

    Returns:
        A :class:`SimEpisode` with ``(B, T, ...)`` leaves.
    """
    g0s, X0s = jnp.asarray(g0s, jnp.float32), jnp.asarray(X0s, jnp.float32)
    B = g0s.shape[0]
    if g0s.shape != (B, 3) or X0s.shape != (B, 3) or keys.shape[0] != B:
        raise ValueError(
            f"run_episodes: expected g0s, X0s (B, 3) and keys (B, 2), got {g0s.shape}, {X0s.shape}, {keys.shape}"
        )
    if steps < 1:
        raise ValueError(f"run_episodes steps: expected >= 1, got {steps}")
    mesh = batch_mesh(devices)
    size = padded_size(B if batch_size is None else max(1, min(int(batch_size), B)), mesh.size)
    height = jnp.asarray(scene.params.floor_height, jnp.float32)
    floor_geom = int(scene.mj_model.geom("floor").id)
    limits = (jnp.float32(max_trn), jnp.float32(max_rot))
    model, height, ctrl, single_shot, sensor, obj = replicate(
        (scene.model, height, ctrl, single_shot, sensor, obj), mesh
    )
    chunks = []
    for lo in range(0, B, size):
        # the last chunk is padded with copies of its last episode (same shapes: no recompilation)
        idx = jnp.minimum(jnp.arange(lo, lo + size), B - 1)
        take = lambda a, idx=idx: a[idx]  # noqa: E731
        s = jax.tree.map(lambda a: jnp.broadcast_to(a, (size, *a.shape)), ctrl.empty_state())
        (goal_c, param_c, key_c, g0_c, X0_c, s), _ = shard_batch(
            (*(jax.tree.map(take, t) for t in (goals, params, keys, g0s, X0s)), s), mesh
        )
        d = _advance_batch(
            model,
            height,
            param_c,
            _start_batch(model, height, obj, g0_c, X0_c, param_c, floor_geom=floor_geom),
            None,
            floor_geom=floor_geom,
            substeps=scene.params.substeps,
        )  # the object settles on the floor for one control step, the gripper held still
        step_keys = jax.vmap(lambda k: jax.random.split(k, steps), out_axes=1)(key_c)  # (T, size, 2)
        records = []
        for t in range(steps):
            s, record, g_cmd = _sense_and_plan_batch(
                ctrl, single_shot, sensor, obj, height, goal_c, param_c, d, s, step_keys[t], *limits
            )
            d = _advance_batch(model, height, param_c, d, g_cmd, floor_geom=floor_geom, substeps=scene.params.substeps)
            records.append(record)
        keep = min(size, B - lo)
        chunks.append(jax.tree.map(lambda *a, keep=keep: jnp.stack(a, axis=1)[:keep], *records))
    out = jax.tree.map(lambda *a: jnp.concatenate(a), *chunks)
    return SimEpisode(*out, floor_height=height + params.floor_offset)


def regrasp_tasks(
    obj: ObjectModel,
    sensor: SensorModel,
    key: jax.Array,
    n: int,
    grid_poses: np.ndarray,
    *,
    turn: tuple[float, float] = (float(np.deg2rad(8.0)), float(np.deg2rad(15.0))),
    tilt: tuple[float, float] = (0.15, 0.6),
    centre: tuple[tuple[float, float], tuple[float, float]] = GRASP_CENTRE,
) -> tuple[Goal, jax.Array, jax.Array]:
    """``n`` regrasp goals of the paper's first category (relative orientation, stationary contact) for any
    object: the insertion experiments' set-up (TEXterity Sec. IV-B).

    Starts: :func:`texterity_jax.sim.rollout.validation_starts` (the object touches the pad and hangs down
    from it, its silhouette's centroid inside the gripper-frame box ``centre``: held near its middle, a
    little below the pad centre) whose lowest hull point, seen from the pad centre, is tilted off the
    gripper's -y axis by ``tilt`` (rad, either side); the gripper starts at ``x = 0``, angle 0. Goal: the
    relative angle turned by ``|turn|`` toward the vertical (``-sign(tilt)``), the rest of the relative
    pose free (``relative_mask = (0, 0, 1)``).

    Returns:
        ``(goals, g0s, X0s)``: a :class:`Goal` with ``(n, ...)`` leaves, ``(n, 3)`` gripper poses and
        ``(n, 3)`` start relative poses.

    Raises:
        ValueError: no start of ``obj`` has a tilt in range.
    """
    k_start, k_turn = jax.random.split(key)
    cands = np.asarray(validation_starts(obj, sensor, k_start, None, grid_poses, centre=centre, tilt=None))
    low = np.asarray(jax.vmap(lambda X: lowest_point(X, obj.hull, Floor())[1])(jnp.asarray(cands)))
    angle = np.arctan2(low[:, 0], -low[:, 1])  # tilt of the lowest point off the gripper's -y axis
    ok = (np.abs(angle) >= tilt[0]) & (np.abs(angle) <= tilt[1])
    if not ok.any():
        raise ValueError(f"regrasp_tasks: no start of {obj.name!r} has its lowest point tilted by {tilt} rad")
    k_pick, k_mag = jax.random.split(k_turn)
    pick = np.asarray(jax.random.choice(k_pick, int(ok.sum()), (n,), replace=int(ok.sum()) < n))
    X0s = cands[ok][pick]
    dtheta = -np.sign(angle[ok][pick]) * np.asarray(jax.random.uniform(k_mag, (n,), minval=turn[0], maxval=turn[1]))
    goal_X = X0s.copy()
    goal_X[:, 2] = np.asarray(wrap_angle(jnp.asarray(X0s[:, 2] + dtheta)))
    goals = [Goal.create(relative=X, relative_mask=(0.0, 0.0, 1.0)) for X in goal_X]
    goals = jax.tree.map(lambda *a: jnp.stack(a), *goals)
    return goals, jnp.zeros((n, 3), jnp.float32), jnp.asarray(X0s, jnp.float32)


class InsertionTask(NamedTuple):
    """An insertion after the regrasp: hole ``depth`` (m) and total diametral ``clearances`` (m)."""

    depth: float = 0.01
    clearances: tuple[float, ...] = (1e-3, 5e-4)


def insertion_errors(
    estimate: jax.Array, truth: jax.Array, gripper: jax.Array, obj: ObjectModel, floor: Floor
) -> tuple[jax.Array, jax.Array]:
    """Errors of an insertion planned from the estimated relative pose (module docstring).

    Args:
        estimate: ``(..., 3)`` estimated relative poses ``X_hat`` (gripper frame).
        truth: ``(..., 3)`` true relative poses ``X``; the symmetric twin nearest the estimate is used
            (``ObjectModel.symmetries``: the twins look alike, either inserts).
        gripper: ``(..., 3)`` gripper poses in W (to find the tip: the true object's lowest hull vertex).
        obj: the object.
        floor: the floor the tip is found against.

    Returns:
        ``(lateral, angle)``, ``(...,)`` each: the true tip's offset across the object's axis (centroid ->
        tip) in the estimated object frame (m), and the absolute angle error (rad).
    """
    X = nearest_twin(estimate, truth, obj.l_obj, obj.symmetries)
    centroid = jnp.mean(obj.silhouette, axis=0)

    def one(X_hat, X_true, g):
        o = compose(g, X_true)
        tip = transform_points(relative(o, jnp.zeros(3)), lowest_point(o, obj.hull, floor)[1][None])[0]
        axis = (tip - centroid) / jnp.maximum(jnp.linalg.norm(tip - centroid), 1e-9)
        seen = transform_points(relative(X_hat, X_true), tip[None])[0]  # true tip in the estimated frame
        lateral = jnp.abs((seen - tip) @ jnp.stack([-axis[1], axis[0]]))
        return lateral, jnp.abs(wrap_angle(X_hat[2] - X_true[2]))

    shape = X.shape[:-1]
    flat = lambda a: jnp.reshape(jnp.asarray(a, jnp.float32), (-1, 3))  # noqa: E731
    lateral, angle = jax.vmap(one)(flat(estimate), flat(X), flat(gripper))
    return lateral.reshape(shape), angle.reshape(shape)


def insertion_success(lateral: jax.Array, angle: jax.Array, task: InsertionTask = InsertionTask()) -> dict:  # noqa: B008
    """``{clearance (m): (...,) bool}``: ``lateral <= c / 2`` and ``angle <= atan(c / depth)`` per clearance."""
    return {c: (lateral <= c / 2) & (angle <= np.arctan(c / task.depth)) for c in task.clearances}
