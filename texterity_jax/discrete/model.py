"""The discrete pose estimator's model: environment prior, neighbour transitions, height consistency.

State: one cell of the relative-pose grid, ``X = g^-1 o`` (object pose in the gripper frame). For the
gripper pose ``g_t`` in W at step ``t`` every cell has a height ``d_t(X)``: the signed distance above the
floor of the object's lowest point when the object sits at ``o = g_t X``. The model is a chain:

- initial environment prior (first step): ``log N(d_1(X); 0, prior_sigma)``;
- floor contact at every step: ``log N(d_t(X); 0, contact_sigma)`` added to the step's evidence (the
  object is pushed against the floor throughout; the paper uses the prior at the first step only, which
  ``contact_sigma = inf`` reproduces). Without it a grasp whose sensed part is symmetric keeps a flipped
  twin whose heights drift consistently a few mm off the floor, and the chain cannot tell them apart;
- transition from cell ``i`` at ``t-1`` to cell ``j`` at ``t``: allowed only when ``j`` is among ``i``'s
  neighbours (3x3x3 on the grid, angle wraps), with weight ``log N(d_t(X_j) - d_{t-1}(X_i); 0,
  height_sigma)`` (the object keeps touching the flat floor, so the lowest point keeps its height);
- evidence: the single-shot log-likelihood of the step's tactile mask over the cells.

Everything is in the log domain and normalised (every Gaussian keeps its ``-log(sigma sqrt(2 pi))``), so
a path's score is its joint log-probability with the evidence taken as given log-likelihoods.

References: TEXterity, Sec. "Discrete Pose Estimator".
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
    "Lattice",
    "OFFSETS",
    "cell_heights",
    "height_terms",
    "pose_heights",
    "log_contact",
    "log_prior",
    "log_transition",
    "with_contact",
    "path_log_prob",
]

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class GridLike(Protocol):
    """What the model needs from a pose grid (``texterity_jax.perception.grid.PoseGrid`` has it)."""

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
        contact_sigma: standard deviation (m) of the per-step floor-contact term on that distance;
            ``inf`` switches it off (the paper's model).
    """

    prior_sigma: jax.Array | float = 0.005
    height_sigma: jax.Array | float = 0.003
    contact_sigma: jax.Array | float = 0.004


OFFSETS: tuple[tuple[int, int, int], ...] = tuple(
    (da, dx, dy) for da in (-1, 0, 1) for dx in (-1, 0, 1) for dy in (-1, 0, 1)
)
"""The 27 lattice offsets ``(d_angle, d_x, d_y)`` of a 3x3x3 neighbourhood (the cell itself included)."""

_MAX_FILL = 4
"""A dense lattice box may hold at most this many lattice points per grid cell (else gathers are cheaper)."""


