"""The record the tactile front-end hands the continuous estimator each step (and nothing else of touch).

It lives apart from the front-end so that the estimator imports the record, not the tactile stages.
Relative poses ``X = g^-1 o`` are ``[x, y, theta]`` of the object in the gripper frame (m, rad).
"""

from __future__ import annotations

from typing import NamedTuple

import jax

__all__ = ["TactileMeasurement", "TWIN_LENGTH"]

TWIN_LENGTH = 0.02
"""Object length (m) in the normalized error by which a symmetric twin is picked: 1 rad counts like 1 cm."""


class TactileMeasurement(NamedTuple):
    """What the front-end hands the estimator for one step (relative poses in the gripper frame).

    Attributes:
        X_map: ``(3,)`` the discrete MAP (refined below the cell size), as the symmetric twin nearest the
            estimator's prediction.
        confidence: ``()`` weight of the MAP in [0, 1]; 0: no tactile factor at this step.
        X_reg: ``(3,)`` the mask registered from ``X_map``.
        information: ``(3, 3)`` Gauss-Newton information of the registration in ``[x, y, theta]`` of the
            gripper frame.
        registered: ``()`` bool, the registration fits (its residual within ``registration_max_rms``, rim
            pixels found); without a mask or an imprint always False.
        discrete: ``(3,)`` the discrete MAP cell's pose (unrefined, as the filter or decode gave it).
        hypotheses: ``(K, 3)`` the K strongest distinct cells of the filter's message (the MAP first).
        hypothesis_scores: ``(K,)`` their log-messages relative to the MAP's (0 first, <= 0).
    """

    X_map: jax.Array
    confidence: jax.Array
    X_reg: jax.Array
    information: jax.Array
    registered: jax.Array
    discrete: jax.Array
    hypotheses: jax.Array
    hypothesis_scores: jax.Array
