"""Commands near the floor contact (``control.pivot``, ``control.contact.pressed_command``): the roll's premise
checked by brute force on the friction model (before it no gripper step turns the object against the floor's
push on a slippery floor, after it some step does), the roll keeping the contact in place and stopping where
it should, and the press guard against a hand computation on a tilted floor."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax.control.contact import pressed_command
from texterity_jax.control.pivot import STEADY_ROT, pivot_command, steady_estimate
from texterity_jax.estimation.estimator import Estimate, EstimatorController, Goal
from texterity_jax.estimation.solver import SolveStatus
from texterity_jax.friction.model import FrictionParams
from texterity_jax.friction.model import step as friction_step
from texterity_jax.geometry import Floor, compose, lowest_point, relative, rotate, wrap_angle

HULL = jnp.array([[-0.03, -0.003], [0.03, -0.003], [0.03, 0.003], [-0.03, 0.003]])
"""A 60 x 6 mm bar, its long axis along the object's x."""
FLOOR = Floor()


def _held(tilt: float, floor: Floor = FLOOR):
    """Gripper, object and contact in W: the bar held 1 cm from its middle, its long axis ``tilt`` (rad) off
    straight below the pad centre, resting on ``floor`` (gripper level with the floor)."""
    g = jnp.array([0.0, 0.0, floor.normal_angle - np.pi / 2])
    axis = -np.pi / 2 + tilt
    X = jnp.array([0.01 * np.cos(axis), 0.01 * np.sin(axis), axis])
    o = compose(g, X)
    d, c = lowest_point(o, HULL, floor)
    down = jnp.concatenate([d * floor.normal(), jnp.zeros(1)])
    return g - down, o - down, c - down[:2]


def _estimate(g, o, c, mu):
    status = SolveStatus(*(jnp.zeros((), t) for t in (jnp.int32,) * 3 + (jnp.float32,) * 4))
    params = FrictionParams(jnp.float32(150.0), jnp.float32(mu))
    return Estimate(g, o, relative(g, o), c, params, jnp.tile(g, (10, 1)), status, status)


def _push(g, c, floor=FLOOR):
    r = c - g[:2]
    n = floor.normal()
    return float(r[0] * n[1] - r[1] * n[0])


def _best_turn(g, o, c, params, sign):
    """The largest change of the relative angle in direction ``sign`` over a grid of small gripper steps
    (presses, drags, turns) on the friction model."""
    moves = jnp.asarray(
        list(itertools.product(np.linspace(-5e-4, 5e-4, 9), np.linspace(-4e-4, 0, 5), np.linspace(-0.03, 0.03, 9)))
    )

    def turn(m):
        g_next = g + m
        res = friction_step(g, o, c, g_next, params, HULL, FLOOR)
        return wrap_angle((res.o_next[2] - g_next[2]) - (o[2] - g[2]))

    return float(jnp.max(sign * jax.vmap(turn)(moves)))


def test_roll_makes_the_turn_against_the_push_possible():
    """tan(tilt) = 0.5 against mu = 0.3: no step on the grid turns the bar against the floor's push; rolled by
    ``pivot_command`` to tan(tilt) = mu / 2, a step does, by more than a milliradian."""
    g, o, c = _held(np.arctan(0.6))
    r = c - g[:2]
    np.testing.assert_allclose(abs(_push(g, c)) / float(-jnp.dot(r, FLOOR.normal())), 0.5, atol=0.01)
    params = FrictionParams(150.0, 0.3)
    sign = -np.sign(_push(g, c))
    assert _best_turn(g, o, c, params, sign) < 1e-5
    goal = Goal.create(relative=relative(g, o) + jnp.array([0.0, 0.0, 0.2 * sign]), relative_mask=(0.0, 0.0, 1.0))
    g_roll, pivoting = pivot_command(g, g, _estimate(g, o, c, 0.3), goal, FLOOR, None, 1.0, 0.01, 2.0)
    assert bool(pivoting)
    phi = float(g_roll[2] - g[2])
    o_roll = jnp.concatenate([c + rotate(phi, o[:2] - c), (o[2] + phi)[None]])
    r = c - g_roll[:2]
    np.testing.assert_allclose(abs(_push(g_roll, c)) / float(-jnp.dot(r, FLOOR.normal())), 0.15, rtol=1e-4)
    assert _best_turn(g_roll, o_roll, c, params, sign) > 1e-3


