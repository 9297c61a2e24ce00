"""The solver's hand-back linearisation and conditioned (partly frozen) solve against direct computations."""

import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax.estimation.solver import (
    FactorGroup,
    LMConfig,
    Problem,
    Values,
    linearize,
    marginalize,
    marginalize_linearized,
    solve,
    solve_and_linearize,
    touching,
)

CONFIG = LMConfig(max_iterations=50, cost_rtol=1e-10)


def odometry(a, b, u):
    return b - a - u


def anchor(a, z):
    return a - z


def curved(a, z):
    """A mildly nonlinear measurement, so linearisation points matter."""
    return jnp.sin(a) + 0.1 * a**3 - z


def _chain(n=5, goal_weight=1.0):
    rng = np.random.default_rng(3)
    u = rng.normal(0.5, 0.1, (n - 1, 2))
    z = rng.normal(0.0, 0.3, (n, 2))
    groups = (
        FactorGroup.create(odometry, [("x", np.arange(n - 1)), ("x", np.arange(1, n))], (u,), (0.1, 0.1)),
        FactorGroup.create(curved, [("x", np.arange(n))], (z,), (0.5, 0.5)),
        FactorGroup.create(
            anchor, [("x", np.array([n - 1]))], (np.full((1, 2), 3.0),), (0.2, 0.2), active=[goal_weight]
        ),
    )
    return Problem(groups), Values.create(euclidean={"x": np.zeros((n, 2))})


@pytest.mark.slow  # compile-heavy: the default run's slowest test after the MJX one
def test_handed_back_linearisation_is_that_of_the_solution():
    problem, init = _chain()
    values, status, lin = solve_and_linearize(problem, init, CONFIG)
    ref_values, _ = solve(problem, init, CONFIG)
    np.testing.assert_allclose(values["x"], ref_values["x"], atol=1e-6)
    cost, g, h = linearize(problem, values)
    np.testing.assert_allclose(lin.cost, cost, rtol=1e-5)
    np.testing.assert_allclose(lin.h, h, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(lin.g, g, atol=1e-3)
    # the selection of the factors touching x0 gives the same prior as marginalising from scratch
    drop, keep = (("x", 0),), (("x", 1),)
    _, _, part = solve_and_linearize(problem, init, CONFIG, touching(problem, drop))
    ours = marginalize_linearized(part, values, drop, keep)
    ref = marginalize(problem, values, drop, keep)
    np.testing.assert_allclose(ours.sqrt_info.T @ ours.sqrt_info, ref.sqrt_info.T @ ref.sqrt_info, rtol=1e-4)
    np.testing.assert_allclose(ours.sqrt_info.T @ ours.offset, ref.sqrt_info.T @ ref.offset, atol=1e-3)


def test_a_solve_with_frozen_entries_is_conditioned_on_them():
    n = 5
    first, init = _chain(n, goal_weight=0.0)
    second, _ = _chain(n, goal_weight=1.0)
    free = np.zeros(2 * n, bool)
    free[-4:] = True  # only the last two states move
    v1, s1 = solve(first, init, CONFIG)
    values, status, _ = solve_and_linearize(second, v1, CONFIG, free=jnp.asarray(free))
    assert int(s1.status) == 0 and int(status.status) == 0
    np.testing.assert_allclose(values["x"][:3], v1["x"][:3], atol=1e-7)  # the frozen ones kept their values
    assert np.abs(np.asarray(values["x"][3:] - v1["x"][3:])).max() > 0.1  # the anchor moved the free ones
    # the optimum of the second problem over the free states alone: zero gradient there, not elsewhere
    _, g, _ = linearize(second, values)
    g0 = np.abs(np.asarray(linearize(second, v1)[1])[free]).max()
    assert np.abs(np.asarray(g)[free]).max() < 1e-2 * g0
    assert np.abs(np.asarray(g)[~free]).max() > 1e-2 * g0
    # the status reports the costs of the start and of the conditioned optimum (0.71 of it here)
    initial, final = float(linearize(second, v1)[0]), float(linearize(second, values)[0])
    np.testing.assert_allclose([float(status.initial_cost), float(status.final_cost)], [initial, final], rtol=1e-5)
    assert final < 0.9 * initial
