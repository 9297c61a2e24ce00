"""The written-out SE(2) products of ``geometry`` against jaxlie's group operations, in float64."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from texterity_jax.geometry import (
    Floor,
    between,
    compose,
    planar_dot,
    relative,
    retract,
    rotate,
    to_se2,
    to_xyt,
    transform_points,
)


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _poses(rng, n):
    return np.concatenate([rng.normal(scale=0.1, size=(n, 2)), rng.uniform(-np.pi, np.pi, size=(n, 1))], axis=1)


def _assert_same_pose(a, b, tol):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=tol)
    np.testing.assert_allclose(np.angle(np.exp(1j * (a[..., 2] - b[..., 2]))), 0.0, atol=tol)


def test_products_match_jaxlie():
    rng = np.random.default_rng(0)
    a, b = _poses(rng, 500), _poses(rng, 500)
    _assert_same_pose(compose(a, b), to_xyt(to_se2(a) @ to_se2(b)), 1e-12)
    _assert_same_pose(relative(a, b), to_xyt(to_se2(a).inverse() @ to_se2(b)), 1e-12)
    points = rng.normal(scale=0.05, size=(7, 2))
    for pose in a[:5]:
        np.testing.assert_allclose(transform_points(pose, points), to_se2(pose).apply(points), atol=1e-12)
    np.testing.assert_allclose(rotate(a[:, 2], b[:, :2]), jaxlie.SO2.from_radians(a[:, 2]) @ b[:, :2], atol=1e-12)
    np.testing.assert_allclose(planar_dot(a[:, :2], b[:, :2]), np.sum(a[:, :2] * b[:, :2], axis=1), atol=1e-15)
    floor = Floor(height=0.01, normal_angle=1.3)
    np.testing.assert_allclose(floor.signed_distance(points), points @ floor.normal() - 0.01, atol=1e-15)


@pytest.mark.parametrize("omega_scale", [1.0, 1e-4, 0.0])
def test_retract_is_jaxlie_exp_and_inverts_between(omega_scale):
    """``a * Exp(delta)`` on both sides of the Taylor branch (|omega| < 1e-3) and at exactly zero (|omega| < 3,
    inside the range where ``log`` inverts ``Exp``)."""
    rng = np.random.default_rng(1)
    a = _poses(rng, 300)
    delta = rng.uniform(-1.0, 1.0, size=(300, 3)) * np.array([0.05, 0.05, 3.0 * omega_scale])
    moved = retract(a, delta)
    _assert_same_pose(moved, to_xyt(to_se2(a) @ jaxlie.SE2.exp(delta)), 1e-12)
    np.testing.assert_allclose(between(a, moved), delta, atol=1e-12)


def test_retract_has_the_tangent_jacobian_at_zero():
    """d/d delta of ``retract(a, delta)`` at 0: rotation of ``[vx, vy]`` into W and 1 for the angle."""
    a = jnp.array([0.1, -0.2, 0.7])
    jac = jax.jacfwd(lambda d: retract(a, d))(jnp.zeros(3))
    c, s = np.cos(0.7), np.sin(0.7)
    np.testing.assert_allclose(jac, [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], atol=1e-12)
