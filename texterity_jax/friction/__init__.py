"""Quasi-static planar friction: the limit-surface step model (``model``), the fit of its parameters
``V = (F_max/M_max, mu)`` to logs (``fit``), motions designed to identify them (``excite``), and
synthetic logs made by the model (``synthetic``).

Poses are ``[x, y, theta]`` in W (frames as in the package docstring of ``texterity_jax``), metres and
radians; ``F_max/M_max`` is in 1/m. The public names of the modules are re-exported here."""

from texterity_jax.friction.excite import Excitation, excite, fisher_information
from texterity_jax.friction.fit import FitResult, FitStatus, FrictionData, fit_friction
from texterity_jax.friction.model import (
    CONSISTENCY_RTOL,
    CONTACT_BAND,
    PRIOR,
    SWITCH_TOL,
    FrictionParams,
    Mode,
    Rollout,
    StepResult,
    rollout,
    step,
)
from texterity_jax.friction.synthetic import synthetic_data

__all__ = [
    "Mode",
    "FrictionParams",
    "PRIOR",
    "StepResult",
    "Rollout",
    "step",
    "rollout",
    "SWITCH_TOL",
    "CONSISTENCY_RTOL",
    "CONTACT_BAND",
    "FrictionData",
    "FitStatus",
    "FitResult",
    "fit_friction",
    "synthetic_data",
    "Excitation",
    "excite",
    "fisher_information",
]
