"""Registration check of the evidence's strongest hypotheses (``perception.mode_check``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax.control.goals import GOALS
from texterity_jax.control.plants import resting_start
from texterity_jax.discrete import DiscreteModel
from texterity_jax.geometry import Floor, compose, lowest_point, wrap_angle
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.mode_check import check_modes
from texterity_jax.perception.registration import Imprint
from texterity_jax.sensing import SensorModel, render_mask

CELL = np.array([5e-3, 5e-3, np.deg2rad(10.0)])


@pytest.fixture(scope="module")
def allen_key():
    """The Allen key's grid and imprint, and the look-alike start grasp of goal 9 (its bend on the pad)."""
    obj, sensor, floor = ObjectModel.builtin("allen_key"), SensorModel.create(), Floor()
    model = DiscreteModel.from_grid(PoseGrid.build(obj, sensor), obj, floor)
    start = GOALS[9]
    X = np.asarray(start.start, np.float32)
    g, _, _ = resting_start(obj, floor, start.gripper_start(), jnp.asarray(X))
    mask = np.asarray(render_mask(sensor, obj, jnp.asarray(X)))
    mask = mask ^ (np.random.default_rng(0).uniform(size=mask.shape) < 0.005)
    return model, Imprint.create(obj, sensor), X, np.asarray(g), mask


def bump(model, X, height):
    """Log-evidence ``height - 2 d^2`` over the cells, ``d`` the distance to ``X`` in cells (a peak about one
    cell wide, as the single shot's are)."""
    poses = np.asarray(model.poses, np.float64)
    d = poses - X
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return height - 2.0 * np.sum((d / CELL) ** 2, axis=1)


def cells_off(model, i, X):
    d = np.asarray(model.poses[i]) - X
    return np.max(np.abs([d[0], d[1], float(wrap_angle(jnp.asarray(d[2])))]) / CELL)


def test_a_look_alike_loses_to_the_hypothesis_that_registers(allen_key):
    """Evidence that prefers the L turned half a turn (by 7.7, as the single shot does at this grasp):
    the mask's rim fits only near the true pose, so the check moves the best cell there."""
    model, imprint, X, g, mask = allen_key
    look_alike = X + np.array([-0.022, 0.006, np.pi])
    evidence = np.maximum(bump(model, look_alike, 7.7), bump(model, X, 0.0)).astype(np.float32)
    out = jax.jit(lambda e, m, p: check_modes(model, imprint, e, m, p))(evidence, mask, g)
    before, after = int(np.argmax(evidence)), int(np.argmax(np.asarray(out.evidence)))
    assert cells_off(model, before, X) > 5
    assert cells_off(model, after, X) <= 1.0
    good = np.asarray(out.good)
    assert good.any()
    for k in np.flatnonzero(good):  # every fitting hypothesis registered to the truth, within a pixel
        err = np.asarray(out.X[k]) - X
        assert np.hypot(err[0], err[1]) < 5e-4 and abs(float(wrap_angle(jnp.asarray(err[2])))) < np.deg2rad(2)
    start = np.asarray(model.poses[np.asarray(out.cells)])
    near_look_alike = [k for k in range(len(good)) if cells_off(model, int(out.cells[k]), look_alike) <= 1.0]
    assert near_look_alike and not good[near_look_alike].any(), start[near_look_alike]


def test_no_rim_leaves_the_evidence_unchanged(allen_key):
    model, imprint, X, g, _ = allen_key
    evidence = bump(model, X, 0.0).astype(np.float32)
    out = check_modes(model, imprint, jnp.asarray(evidence), jnp.zeros_like(jnp.asarray(allen_key[4])), g)
    assert not np.asarray(out.good).any()
    np.testing.assert_array_equal(np.asarray(out.evidence), evidence)


def test_the_bonus_is_bounded_and_local(allen_key):
    model, imprint, X, g, mask = allen_key
    evidence = bump(model, X, 0.0).astype(np.float32)
    out = check_modes(model, imprint, jnp.asarray(evidence), jnp.asarray(mask), g, bonus=4.0)
    gain = np.asarray(out.evidence) - evidence
    assert 3.0 < gain.max() <= 4.0 + 1e-5 and gain.min() >= 0.0
    far = [cells_off(model, i, X) > 4 for i in range(model.num_cells)]
    assert np.all(gain[far] < 1e-3)


@pytest.fixture(scope="module")
def usb_quarter_turns():
    """The USB plug held near its end, whose sensed face fits the mask at quarter turns (so registration
    alone cannot choose), resting on the floor: model, imprint, the true pose, the gripper pose, the mask."""
    obj, sensor, floor = ObjectModel.builtin("usb"), SensorModel.create(), Floor()
    model = DiscreteModel.from_grid(PoseGrid.build(obj, sensor), obj, floor)
    X = np.array([0.8e-3, -7.3e-3, np.deg2rad(228.0) - 2 * np.pi], np.float32)
    g, _, _ = resting_start(obj, floor, jnp.zeros(3), jnp.asarray(X))
    return model, Imprint.create(obj, sensor), X, np.asarray(g), np.asarray(render_mask(sensor, obj, jnp.asarray(X)))


def test_the_registered_heights_are_the_geometry_s(usb_quarter_turns):
    """``pose_heights`` against ``geometry.lowest_point`` of each registered pose (an independent path)."""
    model, imprint, X, g, mask = usb_quarter_turns
    obj = ObjectModel.builtin("usb")
    out = check_modes(model, imprint, jnp.zeros(model.num_cells), jnp.asarray(mask), g)
    ref = [float(lowest_point(compose(jnp.asarray(g), out.X[k]), obj.hull, Floor())[0]) for k in range(len(out.X))]
    np.testing.assert_allclose(np.asarray(out.height), ref, atol=2e-6)


def test_the_floor_chooses_between_poses_that_fit_alike(usb_quarter_turns):
    """Evidence that prefers a quarter-turn look-alike (which fits the mask as well, 6 mm into the floor):
    with the floor test the bonus goes to the poses that rest on the floor, without it to every fit."""
    model, imprint, X, g, mask = usb_quarter_turns
    look_alike = np.array([5.5e-3, -15.7e-3, np.deg2rad(137.8)], np.float32)
    evidence = np.maximum(bump(model, look_alike, 3.0), bump(model, X, 0.0)).astype(np.float32)
    tested = check_modes(model, imprint, jnp.asarray(evidence), jnp.asarray(mask), g)
    untested = check_modes(model, imprint, jnp.asarray(evidence), jnp.asarray(mask), g, floor_sigma=jnp.inf)
    fits = np.asarray(tested.good)
    heights = np.asarray(tested.height)[fits]
    assert (np.abs(heights) > 5e-3).any() and (np.abs(heights) < 1e-3).any()  # fits off and on the floor
    assert cells_off(model, int(np.argmax(np.asarray(untested.evidence))), X) > 5
    best = int(np.argmax(np.asarray(tested.evidence)))
    assert cells_off(model, best, X) <= 1.0, np.asarray(model.poses[best])