@pytest.mark.parametrize("normal_angle", [np.pi / 2, np.pi / 2 + 0.2])
def test_roll_keeps_the_contact_and_steps_by_at_most_max_rot(normal_angle):
    floor = Floor(normal_angle=jnp.float32(normal_angle))
    g, o, c = _held(0.5, floor)
    sign = -np.sign(_push(g, c, floor))
    goal = Goal.create(relative=relative(g, o) + jnp.array([0.0, 0.0, 0.2 * sign]), relative_mask=(0.0, 0.0, 1.0))
    est = _estimate(g, o, c, 0.5)
    # the actual gripper 0.3 mm and 5 mrad off the estimate: the roll is about the contact placed at it
    g_act = g + jnp.array([3e-4, -1e-4, 5e-3])
    g_roll, pivoting = pivot_command(g_act, g_act, est, goal, floor, None, 0.035, 0.01, 2.0)
    assert bool(pivoting)
    tilt = np.arctan2(abs(_push(g, c, floor)), -float(jnp.dot(c - g[:2], floor.normal())))
    step = min(0.035, tilt - np.arctan(0.5 / 2.0))
    assert step > 0.03
    np.testing.assert_allclose(float(g_roll[2] - g_act[2]), -np.sign(_push(g, c, floor)) * step, rtol=1e-4)
    c_act = g_act[:2] + rotate(g_act[2] - g[2], c - g[:2])
    carried = g_roll[:2] + rotate(g_roll[2] - g_act[2], c_act - g_act[:2])
    np.testing.assert_allclose(np.asarray(carried), np.asarray(c_act), atol=1e-7)


def test_no_roll_where_the_push_turns_the_right_way_or_the_world_angle_counts():
    g, o, c = _held(0.5)
    est = _estimate(g, o, c, 0.5)
    sign = -np.sign(_push(g, c))
    against = relative(g, o) + jnp.array([0.0, 0.0, 0.2 * sign])
    cases = {
        "with the push": Goal.create(
            relative=relative(g, o) - jnp.array([0.0, 0.0, 0.2 * sign]), relative_mask=(0, 0, 1)
        ),
        "world angle": Goal.create(relative=against, relative_mask=(0, 0, 1), orientation=0.0),
        "within tolerance": Goal.create(
            relative=relative(g, o) + jnp.array([0.0, 0.0, 0.005 * sign]), relative_mask=(0, 0, 1)
        ),
    }
    for name, goal in cases.items():
        g_cmd = g + jnp.array([1e-4, -1e-4, 0.01])
        out, pivoting = pivot_command(g, g_cmd, est, goal, FLOOR, None, 0.035, 0.01, 2.0)
        assert not bool(pivoting), name
        np.testing.assert_array_equal(np.asarray(out), np.asarray(g_cmd))
    goal = Goal.create(relative=against, relative_mask=(0, 0, 1))
    assert not bool(pivot_command(g, g, est, goal, FLOOR, None, 0.035, 0.01, 0.0)[1])  # margin 0: off
    assert not bool(
        pivot_command(g, g, _estimate(g, o, c, 5.0), goal, FLOOR, None, 0.035, 0.01, 2.0)[1]
    )  # grippy floor