@jdc.pytree_dataclass
class Lattice:
    """Dense layout of a grid whose cells sit on a regular ``(angle, x, y)`` lattice.

    Present on a :class:`DiscreteModel` when the neighbour table is exactly the lattice's 3x3x3
    neighbourhood (angle wraps around the full circle, x and y do not); the max-product step then runs
    as 27 shifted slices of a dense box instead of index gathers (several times faster on a CPU).

    The filter scatters a message into a padded box of shape ``(NA + 2, (NX + 2) (NY + 2))``: one row per
    lattice angle plus a wrapped copy on either side, the ``(x, y)`` plane flattened with a border of
    ``-inf`` so that every shift ``(dx, dy)`` is one contiguous slice of a row. The stencil is evaluated
    on the rows' interior columns (``(NX - 1) (NY + 2) + NY`` of them, from lattice point ``(0, 0)`` to
    ``(NX - 1, NY - 1)``; the border columns in between are computed and ignored).

    Attributes:
        shape: ``(NA, NX, NY)`` lattice points along angle, x and y.
        dense_index: ``(S,)`` int32 flat index of each cell in the row-major ``(NA, NX, NY)`` box.
        origin: ``(2,)`` gripper-frame ``x, y`` (m) of lattice point ``(., 0, 0)``.
        spacing: ``(2,)`` lattice spacing along ``x, y`` (m); lattice angles are ``2 pi / NA`` apart.
        box_index: ``(S + R,)`` int32 flat indices into the padded box: each cell's own place, then the
            places of the ``R`` wrapped copies (the last angle's cells above the first row, the first
            angle's cells below the last).
        wrap_cells: ``(R,)`` int32 cell of each wrapped copy.
        interior_index: ``(S,)`` int32 flat index of each cell in the ``(NA, interior columns)`` output.
        interior_xy: ``(2, interior columns)`` gripper-frame ``x, y`` (m) of each interior column's
            lattice point (the border columns get the coordinates of their formal lattice position).
    """

    shape: jdc.Static[tuple[int, int, int]]
    dense_index: jax.Array
    origin: jax.Array
    spacing: jax.Array
    box_index: jax.Array
    wrap_cells: jax.Array
    interior_index: jax.Array
    interior_xy: jax.Array

    @property
    def row_width(self) -> int:
        """``(NY + 2)``: columns per padded x line; a shift ``(dx, dy)`` moves ``dx * row_width + dy``."""
        return self.shape[2] + 2

    @property
    def interior_start(self) -> int:
        """Padded-row column of lattice point ``(0, 0)``."""
        return self.row_width + 1

    @property
    def interior_size(self) -> int:
        """Columns of the stencil output per angle row."""
        return (self.shape[1] - 1) * self.row_width + self.shape[2]


@jdc.pytree_dataclass
class DiscreteModel:
    """The discrete model over ``S`` grid cells, ready for the Viterbi and PGMax backends.

    Build it with :meth:`create` or :meth:`from_grid` (host-side, once per grid and object); the arrays
    below are derived there so that a filter step needs no per-cell trigonometry.

    Attributes:
        poses: ``(S, 3)`` relative poses ``X`` of the cells, ``[x, y, theta]`` in the gripper frame.
        successors: ``(S, N)`` int32 cells reachable from each cell in one step (its neighbours); rows are
            padded by repeating one of the row's own entries, which changes no max.
        predecessors: ``(S, P)`` int32 cells from which each cell is reachable in one step (the transposed
            neighbour relation), padded the same way.
        angle_index: ``(S,)`` int32 row of ``rotated_hulls`` holding each cell's orientation.
        rotated_hulls: ``(A, K, 2)`` hull vertices rotated by each cell orientation (the distinct cell
            angles, or the ``NA`` lattice angles when there is a lattice), not translated.
        lattice: the dense layout when the grid is a regular lattice (see :class:`Lattice`), else ``None``.
        floor: the floor line in W (the environment).
        config: the numeric knobs.
    """

    poses: jax.Array
    successors: jax.Array
    predecessors: jax.Array
    angle_index: jax.Array
    rotated_hulls: jax.Array
    lattice: Lattice | None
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
        dense_stencil: bool = True,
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
            dense_stencil: look for a regular lattice behind ``poses`` whose 3x3x3 neighbourhood is
                exactly ``neighbors`` and, when found, run the filter on it as dense slices (same results,
                faster). ``False`` always uses index gathers.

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
        edges = edges_of(successors)
        predecessors = _pad_rows(_rows(edges[:, ::-1], num_cells), "neighbors", "is no cell's neighbour")

        found = _find_lattice(poses, edges) if dense_stencil else None
        if found is None:
            angles, angle_index = np.unique(poses[:, 2], return_inverse=True)
            lattice = None
        else:
            angles, angle_index, lattice = found
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
        rotated = np.stack([c * hull[:, 0] - s * hull[:, 1], s * hull[:, 0] + c * hull[:, 1]], axis=-1)
        return DiscreteModel(
            poses=jnp.asarray(poses),
            successors=jnp.asarray(successors, dtype=jnp.int32),
            predecessors=jnp.asarray(predecessors, dtype=jnp.int32),
            angle_index=jnp.asarray(angle_index.reshape(-1), dtype=jnp.int32),
            rotated_hulls=jnp.asarray(rotated, dtype=jnp.float32),
            lattice=lattice,
            # as device arrays: a Python float leaf is copied to the device at every call of a jitted step
            # (on a GPU that copy cost more than the step's work)
            floor=_on_device(Floor() if floor is None else floor),
            config=_on_device(DiscreteConfig() if config is None else config),
        )

    @staticmethod
    def from_grid(
        grid: GridLike,
        obj: HullLike,
        floor: Floor | None = None,
        config: DiscreteConfig | None = None,
        dense_stencil: bool = True,
    ) -> DiscreteModel:
        """:meth:`create` from a pose grid (``.poses``, ``.neighbors``) and an object (``.hull``)."""
        return DiscreteModel.create(grid.poses, grid.neighbors, obj.hull, floor, config, dense_stencil)


