"""The discrete pose estimator's model: environment prior, neighbour transitions, height consistency.

State: one cell of the relative-pose grid, ``X = g^-1 o`` (object pose in the gripper frame). For the
gripper pose ``g_t`` in W at step ``t`` every cell has a height ``d_t(X)``: the signed distance above the
floor of the object's lowest point when the object sits at ``o = g_t X``. The model is a chain:

- initial environment prior (first step): ``log N(d_1(X); 0, prior_sigma)``;
- transition from cell ``i`` at ``t-1`` to cell ``j`` at ``t``: allowed only when ``j`` is among ``i``'s
  neighbours (3x3x3 on the grid, angle wraps), with weight ``log N(d_t(X_j) - d_{t-1}(X_i); 0,
  height_sigma)`` (the object keeps touching the flat floor, so the lowest point keeps its height);
- evidence: the single-shot log-likelihood of the step's tactile mask over the cells.

Everything is in the log domain and normalised (every Gaussian keeps its ``-log(sigma sqrt(2 pi))``), so
a path's score is its joint log-probability with the evidence taken as given log-likelihoods.

References: TEXterity, Sec. "Discrete Pose Estimator" (``../shared/seeds/000_69660ec438ee7c2e.txt``).
"""

from __future__ import annotations

import math
from typing import Protocol

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.geometry import Floor

__all__ = [
    "DiscreteConfig",
    "DiscreteModel",
    "GridLike",
    "HullLike",
    "cell_heights",
    "log_prior",
    "log_transition",
    "path_log_prob",
]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class GridLike(Protocol):
    """What the model needs from a pose grid (``texterity_jax.grid.PoseGrid`` has it)."""

    poses: jax.Array
    """``(S, 3)`` relative poses ``X = g^-1 o`` of the valid cells, ``[x, y, theta]`` in the gripper frame."""
    neighbors: jax.Array
    """``(S, N)`` int indices of each cell's neighbours (itself included), ``-1`` where there is none."""


class HullLike(Protocol):
    """What the model needs from an object (``texterity_jax.objects.ObjectModel`` has it)."""

    hull: jax.Array
    """``(K, 2)`` convex-hull vertices of the silhouette in the object frame (m)."""


@jdc.pytree_dataclass
class DiscreteConfig:
    """Numeric knobs of the discrete model; all traced, so changing them never recompiles.

    The defaults are sized to the paper's 5 mm / 10 deg grid (a cell's height is off by a few mm from the
    true pose's); the paper gives no values. Tune them per setup.

    Attributes:
        prior_sigma: standard deviation (m) of the initial environment prior on the lowest point's
            distance to the floor.
        height_sigma: standard deviation (m) of the transition's Gaussian on the change of that distance
            between consecutive steps.
    """

    prior_sigma: jax.Array | float = 0.005
    height_sigma: jax.Array | float = 0.003


