"""Single-shot (Tac2Pose-style) log-likelihood of a contact mask over every valid cell of a PoseGrid.

Model. Each cell stands for the poses inside it: the masks rendered at the cell centre and at 8
stratified poses inside the cell (+-res/4 in x, y and angle). Pixels are independent Bernoulli
observations with ``p = eps + (1 - 2 eps) q`` (``eps`` covers reconstruction errors), so the
log-likelihood of an observed binary mask ``m`` under a template ``q`` is linear in ``m``:
``l(q) = m . log(p / (1 - p)) + sum log(1 - p)``. Two ways to let the 9 sub-cell masks stand for a cell:

- ``subcells="mixture"`` (default): the cell's likelihood is the mean over its 9 sharp sub-cell
  templates, ``log L(X) = logsumexp_k beta l(q_k) - log 9`` -- the likelihood of the cell with the pose
  uniform inside it. A pose off the cell centre is then explained by the sub-cell near it, so the cell
  holding the truth and the cell holding its near-symmetric twin score alike, and the floor decides
  between them in the discrete filter.
- ``subcells="occupancy"``: one blurred template, the mean of the 9 masks,
  ``log L(X) = beta l(mean_k q_k)``: 9x cheaper per frame, but it favours whichever cell centre is nearer
  the observed pose, twin or not.

Pixels of a mask are not independent (contact comes in blobs), so the raw Bernoulli likelihood is far
too confident; the temperature ``beta`` corrects that.

Calibration (``calibrate_temperature``): on simulated frames (random poses of the object on the grid's
support, rendered to RGB with sensor noise and reconstructed to masks by the same code a user's log goes
through), ``beta`` minimises the mean negative log posterior of the true pose's cell (the proper scoring
rule for the cell posterior; convex in ``beta`` for the occupancy model), by a log-spaced grid search
refined by golden-section search; ``calibration_report`` gives the reliability numbers.

References: Bauza et al., Tac2Pose (2022); TEXterity Sec. III-B.
"""

from __future__ import annotations

import itertools
import math
from typing import Literal

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.objects import ObjectModel
from texterity_jax.perception.grid import PoseGrid, render_in_chunks
from texterity_jax.sensing.reconstruct import reconstruct_mask
from texterity_jax.sensing.sensor import SensorModel, reference_image, render_mask, render_rgb_frames

__all__ = [
    "SingleShotModel",
    "log_likelihood",
    "log_posterior",
    "map_cell",
    "simulate_observations",
    "calibrate_temperature",
]


@jdc.pytree_dataclass
class SingleShotModel:
    """Precomputed per-cell pixel weights of the single-shot likelihood.

    Attributes:
        weights: ``(S, K, P)`` ``log(p / (1 - p))`` per cell, template and pad pixel (P = rows * cols;
            K = 9 sub-cell templates for the mixture, 1 for the occupancy model).
        bias: ``(S, K)`` ``sum_pixels log(1 - p)``.
        temperature: ``beta`` (dimensionless), calibrated by ``calibrate_temperature``.
        eps: pixel flip probability floor used in ``p``.
    """

    weights: jax.Array
    bias: jax.Array
    temperature: jax.Array
    eps: jax.Array

    @classmethod
    def build(
        cls,
        grid: PoseGrid,
        obj: ObjectModel,
        sensor: SensorModel,
        eps: float = 0.02,
        temperature: float = 1.0,
        chunk: int = 256,
        subcells: Literal["mixture", "occupancy"] = "mixture",
    ) -> SingleShotModel:
        """Render each cell's centre + 8 stratified sub-cell masks and fold them into weights.

        ``subcells``: ``"mixture"`` keeps the 9 templates (``(S, 9, P)`` weights, 9x the memory and
        matmul work), ``"occupancy"`` averages them into one (see the module docstring).
        """
        if not 0.0 < eps < 0.5:
            raise ValueError(f"SingleShotModel eps: expected a flip probability in (0, 0.5), got {eps!r}")
        if subcells not in ("mixture", "occupancy"):
            raise ValueError(f"SingleShotModel subcells: expected 'mixture' or 'occupancy', got {subcells!r}")
        quarter = jnp.array([grid.trans_res, grid.trans_res, grid.rot_res]) / 4
        offsets = jnp.concatenate([jnp.zeros((1, 3)), jnp.array(list(itertools.product((-1, 1), repeat=3))) * quarter])

        def templates_of(X):
            masks = jax.vmap(lambda off: render_mask(sensor, obj, X + off))(offsets)
            masks = masks.reshape(len(offsets), -1).astype(jnp.float32)
            return masks if subcells == "mixture" else masks.mean(axis=0, keepdims=True)

        templates = render_in_chunks(templates_of, np.asarray(grid.poses), chunk)
        p = eps + (1 - 2 * eps) * templates
        return cls(
            weights=jnp.asarray(np.log(p / (1 - p)), dtype=jnp.float32),
            bias=jnp.asarray(np.log1p(-p).sum(axis=2), dtype=jnp.float32),
            temperature=jnp.asarray(temperature, dtype=jnp.float32),
            eps=jnp.asarray(eps, dtype=jnp.float32),
        )

    @property
    def num_cells(self) -> int:
        """``S``, the number of pose-grid cells scored (the first axis of ``weights``)."""
        return int(self.weights.shape[0])