@pytest.mark.parametrize("normal_angle", [np.pi / 2, np.pi / 2 - 0.3])
def test_pressed_command_removes_the_lift_and_nothing_else(normal_angle):
    """A command that lifts the carried contact is moved along the normal until it carries it ``epsilon`` into
    the floor (by hand: the carried point's normal displacement); one that presses deeper is left alone."""
    floor = Floor(normal_angle=jnp.float32(normal_angle))
    n = np.asarray(floor.normal())
    g_est = jnp.array([0.001, 0.002, 0.1])
    c_est = g_est[:2] + jnp.asarray(rotate(0.3, jnp.array([0.0, -0.02])))
    g = g_est + jnp.array([2e-4, 0.0, 0.004])  # the actual pose
    eps = 3e-5
    c = np.asarray(g[:2] + rotate(g[2] - g_est[2], c_est - g_est[:2]))
    for lift, expect_moved in ((5e-4, True), (-5e-4, False)):
        g_cmd = g + jnp.concatenate([jnp.asarray(lift * n), jnp.array([0.02])])
        out = np.asarray(pressed_command(g, g_cmd, g_est, c_est, floor, eps))
        carried = out[:2] + np.asarray(rotate(out[2] - g[2], jnp.asarray(c - np.asarray(g[:2]))))
        np.testing.assert_allclose(out[2], float(g_cmd[2]))
        if expect_moved:
            np.testing.assert_allclose(np.dot(n, carried - c), -eps, atol=1e-9)
            moved = out[:2] - np.asarray(g_cmd[:2])
            np.testing.assert_allclose(n[0] * moved[1] - n[1] * moved[0], 0.0, atol=1e-9)  # along the normal
        else:
            np.testing.assert_array_equal(out, np.asarray(g_cmd))


def test_roll_decides_on_the_goal_twin_the_plan_heads_for():
    """A half-turn symmetric object whose goal is given on the far twin of a turn with the push: taken
    literally, that goal lies the other way round (a roll); on the twin nearest the estimate, no roll."""
    g, o, c = _held(0.5)
    est = _estimate(g, o, c, 0.5)
    sign = -np.sign(_push(g, c))
    with_push = relative(g, o) - jnp.array([0.0, 0.0, 0.2 * sign])
    far = compose(with_push, jnp.array([0.0, 0.0, np.pi]))
    goal = Goal.create(relative=far, relative_mask=(0, 0, 1))
    half_turn = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi]])
    assert bool(pivot_command(g, g, est, goal, FLOOR, None, 0.035, 0.01, 2.0)[1])
    assert not bool(pivot_command(g, g, est, goal, FLOOR, half_turn, 0.035, 0.01, 2.0)[1])


def test_roll_waits_for_a_steady_estimate():
    """The roll needs the latest ``slots`` slots of the window filled and registered within ``STEADY_ROT`` of
    the estimate: a look-alike 60 deg off in one of them, or a window not yet that full, stops it."""
    g, o, c = _held(0.5)
    est = _estimate(g, o, c, 0.5)
    sign = -np.sign(_push(g, c))
    goal = Goal.create(relative=relative(g, o) + jnp.array([0.0, 0.0, 0.2 * sign]), relative_mask=(0, 0, 1))
    window = EstimatorController.create(HULL, FLOOR, FrictionParams(150.0, 0.5)).empty_state()
    P = window.X_reg.shape[0]
    X = relative(g, o)
    agreeing = jnp.tile(X, (P, 1)).at[:, 2].add(jnp.linspace(-0.1, 0.1, P))
    full = window._replace(X_reg=agreeing, filled=jnp.ones(P, bool))
    cases = {
        "steady": (full, True),
        "a look-alike in the latest slots": (full._replace(X_reg=agreeing.at[P - 2, 2].add(1.05)), False),
        "a look-alike before them": (full._replace(X_reg=agreeing.at[P - 4, 2].add(1.05)), True),
        "two slots filled": (full._replace(filled=jnp.arange(P) >= P - 2), False),
        "no slots filled": (window, False),
    }
    for name, (w, expected) in cases.items():
        steady = steady_estimate(w, est.relative, 3)
        assert bool(steady) == expected, name
        assert bool(pivot_command(g, g, est, goal, FLOOR, None, 0.035, 0.01, 2.0, steady)[1]) == expected, name
    assert bool(steady_estimate(window, est.relative, 0))  # no slots asked for: always steady
    assert abs(float(agreeing[-1, 2] - X[2])) < STEADY_ROT < 1.05 - 0.1
