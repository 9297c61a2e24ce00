"""The layering the architecture promises (docs/architecture.md): each stage imports only what it consumes."""

from __future__ import annotations

import subprocess
import sys

import pytest

TACTILE = (
    "texterity_jax.sensing",
    "texterity_jax.discrete",
    "texterity_jax.perception.frontend",
    "texterity_jax.perception.mode_check",
    "texterity_jax.perception.registration",
    "texterity_jax.perception.single_shot",
    "texterity_jax.perception.grid",
)


def _imported(module: str) -> set[str]:
    code = f"import sys, {module}; print('\\n'.join(m for m in sys.modules if m.startswith('texterity_jax')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_the_estimator_imports_no_tactile_stage():
    loaded = _imported("texterity_jax.estimation.estimator")
    assert "texterity_jax.perception.measurement" in loaded
    assert not [m for m in loaded if m.startswith(TACTILE)]


@pytest.mark.parametrize(
    "module, forbidden",
    [
        ("texterity_jax.control.loop", ("texterity_jax.apps", "texterity_jax.sim")),
        ("texterity_jax.perception.frontend", ("texterity_jax.estimation", "texterity_jax.control")),
        ("texterity_jax.friction", ("texterity_jax.perception", "texterity_jax.sensing", "texterity_jax.control")),
    ],
)
def test_lower_layers_do_not_import_higher_ones(module, forbidden):
    assert not [m for m in _imported(module) if m.startswith(forbidden)]


def test_one_friction_prior_one_loop_one_episode_record():
    import texterity_jax.control.goals as goals
    import texterity_jax.control.loop as loop
    from texterity_jax import friction

    assert not hasattr(goals, "PRIOR") and not hasattr(friction, "DEFAULT_PRIOR")
    assert [n for n in loop.__all__ if n.startswith("run_")] == ["run_episodes"]
    assert float(friction.PRIOR.ratio) == 100.0