def _check_mask(model: SingleShotModel, mask: jax.Array) -> None:
    n_pix = model.weights.shape[2]
    if mask.ndim < 2 or mask.shape[-2] * mask.shape[-1] != n_pix:
        raise ValueError(
            f"single_shot mask: expected (..., rows, cols) with rows * cols = {n_pix} (the sensor's "
            f"resolution), got shape {tuple(mask.shape)}"
        )


def _template_log_likelihood(model: SingleShotModel, mask: jax.Array) -> jax.Array:
    """``(..., S, K)`` untempered Bernoulli log-likelihood of the masks under every template."""
    m = mask.reshape(*mask.shape[:-2], -1).astype(jnp.float32)
    # einsum, not ``m @ W.T + b``: XLA:CPU fuses that bias add into a slow matrix-vector path (30x).
    return jnp.einsum("...p,skp->...sk", m, model.weights) + model.bias


def _tempered(raw: jax.Array, beta: jax.Array | float) -> jax.Array:
    """``(..., S, K)`` template log-likelihoods -> ``(..., S)`` cell log-likelihood at temperature beta."""
    if raw.shape[-1] == 1:
        return beta * raw[..., 0]
    return jax.nn.logsumexp(beta * raw, axis=-1) - math.log(raw.shape[-1])


@jax.jit
def _log_likelihood(model: SingleShotModel, mask: jax.Array) -> jax.Array:
    return _tempered(_template_log_likelihood(model, mask), model.temperature)


def log_likelihood(model: SingleShotModel, mask: jax.Array) -> jax.Array:
    """``(..., rows, cols)`` binary contact masks -> ``(..., S)`` log-likelihood of every valid cell.

    Leading axes are frames (batched in the one matmul). Shapes are checked before compilation.
    """
    mask = jnp.asarray(mask)
    _check_mask(model, mask)
    return _log_likelihood(model, mask)


def log_posterior(model: SingleShotModel, mask: jax.Array) -> jax.Array:
    """``(..., S)`` normalised log posterior over the valid cells under a uniform prior."""
    return jax.nn.log_softmax(log_likelihood(model, mask), axis=-1)


def map_cell(model: SingleShotModel, mask: jax.Array) -> jax.Array:
    """``(...,)`` valid-cell number of the single-shot MAP."""
    return jnp.argmax(log_likelihood(model, mask), axis=-1)


