"""Batched MJX rollouts of the grasp scene, validation gripper trajectories and their ``Log``s.

A rollout prescribes the gripper pose per control step (``(T, 3)`` poses ``g`` in W, linearly
interpolated over ``SceneParams.substeps`` physics steps; the gripper's ``qpos`` and ``qvel`` are
overwritten each substep, see :mod:`texterity_jax.sim.scene`) and records, per control step, the
gripper pose, the true object pose, the relative pose ``X = g^-1 o``, the extrinsic contact and the floor's
normal force. Each record is the state at the end of a control step: step 0 holds the gripper at ``g_0``
for one control step (the object, placed at ``X_0``, settles on the floor), step ``t >= 1`` moves it from
``g_{t-1}`` to ``g_t``. One ``lax.scan`` over the control steps with a ``lax.scan`` over substeps
inside; ``vmap`` over trajectories for a batch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax

from texterity_jax.geometry import Floor, compose, lowest_point, relative, transform_points, wrap_angle
from texterity_jax.logs import Log, sensor_to_dict
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import SensorModel, render_masks
from texterity_jax.sharding import Devices, replicate, shard_batch, unpad
from texterity_jax.sim.kinematic import observe, start_candidates
from texterity_jax.sim.scene import CONTACT_RADIUS, GRIPPER_DOFS, Scene, mjx, qpos_from_poses, relative_from_qpos

__all__ = [
    "CONTACT_TOLERANCE",
    "Rollout",
    "control_step",
    "rollout",
    "rollout_mujoco",
    "rollout_log",
    "validation_trajectories",
    "validation_starts",
    "GRASP_CENTRE",
    "GRASP_TILT",
    "GRASP_REACH",
    "validation_logs",
]

CONTACT_TOLERANCE = 2e-5
"""Gap (m) between a contact sphere and the floor below which it counts as touching: above the
micrometre jitter of a lightly loaded soft contact, below any visible lift-off."""


class Rollout(NamedTuple):
    """Per-control-step record of one or many rollouts (leading batch axes ``...``; poses
    ``[x, y, theta]``, metres and radians).

    gripper: ``(..., T, 3)`` gripper poses g in W (MJX's state; equal to the command up to ~1e-9 m).
    object: ``(..., T, 3)`` ground-truth object poses o in W.
    relative: ``(..., T, 3)`` relative poses ``X = g^-1 o`` (object in the gripper frame).
    contact: ``(..., T, 2)`` extrinsic contact point in W: when in contact, the mean of the touching contact
    spheres (silhouette-hull vertices, see :mod:`texterity_jax.sim.scene`) weighted by
    ``CONTACT_TOLERANCE - gap``, so a face flat on the floor gives its middle; else the lowest point.
    in_contact: ``(..., T)`` bool, some contact sphere's gap to the floor is below ``CONTACT_TOLERANCE``.
    normal_force: ``(..., T)`` total floor normal force on the object (N).
    """

    gripper: jax.Array
    object: jax.Array
    relative: jax.Array
    contact: jax.Array
    in_contact: jax.Array
    normal_force: jax.Array


def _floor_contact(o: jax.Array, hull: jax.Array, floor: Floor) -> tuple[jax.Array, jax.Array]:
    """``(3,)`` object pose -> (``(2,)`` contact point in W, touching flag) from the contact spheres at the
    ``(K, 2)`` silhouette-hull vertices: the same gaps as MJX's sphere-plane contacts."""
    points = transform_points(o, hull)
    gap = floor.signed_distance(points) - CONTACT_RADIUS
    weight = jnp.maximum(CONTACT_TOLERANCE - gap, 0.0)
    touching = jnp.any(gap < CONTACT_TOLERANCE)
    mean = (weight @ points) / jnp.maximum(jnp.sum(weight), 1e-12)
    return jnp.where(touching, mean, points[jnp.argmin(gap)]), touching


def floor_record(d: mjx.Data, hull: jax.Array, floor: Floor) -> tuple:
    """The true state of MJX state ``d``: gripper pose, object pose, relative pose ``(3,)``, floor contact point
    ``(2,)`` (all in W but the relative pose), touching flag and total floor normal force (N)."""
    g = d.qpos[GRIPPER_DOFS]
    X = relative_from_qpos(d.qpos)
    o = compose(g, X)
    contact, touching = _floor_contact(o, hull, floor)
    con = d._impl.contact  # elliptic cones: row efc_address of a contact is its normal force
    force = jnp.where(con.efc_address >= 0, d._impl.efc_force[con.efc_address], 0.0)
    return g, o, X, contact, touching, jnp.sum(force)


def control_step(model: mjx.Model, d: mjx.Data, g_prev: jax.Array, g_next: jax.Array, substeps: int) -> mjx.Data:
    """Advance MJX state ``d`` by one control step that moves the gripper from ``(3,)`` pose ``g_prev`` to
    ``g_next`` (in W): ``substeps`` physics steps, the gripper's ``qpos`` linearly interpolated (angle
    wrapped) and its ``qvel`` set to the constant command velocity before each (jittable, vmappable)."""
    dt = model.opt.timestep
    delta = (g_next - g_prev).at[2].set(wrap_angle(g_next[2] - g_prev[2]))
    vel = delta / (substeps * dt)

    def physics(d, k):
        qpos = d.qpos.at[GRIPPER_DOFS].set(g_prev + delta * (k / substeps))
        qvel = d.qvel.at[GRIPPER_DOFS].set(vel)
        return mjx.step(model, d.replace(qpos=qpos, qvel=qvel)), None

    # Full float32 matmuls: with the GPU default (TF32) the contact solver diverges to NaN in large batched
    # rollouts; CPU results are unchanged.
    with jax.default_matmul_precision("highest"):
        d, _ = lax.scan(physics, d, jnp.arange(substeps, dtype=dt.dtype))
    return d


def _simulate(
    model: mjx.Model, hull: jax.Array, floor_height: jax.Array, gripper: jax.Array, relative0: jax.Array, substeps: int
) -> tuple:
    """One rollout: ``(T, 3)`` gripper trajectory and ``(3,)`` initial relative pose -> record tuple."""
    floor = Floor(height=floor_height)
    d = mjx.make_data(model)
    d = d.replace(qpos=qpos_from_poses(gripper[0], relative0))

    def control(d, pair):
        d = control_step(model, d, *pair, substeps)
        return d, floor_record(d, hull, floor)

    # Control step 0 holds the gripper at g_0 (the object settles); step t moves it from g_{t-1} to g_t.
    _, records = lax.scan(control, d, (jnp.concatenate([gripper[:1], gripper[:-1]]), gripper))
    return records


@functools.partial(jax.jit, static_argnames="substeps")
def _rollout_one(model, hull, floor_height, gripper, relative0, substeps):
    return _simulate(model, hull, floor_height, gripper, relative0, substeps)


@functools.partial(jax.jit, static_argnames="substeps")
def _rollout_batch(model, hull, floor_height, gripper, relative0, substeps):
    sim = functools.partial(_simulate, substeps=substeps)
    return jax.vmap(sim, in_axes=(None, None, None, 0, 0))(model, hull, floor_height, gripper, relative0)


def rollout(scene: Scene, gripper: jax.Array, relative0: jax.Array, devices: Devices = None) -> Rollout:
    """Simulate the scene for prescribed gripper trajectories.

    Args:
        scene: the compiled scene (:func:`texterity_jax.sim.scene.build_scene`).
        gripper: ``(T, 3)`` or ``(B, T, 3)`` gripper poses g in W, one per control step.
        relative0: ``(3,)`` or ``(B, 3)`` initial relative poses ``X_0 = g_0^-1 o_0``; the object starts
            at rest. Place it on the floor (e.g. :func:`validation_trajectories`): a gap makes it drop,
            a penetration makes the contact push it out.
        devices: a batch is split over these (``sharding.Devices``; default every local device), padded to
            a multiple of their number.

    Returns:
        A :class:`Rollout` with arrays ``(T, ...)`` or ``(B, T, ...)``. One jitted call (compiled once
        per scene structure, batch size, ``T`` and device set).
    """
    gripper = jnp.asarray(gripper, jnp.float32)
    relative0 = jnp.asarray(relative0, jnp.float32)
    batched = gripper.ndim == 3
    if gripper.ndim not in (2, 3) or gripper.shape[-1] != 3 or gripper.shape[-2] < 1:
        raise ValueError(f"rollout gripper: expected (T, 3) or (B, T, 3) poses, got {gripper.shape}")
    if relative0.shape != gripper.shape[:-2] + (3,):
        raise ValueError(f"rollout relative0: expected shape {gripper.shape[:-2] + (3,)}, got {relative0.shape}")
    height = jnp.asarray(scene.params.floor_height, jnp.float32)
    if not batched:
        return Rollout(*_rollout_one(scene.model, scene.hull, height, gripper, relative0, scene.params.substeps))
    (gripper, relative0), n = shard_batch((gripper, relative0), devices)
    shared = replicate((scene.model, scene.hull, height), devices)
    return Rollout(*unpad(_rollout_batch(*shared, gripper, relative0, scene.params.substeps), n))


def rollout_mujoco(scene: Scene, gripper: np.ndarray, relative0: np.ndarray) -> Rollout:
    """The same rollout as :func:`rollout` for ONE trajectory with classic MuJoCo (``mujoco.mj_step`` on
    ``scene.mj_model``: float64 physics, one thread): a reference for MJX and the viewer.

    Args:
        scene: the compiled scene.
        gripper: ``(T, 3)`` gripper poses g in W, one per control step.
        relative0: ``(3,)`` initial relative pose ``X_0``.

    Returns:
        A :class:`Rollout` of NumPy arrays ``(T, ...)`` (poses through the library's float32 helpers).
    """
    gripper = np.asarray(gripper, np.float64)
    if gripper.ndim != 2 or gripper.shape[1] != 3:
        raise ValueError(f"rollout_mujoco gripper: expected (T, 3) poses, got {gripper.shape}")
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(qpos_from_poses(jnp.asarray(gripper[0]), jnp.asarray(relative0)), np.float64)
    S = scene.params.substeps
    qpos, normal = [], []
    force = np.zeros(6)
    for t in range(len(gripper)):
        g_prev = gripper[max(t - 1, 0)]
        delta = gripper[t] - g_prev
        delta[2] = (delta[2] + np.pi) % (2 * np.pi) - np.pi
        vel = delta / (S * m.opt.timestep)
        for k in range(S):
            d.qpos[GRIPPER_DOFS] = g_prev + delta * (k / S)
            d.qvel[GRIPPER_DOFS] = vel
            mujoco.mj_step(m, d)
        qpos.append(d.qpos.copy())
        total = 0.0
        for j in range(d.ncon):
            mujoco.mj_contactForce(m, d, j, force)
            total += force[0]
        normal.append(total)
    records = _records_of_qpos(jnp.asarray(np.array(qpos)), scene.hull, scene.params.floor)
    return Rollout(*(np.asarray(a) for a in records), normal_force=np.array(normal))


@jax.jit
def _records_of_qpos(qpos: jax.Array, hull: jax.Array, floor: Floor) -> tuple:
    """``(T, 6)`` ``qpos`` -> gripper, object, relative poses, contact points and flags (``(T, ...)``)."""
    g = qpos[:, GRIPPER_DOFS]
    X = jax.vmap(relative_from_qpos)(qpos)
    o = compose(g, X)
    contact, touching = jax.vmap(_floor_contact, in_axes=(0, None, None))(o, hull, floor)
    return g, o, X, contact, touching


def _smoothstep(u: jax.Array) -> jax.Array:
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _pivot_trajectory(hull, floor: Floor, relative0, steps: int, press_steps: int, press, pivot, slip):
    """One validation trajectory (see :func:`validation_trajectories`): ``(T, 3)`` gripper poses."""
    n = floor.normal()
    d, c0 = lowest_point(relative0, hull, floor)  # from a gripper at the origin
    g0 = -d * jnp.concatenate([n, jnp.zeros(1)])
    c0 = c0 - d * n
    o0 = compose(g0, relative0)
    # Hull vertices as angles about c0 measured from the floor tangent: the nominal object, rotated about
    # c0 by phi, stays above the floor while every alpha_k + phi lies in [0, pi].
    rel = transform_points(o0, hull) - c0
    r = jnp.linalg.norm(rel, axis=-1)
    alpha = jnp.arctan2(rel @ n, rel @ floor.tangent())
    far = r > 1e-6
    lo = jnp.max(jnp.where(far, -alpha, -jnp.pi))
    hi = jnp.min(jnp.where(far, jnp.pi - alpha, jnp.pi))
    # Turn the way in which the object, were it stuck in the grasp, would be pushed into the floor (the
    # in-grasp rotation about the pad centre p0 moves the contact by -psi z x (c0 - p0)): the floor then
    # has to make it slip. The other way the floor would have to pull, and the contact would open.
    sign = jnp.where((c0 - g0[:2]) @ floor.tangent() >= 0, 1.0, -1.0)
    phi_max = 0.8 * jnp.where(sign > 0, jnp.maximum(hi, 0.0), jnp.maximum(-lo, 0.0))
    phi_total = sign * jnp.minimum(pivot, phi_max)

    t = jnp.arange(steps, dtype=jnp.float32)
    s_press = _smoothstep(t / press_steps)
    s_move = _smoothstep((t - press_steps) / jnp.maximum(steps - 1 - press_steps, 1))
    phi = phi_total * s_move
    psi = slip * phi_total * s_move

    def gripper_at(phi_t, psi_t, press_t):
        o = compose(
            jnp.concatenate([c0, jnp.zeros(1)]),
            compose(jnp.stack([0.0, 0.0, phi_t]), compose(jnp.concatenate([-c0, jnp.zeros(1)]), o0)),
        )
        X = compose(jnp.stack([0.0, 0.0, psi_t]), relative0)  # in-grasp rotation about the pad centre
        g = compose(o, relative(X, jnp.zeros(3)))  # g = o X^-1
        return g - press_t * jnp.concatenate([n, jnp.zeros(1)])

    return jax.vmap(gripper_at)(phi, psi, press * (s_press + s_move))


def validation_trajectories(
    obj: ObjectModel,
    relative0: jax.Array,
    steps: int,
    key: jax.Array,
    floor: Floor | None = None,
    *,
    press: tuple[float, float] = (5e-4, 1e-3),
    pivot: tuple[float, float] = (np.deg2rad(5.0), np.deg2rad(20.0)),
    slip: tuple[float, float] = (0.3, 1.0),
    press_fraction: float = 0.2,
) -> jax.Array:
    """Gripper trajectories that press the object on the floor and make it pivot and slide in the grasp.

    Each trajectory starts with the object at rest on the floor (the gripper height is solved so the
    object's lowest point touches it, from a gripper at ``x = 0``, ``theta = 0``), presses down by ``press``
    (along the floor normal) over the first ``press_fraction`` of the steps, then presses by as much again
    while it follows the nominal motion of a pivot: the object turns about its initial contact point by
    ``phi`` (in W) while a fraction ``slip`` of that turn is rotation in the grasp (about the pad centre),
    so the gripper turns by ``(1 - slip) phi``; ``slip = 1`` is a pure sideways push. The sign of ``phi`` is
    the one that would push the contact into the floor if the object stuck in the grasp (the floor then
    makes it slip; the other way round the contact would open), and ``|phi|`` is clipped to 80 % of the
    turn that keeps every hull vertex above the floor. The physics decides what really happens: the press
    makes the object slide in the grasp (which shifts the real contact off the nominal pivot; the continued
    press keeps it loaded), and the grasp and floor friction decide between pivoting and sliding.

    Args:
        obj: the object (its silhouette hull is used).
        relative0: ``(B, 3)`` initial relative poses ``X_0`` (object in the gripper frame); choose ones
            whose object sticks out below the sensor pad.
        steps: number of control steps T (``>= 3``).
        key: PRNG key for the per-trajectory ``press``, ``|phi|`` and ``slip``.
        floor: the floor line (default level at height 0; use ``SceneParams.floor``).
        press: ``(lo, hi)`` range of the press depth (m).
        pivot: ``(lo, hi)`` range of ``|phi|`` (rad).
        slip: ``(lo, hi)`` range of the in-grasp fraction of the turn.
        press_fraction: fraction of the steps spent pressing before the pivot starts.

    Returns:
        ``(B, T, 3)`` gripper poses g in W, float32.
    """
    relative0 = jnp.asarray(relative0, jnp.float32)
    if relative0.ndim != 2 or relative0.shape[1] != 3:
        raise ValueError(f"validation_trajectories relative0: expected (B, 3), got {relative0.shape}")
    if steps < 3:
        raise ValueError(f"validation_trajectories steps: expected >= 3, got {steps}")
    if not 0 < press_fraction < 1:
        raise ValueError(f"validation_trajectories press_fraction: expected in (0, 1), got {press_fraction}")
    floor = Floor() if floor is None else floor
    B = relative0.shape[0]
    k_press, k_pivot, k_slip = jax.random.split(key, 3)
    uniform = lambda k, rng: jax.random.uniform(k, (B,), minval=rng[0], maxval=rng[1])  # noqa: E731
    press_steps = max(1, int(round(press_fraction * (steps - 1))))
    return _pivot_trajectories(
        obj.hull,
        floor,
        relative0,
        uniform(k_press, press),
        uniform(k_pivot, pivot),
        uniform(k_slip, slip),
        steps=steps,
        press_steps=press_steps,
    )


@functools.partial(jax.jit, static_argnames=("steps", "press_steps"))
def _pivot_trajectories(hull, floor, relative0, press, pivot, slip, *, steps, press_steps):
    """:func:`_pivot_trajectory` over ``(B,)`` parameters -> ``(B, T, 3)`` gripper poses."""
    one = functools.partial(_pivot_trajectory, hull, floor, steps=steps, press_steps=press_steps)
    return jax.vmap(lambda X, p, ph, sl: one(relative0=X, press=p, pivot=ph, slip=sl))(relative0, press, pivot, slip)


def rollout_log(
    scene: Scene,
    result: Rollout,
    obj: ObjectModel,
    sensor: SensorModel,
    key: jax.Array,
    object_ref: dict | None = None,
) -> Log:
    """A validated ``Log`` of ONE rollout (arrays ``(T, ...)``): tactile RGB frames and masks rendered from
    the true relative poses (:func:`texterity_jax.sim.kinematic.observe`), ground-truth object poses and
    contacts, timestamps ``t * SceneParams.control_dt``; ``info`` holds the scene parameters and the
    per-step ``in_contact`` flags. ``object_ref`` overrides ``scene.object_ref`` (e.g. a path relative to
    where the log will be saved, or a file for an object built from an in-memory mesh)."""
    rel = np.asarray(result.relative, np.float64)
    if rel.ndim != 2:
        raise ValueError(f"rollout_log: expected one rollout ((T, 3) poses), got relative poses {rel.shape}")
    rgb, ref, masks = observe(sensor, obj, rel, key)
    floor = scene.params.floor
    T = rel.shape[0]
    return Log(
        timestamps=np.arange(T, dtype=np.float64) * scene.params.control_dt,
        gripper_poses=np.asarray(result.gripper, np.float64),
        object=dict(scene.object_ref if object_ref is None else object_ref),
        sensor=sensor_to_dict(sensor),
        floor={"height": float(floor.height), "normal_angle": float(floor.normal_angle)},
        rgb=rgb,
        rgb_reference=ref,
        masks=masks,
        object_poses=np.asarray(result.object, np.float64),
        contacts=np.asarray(result.contact, np.float64),
        info={
            "generator": "mjx",
            "scene": dataclasses.asdict(scene.params),
            "in_contact": np.asarray(result.in_contact).tolist(),
        },
    ).validate()


GRASP_CENTRE = ((-4e-3, 4e-3), (-10e-3, -2e-3))
"""Default gripper-frame box (m) of the silhouette centroid in :func:`validation_starts`: the object held
near its middle, a little below the pad centre, so that its lower end reaches further than its upper one
(its 180-degree twin in the grasp would then float off the floor, as in the paper's grasps)."""
GRASP_TILT = (0.1, 0.8)
"""Default range (rad) of :func:`validation_starts`' tilt of the lowest point off the gripper's -y axis."""
GRASP_REACH = 0.55
"""Default least depth of the lowest point below the pad centre in :func:`validation_starts`, in units of
``l_obj``: the object hangs down from the grasp rather than lying across the pad (a nearly horizontal
object held near its middle looks the same turned by 180 degrees, to the sensor and to the floor alike)."""


def validation_starts(
    obj: ObjectModel,
    sensor: SensorModel,
    key: jax.Array,
    n: int | None,
    grid_poses: np.ndarray,
    *,
    margin: float = 2e-3,
    jitter: tuple[float, float] = (2.5e-3, float(np.deg2rad(5.0))),
    centre: tuple[tuple[float, float], tuple[float, float]] | None = GRASP_CENTRE,
    tilt: tuple[float, float] | None = GRASP_TILT,
    reach: float | None = GRASP_REACH,
) -> jax.Array:
    """``(n, 3)`` initial relative poses ``X_0 = g^-1 o`` (gripper frame) for :func:`validation_trajectories`.

    Candidates are ``grid_poses`` (e.g. ``PoseGrid.poses``, the cells whose mask is non-empty) moved by a
    uniform jitter of up to ``jitter = (translation m, rotation rad)`` per axis (half a 5 mm / 10 deg cell
    by default, so that starts do not sit on cell centres); kept are those whose rendered mask is still
    non-empty and whose object sticks out below the sensor pad by ``margin`` (m), so it can be pressed on
    the floor; with ``centre = ((x_lo, x_hi), (y_lo, y_hi))`` (m), those whose silhouette centroid lies in
    that gripper-frame box; with ``tilt = (lo, hi)`` (rad), those whose lowest hull point, seen from the pad
    centre, is tilted off the gripper's -y axis by ``lo <= |angle| <= hi`` (either side); with ``reach``,
    those whose lowest point lies at least ``reach * l_obj`` below the pad centre. ``None`` drops a
    condition. ``n`` of them are drawn at random (without replacement when there are enough); ``n=None``
    returns every candidate, shuffled.

    Raises:
        ValueError: no candidate is left.
    """
    k_jitter, k_pick = jax.random.split(key)
    cands = np.asarray(grid_poses, np.float32)
    scale = np.array([jitter[0], jitter[0], jitter[1]], np.float32)
    cands = cands + np.asarray(jax.random.uniform(k_jitter, cands.shape, minval=-1.0, maxval=1.0)) * scale
    cands = start_candidates(obj, sensor, cands, margin)
    if centre is not None and len(cands):
        mid = np.asarray(transform_points(jnp.asarray(cands), jnp.mean(obj.silhouette, axis=0)))
        (x_lo, x_hi), (y_lo, y_hi) = centre
        cands = cands[(mid[:, 0] >= x_lo) & (mid[:, 0] <= x_hi) & (mid[:, 1] >= y_lo) & (mid[:, 1] <= y_hi)]
    if (tilt is not None or reach is not None) and len(cands):
        low = np.asarray(jax.vmap(lambda X: lowest_point(X, obj.hull, Floor())[1])(jnp.asarray(cands)))
        angle = np.abs(np.arctan2(low[:, 0], -low[:, 1]))
        keep = np.ones(len(cands), bool)
        if tilt is not None:
            keep &= (angle >= tilt[0]) & (angle <= tilt[1])
        if reach is not None:
            keep &= -low[:, 1] >= reach * float(obj.l_obj)
        cands = cands[keep]
    if len(cands):
        cands = cands[np.asarray(render_masks(sensor, obj, jnp.asarray(cands))).any(axis=(1, 2))]
    if not len(cands):
        raise ValueError(
            f"validation_starts: no relative pose of {obj.name!r} touches the pad, sticks out below it and meets "
            f"centre={centre}, tilt={tilt}, reach={reach}"
        )
    if n is None:
        pick = jax.random.permutation(k_pick, len(cands))
    else:
        pick = jax.random.choice(k_pick, len(cands), (n,), replace=len(cands) < n)
    return jnp.asarray(cands[np.asarray(pick)], jnp.float32)


def validation_logs(
    scene: Scene,
    obj: ObjectModel,
    sensor: SensorModel,
    relative0: jax.Array,
    steps: int,
    key: jax.Array,
    object_ref: dict | None = None,
    progress: bool = True,
    devices: Devices = None,
) -> tuple[list[Log], Rollout]:
    """Simulate ``B`` validation episodes in ONE batched :func:`rollout` call and turn each into a ``Log``.

    Args:
        scene: the compiled scene.
        obj: the object (the scene's).
        sensor: the tactile sensor rendering the logs' RGB frames and masks.
        relative0: ``(B, 3)`` initial relative poses (e.g. :func:`validation_starts`).
        steps: control steps T per episode.
        key: PRNG key (trajectory parameters and image noise).
        object_ref: the logs' object entry (default ``scene.object_ref``).
        progress: show a progress bar over the rendered logs.
        devices: the rollout's batch is split over these (:func:`rollout`).

    Returns:
        ``(logs, rollout)``: ``B`` validated logs of ``T`` steps (:func:`rollout_log`) and the batched
        :class:`Rollout` (``(B, T, ...)`` arrays).
    """
    from tqdm import tqdm

    k_traj, k_obs = jax.random.split(key)
    relative0 = jnp.asarray(relative0, jnp.float32)
    gripper = validation_trajectories(obj, relative0, steps, k_traj, scene.params.floor)
    result = rollout(scene, gripper, relative0, devices)
    logs = []
    for b in tqdm(range(relative0.shape[0]), desc=f"render {obj.name} logs", unit="log", disable=not progress):
        one = jax.tree.map(lambda a, b=b: a[b], result)
        logs.append(rollout_log(scene, one, obj, sensor, jax.random.fold_in(k_obs, b), object_ref))
    return logs, result
