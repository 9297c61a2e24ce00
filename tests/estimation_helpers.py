"""Helpers shared by the friction, solver and estimator tests: the test object's hull, float64 pose
comparisons, GTSAM LM settings, estimator windows built from friction-model trajectories with measurement
noise, and tactile measurements that carry given MAPs (directly, or through a discrete model whose filter
hands them out)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.discrete import DiscreteModel
from texterity_jax.estimation.estimator import _PRIOR_SLOTS, EstimatorController, EstimatorState
from texterity_jax.estimation.solver import DensePrior
from texterity_jax.friction.model import FrictionParams
from texterity_jax.geometry import Floor, compose, lowest_point, relative
from texterity_jax.perception.measurement import TactileMeasurement

HULL = np.array([[-0.025, -0.005], [0.0, -0.008], [0.025, -0.004], [0.027, 0.005], [0.0, 0.008], [-0.024, 0.006]])
"""The test object: a convex hexagon, 5.2 x 1.6 cm, counter-clockwise, in the object frame (m)."""
TRUTH = FrictionParams(150.0, 0.5)
"""The plant's friction parameters ``(F_max/M_max [1/m], mu)``."""
PRIOR = FrictionParams(100.0, 0.35)
"""The estimator's prior on them (off by a factor 1.5 / 1.43)."""
GRIPPER_NOISE = np.array([1e-4, 1e-4, 1e-3])
"""Std of the proprioception noise on ``[x, y, theta]`` (m, m, rad), as ``closed_loop.PlantNoise``."""
MAP_NOISE = np.array([2.5e-3, 2.5e-3, 0.08])
"""Std of the noise on the tactile MAP relative pose: half a 5 mm / ~10 deg grid cell, the estimator's
``sigma_tac``."""


def angle_diff(a, b):
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


def pose_error(x, ref) -> float:
    """Largest coordinate difference of ``(..., 3)`` poses, metres and (wrapped) radians mixed."""
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(max(np.abs(x[..., :2] - ref[..., :2]).max(), np.abs(angle_diff(x[..., 2], ref[..., 2])).max()))


def pose_gaps(x, ref) -> tuple[float, float]:
    """``(translation, rotation)``: largest ``|dx|, |dy|`` (m) and largest wrapped ``|dtheta|`` (rad)."""
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.abs(x[..., :2] - ref[..., :2]).max()), float(np.abs(angle_diff(x[..., 2], ref[..., 2])).max())