@jdc.pytree_dataclass
class DiscreteModel:
    """The discrete model over ``S`` grid cells, ready for the Viterbi and PGMax backends.

    Build it with :meth:`create` or :meth:`from_grid` (host-side, once per grid and object); the arrays
    below are derived there so that a filter step does no per-cell geometry beyond one dot product.

    Attributes:
        poses: ``(S, 3)`` relative poses ``X`` of the cells, ``[x, y, theta]`` in the gripper frame.
        successors: ``(S, N)`` int32 cells reachable from each cell in one step (its neighbours); rows are
            padded by repeating one of the row's own entries, which changes no max.
        predecessors: ``(S, P)`` int32 cells from which each cell is reachable in one step (the transposed
            neighbour relation), padded the same way.
        angle_index: ``(S,)`` int32 index of each cell's orientation among the distinct cell orientations.
        rotated_hulls: ``(A, K, 2)`` hull vertices rotated by each distinct cell orientation (object frame
            turned into gripper-frame axes, not translated).
        floor: the floor line in W (the environment).
        config: the numeric knobs.
    """

    poses: jax.Array
    successors: jax.Array
    predecessors: jax.Array
    angle_index: jax.Array
    rotated_hulls: jax.Array
    floor: Floor
    config: DiscreteConfig

    @property
    def num_cells(self) -> int:
        """``S``, the number of grid cells (states)."""
        return self.poses.shape[0]

    @staticmethod
    def create(
        poses: jax.Array | np.ndarray,
        neighbors: jax.Array | np.ndarray,
        hull: jax.Array | np.ndarray,
        floor: Floor | None = None,
        config: DiscreteConfig | None = None,
    ) -> DiscreteModel:
        """Build the model from explicit arrays (host-side; not jittable).

        Args:
            poses: ``(S, 3)`` relative poses ``X = g^-1 o`` of the cells, gripper frame.
            neighbors: ``(S, N)`` int neighbour table: cell ``i`` may move to ``neighbors[i, k]`` in one
                step; ``-1`` marks no neighbour. Every cell needs at least one neighbour and must be some
                cell's neighbour (the 3x3x3 neighbourhood contains the cell itself, which covers both).
            hull: ``(K, 2)`` convex-hull vertices of the object's silhouette in the object frame.
            floor: the floor line in W; default level at height 0.
            config: numeric knobs; default :class:`DiscreteConfig`.

        Raises:
            ValueError: on bad shapes or neighbour indices; the message names the argument.
        """
        poses = np.asarray(poses, dtype=np.float32)
        neighbors = np.asarray(neighbors)
        hull = np.asarray(hull, dtype=np.float32)
        if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] == 0:
            raise ValueError(f"poses: expected shape (S, 3) with S > 0, got {poses.shape}")
        num_cells = poses.shape[0]
        if not np.issubdtype(neighbors.dtype, np.integer):
            raise ValueError(f"neighbors: expected an integer array, got dtype {neighbors.dtype}")
        if neighbors.ndim != 2 or neighbors.shape[0] != num_cells or neighbors.shape[1] == 0:
            raise ValueError(f"neighbors: expected shape ({num_cells}, N) with N > 0, got {neighbors.shape}")
        if neighbors.min() < -1 or neighbors.max() >= num_cells:
            raise ValueError(
                f"neighbors: entries must lie in [-1, {num_cells}), got [{neighbors.min()}, {neighbors.max()}]"
            )
        if hull.ndim != 2 or hull.shape[1] != 2 or hull.shape[0] == 0:
            raise ValueError(f"hull: expected shape (K, 2) with K > 0, got {hull.shape}")

        successors = _pad_rows(neighbors.astype(np.int64), "neighbors", "has no neighbour")
        src = np.repeat(np.arange(num_cells), successors.shape[1])
        dst = successors.reshape(-1)
        edges = np.unique(np.stack([dst, src], axis=1), axis=0)  # sorted by destination
        counts = np.bincount(edges[:, 0], minlength=num_cells)
        table = np.full((num_cells, max(int(counts.max()), 1)), -1, dtype=np.int64)
        slot = np.arange(len(edges)) - np.repeat(np.cumsum(counts) - counts, counts)
        table[edges[:, 0], slot] = edges[:, 1]
        predecessors = _pad_rows(table, "neighbors", "is no cell's neighbour")

        angles, angle_index = np.unique(poses[:, 2], return_inverse=True)
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
        rotated = np.stack([c * hull[:, 0] - s * hull[:, 1], s * hull[:, 0] + c * hull[:, 1]], axis=-1)
        return DiscreteModel(
            poses=jnp.asarray(poses),
            successors=jnp.asarray(successors, dtype=jnp.int32),
            predecessors=jnp.asarray(predecessors, dtype=jnp.int32),
            angle_index=jnp.asarray(angle_index.reshape(-1), dtype=jnp.int32),
            rotated_hulls=jnp.asarray(rotated, dtype=jnp.float32),
            floor=Floor() if floor is None else floor,
            config=DiscreteConfig() if config is None else config,
        )

    @staticmethod
    def from_grid(
        grid: GridLike, obj: HullLike, floor: Floor | None = None, config: DiscreteConfig | None = None
    ) -> DiscreteModel:
        """:meth:`create` from a pose grid (``.poses``, ``.neighbors``) and an object (``.hull``)."""
        return DiscreteModel.create(grid.poses, grid.neighbors, obj.hull, floor, config)


def _pad_rows(table: np.ndarray, name: str, what: str) -> np.ndarray:
    """Replace the ``-1`` entries of each row by the row's first valid entry; rows need one."""
    valid = table >= 0
    empty = ~valid.any(axis=1)
    if empty.any():
        raise ValueError(f"{name}: cell {int(np.argmax(empty))} {what}")
    first = table[np.arange(len(table)), np.argmax(valid, axis=1)]
    return np.where(valid, table, first[:, None])


