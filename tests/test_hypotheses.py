"""Online multi-hypothesis estimation (``control.hypotheses``): the modes it tracks against a brute-force
scan, each hypothesis's window against an independent single-hypothesis estimator fed the same mode's
measurements, and a constructed ambiguous episode in which the single-hypothesis estimator locks onto the
wrong half-turn twin and the tracker recovers (the last two slow: estimator compilations, about a minute
each on a loaded 2-core CPU)."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import GRIPPER_NOISE, HULL, PRIOR, TRUTH, angle_diff

from texterity_jax import friction as fr
from texterity_jax.control.hypotheses import MultiHypothesis, twin_modes
from texterity_jax.control.loop import empty_state, update
from texterity_jax.discrete import DiscreteModel
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal
from texterity_jax.geometry import Floor, relative
from texterity_jax.metrics import nearest_twin, normalized_error
from texterity_jax.perception.frontend import TactileFrontend
from texterity_jax.perception.measurement import TWIN_LENGTH

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from discrete import synthetic_grid  # noqa: E402

SIGMA = np.array([5e-3, 5e-3, np.deg2rad(10.0)])
"""Width (m, m, rad) of the synthetic single-shot likelihood around a pose, half a cell to a cell."""


def _lattice() -> DiscreteModel:
    """A full 13 x 13 x 36 lattice (5 mm, 10 deg) over the test hexagon."""
    poses, neighbors = synthetic_grid(13 * 13 * 36, keep=1.0)
    return DiscreteModel.create(poses, neighbors, HULL, Floor())


def _evidence(model: DiscreteModel, X: np.ndarray) -> np.ndarray:
    """``(T, S)`` Gaussian log-likelihood of the cells around each of the ``(T, 3)`` poses."""
    cells = np.asarray(model.poses, np.float64)
    d = cells[None] - X[:, None]
    d[..., 2] = angle_diff(d[..., 2], 0.0)
    return -0.5 * np.sum((d / SIGMA) ** 2, axis=-1)


def _ambiguous_episode(model: DiscreteModel, steps: int, bias: float = 3.0, seed: int = 0):
    """A friction-model log of the hexagon pressed onto the floor whose frames look alike at the true
    relative pose and at its half-turn twin about the pad centre (``[-x, -y, theta + pi]``), the twin
    favoured by ``bias`` in the first three frames: ``(measured gripper poses (T, 3), evidence (T, S), true
    relative poses (T, 3))``. The twin's hull does not rest on the floor where the truth's does, so only
    the friction model's fit to the motion tells them apart."""
    data, truth = fr.synthetic_data(seed, TRUTH, HULL, 1, steps, lift=0.0)
    X = np.asarray(jax.vmap(relative)(data.gripper[0], truth.object[0]), np.float64)
    rng = np.random.default_rng(seed)
    g = np.asarray(data.gripper[0], np.float64) + rng.standard_normal((steps, 3)) * GRIPPER_NOISE
    X_seen = X + rng.standard_normal(X.shape) * np.array([1e-3, 1e-3, 0.03])
    twin = np.stack([-X_seen[:, 0], -X_seen[:, 1], X_seen[:, 2] + np.pi], axis=1)
    favour = np.where(np.arange(steps) < 3, bias, 0.0)[:, None]
    evidence = np.maximum(_evidence(model, X_seen), _evidence(model, twin) + favour)
    return g.astype(np.float32), evidence.astype(np.float32), X


def test_twin_modes_are_the_map_and_the_best_cell_of_its_other_half_turn():
    model = _lattice()
    rng = np.random.default_rng(3)
    theta = np.asarray(model.poses[:, 2], np.float64)
    for _ in range(5):
        log_msg = rng.normal(size=model.num_cells).astype(np.float32)
        cells, valid = (np.asarray(a) for a in twin_modes(model, jnp.asarray(log_msg), 2))
        first = int(np.argmax(log_msg))
        other = np.abs(angle_diff(theta, theta[first])) > np.pi / 2
        assert cells[0] == first and valid.all()
        assert cells[1] == np.flatnonzero(other)[np.argmax(log_msg[other])]