def gtsam_lm_params(gtsam, diagonal_damping: bool = False):
    """GTSAM LM run to its limits (tolerances 1e-15, 200 iterations). ``diagonal_damping``: Marquardt's
    ``lambda diag(H)`` like the JAX solver, with a lambda ceiling of 1e12 instead of GTSAM's 1e5 (under
    ``lambda I`` damping 1e5 is small next to the ~1e7 information of a 0.2 mm measurement; under
    diagonal damping a kink of the cost needs more than 1e5 before a step stops being rejected)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(200)
    if diagonal_damping:
        params.setDiagonalDamping(True)
        params.setlambdaUpperBound(1e12)
    return params


def noisy_measurements(rng: np.random.Generator, gripper, objects) -> tuple[np.ndarray, np.ndarray]:
    """``(g_measured, X_map)`` for ``(T, 3)`` true gripper and object poses: proprioception with
    :data:`GRIPPER_NOISE`, the tactile MAP = true relative pose with :data:`MAP_NOISE` (float64)."""
    gripper, objects = np.asarray(gripper, np.float64), np.asarray(objects, np.float64)
    true_relative = np.asarray(relative(gripper, objects), np.float64)
    g_measured = gripper + rng.standard_normal(gripper.shape) * GRIPPER_NOISE
    X_map = true_relative + rng.standard_normal(true_relative.shape) * MAP_NOISE
    return g_measured, X_map


def measured_state(
    ctrl: EstimatorController,
    g_measured,
    X_map,
    map_weight=None,
    filled=None,
    first_contact: bool = True,
) -> EstimatorState:
    """The estimator's state for a window whose past slots hold the given measurements (an offline log
    segment), with the values initialised as ``EstimatorController.step`` initialises a new slot (``g``
    measured, ``o = g X_map``, ``c`` its lowest point, ``v`` the prior); slots before the first filled
    one and the future slots repeat the nearest filled slot. Zero prior. ``first_contact``: the first
    filled slot carries F_cp (the episode's first step), else no slot does.

    Args:
        ctrl: the estimator (its ``config.past`` = ``P``).
        g_measured, X_map: ``(P, 3)``.
        map_weight: ``(P,)`` tactile confidence, default 1.
        filled: ``(P,)`` bool, default all.
        first_contact: see above.
    """
    cfg = ctrl.config
    P, F = cfg.past, cfg.future
    dtype = jnp.result_type(float)
    g_measured, X_map = jnp.asarray(g_measured, dtype), jnp.asarray(X_map, dtype)
    map_weight = jnp.ones(P, dtype) if map_weight is None else jnp.asarray(map_weight, dtype)
    filled = np.ones(P, bool) if filled is None else np.asarray(filled, bool)
    first = int(np.argmax(filled))
    o = compose(g_measured, X_map)
    c = jax.vmap(lambda p: lowest_point(p, ctrl.hull, ctrl.floor)[1])(o)
    src = np.concatenate([np.maximum(np.arange(P), first), np.full(F, P - 1)])
    s = ctrl.empty_state()
    values = s.values.set(g=g_measured[src], o=o[src], c=c[src].astype(dtype))
    return s._replace(
        values=values,
        g_measured=g_measured,
        X_map=X_map,
        map_weight=map_weight,
        filled=jnp.asarray(filled),
        first_slot=jnp.int32(first if first_contact else -1),
        prior=DensePrior.create(values, _PRIOR_SLOTS),
        count=jnp.int32(int(filled.sum())),
    )


def tactile_measurement(X_map, confidence=None) -> TactileMeasurement:
    """The front-end's measurement of ``(..., 3)`` MAP relative poses at ``(...,)`` confidences (default 1)
    without a mask: what ``TactileFrontend.step`` hands the estimator when the filter's MAP is ``X_map``
    (not registered, one hypothesis). Batched over the leading axes, e.g. ``(T, ...)`` for ``lax.scan``."""
    X_map = jnp.asarray(X_map, jnp.float32)
    batch = X_map.shape[:-1]
    confidence = jnp.ones(batch, jnp.float32) if confidence is None else jnp.asarray(confidence, jnp.float32)
    return TactileMeasurement(
        X_map=X_map,
        confidence=jnp.broadcast_to(confidence, batch),
        X_reg=X_map,
        information=jnp.zeros((*batch, 3, 3), jnp.float32),
        registered=jnp.zeros(batch, bool),
        discrete=X_map,
        hypotheses=X_map[..., None, :],
        hypothesis_scores=jnp.zeros((*batch, 1), jnp.float32),
    )


def map_model(X_map, hull, floor: Floor, confidence=None) -> tuple[DiscreteModel, np.ndarray]:
    """A discrete model that hands the estimator given MAP relative poses at given confidences, and its
    evidence.

    Its cells are ``K`` copies of each of the ``T`` poses ``X_map`` (``(T, 3)``), every cell reachable from
    every other. Row ``t`` of the returned ``(T, K T)`` evidence is 0 on ``n_t = round(1 / confidence[t])``
    copies of pose ``t`` and -1e4 elsewhere, far below the model's height terms: the copies tie exactly
    (same pose, same heights), so the filter's MAP at step ``t`` is ``X_map[t]`` and its confidence (the
    MAP's share of the max-marginals) ``1 / n_t``. With it the front-end's filter
    (``TactileFrontend.step``) runs unchanged on tactile MAPs that come from outside the grid.
    ``confidence``: ``(T,)`` in (0, 1], default 1.
    """
    X_map = np.asarray(X_map, np.float32)
    n = len(X_map)
    copies = np.ones(n, int) if confidence is None else np.rint(1.0 / np.asarray(confidence)).astype(int)
    k = int(copies.max())
    cells = np.tile(X_map, (k, 1))  # cell j is pose j % n
    model = DiscreteModel.create(cells, np.tile(np.arange(k * n), (k * n, 1)), hull, floor, dense_stencil=False)
    on = (np.arange(k * n)[None] % n == np.arange(n)[:, None]) & (np.arange(k * n)[None] // n < copies[:, None])
    return model, np.where(on, 0.0, -1e4).astype(np.float32)


def assert_identical(a, b, err_msg: str) -> None:
    """Two pytrees with the same structure and bit-identical leaves."""
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b), err_msg
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=err_msg)