def cell_heights(model: DiscreteModel, gripper_pose: jax.Array) -> jax.Array:
    """Heights ``d(X)`` of all cells for one gripper pose.

    Args:
        model: the discrete model.
        gripper_pose: ``(3,)`` gripper pose ``g`` in W.

    Returns:
        ``(S,)`` signed distance (m) above the floor of the object's lowest point for the object pose
        ``o = g X`` of every cell (negative when the object would penetrate the floor). Same value as
        ``geometry.lowest_point(compose(g, X), hull, floor)[0]``, computed as the floor normal in the
        gripper frame against the hull's distinct rotations.
    """
    floor = model.floor
    normal = floor.normal()
    c, s = jnp.cos(gripper_pose[2]), jnp.sin(gripper_pose[2])
    u = jnp.stack([c * normal[0] + s * normal[1], -s * normal[0] + c * normal[1]])  # normal in gripper frame
    support = jnp.min(model.rotated_hulls @ u, axis=1)  # (A,)
    offset = gripper_pose[:2] @ normal - floor.height
    return support[model.angle_index] + model.poses[:, :2] @ u + offset


def log_prior(model: DiscreteModel, heights: jax.Array) -> jax.Array:
    """Initial environment prior ``log N(d; 0, prior_sigma)`` for heights ``d`` of any shape (m)."""
    return _log_normal(heights, model.config.prior_sigma)


def log_transition(model: DiscreteModel, heights_prev: jax.Array, heights: jax.Array) -> jax.Array:
    """Height-consistency weight ``log N(d_t - d_{t-1}; 0, height_sigma)`` of a move between neighbours.

    Args:
        model: the discrete model.
        heights_prev: heights ``d_{t-1}(X_i)`` (m) of the source cells at the previous step.
        heights: heights ``d_t(X_j)`` (m) of the destination cells; broadcasts against ``heights_prev``.

    Returns:
        The log weight, broadcast shape. Whether the move is allowed at all (``j`` a neighbour of ``i``)
        is the neighbour table's business, not this function's.
    """
    return _log_normal(heights - heights_prev, model.config.height_sigma)


def _log_normal(x: jax.Array, sigma: jax.Array | float) -> jax.Array:
    return -0.5 * jnp.square(x / sigma) - jnp.log(sigma) - _LOG_SQRT_2PI


def path_log_prob(
    model: DiscreteModel,
    evidence: jax.Array,
    gripper_poses: jax.Array,
    path: jax.Array,
    valid: jax.Array | None = None,
) -> jax.Array:
    """Joint log-probability of a cell path: prior + transitions + evidence over the valid steps.

    Args:
        model: the discrete model.
        evidence: ``(T, S)`` single-shot log-likelihood of every cell at every step.
        gripper_poses: ``(T, 3)`` gripper poses ``g_t`` in W.
        path: ``(T,)`` int cell index per step; entries at invalid steps are ignored.
        valid: ``(T,)`` bool, ``False`` for steps to skip (no evidence, no transition); default all valid.
            The prior applies at the first valid step and a transition links consecutive valid steps.

    Returns:
        Scalar log-probability; ``-inf`` when the path makes a move that is not between neighbours.
    """
    evidence = jnp.asarray(evidence)
    path = jnp.asarray(path)
    valid = jnp.ones(path.shape, bool) if valid is None else jnp.asarray(valid)

    def step(carry, xs):
        prev, d_prev, total, started = carry
        e, g, cell, ok = xs
        d = cell_heights(model, g)[cell]
        allowed = jnp.any(model.successors[prev] == cell)
        move = jnp.where(allowed, log_transition(model, d_prev, d), -jnp.inf)
        term = e[cell] + jnp.where(started, move, log_prior(model, d))
        new = (cell, d, total + term, jnp.bool_(True))
        return jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, carry), None

    init = (jnp.int32(0), jnp.zeros((), evidence.dtype), jnp.zeros((), evidence.dtype), jnp.bool_(False))
    (_, _, total, _), _ = jax.lax.scan(step, init, (evidence, gripper_poses, path.astype(jnp.int32), valid))
    return total
