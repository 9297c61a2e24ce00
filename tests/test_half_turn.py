"""The offline pipeline's half-turn check (``pipeline.estimate_continuous``): the other half-turn's evidence
against a brute-force enumeration, the steps left out of the evidence (both paths register) against rendered
masks of known poses, and the rule that picks a run against a hand computation. Its effect on MJX logs is
measured by ``benchmarks/mjx_validation.py`` (Table I)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from sensing_helpers import HULL, flat_box

from texterity_jax.apps.pipeline import _EXCLUDED, _both_register, _evidence_along, _half_turn_wins, _other_half_turn
from texterity_jax.discrete import DiscreteModel
from texterity_jax.geometry import Floor
from texterity_jax.perception.frontend import FrontendConfig, TactileFrontend
from texterity_jax.perception.registration import Imprint
from texterity_jax.sensing import SensorModel, render_mask


def test_the_other_half_turn_excludes_exactly_the_cells_within_a_quarter_turn_of_the_map():
    angles = np.deg2rad(np.arange(-170.0, 180.0, 20.0))  # differences are multiples of 20 deg: none on the boundary
    poses = np.array([[x, -0.01, a] for a in angles for x in (-0.005, 0.0, 0.005)], np.float32)
    S = len(poses)
    only_self = np.repeat(np.arange(S)[:, None], 27, axis=1)
    model = DiscreteModel.create(poses, only_self, HULL, Floor(), dense_stencil=False)
    rng = np.random.default_rng(0)
    evidence = rng.normal(size=(2, 5, S)).astype(np.float32)
    cells = rng.integers(0, S, (2, 5)).astype(np.int32)
    out = np.asarray(_other_half_turn(model, evidence, cells))
    for b in range(2):
        for t in range(5):
            for s in range(S):
                turn = abs((poses[s, 2] - poses[cells[b, t], 2] + np.pi) % (2 * np.pi) - np.pi)
                assert out[b, t, s] == (_EXCLUDED if turn < np.pi / 2 else evidence[b, t, s]), (b, t, s)
    assert np.all((out == _EXCLUDED).sum(axis=2) == 3 * 9)  # 9 of the 18 angles, 3 cells each


def test_the_half_turn_wins_where_its_score_less_its_costs_per_window_is_higher():
    score, score_other = np.array([100.0, 100.0, 100.0, 100.0]), np.array([95.0, 95.0, 50.0, 60.0])
    cost = np.array([[40.0, 40.0, 1e6], [10.0, 10.0, 10.0], [100.0, 100.0, 100.0], [400.0, 400.0, 400.0]])
    cost_other = np.array([[10.0, 10.0, 0.0], [40.0, 40.0, 40.0], [0.0, 0.0, 0.0], [10.0, 10.0, 10.0]])
    valid = np.array([[True, True, False], [True, True, True], [True, True, True], [True, True, True]])
    # score - (sum of the valid steps' costs) / 10, this log's run against the other's:
    # 92 < 93 (wins; counting the invalid step it would not), 97 > 83, 70 > 50 (not without the / 10), -20 < 57
    wins = np.asarray(_half_turn_wins(score, cost, score_other, cost_other, valid, past=10))
    np.testing.assert_array_equal(wins, [True, False, False, True])


def test_both_paths_register_where_the_mask_fits_at_both_cells_and_only_there():
    # a 12 x 8 mm rectangle looks the same turned by half a turn, not by a quarter turn
    sensor, obj = SensorModel.create(), flat_box()
    truth = np.array([0.5e-3, -0.3e-3, 0.2])
    mask = np.asarray(render_mask(sensor, obj, jnp.asarray(truth, jnp.float32)))
    near = truth + np.array([1e-3, -1e-3, np.deg2rad(3.0)])  # within a grid cell of the pose
    poses = np.array([near, near + [0.0, 0.0, np.pi], near + [0.0, 0.0, np.pi / 2]], np.float32)
    model = DiscreteModel.create(
        poses, np.repeat(np.arange(3)[:, None], 27, axis=1), HULL, Floor(), dense_stencil=False
    )
    masks = jnp.asarray(np.broadcast_to(mask, (1, 4, *mask.shape)))
    cells = jnp.array([[0, 0, 1, 2]], jnp.int32)
    other = jnp.array([[1, 2, 0, 2]], jnp.int32)
    config = FrontendConfig(registration_max_rms=3e-4)
    frontend = TactileFrontend.create(model, imprint=Imprint.create(obj, sensor), config=config)
    out = np.asarray(_both_register(frontend, masks, cells, other))
    np.testing.assert_array_equal(out, [[True, False, True, False]])


def test_the_evidence_along_a_path_sums_the_cells_of_the_chosen_steps():
    rng = np.random.default_rng(1)
    evidence = rng.normal(size=(3, 6, 10)).astype(np.float32)
    cells = rng.integers(0, 10, (3, 6)).astype(np.int32)
    where = rng.uniform(size=(3, 6)) < 0.5
    out = np.asarray(_evidence_along(evidence, cells, where))
    brute = [sum(evidence[b, t, cells[b, t]] for t in range(6) if where[b, t]) for b in range(3)]
    np.testing.assert_allclose(out, brute, rtol=1e-6)
