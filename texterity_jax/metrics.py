"""Estimation error metrics of the paper: normalized error, translation error (mm), rotation error (deg).

``e_norm = |e_rot [rad]| + e_trn / (l_obj / 2)`` (TEXterity, Sec. IV-A), computed on relative poses
``X = g^-1 o`` (object in the gripper frame) or on object poses in W alike.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from texterity_jax.geometry import wrap_angle

__all__ = ["translation_error", "rotation_error", "normalized_error", "error_summary"]


def translation_error(estimate: jax.Array, truth: jax.Array) -> jax.Array:
    """``(..., 3)`` poses -> ``(...,)`` Euclidean position error (m)."""
    return jnp.linalg.norm(estimate[..., :2] - truth[..., :2], axis=-1)


def rotation_error(estimate: jax.Array, truth: jax.Array) -> jax.Array:
    """``(..., 3)`` poses -> ``(...,)`` absolute angle error (rad), wrapped into [0, pi]."""
    return jnp.abs(wrap_angle(estimate[..., 2] - truth[..., 2]))


def normalized_error(estimate: jax.Array, truth: jax.Array, l_obj: jax.Array | float) -> jax.Array:
    """``(..., 3)`` poses -> ``(...,)`` normalized error ``|e_rot| + e_trn / (l_obj / 2)``."""
    return rotation_error(estimate, truth) + translation_error(estimate, truth) / (0.5 * l_obj)


def error_summary(estimate, truth, l_obj, valid=None) -> dict[str, float]:
    """Mean normalized error, translation error (mm) and rotation error (deg) over valid steps.

    Args:
        estimate, truth: ``(..., 3)`` poses.
        l_obj: object length (m).
        valid: optional ``(...,)`` bool mask of the steps to average over.
    """
    estimate, truth = jnp.asarray(estimate), jnp.asarray(truth)
    w = jnp.ones(estimate.shape[:-1]) if valid is None else jnp.asarray(valid, dtype=jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    mean = lambda v: float((v * w).sum() / n)  # noqa: E731
    return {
        "normalized_error": mean(normalized_error(estimate, truth, l_obj)),
        "translation_error_mm": 1e3 * mean(translation_error(estimate, truth)),
        "rotation_error_deg": float(jnp.rad2deg(mean(rotation_error(estimate, truth)))),
    }
