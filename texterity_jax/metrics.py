"""Estimation error metrics of the paper: normalized error, translation error (mm), rotation error (deg).

``e_norm = |e_rot [rad]| + e_trn / (l_obj / 2)`` (TEXterity, Sec. IV-A), computed on relative poses
``X = g^-1 o`` (object in the gripper frame) or on object poses in W alike. For an object with in-plane
rotational symmetry (``ObjectModel.symmetries``) the error is taken against the truth's twin nearest to
the estimate (:func:`nearest_twin`): twins are indistinguishable by touch and by the floor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from texterity_jax.geometry import compose, wrap_angle

__all__ = ["translation_error", "rotation_error", "normalized_error", "nearest_twin", "error_summary"]


def translation_error(estimate: jax.Array, truth: jax.Array) -> jax.Array:
    """``(..., 3)`` poses -> ``(...,)`` Euclidean position error (m)."""
    return jnp.linalg.norm(estimate[..., :2] - truth[..., :2], axis=-1)


def rotation_error(estimate: jax.Array, truth: jax.Array) -> jax.Array:
    """``(..., 3)`` poses -> ``(...,)`` absolute angle error (rad), wrapped into [0, pi]."""
    return jnp.abs(wrap_angle(estimate[..., 2] - truth[..., 2]))


def normalized_error(estimate: jax.Array, truth: jax.Array, l_obj: jax.Array | float) -> jax.Array:
    """``(..., 3)`` poses -> ``(...,)`` normalized error ``|e_rot| + e_trn / (l_obj / 2)``."""
    return rotation_error(estimate, truth) + translation_error(estimate, truth) / (0.5 * l_obj)


def nearest_twin(estimate: jax.Array, truth: jax.Array, l_obj: jax.Array | float, symmetries: jax.Array) -> jax.Array:
    """The symmetric twin ``truth S_k`` of each true pose with the smallest normalized error to the estimate.

    Args:
        estimate, truth: ``(..., 3)`` poses (relative poses, or object poses in W).
        l_obj: object length (m).
        symmetries: ``(M, 3)`` object-frame symmetry transforms, the identity among them.

    Returns:
        ``(..., 3)`` twins of ``truth``.
    """
    twins = jax.vmap(lambda s: compose(truth, s))(jnp.asarray(symmetries))
    best = jnp.argmin(normalized_error(estimate[None], twins, l_obj), axis=0)
    return jnp.take_along_axis(twins, best[None, ..., None], axis=0)[0]


def error_summary(estimate, truth, l_obj, valid=None, symmetries=None) -> dict[str, float]:
    """Mean normalized error, translation error (mm) and rotation error (deg) over valid steps.

    Args:
        estimate, truth: ``(..., 3)`` poses.
        l_obj: object length (m).
        valid: optional ``(...,)`` bool mask of the steps to average over.
        symmetries: optional ``(M, 3)`` object symmetries (``ObjectModel.symmetries``): errors against
            the nearest twin of the truth.
    """
    estimate, truth = jnp.asarray(estimate), jnp.asarray(truth)
    if symmetries is not None:
        truth = nearest_twin(estimate, truth, l_obj, symmetries)
    w = jnp.ones(estimate.shape[:-1]) if valid is None else jnp.asarray(valid, dtype=jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    mean = lambda v: float((v * w).sum() / n)  # noqa: E731
    return {
        "normalized_error": mean(normalized_error(estimate, truth, l_obj)),
        "translation_error_mm": 1e3 * mean(translation_error(estimate, truth)),
        "rotation_error_deg": float(jnp.rad2deg(mean(rotation_error(estimate, truth)))),
    }
