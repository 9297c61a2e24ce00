"""Discrete pose estimator: grid-cell model, native JAX Viterbi (online filter, offline exact MAP) and its
temperature-smoothed, differentiable forward-backward (``smoothed``).

The same model on PGMax, for comparison, is ``texterity_jax.discrete.pgmax_backend`` (not imported here:
it imports PGMax and carries its compatibility shim).
"""

from texterity_jax.discrete.model import (
    DiscreteConfig,
    DiscreteModel,
    Lattice,
    cell_heights,
    log_contact,
    log_prior,
    log_transition,
    path_log_prob,
)
from texterity_jax.discrete.smoothed import SmoothedResult, smoothed
from texterity_jax.discrete.viterbi import DecodeResult, FilterState, decode, decode_batch, filter_step, init

__all__ = [
    "DiscreteConfig",
    "DiscreteModel",
    "Lattice",
    "cell_heights",
    "log_contact",
    "log_prior",
    "log_transition",
    "path_log_prob",
    "SmoothedResult",
    "smoothed",
    "DecodeResult",
    "FilterState",
    "decode",
    "decode_batch",
    "filter_step",
    "init",
]