def _on_device(tree):
    """A pytree of numbers with every leaf a float32 device array."""
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), tree)


def _pad_rows(table: np.ndarray, name: str, what: str) -> np.ndarray:
    """Replace the ``-1`` entries of each row by the row's first valid entry; rows need one."""
    valid = table >= 0
    empty = ~valid.any(axis=1)
    if empty.any():
        raise ValueError(f"{name}: cell {int(np.argmax(empty))} {what}")
    first = table[np.arange(len(table)), np.argmax(valid, axis=1)]
    return np.where(valid, table, first[:, None])


def edges_of(table: np.ndarray) -> np.ndarray:
    """``(E, 2)`` distinct ``(row, entry)`` pairs of a neighbour table, ``-1`` entries dropped, sorted."""
    rows = np.repeat(np.arange(len(table)), table.shape[1])
    pairs = np.stack([rows, table.reshape(-1)], axis=1)
    return np.unique(pairs[pairs[:, 1] >= 0], axis=0)


def _rows(pairs: np.ndarray, num_rows: int) -> np.ndarray:
    """Sorted distinct ``(row, entry)`` pairs -> ``(num_rows, max count)`` table padded with ``-1``."""
    counts = np.bincount(pairs[:, 0], minlength=num_rows)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs = pairs[order]
    table = np.full((num_rows, max(int(counts.max()), 1)), -1, dtype=np.int64)
    slot = np.arange(len(pairs)) - np.repeat(np.cumsum(counts) - counts, counts)
    table[pairs[:, 0], slot] = pairs[:, 1]
    return table


def _axis(values: np.ndarray, tol: float) -> tuple[np.ndarray, float, float, int] | None:
    """Integer coordinates of values on a regular 1-D lattice: ``(index, origin, spacing, count)``."""
    distinct = np.unique(values)
    if len(distinct) == 1:
        return np.zeros(len(values), np.int64), float(distinct[0]), 1.0, 1
    index = np.round((values - distinct[0]) / np.diff(distinct).min())
    spacing, origin = np.linalg.lstsq(np.stack([index, np.ones_like(index)], 1), values, rcond=None)[0]
    if np.abs(index * spacing + origin - values).max() > tol * spacing:
        return None
    return index.astype(np.int64), float(origin), float(spacing), int(index.max()) + 1