@pytest.mark.slow
@pytest.mark.parametrize("vmapped", [True, False])
def test_each_hypothesis_is_an_independent_single_hypothesis_estimator_of_its_mode(vmapped):
    """K windows stepped together (one vmap, or one after another) against K estimators stepped one by one,
    each given the measurement of the mode nearest its own prediction (brute force over the modes), and the
    running scores against their definition: the mode's message less the summed window costs per filled
    slot."""
    model = _lattice()
    steps = 6
    g, evidence, _ = _ambiguous_episode(model, steps)
    fe = TactileFrontend.create(model)
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=4, future=0))
    hyp, goal = MultiHypothesis(vmapped=vmapped), Goal.create()
    multi = jax.jit(lambda fs, hs, g, e: update(fe, ctrl, fs, hs, g, e, goal, plan=False, hypotheses=hyp))
    single = jax.jit(lambda s, g, m: ctrl.step(s, g, m, goal, plan=False))
    measure, predict = jax.jit(fe.measure_cell), jax.jit(ctrl.predict)
    fs, hs = fe.empty_state(), empty_state(ctrl, hyp)
    states = [ctrl.empty_state() for _ in range(2)]
    cost = np.zeros(2)
    for t in range(steps):
        fs, hs, _, est = multi(fs, hs, g[t], evidence[t])
        cells, _ = twin_modes(model, fs.filter.log_msg, 2)
        for k in range(2):
            if t == 0:
                mode = k
            else:
                predicted = predict(states[k], g[t])
                dist = [
                    float(
                        normalized_error(
                            predicted, nearest_twin(predicted, model.poses[c], TWIN_LENGTH, fe.symmetries), TWIN_LENGTH
                        )
                    )
                    for c in cells
                ]
                mode = int(np.argmin(dist))
                assert dist[mode] < hyp.reseed_distance  # no re-seed in this episode
            anchor = model.poses[cells[mode]] if t == 0 else predicted
            states[k], est_k = single(states[k], g[t], measure(fs, cells[mode], None, anchor))
            cost[k] += float(est_k.status.final_cost) / float(np.sum(states[k].filled))
            window = jax.tree.map(lambda a, k=k: a[k], hs.estimator)
            for a, b in zip(jax.tree.leaves(window.values), jax.tree.leaves(states[k].values), strict=True):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, err_msg=f"step {t}, hypothesis {k}")
            np.testing.assert_allclose(float(hs.cost[k]), cost[k], rtol=1e-3, atol=1e-4)
            expected = float(fs.filter.log_msg[cells[mode]]) - cost[k]
            np.testing.assert_allclose(float(hs.score[k]), expected, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(
            np.asarray(est.relative),
            np.asarray(relative(*(hs.estimator.values[n][int(hs.leader), -1] for n in ("g", "o")))),
            atol=1e-6,
        )


@pytest.mark.slow
def test_a_single_hypothesis_locks_onto_the_wrong_twin_where_the_tracker_recovers():
    model = _lattice()
    steps = 20
    g, evidence, X = _ambiguous_episode(model, 30)  # its first 20 steps
    fe = TactileFrontend.create(model)
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR)
    goal = Goal.create()
    step = jax.jit(update, static_argnames=("plan",))
    errors = {}
    for name, hyp in (("single", None), ("multi", MultiHypothesis())):
        fs, s, err = fe.empty_state(), empty_state(ctrl, hyp), []
        for t in range(steps):
            fs, s, _, est = step(fe, ctrl, fs, s, g[t], evidence[t], goal, None, False, hyp)
            err.append(abs(angle_diff(float(est.relative[2]), X[t, 2])))
        errors[name] = np.asarray(err)
    # the first frames favour the twin: both start on it
    assert errors["single"][0] > np.pi / 2 and errors["multi"][0] > np.pi / 2
    assert np.all(errors["single"][-5:] > np.pi / 2), "the single hypothesis should stay on the wrong twin"
    assert np.all(errors["multi"][-10:] < np.deg2rad(6.0)), errors["multi"]


def test_bad_tracker_settings_are_named():
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=4, future=0))
    with pytest.raises(ValueError, match="MultiHypothesis count"):
        MultiHypothesis(count=1).empty_state(ctrl)
    with pytest.raises(ValueError, match="MultiHypothesis vmapped"):
        MultiHypothesis(vmapped="yes").empty_state(ctrl)