def simulate_observations(
    grid: PoseGrid,
    obj: ObjectModel,
    sensor: SensorModel,
    key: jax.Array,
    num: int,
    noise_std: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random relative poses on the grid's support, observed through RGB rendering + reconstruction.

    Poses are drawn uniformly inside random valid cells (so the true cell is known).

    Returns:
        ``(poses (num, 3), true_cells (num,), masks (num, rows, cols) bool)``.
    """
    k_cell, k_off, k_img = jax.random.split(key, 3)
    cells = np.asarray(jax.random.randint(k_cell, (num,), 0, grid.num_cells))
    half = np.array([grid.trans_res, grid.trans_res, grid.rot_res]) / 2
    off = np.asarray(jax.random.uniform(k_off, (num, 3), minval=-1.0, maxval=1.0)) * half * 0.999
    poses = (np.asarray(grid.poses)[cells] + off).astype(np.float32)
    if noise_std is not None:
        sensor = jdc.replace(sensor, noise_std=noise_std)
    keys = jax.random.split(k_img, num)
    rgb = render_rgb_frames(sensor, obj, jnp.asarray(poses), keys)
    ref = reference_image(sensor)
    masks = reconstruct_mask(np.asarray(rgb), np.asarray(ref), rgb_upsample=sensor.rgb_upsample)
    return poses, cells, masks


def calibrate_temperature(
    model: SingleShotModel,
    masks: np.ndarray,
    true_cells: np.ndarray,
    betas: np.ndarray | None = None,
) -> tuple[SingleShotModel, dict]:
    """Fit ``beta`` by maximising the mean log posterior of the true cells (concave in beta for the
    occupancy model; the log-spaced grid search guards the mixture against local optima).

    Args:
        model: the single-shot model (its current temperature is ignored).
        masks: ``(N, rows, cols)`` observed masks of simulated frames.
        true_cells: ``(N,)`` valid-cell numbers of their true poses.
        betas: candidate temperatures (default: 121 log-spaced values in [1e-4, 10]); the best is
            refined by golden-section search between its neighbours.

    Returns:
        The model with the calibrated temperature, and a report: ``temperature``, ``nll`` (mean negative
        log posterior of the true cell), ``top1`` (share of frames whose MAP is the true cell),
        ``mean_p_map`` (mean posterior of the MAP cell: matches ``top1`` when calibrated).
    """
    raw = np.asarray(jax.jit(_template_log_likelihood)(model, jnp.asarray(masks)), np.float64)  # (N, S, K)
    true_cells = np.asarray(true_cells)
    if raw.shape[0] != true_cells.shape[0] or raw.shape[0] == 0:
        raise ValueError(
            f"calibrate_temperature: expected as many true_cells as masks (> 0), got {true_cells.shape[0]} "
            f"for {raw.shape[0]} masks"
        )
    rows = np.arange(len(true_cells))

    def cell_scores(beta: float) -> np.ndarray:
        z = beta * raw
        zmax = z.max(axis=2, keepdims=True)
        return zmax[..., 0] + np.log(np.exp(z - zmax).mean(axis=2))

    def nll(beta: float) -> float:
        z = cell_scores(beta)
        zmax = z.max(axis=1, keepdims=True)
        lse = zmax[:, 0] + np.log(np.exp(z - zmax).sum(axis=1))
        return float(np.mean(lse - z[rows, true_cells]))

    grid_b = np.logspace(-4, 1, 121) if betas is None else np.asarray(betas, dtype=np.float64)
    vals = [nll(b) for b in grid_b]
    k = int(np.argmin(vals))
    lo, hi = grid_b[max(k - 1, 0)], grid_b[min(k + 1, len(grid_b) - 1)]
    golden = (np.sqrt(5) - 1) / 2
    for _ in range(40):
        a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
        lo, hi = (lo, b) if nll(a) < nll(b) else (a, hi)
    beta = 0.5 * (lo + hi)
    post = cell_scores(beta)
    post = np.exp(post - post.max(axis=1, keepdims=True))
    post /= post.sum(axis=1, keepdims=True)
    report = {
        "temperature": beta,
        "nll": nll(beta),
        "top1": float(np.mean(post.argmax(axis=1) == true_cells)),
        "mean_p_map": float(np.mean(post.max(axis=1))),
        "frames": int(len(true_cells)),
    }
    return jdc.replace(model, temperature=jnp.float32(beta)), report
