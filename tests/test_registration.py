"""Sub-cell tactile registration (``perception.registration``) against known poses of rendered masks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sensing_helpers import flat_box

from texterity_jax.estimation.estimator import registered_sqrt_info
from texterity_jax.estimation.factors import tactile_registered
from texterity_jax.geometry import wrap_angle
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.registration import Imprint, register
from texterity_jax.sensing import SensorModel, render_mask

HALF_CELL = np.array([2.5e-3, 2.5e-3, np.deg2rad(5.0)])
"""Half a 5 mm / 10 deg grid cell: the starts are drawn this far from the truth."""


@pytest.fixture(scope="module")
def sensor():
    return SensorModel.create()


def pose_error(X, truth):
    X, truth = np.asarray(X), np.asarray(truth)
    return np.linalg.norm(X[:2] - truth[:2]), abs(float(wrap_angle(jnp.asarray(X[2] - truth[2]))))


def test_signed_distance_of_a_box(sensor):
    imprint = Imprint.create(flat_box(), sensor)
    q = jnp.array([[0.0, 0.0], [6e-3, 0.0], [8e-3, 0.0], [0.0, -5e-3], [3e-3, 1e-3], [7e-3, 5e-3]])
    truth = [-4e-3, 0.0, 2e-3, 1e-3, -3e-3, np.hypot(1e-3, 1e-3)]
    np.testing.assert_allclose(np.asarray(imprint.distance(q)), truth, atol=1.5e-4)


@pytest.mark.parametrize("name", ["box", "stud"])
def test_registration_recovers_sub_cell_poses(sensor, name):
    obj = flat_box() if name == "box" else ObjectModel.builtin(name)
    imprint = Imprint.create(obj, sensor)
    rng = np.random.default_rng(0)
    reg = jax.jit(lambda m, X: register(imprint, m, X))
    errors = []
    for _ in range(12):
        if name == "box":
            truth = np.array([*rng.uniform(-3e-3, 3e-3, 2), rng.uniform(-np.pi, np.pi)])
        else:  # the stud, whole on the pad: its middle near the pad centre, any angle
            truth = np.array([*rng.uniform(-4e-3, 4e-3, 2), rng.uniform(-np.pi, np.pi)])
        mask = np.asarray(render_mask(sensor, obj, jnp.asarray(truth, jnp.float32)))
        if mask.sum() < 30:
            continue
        mask = mask ^ (rng.uniform(size=mask.shape) < 0.005)  # sensor noise: isolated flipped pixels
        start = truth + rng.uniform(-1, 1, 3) * HALF_CELL
        out = reg(jnp.asarray(mask), jnp.asarray(start, jnp.float32))
        errors.append([*pose_error(out.X, truth), *pose_error(start, truth), float(out.rms)])
    e = np.array(errors)
    assert len(e) >= 8
    # far below the cell, whose half-size the starts were off by
    assert np.median(e[:, 0]) < 0.25e-3 and np.median(e[:, 1]) < np.deg2rad(1.0), e
    assert np.median(e[:, 0]) < 0.3 * np.median(e[:, 2])
    assert np.median(e[:, 4]) < 3e-4  # the rim fits to a fraction of a pixel


def test_a_strip_cut_by_the_pad_keeps_the_start_along_it(sensor):
    """A bar longer than the pad: the rim fixes across-bar position and angle, not the position along it."""
    bar = flat_box(a=30e-3, b=2e-3)
    imprint = Imprint.create(bar, sensor)
    truth = np.array([0.0, 1e-3, 0.0])
    mask = render_mask(sensor, bar, jnp.asarray(truth, jnp.float32))
    start = truth + np.array([2e-3, -1.5e-3, 0.03])
    out = register(imprint, mask, jnp.asarray(start, jnp.float32))
    assert abs(float(out.X[1]) - truth[1]) < 2e-4 and abs(float(out.X[2])) < 5e-3
    assert abs(float(out.X[0]) - start[0]) < 2e-4  # unobservable: stays where the prior holds it
    info = np.asarray(out.information)
    assert info[0, 0] < 1e-3 * info[1, 1]


def test_no_contact_returns_the_start(sensor):
    imprint = Imprint.create(flat_box(), sensor)
    start = jnp.array([1e-3, 2e-3, 0.3])
    out = register(imprint, jnp.zeros(sensor.shape, bool), start)
    np.testing.assert_array_equal(np.asarray(out.X), np.asarray(start))
    assert int(out.rim) == 0 and not bool(out.converged)
    assert np.all(np.isfinite(np.asarray(out.information)))


def test_a_face_the_sensor_cannot_reach_is_refused(sensor):
    deep = flat_box()
    deep = ObjectModel(**{**deep.__dict__, "face_depth": jnp.full_like(deep.face_depth, 5e-3)})
    with pytest.raises(ValueError, match="penetration_depth"):
        Imprint.create(deep, sensor)


def test_registered_factor_weighs_offsets_by_the_registration_information():
    """The factor's residual lives in the registered pose's frame; its whitening must reproduce the
    gripper-frame information for any registered angle."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((3, 3)) * np.array([3e3, 1e2, 30.0])
    information = jnp.asarray(A @ A.T, jnp.float32)
    sigma_tac = jnp.array([2.5e-3, 2.5e-3, 0.08])
    for angle in (0.0, 0.7, 2.5, -2.0):
        X_reg = jnp.array([1e-3, -2e-3, angle])
        upper = registered_sqrt_info(X_reg, information, 0.5, sigma_tac)
        for _ in range(4):
            d = jnp.asarray(rng.standard_normal(3) * np.array([1e-4, 1e-4, 2e-3]), jnp.float32)
            whitened = tactile_registered(jnp.zeros(3), X_reg + d, X_reg, upper)
            expected = 0.5 * d @ information @ d + d @ jnp.diag(1e-4 * sigma_tac**-2) @ d
            np.testing.assert_allclose(float(whitened @ whitened), float(expected), rtol=2e-2)
