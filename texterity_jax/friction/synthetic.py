"""Synthetic friction logs made by the step model itself, for tests, benchmarks and for checking that a
planned motion identifies ``V`` before recording it.

``synthetic_data`` draws random grasps and gripper motions on the host (NumPy, so that a seed gives the
same draws on every backend) and rolls the model out for all logs at once (one vmapped ``rollout``). Logs are
``(B, T, 3)`` gripper and object poses and ``(B, T, 2)`` contact points in W (frames as in the package
docstring of ``texterity_jax``), metres and radians, packed as ``fit.FrictionData``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.friction.fit import FrictionData
from texterity_jax.friction.model import FrictionParams, Rollout, rollout
from texterity_jax.geometry import Floor, transform_points

__all__ = ["synthetic_data"]


def synthetic_data(
    seed: int | np.random.Generator,
    params: FrictionParams,
    hull,
    n_logs: int,
    n_steps: int,
    floor: Floor | None = None,
    *,
    grasp_depth: tuple[float, float] = (0.01, 0.04),
    step_length: float = 1e-3,
    step_angle: float = float(np.deg2rad(1.0)),
    lift: float = 0.25,
    noise_trn: float = 0.0,
    noise_rot: float = 0.0,
) -> tuple[FrictionData, Rollout]:
    """Logs made by the model itself: for tests, benchmarks, and for checking that a planned motion
    identifies the parameters before recording it. Inputs are drawn on the host (NumPy); the rollouts
    run as one vmapped ``rollout``.

    Each log starts with a random grasp: the gripper tilted by up to 0.3 rad from the floor, the object
    at a uniform orientation in the grasp with its lowest point on the floor, and the pad centre a random
    point inside the silhouette about ``grasp_depth`` above the floor (the best of 32 draws). The gripper
    then moves by i.i.d. steps in the floor frame: tangential ``U(-1, 1) * step_length``, normal
    ``U(-1, lift) * step_length`` (mostly pressing), rotation ``U(-1, 1) * step_angle``.

    Args:
        seed: NumPy seed or generator.
        params: the true parameters.
        hull: ``(K, 2)`` object hull in the object frame.
        n_logs, n_steps: ``B`` logs of ``T`` poses each.
        floor: the floor line (default ``Floor()``).
        grasp_depth: range of the pad centre's height above the floor at the start (m).
        step_length, step_angle: gripper step scale (m, rad).
        lift: largest upward normal step, as a fraction of ``step_length``.
        noise_trn, noise_rot: std of the Gaussian noise put on the logged object poses (m on x, y; rad on
            theta) and on the logged contacts (m, along the floor).

    Returns:
        ``(data, truth)``: the (noisy) ``FrictionData`` and the noise-free ``Rollout`` with ``(B, T, ...)``
        leaves.
    """
    rng = np.random.default_rng(seed)
    floor = Floor() if floor is None else floor
    hull_np = np.asarray(hull, dtype=np.float64)
    angle, height = float(floor.normal_angle), float(floor.height)
    n, t = np.array([np.cos(angle), np.sin(angle)]), np.array([np.sin(angle), -np.cos(angle)])
    n_draws = 32

    theta_g = angle - np.pi / 2 + rng.uniform(-0.3, 0.3, n_logs)
    theta_o = theta_g[:, None] + rng.uniform(-np.pi, np.pi, (n_logs, n_draws))
    turned = np.stack([np.zeros_like(theta_o), np.zeros_like(theta_o), theta_o], axis=-1)
    rotated = np.asarray(transform_points(turned[..., None, :], hull_np), dtype=np.float64)  # (B, draws, K, 2)
    lowest = np.take_along_axis(rotated, np.argmin(rotated @ n, axis=-1)[..., None, None], axis=2)[:, :, 0]
    offset = height * n - lowest  # puts the lowest point on the floor
    weights = rng.dirichlet(np.ones(len(hull_np)), (n_logs, n_draws))
    pad = np.einsum("bdk,bdkx->bdx", weights, rotated) + offset
    depth = pad @ n - height
    best = np.argmin(np.abs(depth - rng.uniform(*grasp_depth, (n_logs, 1))), axis=1)
    pick = np.arange(n_logs), best
    o0 = np.concatenate([offset[pick], theta_o[pick][:, None]], axis=-1)
    c0 = lowest[pick] + offset[pick]

    inc = (
        np.stack([rng.uniform(-1, 1, (n_logs, n_steps - 1)), rng.uniform(-1, lift, (n_logs, n_steps - 1))], axis=-1)
        * step_length
    )
    xy = pad[pick][:, None] + np.concatenate(
        [np.zeros((n_logs, 1, 2)), np.cumsum(inc[..., :1] * t + inc[..., 1:] * n, axis=1)], axis=1
    )
    turn = np.cumsum(rng.uniform(-1, 1, (n_logs, n_steps - 1)) * step_angle, axis=1)
    theta = theta_g[:, None] + np.concatenate([np.zeros((n_logs, 1)), turn], axis=1)
    gripper = np.concatenate([xy, theta[..., None]], axis=-1)
    truth = _rollout_batch(jnp.asarray(gripper), jnp.asarray(o0), jnp.asarray(c0), params, jnp.asarray(hull_np), floor)

    obj = np.asarray(truth.object) + np.array([noise_trn, noise_trn, noise_rot]) * rng.standard_normal(
        (n_logs, n_steps, 3)
    )
    con = np.asarray(truth.contact) + noise_trn * rng.standard_normal((n_logs, n_steps, 1)) * t
    return FrictionData.from_arrays(gripper, obj, con, hull_np, floor), truth


_rollout_batch = jax.jit(jax.vmap(rollout, in_axes=(0, 0, 0, None, None, None)))
"""``rollout`` vmapped over (gripper trajectory, o0, c0)."""
