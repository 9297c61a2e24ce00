"""Quasi-static planar friction: the limit-surface step model, fits of its parameters to logs, and
synthetic logs made by the model."""

from texterity_jax.friction.model import *  # noqa: F403
from texterity_jax.friction.model import __all__  # noqa: F401
