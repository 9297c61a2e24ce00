"""Kinematic synthetic episodes: the object slides continuously in the grasp while its lowest point
stays on the floor. No physics: the relative pose follows a smooth random walk and the gripper height is
solved so that the object touches the floor. Frames go through RGB rendering and reconstruction, the
same path as a user's log.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.geometry import Floor, compose, transform_points
from texterity_jax.logs import Log, sensor_to_dict
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.reconstruct import reconstruct_mask
from texterity_jax.sensing.sensor import SensorModel, reference_image, render_masks, render_rgb_frames

__all__ = ["KinematicEpisode", "kinematic_episode", "observe", "episode_log"]


class KinematicEpisode(NamedTuple):
    """Ground truth of one episode (poses ``[x, y, theta]`` in W unless said otherwise).

    gripper: ``(T, 3)`` gripper poses g. object: ``(T, 3)`` object poses o. relative: ``(T, 3)``
    ``X = g^-1 o`` in the gripper frame. contacts: ``(T, 2)`` the object's lowest point (on the floor).
    """

    gripper: np.ndarray
    object: np.ndarray
    relative: np.ndarray
    contacts: np.ndarray


def start_candidates(obj: ObjectModel, sensor: SensorModel, grid_poses: np.ndarray, margin: float) -> np.ndarray:
    """Relative poses whose mask is non-empty and whose object sticks out below the pad by ``margin``."""
    pts = np.asarray(jax.vmap(lambda X: transform_points(X, obj.hull))(jnp.asarray(grid_poses)))
    return grid_poses[pts[..., 1].min(axis=1) < -float(sensor.pad_height) / 2 - margin]


def _walk(key: jax.Array, X0: jax.Array, steps: int, step_trn: float, step_rot: float) -> jax.Array:
    """Smooth random walk of the relative pose: velocity is an AR(1) process, positions revert to X0."""

    def body(carry, k):
        X, v = carry
        noise = jax.random.normal(k, (3,)) * jnp.array([step_trn, step_trn, step_rot])
        v = 0.85 * v + 0.5 * noise - 0.02 * (X - X0)
        v = jnp.clip(v, -jnp.array([step_trn, step_trn, step_rot]) * 2, jnp.array([step_trn, step_trn, step_rot]) * 2)
        X = X + v
        return (X, v), X

    _, path = jax.lax.scan(body, (X0, jnp.zeros(3)), jax.random.split(key, steps - 1))
    return jnp.concatenate([X0[None], path])


def kinematic_episode(
    obj: ObjectModel,
    sensor: SensorModel,
    floor: Floor,
    key: jax.Array,
    steps: int,
    start_poses: np.ndarray,
    *,
    step_trn: float = 4e-4,
    step_rot: float = np.deg2rad(1.5),
    max_tries: int = 50,
) -> KinematicEpisode:
    """Sample one episode whose every frame touches the pad and whose gripper stays above the floor.

    Args:
        obj, sensor, floor: the object, the tactile sensor and the floor.
        key: PRNG key.
        steps: number of steps T.
        start_poses: ``(N, 3)`` candidate initial relative poses (e.g. the valid cells of a PoseGrid).
        step_trn, step_rot: typical per-step sliding in the grasp (m, rad).
        max_tries: rejection-sampling attempts before giving up with an error.
    """
    if steps < 1:
        raise InputError(f"kinematic_episode steps: expected >= 1, got {steps}")
    cands = start_candidates(obj, sensor, np.asarray(start_poses, np.float64), margin=2e-3)
    if len(cands) == 0:
        raise InputError(f"kinematic_episode: no start pose of {obj.name!r} sticks out below the sensor pad")
    half = np.array([float(sensor.pad_width), float(sensor.pad_height)]) / 2
    pad_corners = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]]) * half
    for _ in range(max_tries):
        key, k_start, k_walk, k_g = jax.random.split(key, 4)
        X0 = jnp.asarray(cands[int(jax.random.randint(k_start, (), 0, len(cands)))], jnp.float32)
        rel = _walk(k_walk, X0, steps, step_trn, step_rot)
        # Gripper: slow drift in x and orientation; its height is solved so the object touches the floor.
        t = jnp.linspace(0.0, 1.0, steps)
        ga, gb = jax.random.normal(k_g, (2,))
        g_theta = jnp.deg2rad(10.0) * ga * jnp.sin(np.pi * t)
        g_x = 0.01 * gb * t
        g = jnp.stack([g_x, jnp.zeros(steps), g_theta], axis=1)
        o = compose(g, rel)
        d = obj.floor_distance(o, floor)
        g = g - d[:, None] * jnp.concatenate([floor.normal(), jnp.zeros(1)])[None]
        o = compose(g, rel)
        pad_w = jax.vmap(lambda p: transform_points(p, jnp.asarray(pad_corners, jnp.float32)))(g)
        touching = render_masks(sensor, obj, rel).reshape(steps, -1).any(axis=1)
        if not bool(touching.all()) or float(floor.signed_distance(pad_w).min()) < 1e-3:
            continue
        contacts = jax.vmap(lambda p: obj.lowest_point(p, floor)[1])(o)
        return KinematicEpisode(*(np.asarray(a, np.float64) for a in (g, o, rel, contacts)))
    raise RuntimeError(f"kinematic_episode: no valid episode of {obj.name!r} in {max_tries} tries")


def observe(sensor: SensorModel, obj: ObjectModel, relative: np.ndarray, key: jax.Array):
    """Tactile frames of ``(T, 3)`` relative poses: RGB ``(T, rows, cols, 3)`` uint8, the reference frame
    ``(rows, cols, 3)`` uint8, and the masks reconstructed from them ``(T, rows, cols)`` bool."""
    keys = jax.random.split(key, len(relative))
    rgb = render_rgb_frames(sensor, obj, jnp.asarray(relative, jnp.float32), keys)
    to_u8 = lambda a: np.clip(np.round(np.asarray(a) * 255), 0, 255).astype(np.uint8)  # noqa: E731
    rgb, ref = to_u8(rgb), to_u8(reference_image(sensor))
    return rgb, ref, reconstruct_mask(rgb, ref, rgb_upsample=sensor.rgb_upsample)


def episode_log(
    episode: KinematicEpisode,
    obj: ObjectModel,
    sensor: SensorModel,
    floor: Floor,
    key: jax.Array,
    dt: float = 0.1,
    object_ref: dict | None = None,
) -> Log:
    """A ``Log`` (RGB frames, reconstructed masks, ground truth) of a kinematic episode."""
    rgb, ref, masks = observe(sensor, obj, episode.relative, key)
    T = len(episode.gripper)
    return Log(
        timestamps=np.arange(T, dtype=np.float64) * dt,
        gripper_poses=episode.gripper,
        object=object_ref or {"name": obj.name},
        sensor=sensor_to_dict(sensor),
        floor={"height": float(floor.height), "normal_angle": float(floor.normal_angle)},
        rgb=rgb,
        rgb_reference=ref,
        masks=masks,
        object_poses=episode.object,
        contacts=episode.contacts,
        info={"generator": "kinematic"},
    ).validate()
