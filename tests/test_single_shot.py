import itertools

import jax
import jax_dataclasses as jdc
import numpy as np
import pytest

from texterity_jax.objects import ObjectModel
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.single_shot import (
    SingleShotModel,
    calibrate_temperature,
    log_likelihood,
    log_posterior,
    map_cell,
    simulate_observations,
)
from texterity_jax.sensing.sensor import SensorModel, render_mask


def _setup(name):
    obj, sensor = ObjectModel.builtin(name), SensorModel.create()
    grid = PoseGrid.build(obj, sensor)
    return obj, sensor, grid, SingleShotModel.build(grid, obj, sensor)


@pytest.fixture(scope="module")
def stud():
    return _setup("stud")


@pytest.fixture(scope="module")
def pin():
    return _setup("pin")


def test_noise_free_mask_at_unambiguous_pose_maps_to_true_cell(stud):
    _, _, grid, model = stud
    masks = np.asarray(grid.masks).reshape(grid.num_cells, -1).astype(np.int32)
    # Independent truth: brute-force Hamming distances between all cell-centre masks; the cells whose
    # mask differs from every other cell's by the most pixels are unambiguous.
    ham = masks.sum(1)[:, None] + masks.sum(1)[None] - 2 * masks @ masks.T
    np.fill_diagonal(ham, 10**9)
    unique = np.argsort(-ham.min(axis=1))[:8]
    assert ham.min(axis=1)[unique].min() >= 10
    found = np.asarray(map_cell(model, np.asarray(grid.masks)[unique]))
    np.testing.assert_array_equal(found, unique)


def test_pin_along_its_axis_is_ambiguous(pin):
    obj, sensor, grid, model = pin
    X = np.array([0.0, 0.0, 0.0], np.float32)  # pin axis along the pad's x, its middle at the centre
    mask = np.asarray(render_mask(sensor, obj, X))
    assert mask[:, 0].any() and mask[:, -1].any()  # the pin crosses the whole pad
    ll = np.asarray(log_likelihood(model, mask))
    best = ll.max()
    close = np.nonzero(ll > best - 0.05 * (best - np.median(ll)))[0]
    poses = np.asarray(grid.poses)[close]
    # Several distinct cells, spread along the axis by at least two cells, share the top likelihood.
    assert len(close) >= 3
    assert np.ptp(poses[:, 0]) >= 2 * grid.trans_res - 1e-6
    assert int(grid.nearest_cell(X)) in close


def test_batched_frames_and_posterior_normalisation(stud):
    _, _, grid, model = stud
    frames = np.asarray(grid.masks)[:5]
    ll = np.asarray(log_likelihood(model, frames))
    assert ll.shape == (5, grid.num_cells) and np.all(np.isfinite(ll))
    for k in range(5):
        np.testing.assert_allclose(ll[k], np.asarray(log_likelihood(model, frames[k])), rtol=1e-5, atol=1e-3)
    post = np.exp(np.asarray(log_posterior(model, frames)))
    np.testing.assert_allclose(post.sum(axis=1), 1.0, atol=1e-5)
    empty = np.asarray(log_likelihood(model, np.zeros_like(frames[0])))
    assert np.all(np.isfinite(empty))


def test_temperature_calibration_gives_honest_probabilities(stud):
    obj, sensor, grid, model = stud
    _, cells, masks = simulate_observations(grid, obj, sensor, jax.random.PRNGKey(3), 160)
    calibrated, report = calibrate_temperature(model, masks[:80], cells[:80])
    beta = float(calibrated.temperature)
    assert 1e-4 < beta < 10
    # Held-out frames: the mean probability of the MAP cell matches how often the MAP is right.
    post = np.exp(np.asarray(log_posterior(calibrated, masks[80:])))
    top1 = np.mean(post.argmax(axis=1) == cells[80:])
    assert abs(post.max(axis=1).mean() - top1) < 0.12

    # And the calibrated temperature beats a 3x hotter or colder one on held-out log-loss.
    def nll(m):
        return -np.mean(np.asarray(log_posterior(m, masks[80:]))[np.arange(80), cells[80:]])

    for factor in (3.0, 1 / 3):
        assert nll(calibrated) < nll(jdc.replace(calibrated, temperature=calibrated.temperature * factor))


def test_bad_mask_shape_is_named(stud):
    _, _, _, model = stud
    with pytest.raises(ValueError, match=r"single_shot mask: expected .*rows \* cols = 1728"):
        log_likelihood(model, np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="eps"):
        SingleShotModel.build(stud[2], stud[0], stud[1], eps=0.7)


def test_mixture_and_occupancy_match_float64_brute_force(stud):
    obj, sensor, grid, mixture = stud
    occupancy = SingleShotModel.build(grid, obj, sensor, subcells="occupancy")
    assert mixture.weights.shape == (grid.num_cells, 9, 1728) and occupancy.weights.shape == (grid.num_cells, 1, 1728)
    cells = np.array([0, grid.num_cells // 3, grid.num_cells - 1])
    # Independent truth: re-render the 9 sub-cell masks of a few cells and evaluate in float64.
    quarter = np.array([grid.trans_res, grid.trans_res, grid.rot_res]) / 4
    offsets = np.concatenate([np.zeros((1, 3)), np.array(list(itertools.product((-1, 1), repeat=3))) * quarter])
    mask = np.asarray(render_mask(sensor, obj, np.asarray(grid.poses)[cells[1]] + [1e-3, -1e-3, 0.05]))
    m = mask.reshape(-1).astype(np.float64)
    beta, eps = 0.05, float(mixture.eps)
    for cell in cells:
        sub = np.stack([np.asarray(render_mask(sensor, obj, np.asarray(grid.poses)[cell] + off)) for off in offsets])
        sub = sub.reshape(9, -1).astype(np.float64)

        def bernoulli(q):
            p = eps + (1 - 2 * eps) * q
            return np.sum(m * np.log(p) + (1 - m) * np.log1p(-p), axis=-1)

        want_mix = np.log(np.mean(np.exp(beta * bernoulli(sub))))
        want_occ = beta * bernoulli(sub.mean(axis=0))
        got_mix = np.asarray(log_likelihood(jdc.replace(mixture, temperature=np.float32(beta)), mask))[cell]
        got_occ = np.asarray(log_likelihood(jdc.replace(occupancy, temperature=np.float32(beta)), mask))[cell]
        np.testing.assert_allclose(got_mix, want_mix, rtol=2e-4, atol=2e-2)
        np.testing.assert_allclose(got_occ, want_occ, rtol=2e-4, atol=2e-2)


def test_mixture_is_better_calibrated_than_occupancy(stud):
    obj, sensor, grid, mixture = stud
    occupancy = SingleShotModel.build(grid, obj, sensor, subcells="occupancy")
    _, cells, masks = simulate_observations(grid, obj, sensor, jax.random.PRNGKey(5), 160)
    held_out = {}
    for name, model in (("mixture", mixture), ("occupancy", occupancy)):
        calibrated, _ = calibrate_temperature(model, masks[:80], cells[:80])
        held_out[name] = -np.mean(np.asarray(log_posterior(calibrated, masks[80:]))[np.arange(80), cells[80:]])
    # Measured on the stud: ~2.9 vs ~4.0 nats (the mixture explains off-centre poses by their sub-cell).
    assert held_out["mixture"] < held_out["occupancy"] - 0.3
