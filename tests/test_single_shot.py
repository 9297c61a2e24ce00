import jax
import numpy as np
import pytest

from texterity_jax.grid import PoseGrid
from texterity_jax.objects import ObjectModel
from texterity_jax.single_shot import (
    SingleShotModel,
    calibrate_temperature,
    log_likelihood,
    log_posterior,
    map_cell,
    simulate_observations,
)
from texterity_jax.tactile.sensor import SensorModel, render_mask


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

    import jax_dataclasses as jdc

    for factor in (3.0, 1 / 3):
        assert nll(calibrated) < nll(jdc.replace(calibrated, temperature=calibrated.temperature * factor))


def test_bad_mask_shape_is_named(stud):
    _, _, _, model = stud
    with pytest.raises(ValueError, match=r"single_shot mask: expected .*rows \* cols = 1728"):
        log_likelihood(model, np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="eps"):
        SingleShotModel.build(stud[2], stud[0], stud[1], eps=0.7)
