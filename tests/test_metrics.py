import numpy as np
import pytest

from texterity_jax.geometry import compose
from texterity_jax.metrics import error_summary, nearest_twin, normalized_error, rotation_error, translation_error


def test_normalized_error_matches_hand_computation():
    est = np.array([[0.003, -0.004, np.pi - 0.05], [0.0, 0.0, 0.1]])
    truth = np.array([[0.0, 0.0, -np.pi + 0.05], [0.0, 0.001, 0.0]])
    l_obj = 0.04
    # Row 0: 5 mm and a 0.1 rad error across the +-pi seam; row 1: 1 mm and 0.1 rad.
    np.testing.assert_allclose(translation_error(est, truth), [0.005, 0.001], atol=1e-7)
    np.testing.assert_allclose(rotation_error(est, truth), [0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(normalized_error(est, truth, l_obj), [0.1 + 0.25, 0.1 + 0.05], atol=1e-6)
    s = error_summary(est, truth, l_obj, valid=np.array([True, False]))
    assert s["normalized_error"] == pytest.approx(0.35, abs=1e-6)
    assert s["translation_error_mm"] == pytest.approx(5.0, abs=1e-4)
    assert s["rotation_error_deg"] == pytest.approx(np.rad2deg(0.1), abs=1e-3)


def test_nearest_twin_is_the_brute_force_minimum():
    rng = np.random.default_rng(0)
    symmetries = np.array([[0.0, 0.0, 0.0], [0.004, -0.002, np.pi]])
    truth = rng.normal(0, [0.01, 0.01, 2.0], (50, 3))
    estimate = rng.normal(0, [0.01, 0.01, 2.0], (50, 3))
    twins = np.asarray(nearest_twin(estimate, truth, 0.04, symmetries))
    for e, t, w in zip(estimate, truth, twins, strict=True):
        candidates = [np.asarray(compose(t, s)) for s in symmetries]
        errors = [float(normalized_error(e, c, 0.04)) for c in candidates]
        np.testing.assert_allclose(w, candidates[int(np.argmin(errors))], atol=1e-6)
    # An estimate on the flipped twin has zero error with symmetries, about pi without.
    flipped = np.asarray(compose(truth, symmetries[1]))
    assert error_summary(flipped, truth, 0.04, symmetries=symmetries)["normalized_error"] < 1e-5
    assert error_summary(flipped, truth, 0.04)["normalized_error"] > 3.0
