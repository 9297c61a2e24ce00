"""Native JAX Viterbi for the discrete model: online max-product filter and offline exact MAP decoding.

All in the log domain. Messages are renormalised every step (their max is 0, the removed constant is
accumulated in the score), so any number of steps stays finite. Shapes are fixed: ``S`` cells, ``T``
steps; no Python loop over steps or cells.

- Online: ``state = init(model, e_0, g_0)`` then ``state = filter_step(model, state, e_t, g_t)``; the
  state's ``log_msg`` is the forward max-product message (filtered max-marginal, unnormalised).
- Offline: ``decode(model, evidence, gripper_poses, valid)`` runs a backward max-product pass, then a
  forward pass that both filters and picks the MAP path by sequential conditioning
  (``x_t = argmax_j psi(x_{t-1}, j) + e_t(j) + beta_t(j)``, exact and consistent under ties), and
  returns the per-step confidence ``p_t = max-marginal probability of x_t`` normalised over the cells.
- Padding (batched logs of different lengths): steps with ``valid[t] = False`` are passed through:
  no evidence, identity transition; the path there repeats the last valid cell (``-1`` and confidence 0
  before the first valid step).

References: TEXterity, Sec. "Discrete Pose Estimator"; Forney, "The Viterbi algorithm" (1973).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.discrete.model import (
    LOG_SQRT_2PI,
    OFFSETS,
    DiscreteModel,
    cell_heights,
    height_terms,
    log_prior,
    log_transition,
    with_contact,
)

__all__ = ["FilterState", "DecodeResult", "init", "filter_step", "decode", "decode_batch"]

_DA, _DX, _DY = (np.array(column) for column in zip(*OFFSETS, strict=True))
_SCATTER_DIMS = jax.lax.ScatterDimensionNumbers(
    update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
)


class FilterState(NamedTuple):
    """Online state of the max-product filter (fixed shapes, a pytree).

    Attributes:
        log_msg: ``(S,)`` forward message ``alpha_t(j)`` = best log-probability of a path ending in cell
            ``j``, relative to ``score`` (its max is 0).
        score: scalar log-probability of the best path so far (prior + transitions + evidence).
        gripper_pose: ``(3,)`` gripper pose ``g`` in W of the last absorbed step.
        count: int32 number of absorbed (valid) steps; 0 before the first.
    """

    log_msg: jax.Array
    score: jax.Array
    gripper_pose: jax.Array
    count: jax.Array


class DecodeResult(NamedTuple):
    """Exact MAP decoding of one log.

    Attributes:
        path: ``(T,)`` int32 MAP cell per step (at invalid steps the last valid cell, ``-1`` before any).
        score: scalar joint log-probability of the path (:func:`~texterity_jax.discrete.path_log_prob`).
        confidence: ``(T,)`` in [0, 1]: max-marginal probability of ``path[t]``, i.e.
            ``max_{x: x_t = path[t]} p(x) / sum_j max_{x: x_t = j} p(x)`` (0 before the first valid step);
            1 where the evidence singles the cell out, at most ``1/n`` for an ``n``-way tie.
        final_state: the :class:`FilterState` after the last valid step, ready for :func:`filter_step`.
    """

    path: jax.Array
    score: jax.Array
    confidence: jax.Array
    final_state: FilterState


def _check(name: str, x: jax.Array, shape: tuple[int, ...]) -> None:
    if x.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {x.shape}")


def _empty_state(model: DiscreteModel, dtype) -> FilterState:
    return FilterState(
        log_msg=jnp.zeros(model.num_cells, dtype),
        score=jnp.zeros((), dtype),
        gripper_pose=jnp.zeros(3, model.poses.dtype),
        count=jnp.zeros((), jnp.int32),
    )


def _neighbour_max(
    model: DiscreteModel,
    values: jax.Array,
    g_here: jax.Array,
    g_there: jax.Array,
    table: jax.Array,
    skip: jax.Array,
) -> jax.Array:
    """``out[c] = max_{n in table[c]} values[n] + log N(d_here(c) - d_there(n); 0, height_sigma)``.

    ``values`` live on the cells at gripper pose ``g_there``, the output on the cells at ``g_here``.
    Forward (``table = predecessors``, there = previous step) this is the max-product message into step
    ``t``; backward (``table = successors``, there = next step) the message out of it. On a lattice the
    neighbourhood is symmetric, so both use the same dense 27-slice stencil. Where the scalar bool
    ``skip`` holds, the work is skipped and the output is 0 (for the caller to replace).
    """
    sigma = model.config.height_sigma
    log_const = -jnp.log(sigma) - LOG_SQRT_2PI
    if model.lattice is None:

        def gathered():
            d_here, d_there = cell_heights(model, g_here), cell_heights(model, g_there)
            z = (d_here[:, None] - d_there[table]) / sigma
            return jnp.max(values[table] - 0.5 * jnp.square(z), axis=1) + log_const

        return _skippable(skip, jnp.zeros(model.num_cells, values.dtype), gathered)
    lat = model.lattice
    # The stencil runs on the dense box; only the lattice points that are cells are read back. On a CPU
    # the conditional is also what keeps XLA from fusing that read-back gather into the stencil, which
    # would evaluate the stencil point by point with index arithmetic instead of as contiguous vector
    # loops (about three times slower).
    box = _skippable(
        skip,
        jnp.zeros((lat.shape[0], lat.interior_size), values.dtype),
        lambda: _stencil(model, values, g_here, g_there),
    )
    return box.reshape(-1)[lat.interior_index] + log_const


def _skippable(skip: jax.Array, skipped: jax.Array, compute) -> jax.Array:
    """``skipped`` where the scalar bool ``skip`` holds, else ``compute()``.

    A conditional on a CPU (the work is skipped); a select elsewhere: a GPU conditional reads its
    predicate back to the host, a synchronisation that costs more than the work it would skip.
    """
    return jax.lax.platform_dependent(
        cpu=lambda: jax.lax.cond(skip, lambda: skipped, compute),
        default=lambda: jnp.where(skip, skipped, compute()),
    )


def _stencil(model: DiscreteModel, values: jax.Array, g_here: jax.Array, g_there: jax.Array) -> jax.Array:
    """The lattice case of :func:`_neighbour_max` without the constant, on the ``(NA, interior)`` box."""
    sigma = model.config.height_sigma
    lat = model.lattice
    na, nx, ny = lat.shape
    width, first, size = lat.row_width, lat.interior_start, lat.interior_size
    # A scatter with unique indices into a -inf box is far cheaper on a CPU than a gather of the box; the
    # wrapped copies of the first and last angle are scattered along.
    # (lax.scatter directly: the indices are known to be in bounds and non-negative, no normalisation pass.)
    box = jax.lax.scatter(
        jnp.full((na + 2) * (nx + 2) * width, -jnp.inf, values.dtype),
        lat.box_index[:, None],
        jnp.concatenate([values, values[lat.wrap_cells]]),
        _SCATTER_DIMS,
        indices_are_sorted=False,
        unique_indices=True,
        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    ).reshape(na + 2, -1)
    s_here, n_here, c_here = height_terms(model, g_here)
    s_there, n_there, c_there = height_terms(model, g_there)
    # d_here(a, x, y) - d_there(a + da, x + dx, y + dy) = p[k, a] + q[x, y] for offset k = (da, dx, dy).
    xy = lat.interior_xy
    q = (xy[0] * (n_here[0] - n_there[0]) + xy[1] * (n_here[1] - n_there[1])) / sigma
    rolled = jnp.stack([jnp.roll(s_there, 1), s_there, jnp.roll(s_there, -1)])  # [da + 1, a] = s_there[a + da]
    step = lat.spacing * n_there
    p = (s_here - rolled[_DA + 1] - (_DX * step[0] + _DY * step[1])[:, None] + c_here - c_there) / sigma
    cands = []
    for k, (da, dx, dy) in enumerate(OFFSETS):
        shift = first + dx * width + dy
        shifted = box[1 + da : 1 + da + na, shift : shift + size]
        cands.append(shifted - 0.5 * jnp.square(p[k, :, None] + q[None]))
    return _tree_max(cands)


def _tree_max(values: list[jax.Array]) -> jax.Array:
    """Elementwise max of equally shaped arrays, as a balanced tree of compare-and-selects.

    ``where(a > b, a, b)`` instead of ``maximum``: XLA's maximum propagates NaN (and orders -0 < +0),
    which costs several instructions per element on a CPU; the messages hold no NaN, so the select gives
    the same values. The tree shortens the dependency chain.
    """
    while len(values) > 1:
        pairs = [jnp.where(a > b, a, b) for a, b in zip(values[0::2], values[1::2], strict=False)]
        values = pairs + values[len(pairs) * 2 :]
    return values[0]


def _absorb(model: DiscreteModel, state: FilterState, evidence: jax.Array, g: jax.Array) -> FilterState:
    """One valid step: prior (first step) or max-product transition, then evidence (the floor-contact
    term already added, see :func:`with_contact`), then renormalise."""
    first = state.count == 0
    moved = jnp.where(
        first,
        log_prior(model, cell_heights(model, g)).astype(evidence.dtype),
        _neighbour_max(model, state.log_msg, g, state.gripper_pose, model.predecessors, skip=first),
    )
    alpha = evidence + moved
    top = jnp.max(alpha)
    return FilterState(alpha - top, state.score + top, g.astype(state.gripper_pose.dtype), state.count + 1)


def _where(valid: jax.Array, new, old):
    return jax.tree.map(lambda n, o: jnp.where(valid, n, o), new, old)


@jax.jit
def init(model: DiscreteModel, evidence0: jax.Array, gripper_pose0: jax.Array) -> FilterState:
    """Start the filter: environment prior times the first step's evidence.

    Args:
        model: the discrete model.
        evidence0: ``(S,)`` single-shot log-likelihood of the first tactile frame over the cells.
        gripper_pose0: ``(3,)`` gripper pose ``g_1`` in W at the first step.

    Returns:
        The state after one step.
    """
    evidence0, gripper_pose0 = jnp.asarray(evidence0), jnp.asarray(gripper_pose0)
    _check("evidence0", evidence0, (model.num_cells,))
    _check("gripper_pose0", gripper_pose0, (3,))
    evidence0 = with_contact(model, evidence0, gripper_pose0)
    return _absorb(model, _empty_state(model, evidence0.dtype), evidence0, gripper_pose0)


@jax.jit
def filter_step(
    model: DiscreteModel,
    state: FilterState,
    evidence: jax.Array,
    gripper_pose: jax.Array,
    valid: jax.Array | bool = True,
) -> FilterState:
    """Advance the filter by one step (max-product forward update).

    Args:
        model: the discrete model.
        state: the state after the previous step (from :func:`init`, :func:`filter_step` or
            ``decode(...).final_state``).
        evidence: ``(S,)`` single-shot log-likelihood of this step's tactile frame over the cells.
        gripper_pose: ``(3,)`` gripper pose ``g_t`` in W at this step.
        valid: scalar bool; ``False`` returns ``state`` unchanged (a skipped frame).

    Returns:
        The new state; its ``log_msg`` is the filtered max-marginal of the current cell.
    """
    evidence, gripper_pose = jnp.asarray(evidence), jnp.asarray(gripper_pose)
    _check("evidence", evidence, (model.num_cells,))
    _check("gripper_pose", gripper_pose, (3,))
    evidence = with_contact(model, evidence, gripper_pose)
    return _where(valid, _absorb(model, state, evidence, gripper_pose), state)


def _decode(model: DiscreteModel, evidence: jax.Array, gripper_poses: jax.Array, valid: jax.Array) -> DecodeResult:
    evidence, gripper_poses = jnp.asarray(evidence), jnp.asarray(gripper_poses)
    if evidence.ndim != 2 or evidence.shape[1] != model.num_cells:
        raise ValueError(f"evidence: expected shape (T, {model.num_cells}), got {evidence.shape}")
    num_steps = evidence.shape[0]
    _check("gripper_poses", gripper_poses, (num_steps, 3))
    _check("valid", valid, (num_steps,))
    num_cells, dtype = model.num_cells, evidence.dtype
    evidence = jax.vmap(lambda e, g: with_contact(model, e, g))(evidence, gripper_poses)

    def backward(carry, xs):
        # carry: (w, g_next, has_next) with w = e + beta of the next valid step, renormalised.
        w, g_next, has_next = carry
        e, g, ok = xs
        beta = jnp.where(has_next, _neighbour_max(model, w, g, g_next, model.successors, skip=~has_next), 0.0)
        beta = beta - jnp.max(beta)
        w_new = e + beta
        return _where(ok, (w_new - jnp.max(w_new), g, jnp.bool_(True)), carry), beta

    carry0 = (jnp.zeros(num_cells, dtype), jnp.zeros(3, gripper_poses.dtype), jnp.bool_(False))
    _, betas = jax.lax.scan(backward, carry0, (evidence, gripper_poses, valid), reverse=True)

    def forward(carry, xs):
        state, cell, conf = carry
        e, g, ok, beta = xs
        new = _absorb(model, state, e, g)
        joint = new.log_msg + beta

        succ = model.successors[cell]  # garbage at the first step (cell -1), where it is not taken
        d_prev = cell_heights(model, state.gripper_pose, cell)
        scores = log_transition(model, d_prev, cell_heights(model, g, succ)) + e[succ] + beta[succ]
        nxt = jnp.where(state.count == 0, jnp.argmax(joint).astype(jnp.int32), succ[jnp.argmax(scores)])
        p = jnp.exp(joint[nxt] - jax.nn.logsumexp(joint))
        carry = _where(ok, (new, nxt, p), carry)
        return carry, carry[1:]

    carry0 = (_empty_state(model, dtype), jnp.int32(-1), jnp.zeros((), dtype))
    (final, _, _), (path, confidence) = jax.lax.scan(forward, carry0, (evidence, gripper_poses, valid, betas))
    return DecodeResult(path=path, score=final.score, confidence=confidence, final_state=final)


_decode_jit = jax.jit(_decode)


@functools.partial(jax.jit, static_argnames="batch_size")
def _decode_batch_jit(model, evidence, gripper_poses, valid, batch_size):
    if batch_size is None:
        return jax.vmap(_decode, in_axes=(None, 0, 0, 0))(model, evidence, gripper_poses, valid)
    return jax.lax.map(lambda log: _decode(model, *log), (evidence, gripper_poses, valid), batch_size=batch_size)


def decode(
    model: DiscreteModel, evidence: jax.Array, gripper_poses: jax.Array, valid: jax.Array | None = None
) -> DecodeResult:
    """Exact MAP cell sequence of one log (Viterbi), with per-step confidence. Jitted; vmappable.

    Args:
        model: the discrete model.
        evidence: ``(T, S)`` single-shot log-likelihood of every step's tactile frame over the cells
            (finite; an all-equal frame carries no information and is fine).
        gripper_poses: ``(T, 3)`` gripper poses ``g_t`` in W.
        valid: ``(T,)`` bool, ``False`` at padding steps (passed through, see the module docstring);
            default all valid (same compiled function as passing all ``True``).

    Returns:
        :class:`DecodeResult`. Ties between equally good paths are broken towards the first entry of the
        successor table, deterministically.
    """
    evidence = jnp.asarray(evidence)
    valid = jnp.ones(evidence.shape[:1], bool) if valid is None else jnp.asarray(valid)
    return _decode_jit(model, evidence, gripper_poses, valid)


def decode_batch(
    model: DiscreteModel,
    evidence: jax.Array,
    gripper_poses: jax.Array,
    valid: jax.Array | None = None,
    batch_size: int | None = None,
) -> DecodeResult:
    """:func:`decode` over a batch of padded logs: ``(B, T, S)``, ``(B, T, 3)``, ``(B, T)`` -> batched
    :class:`DecodeResult` (each leaf with a leading ``B``).

    ``batch_size=None`` vmaps over all ``B`` logs at once (memory ~ ``B T S``: the backward messages are
    kept); an int decodes that many at a time (``lax.map``), which bounds memory and, on a CPU, keeps the
    working set in cache. Same results either way; ``batch_size`` is static (one compile per value).
    """
    evidence, gripper_poses = jnp.asarray(evidence), jnp.asarray(gripper_poses)
    if evidence.ndim != 3:
        raise ValueError(f"evidence: expected shape (B, T, S), got {evidence.shape}")
    valid = jnp.ones(evidence.shape[:2], bool) if valid is None else jnp.asarray(valid)
    _check("gripper_poses", gripper_poses, (*evidence.shape[:2], 3))
    _check("valid", valid, evidence.shape[:2])
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int or None, got {batch_size}")
    return _decode_batch_jit(model, evidence, gripper_poses, valid, batch_size)