def _find_lattice(poses: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, Lattice] | None:
    """The regular lattice behind ``poses`` whose 3x3x3 neighbourhood (angle wrapping) is ``edges``.

    Returns ``(lattice angles (NA,), cell angle index (S,), Lattice)``, or ``None`` when the cells are
    not on such a lattice, the neighbour table differs from its neighbourhood, or the dense box would be
    mostly empty.
    """
    poses = poses.astype(np.float64)
    theta = poses[:, 2]
    distinct = np.unique(theta)
    num_angles = 1
    if len(distinct) > 1:
        gaps = np.diff(np.append(distinct, distinct[0] + 2 * np.pi))
        num_angles = int(np.round(2 * np.pi / gaps.min()))
    step = 2 * np.pi / num_angles
    a = np.round((theta - distinct[0]) / step)
    off = (theta - distinct[0] - a * step + np.pi) % (2 * np.pi) - np.pi
    x, y = _axis(poses[:, 0], 1e-4), _axis(poses[:, 1], 1e-4)
    if np.abs(off).max() > 1e-4 * step or x is None or y is None:
        return None
    shape = (num_angles, x[3], y[3])
    if np.prod(shape) > _MAX_FILL * len(poses):
        return None
    coords = np.stack([a.astype(np.int64) % num_angles, x[0], y[0]], axis=1)
    flat = np.ravel_multi_index(coords.T, shape)
    box = np.full(shape, -1, np.int64)
    box.reshape(-1)[flat] = np.arange(len(poses))
    if (box >= 0).sum() != len(poses):  # two cells on one lattice point
        return None
    expected = []
    for da, dx, dy in OFFSETS:
        na, nx, ny = (coords[:, 0] + da) % num_angles, coords[:, 1] + dx, coords[:, 2] + dy
        inside = (nx >= 0) & (nx < shape[1]) & (ny >= 0) & (ny < shape[2])
        expected.append(np.where(inside, box[na, nx.clip(0, shape[1] - 1), ny.clip(0, shape[2] - 1)], -1))
    lattice_edges = edges_of(np.stack(expected, axis=1))
    if lattice_edges.shape != edges.shape or np.any(lattice_edges != edges):
        return None
    angles = distinct[0] + step * np.arange(num_angles)
    width = shape[2] + 2
    size = (shape[1] - 1) * width + shape[2]
    plane = (shape[1] + 2) * width
    row, in_row = (coords[:, 0] + 1) * plane, (coords[:, 1] + 1) * width + coords[:, 2] + 1
    last, zero = coords[:, 0] == num_angles - 1, coords[:, 0] == 0
    column = np.arange(size)
    lattice = Lattice(
        shape=shape,
        dense_index=jnp.asarray(flat, dtype=jnp.int32),
        origin=jnp.asarray([x[1], y[1]], dtype=jnp.float32),
        spacing=jnp.asarray([x[2], y[2]], dtype=jnp.float32),
        box_index=jnp.asarray(
            np.concatenate([row + in_row, in_row[last], (num_angles + 1) * plane + in_row[zero]]), dtype=jnp.int32
        ),
        wrap_cells=jnp.asarray(np.concatenate([np.flatnonzero(last), np.flatnonzero(zero)]), dtype=jnp.int32),
        interior_index=jnp.asarray(coords[:, 0] * size + coords[:, 1] * width + coords[:, 2], dtype=jnp.int32),
        interior_xy=jnp.asarray([x[1] + x[2] * (column // width), y[1] + y[2] * (column % width)], dtype=jnp.float32),
    )
    return angles, coords[:, 0], lattice


def cell_heights(model: DiscreteModel, gripper_pose: jax.Array, cells: jax.Array | None = None) -> jax.Array:
    """Heights ``d(X)`` of the cells for one gripper pose.

    Args:
        model: the discrete model.
        gripper_pose: ``(3,)`` gripper pose ``g`` in W.
        cells: optional int array of cell indices (any shape); default all ``S`` cells.

    Returns:
        ``(S,)`` (or ``cells.shape``) signed distance (m) above the floor of the object's lowest point for
        the object pose ``o = g X`` of each cell (negative when the object would penetrate the floor).
        Same value as ``geometry.lowest_point(compose(g, X), hull, floor)[0]``, computed as the floor
        normal in the gripper frame against the hull's distinct rotations.
    """
    support, normal, offset = height_terms(model, gripper_pose)
    if cells is None:
        angle, x, y = model.angle_index, model.poses[:, 0], model.poses[:, 1]
    else:
        angle, x, y = model.angle_index[cells], model.poses[cells, 0], model.poses[cells, 1]
    # Written out rather than as a matrix product, so that XLA fuses it into its consumer.
    return support[angle] + (x * normal[0] + y * normal[1]) + offset


def pose_heights(model: DiscreteModel, gripper_pose: jax.Array, X: jax.Array, cells: jax.Array) -> jax.Array:
    """Heights of arbitrary relative poses, not only of cell centres (a registered pose, say).

    Args:
        model: the discrete model.
        gripper_pose: ``(3,)`` gripper pose ``g`` in W.
        X: ``(M, 3)`` relative poses ``[x, y, theta]`` in the gripper frame.
        cells: ``(M,)`` int cell near each pose, whose rotated hull is turned on to the pose's angle.

    Returns:
        ``(M,)`` signed distance (m) above the floor of the object's lowest point at ``o = g X``, as
        :func:`cell_heights` (``geometry.lowest_point(compose(g, X), hull, floor)[0]``).
    """
    _, normal, offset = height_terms(model, gripper_pose)
    turn = X[:, 2] - model.poses[cells, 2]
    hulls = model.rotated_hulls[model.angle_index[cells]]
    c, s = jnp.cos(turn)[:, None], jnp.sin(turn)[:, None]
    along = (c * hulls[..., 0] - s * hulls[..., 1]) * normal[0] + (s * hulls[..., 0] + c * hulls[..., 1]) * normal[1]
    return jnp.min(along, axis=1) + X[:, :2] @ normal + offset


def height_terms(model: DiscreteModel, gripper_pose: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The pieces of :func:`cell_heights` for one ``(3,)`` gripper pose in W.

    A cell's height is ``support[angle_index] + t . normal + offset`` with ``t`` its gripper-frame
    translation.

    Returns:
        ``support``: ``(A,)`` lowest hull vertex along the floor normal for each orientation of
        ``rotated_hulls`` (m, in the gripper frame); ``normal``: ``(2,)`` floor normal in the gripper
        frame; ``offset``: scalar height (m) of the gripper origin above the floor.
    """
    floor = model.floor
    n = floor.normal()
    c, s = jnp.cos(gripper_pose[2]), jnp.sin(gripper_pose[2])
    normal = jnp.stack([c * n[0] + s * n[1], -s * n[0] + c * n[1]])
    hulls = model.rotated_hulls
    support = jnp.min(hulls[..., 0] * normal[0] + hulls[..., 1] * normal[1], axis=1)
    return support, normal, gripper_pose[0] * n[0] + gripper_pose[1] * n[1] - floor.height


def log_prior(model: DiscreteModel, heights: jax.Array) -> jax.Array:
    """Initial environment prior ``log N(d; 0, prior_sigma)`` for heights ``d`` of any shape (m)."""
    return _log_normal(heights, model.config.prior_sigma)


def log_contact(model: DiscreteModel, heights: jax.Array) -> jax.Array:
    """Per-step floor-contact term ``log N(d; 0, contact_sigma)`` (0 when ``contact_sigma`` is inf)."""
    sigma = model.config.contact_sigma
    safe = jnp.where(jnp.isfinite(sigma), sigma, 1.0)
    return jnp.where(jnp.isfinite(sigma), _log_normal(heights, safe), 0.0)


def with_contact(model: DiscreteModel, evidence: jax.Array, gripper_pose: jax.Array) -> jax.Array:
    """One step's ``(S,)`` evidence plus the floor-contact term of every cell at ``(3,)`` gripper pose."""
    return evidence + log_contact(model, cell_heights(model, gripper_pose)).astype(evidence.dtype)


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
    return -0.5 * jnp.square(x / sigma) - jnp.log(sigma) - LOG_SQRT_2PI


@jax.jit
def path_log_prob(
    model: DiscreteModel,
    evidence: jax.Array,
    gripper_poses: jax.Array,
    path: jax.Array,
    valid: jax.Array | None = None,
) -> jax.Array:
    """Joint log-probability of a cell path: prior + transitions + evidence + floor contact over the
    valid steps.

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
        d = cell_heights(model, g, cell)
        allowed = jnp.any(model.successors[prev] == cell)
        move = jnp.where(allowed, log_transition(model, d_prev, d), -jnp.inf)
        term = e[cell] + log_contact(model, d) + jnp.where(started, move, log_prior(model, d))
        new = (cell, d, total + term, jnp.bool_(True))
        return jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, carry), None

    init = (jnp.int32(0), jnp.zeros((), evidence.dtype), jnp.zeros((), evidence.dtype), jnp.bool_(False))
    (_, _, total, _), _ = jax.lax.scan(step, init, (evidence, gripper_poses, path.astype(jnp.int32), valid))
    return total
