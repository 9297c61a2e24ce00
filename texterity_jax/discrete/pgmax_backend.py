"""The discrete model as a PGMax factor graph, solved by max-product belief propagation.

The paper's implementation (PGMax); kept as a reference and for comparison with the native Viterbi in
``discrete.viterbi``, which finds the same MAP much faster. The graph is a chain: one variable per step with ``S``
states, the evidence (plus the environment prior at the first step) as unaries, and one pairwise
``EnumFactor`` per consecutive pair of steps that lists only the allowed neighbour moves (``E`` ~ 27 S
configurations, never a dense ``S x S`` table) with the height-consistency log-weights of that step.

Exactness: max-product BP is exact on a chain with ``damping=0`` and at least ``T`` iterations (every
message has then crossed the whole chain); PGMax's default damping 0.5 is not, so it is set to 0.

Tie-breaking (PGMax's ``decode_map_states`` takes each variable's belief argmax on its own, which can
stitch two equally good paths into an impossible one): the MAP path is decoded here by sequential
conditioning on PGMax's converged messages. With ``m_t`` the message from factor ``(t, t+1)`` to
variable ``t`` (the best continuation of each cell, ``m_{T-1} = 0``), ``x_0 = argmax_j u_0(j) + m_0(j)``
and ``x_{t+1} = argmax_{j in succ(x_t)} psi_t(x_t, j) + u_{t+1}(j) + m_{t+1}(j)``: every choice is
consistent with the previous one, so the path is always feasible and optimal; ties go to the first
entry of the successor table. The per-step confidence is PGMax's normalised max-marginal
(``get_marginals``) of the chosen cell.

Compatibility shim: PGMax 0.6.1 calls ``jax.lib.xla_bridge.get_backend()``, which current JAX no longer
has; ``jax.lib.xla_bridge`` is restored (only its ``get_backend``) before PGMax is imported. This module
is the only place that does it.

References: Zhou et al., "PGMax: Factor Graphs for Discrete Probabilistic Graphical Models and Loopy
Belief Propagation in JAX" (2022); TEXterity, Sec. "Discrete Pose Estimator".
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable

import jax
import jax.extend.backend
import jax.lib
import jax.numpy as jnp
import numpy as np

if not hasattr(jax.lib, "xla_bridge"):  # PGMax 0.6.1 on JAX >= 0.5
    jax.lib.xla_bridge = types.SimpleNamespace(get_backend=jax.extend.backend.get_backend)

from pgmax import fgraph, fgroup, infer, vgroup  # noqa: E402

from texterity_jax.discrete.model import (  # noqa: E402
    DiscreteModel,
    cell_heights,
    edges_of,
    log_contact,
    log_prior,
    log_transition,
    path_log_prob,
)
from texterity_jax.discrete.viterbi import DecodeResult, FilterState  # noqa: E402

__all__ = ["PGMaxChain", "build_chain", "decode_pgmax"]


@dataclasses.dataclass(frozen=True, eq=False)
class PGMaxChain:
    """A PGMax chain graph for one model structure and one log length (host-side; build once, reuse).

    Attributes:
        num_cells: ``S``, the number of states per variable.
        num_steps: ``T``, the number of variables.
        edges: ``(E, 2)`` int allowed moves ``(i, j)``: cell ``i`` at step ``t`` to ``j`` at ``t + 1``.
        variables: the PGMax variable group, ``T`` variables of ``S`` states.
        factors: the PGMax ``EnumFactorGroup`` of the ``T - 1`` transitions, configurations ``edges``.
        run: ``(log_potentials (T-1, E), unaries (T, S)) -> (beliefs (T, S), to_earlier (T-1, S))``:
            max-product BP with ``damping=0`` and ``T`` iterations (jitted, potentials and initial
            messages as arguments, not constants); ``to_earlier[t]`` is the converged message from factor
            ``(t, t+1)`` to variable ``t``.
    """

    num_cells: int
    num_steps: int
    edges: np.ndarray
    variables: vgroup.NDVarArray
    factors: fgroup.EnumFactorGroup
    run: Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def build_chain(model: DiscreteModel, num_steps: int) -> PGMaxChain:
    """Build the factor graph and its jitted BP run for ``num_steps`` (``T >= 2``) steps of ``model``.

    Raises:
        ValueError: ``num_steps`` below 2 (a chain needs a transition; use the native decoder).
    """
    if num_steps < 2:
        raise ValueError(f"num_steps: the PGMax chain needs at least 2 steps, got {num_steps}")
    num_cells = model.num_cells
    edges = edges_of(np.asarray(model.successors))
    variables = vgroup.NDVarArray(num_states=num_cells, shape=(num_steps,))
    factors = fgroup.EnumFactorGroup(
        variables_for_factors=[[variables[t], variables[t + 1]] for t in range(num_steps - 1)],
        factor_configs=edges,
        log_potentials=np.zeros(len(edges), np.float32),
    )
    graph = fgraph.FactorGraph(variable_groups=variables)
    graph.add_factors(factors)
    bp = infer.BP(graph.bp_state, temperature=0.0)
    num_msgs = graph.fg_state.total_factor_num_states

    def bp_run(log_potentials: jax.Array, unaries: jax.Array, msgs: jax.Array) -> tuple[jax.Array, jax.Array]:
        arrays = infer.BPArrays(
            log_potentials=factors.flatten(log_potentials), ftov_msgs=msgs, evidence=variables.flatten(unaries)
        )
        arrays = bp.run(arrays, num_iters=num_steps, damping=0.0)
        beliefs = bp.get_beliefs(arrays)[variables]
        to_both = factors.unflatten(arrays.ftov_msgs)  # (T-1, 2S): to variable t, then to variable t+1
        return beliefs, to_both[:, :num_cells]

    bp_run = jax.jit(bp_run)

    def run(log_potentials: jax.Array, unaries: jax.Array) -> tuple[jax.Array, jax.Array]:
        # Initial messages as an argument too: as a constant XLA would fold PGMax's first normalisation.
        return bp_run(log_potentials, unaries, jnp.zeros(num_msgs, jnp.asarray(log_potentials).dtype))

    return PGMaxChain(num_cells, num_steps, edges, variables, factors, run)


@jax.jit
def _potentials(model: DiscreteModel, evidence: jax.Array, gripper_poses: jax.Array, edges: jax.Array):
    """Unaries ``(T, S)`` (evidence plus floor contact, prior added at step 0) and pairwise
    log-potentials ``(T-1, E)``."""
    heights = jax.vmap(lambda g: cell_heights(model, g))(gripper_poses)
    unaries = (evidence + log_contact(model, heights)).at[0].add(log_prior(model, heights[0]))
    pairwise = log_transition(model, heights[:-1, edges[:, 0]], heights[1:, edges[:, 1]])
    return unaries, pairwise, heights


@jax.jit
def _condition(model: DiscreteModel, unaries, heights, to_earlier, beliefs):
    """Sequential conditioning on the converged messages -> (path (T,), confidence (T,))."""
    beyond = jnp.concatenate([to_earlier, jnp.zeros_like(to_earlier[:1])])  # m_t, with m_{T-1} = 0
    first = jnp.argmax(unaries[0] + beyond[0]).astype(jnp.int32)

    def step(cell, xs):
        u, m, d_prev, d = xs
        succ = model.successors[cell]
        nxt = succ[jnp.argmax(log_transition(model, d_prev[cell], d[succ]) + u[succ] + m[succ])]
        return nxt, nxt

    _, rest = jax.lax.scan(step, first, (unaries[1:], beyond[1:], heights[:-1], heights[1:]))
    path = jnp.concatenate([first[None], rest])
    marginals = infer.get_marginals({"b": beliefs})["b"]
    return path, jnp.take_along_axis(marginals, path[:, None], axis=1)[:, 0]


def decode_pgmax(
    model: DiscreteModel,
    evidence: jax.Array,
    gripper_poses: jax.Array,
    chain: PGMaxChain | None = None,
) -> DecodeResult:
    """MAP cell sequence of one log by PGMax max-product (same model and outputs as ``discrete.viterbi.decode``).

    Args:
        model: the discrete model.
        evidence: ``(T, S)`` single-shot log-likelihood over the cells, ``T >= 2``, all steps valid.
        gripper_poses: ``(T, 3)`` gripper poses ``g_t`` in W.
        chain: a :func:`build_chain` result for this model and ``T``; built here when omitted (slow:
            reuse one for repeated calls).

    Returns:
        :class:`~texterity_jax.discrete.viterbi.DecodeResult`; ``final_state.log_msg`` is PGMax's belief
        at the last step, which on a chain equals the forward message there.

    Raises:
        ValueError: on bad shapes (the message names the argument) or a chain of another length.
    """
    evidence, gripper_poses = jnp.asarray(evidence), jnp.asarray(gripper_poses)
    if evidence.ndim != 2 or evidence.shape[1] != model.num_cells:
        raise ValueError(f"evidence: expected shape (T, {model.num_cells}), got {evidence.shape}")
    num_steps = evidence.shape[0]
    if gripper_poses.shape != (num_steps, 3):
        raise ValueError(f"gripper_poses: expected shape {(num_steps, 3)}, got {gripper_poses.shape}")
    chain = build_chain(model, num_steps) if chain is None else chain
    if (chain.num_cells, chain.num_steps) != (model.num_cells, num_steps):
        raise ValueError(
            f"chain: built for {chain.num_steps} steps of {chain.num_cells} cells, "
            f"evidence is {num_steps} steps of {model.num_cells}"
        )
    unaries, pairwise, heights = _potentials(model, evidence, gripper_poses, jnp.asarray(chain.edges))
    beliefs, to_earlier = chain.run(pairwise, unaries)
    path, confidence = _condition(model, unaries, heights, to_earlier, beliefs)
    score = path_log_prob(model, evidence, gripper_poses, path)
    last = beliefs[-1]
    final = FilterState(
        log_msg=last - jnp.max(last), score=score, gripper_pose=gripper_poses[-1], count=jnp.int32(num_steps)
    )
    return DecodeResult(path=path, score=score, confidence=confidence, final_state=final)
