"""Check the single-shot evidence's strongest hypotheses against the mask by registration.

The single-shot likelihood compares the mask with imprints rendered at the grid cells, 5 mm / 10 deg
apart. An imprint that changes quickly with the pose (the Allen key's L-shaped bend) can then score
lower at the cell nearest the true pose than at a look-alike half a turn away: the look-alike's cell
happens to line up, the true one is half a cell off. Every frame repeats the error, so the discrete
filter, which takes frames as independent, grows ever surer of the look-alike.

Registration (``perception.registration``) settles it: started near the true pose it fits the mask's rim to
a fraction of a pixel, while no pose near a look-alike does. :func:`check_modes` takes the ``modes``
strongest distinct hypotheses of one frame (of the evidence with the floor-contact term of the measured
gripper pose, ``discrete.model.with_contact``, which rules out poses far off the floor), registers the
mask from each, and adds ``bonus`` (log-likelihood) to the cells near every hypothesis whose rim fits
within ``max_rms``, weighted by how well the registered pose rests on the floor: the object is pushed
against it, and a registered pose, unlike a cell centre (whose height is off by a few mm), is precise
enough to tell. A sensed face that fits the mask at several poses (the USB plug's rectangle at quarter
turns, the auxiliary cable's end at a half turn) leaves only the floor to choose: the look-alikes rest
millimetres into it or above it. When none fits (a smudged frame, a pose between basins) the evidence is
unchanged: only a good fit has the authority to re-rank. Symmetric twins fit alike and keep their tie.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.discrete.model import DiscreteModel, pose_heights, with_contact
from texterity_jax.geometry import pose_offset
from texterity_jax.perception.registration import Imprint, register

__all__ = ["MODES", "BONUS", "MAX_RMS", "FLOOR_SIGMA", "ModeCheck", "check_modes", "distinct_modes"]

MODES = 10
"""Default number of hypotheses registered per frame: enough to reach the true pose's basin when it is
not among the few strongest (the Allen key's look-alike grasp), at about a quarter of the cost of the
frame's single-shot likelihood."""
BONUS = 10.0
"""Default log-likelihood bonus of a fitting hypothesis: above the margin (7.7 at the Allen key's
look-alike grasp) by which a look-alike outscores the true cell per frame, far below the evidence's spread
over the grid."""

MAX_RMS = 3e-4
"""Default rim residual (m) under which a hypothesis fits
(``perception.frontend.FrontendConfig.registration_max_rms``'s)."""

FLOOR_SIGMA = 1.5e-3
"""Default scale (m) of the floor test: a fitting hypothesis whose registered pose lies ``h`` above the floor
(below, when negative) gets ``exp(-h^2 / 2 FLOOR_SIGMA^2)`` of the bonus. Above the penetration of a
pressed object (up to 1 mm), the floor prior's error (0.5 mm) and proprioception's; ``inf``: no test."""

_CELL = (5e-3, 5e-3, float(np.deg2rad(10.0)))
"""The scale (m, m, rad) of one grid cell: hypotheses closer than 1.5 cells on every axis are one mode,
and the bonus falls off with the distance in cells from the registered pose."""


class ModeCheck(NamedTuple):
    """Result of :func:`check_modes`.

    evidence: ``(S,)`` the evidence with the bonus added. X: ``(modes, 3)`` registered relative pose of each
    hypothesis (gripper frame). rms: ``(modes,)`` rim residual (m) of each. good: ``(modes,)`` bool, the rim
    fits within ``max_rms``. cells: ``(modes,)`` int32 cell each hypothesis started from. height: ``(modes,)``
    the floor clearance (m) of each registered pose at the gripper pose.
    """

    evidence: jax.Array
    X: jax.Array
    rms: jax.Array
    good: jax.Array
    cells: jax.Array
    height: jax.Array


def distinct_modes(model: DiscreteModel, score: jax.Array, modes: int) -> jax.Array:
    """``(modes,)`` cells of the ``modes`` best ``score`` values, each at least 1.5 cells from the others on
    some axis (greedy). Not only local maxima: a cell on the shoulder of a peak can register to the true
    pose where the peak's own start misses the basin (the Allen key's look-alike grasp)."""
    poses = model.poses
    cell = jnp.asarray(_CELL, poses.dtype)

    def pick(left, _):
        best = jnp.argmax(left)
        near = jnp.all(jnp.abs(pose_offset(poses, poses[best])) < 1.5 * cell, axis=1)
        return jnp.where(near, -jnp.inf, left), best

    _, cells = jax.lax.scan(pick, score, None, length=modes)
    return cells.astype(jnp.int32)


def check_modes(
    model: DiscreteModel,
    imprint: Imprint,
    evidence: jax.Array,
    mask: jax.Array,
    gripper_pose: jax.Array,
    modes: int = MODES,
    bonus: float | jax.Array = BONUS,
    max_rms: float | jax.Array = MAX_RMS,
    floor_sigma: float | jax.Array = FLOOR_SIGMA,
) -> ModeCheck:
    """Re-rank one frame's evidence by registering its strongest hypotheses to the mask.

    Args:
        model: the discrete model (its cells and floor).
        imprint: the object's imprint on the sensor.
        evidence: ``(S,)`` single-shot log-likelihood of the frame over the cells.
        mask: ``(rows, cols)`` the frame's contact mask.
        gripper_pose: ``(3,)`` measured gripper pose in W (for the floor-contact term that picks the
            hypotheses, and the floor test of their registered poses; the returned evidence does not include
            the former).
        modes: static number of hypotheses registered.
        bonus: log-likelihood added at the registered pose of each hypothesis that fits, falling off as
            ``exp(-d^2 / 2)`` with the distance ``d`` in cells.
        max_rms: a hypothesis fits when its rim residual is at most this (m).
        floor_sigma: scale (m) of the floor test (:data:`FLOOR_SIGMA`).

    Returns:
        :class:`ModeCheck`. Works under jit and vmap.
    """
    cells = distinct_modes(model, with_contact(model, evidence, gripper_pose), modes)
    regs = jax.vmap(lambda X: register(imprint, mask, X))(model.poses[cells])
    good = regs.fits(max_rms)
    height = pose_heights(model, gripper_pose, regs.X, cells)
    rests = jnp.exp(-0.5 * jnp.square(height / floor_sigma))
    poses = model.poses
    d = pose_offset(poses[None], regs.X[:, None]) / jnp.asarray(_CELL, poses.dtype)
    near = jnp.exp(-0.5 * jnp.sum(d * d, axis=-1))
    boost = jnp.max(jnp.where(good[:, None], rests[:, None] * near, 0.0), axis=0)
    return ModeCheck(evidence + bonus * boost.astype(evidence.dtype), regs.X, regs.rms, good, cells, height)
