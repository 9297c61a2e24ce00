"""Temperature-smoothed forward-backward on the discrete chain: per-step marginals and an expected pose,
differentiable with respect to the evidence, the model's parameters and the temperature.

Beside the exact max-product of :mod:`~texterity_jax.discrete.viterbi` (whose MAP is an argmax, with no
useful gradient), every max over neighbours becomes ``tau * logsumexp(. / tau)``: at ``tau = 1`` this is
sum-product (the posterior marginals of the chain model), as ``tau -> 0`` it tends to max-product, whose
marginals concentrate on the Viterbi MAP path and whose log-partition is the MAP's score. The model is the
one Viterbi decodes (environment prior, floor-contact term, height-consistent neighbour transitions); the
neighbour sums gather over the successor and predecessor tables (their padding, repeated entries, is
masked out). Padding steps (``valid[t] = False``) are passed through as in Viterbi; their marginals are 0.

Memory ``T S K`` for ``K`` neighbours per cell (27 on a grid); every step is renormalised.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from texterity_jax.discrete.model import DiscreteModel, cell_heights, log_prior, log_transition, with_contact

__all__ = ["SmoothedResult", "smoothed"]


class SmoothedResult(NamedTuple):
    """The smoothed chain of one log.

    Attributes:
        marginals: ``(T, S)`` ``p_t(j)`` proportional to ``exp((alpha_t(j) + beta_t(j)) / tau)``, summing to 1
            at valid steps (0 at padding steps).
        expected: ``(T, 3)`` the expected relative pose ``[x, y, theta]`` under the marginals (gripper frame;
            the angle a circular mean), 0 at padding steps.
        log_partition: ``()`` ``tau log sum_paths exp(score / tau)``: the log-evidence of the log at
            ``tau = 1``, the MAP path's score (``DecodeResult.score``) as ``tau -> 0``.
    """

    marginals: jax.Array
    expected: jax.Array
    log_partition: jax.Array


def _soft_max(x: jax.Array, tau: jax.Array, axis: int, where: jax.Array | None = None) -> jax.Array:
    """``tau logsumexp(x / tau)`` over ``axis``, of the entries ``where`` holds (weights, not ``-inf``
    entries, so that the temperature's gradient stays finite)."""
    if where is None:
        return tau * jax.nn.logsumexp(x / tau, axis=axis)
    return tau * jax.nn.logsumexp(jnp.where(where, x, 0.0) / tau, axis=axis, b=where.astype(x.dtype))


def _distinct(table: jax.Array) -> jax.Array:
    """``(S, K)`` bool: the entry is the first occurrence of its cell in its row (the others are padding)."""
    k = table.shape[1]
    same = table[:, :, None] == table[:, None, :]
    return ~jnp.any(same & (jnp.arange(k)[None, :] < jnp.arange(k)[:, None])[None], axis=2)


def _neighbour_sum(model, values, g_here, g_there, table, distinct, tau):
    """``out[c] = tau logsumexp_{n in table[c]} (values[n] + log N(d_here(c) - d_there(n)) / tau)``."""
    d_here, d_there = cell_heights(model, g_here), cell_heights(model, g_there)
    terms = values[table] + log_transition(model, d_there[table], d_here[:, None])
    return _soft_max(terms, tau, axis=1, where=distinct)


@jax.jit
def smoothed(
    model: DiscreteModel,
    evidence: jax.Array,
    gripper_poses: jax.Array,
    valid: jax.Array | None = None,
    temperature: jax.Array | float = 1.0,
) -> SmoothedResult:
    """The smoothed forward-backward of one log. Jitted; vmappable and differentiable in every float input.

    Args:
        model: the discrete model (``model.config``'s sigmas and the floor carry gradients).
        evidence: ``(T, S)`` single-shot log-likelihoods (their temperature's gradient flows through them).
        gripper_poses: ``(T, 3)`` gripper poses in W.
        valid: ``(T,)`` bool, default all valid.
        temperature: ``tau > 0``, 1 for sum-product; small for the MAP limit.

    Returns:
        :class:`SmoothedResult`.
    """
    evidence, gripper_poses = jnp.asarray(evidence), jnp.asarray(gripper_poses)
    valid = jnp.ones(evidence.shape[:1], bool) if valid is None else jnp.asarray(valid)
    tau = jnp.asarray(temperature, evidence.dtype)
    evidence = jax.vmap(lambda e, g: with_contact(model, e, g))(evidence, gripper_poses)
    succ_ok, pred_ok = _distinct(model.successors), _distinct(model.predecessors)
    num_cells = model.num_cells

    def forward(carry, xs):
        alpha, g_prev, started, total = carry
        e, g, ok = xs
        moved = jnp.where(
            started,
            _neighbour_sum(model, alpha, g, g_prev, model.predecessors, pred_ok, tau),
            log_prior(model, cell_heights(model, g)).astype(e.dtype),
        )
        new = e + moved
        top = _soft_max(new, tau, axis=0)
        out = (new - top, g, jnp.bool_(True), total + top)
        carry = jax.tree.map(lambda n, o: jnp.where(ok, n, o), out, carry)
        return carry, carry[0]

    zero = jnp.zeros(num_cells, evidence.dtype)
    carry0 = (zero, jnp.zeros(3, gripper_poses.dtype), jnp.bool_(False), jnp.zeros((), evidence.dtype))
    (_, _, _, log_partition), alphas = jax.lax.scan(forward, carry0, (evidence, gripper_poses, valid))

    def backward(carry, xs):
        w, g_next, has_next = carry  # w = e + beta of the next valid step, renormalised
        e, g, ok = xs
        beta = jnp.where(has_next, _neighbour_sum(model, w, g, g_next, model.successors, succ_ok, tau), 0.0)
        w_new = e + beta
        out = (w_new - _soft_max(w_new, tau, axis=0), g, jnp.bool_(True))
        return jax.tree.map(lambda n, o: jnp.where(ok, n, o), out, carry), beta

    carry0 = (zero, jnp.zeros(3, gripper_poses.dtype), jnp.bool_(False))
    _, betas = jax.lax.scan(backward, carry0, (evidence, gripper_poses, valid), reverse=True)
    marginals = jnp.where(valid[:, None], jax.nn.softmax((alphas + betas) / tau, axis=1), 0.0)
    poses = model.poses.astype(marginals.dtype)
    xy = marginals @ poses[:, :2]
    cos = jnp.where(valid, marginals @ jnp.cos(poses[:, 2]), 1.0)  # no arctan2(0, 0) at padding steps
    angle = jnp.arctan2(marginals @ jnp.sin(poses[:, 2]), cos)
    expected = jnp.where(valid[:, None], jnp.concatenate([xy, angle[:, None]], axis=1), 0.0)
    return SmoothedResult(marginals=marginals, expected=expected, log_partition=log_partition)
