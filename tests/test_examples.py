"""Every example runs in its fast mode and its result is checked (not just that it ran)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_offline_estimation_example():
    import offline_estimation

    errors = offline_estimation.main(fast=True)
    # Fusing the stream with the floor beats the single frame by far (measured 0.18 vs 1.32).
    assert errors["discrete"] < 0.4
    assert errors["discrete"] < 0.5 * errors["single_shot"]


def test_fit_friction_example():
    import fit_friction_from_logs

    errors = fit_friction_from_logs.main(fast=True)
    # From a 2x-off prior with 1 mm / 1 deg pose noise (measured 4.4 % and 1.4 %).
    assert errors["ratio"] < 0.10 and errors["mu"] < 0.10


def test_jax_pipeline_example():
    import jax_pipeline

    out = jax_pipeline.main()
    np.testing.assert_allclose(out["grad"], out["finite_difference"], rtol=0.05, atol=2e-5)
    assert np.abs(out["grad"]).max() > 1e-4  # the parameters really move the user's loss


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_your_own_mesh_example():
    import your_own_mesh

    out = your_own_mesh.main(fast=True)
    # The bracket's length: corner (-18, 3) to corner (18, -17) mm.
    assert out["l_obj"] == pytest.approx(np.hypot(36.0, 20.0) * 1e-3, abs=2e-4)
    assert out["mask_px"] > 100 and out["cells"] > 500
    assert out["errors"]["discrete"]["normalized_error"] < 0.4
    assert out["errors"]["discrete"]["normalized_error"] < out["errors"]["single_shot"]["normalized_error"]
