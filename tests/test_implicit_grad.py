"""Gradients through the Levenberg-Marquardt solve (``estimation.solver``): the implicit backward pass against
float64 central finite differences and against the unrolled one, on random windows of SE(2) and Euclidean
variables with noisy (non-zero residual) data, a Cauchy-robust group, per-row switches and a dense prior.

Everything runs inside ``jax.enable_x64(True)``: float32 finite differences of a solve are rounding."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax.errors import InputError
from texterity_jax.estimation import factors
from texterity_jax.estimation.solver import (
    DensePrior,
    FactorGroup,
    LMConfig,
    Problem,
    Status,
    Values,
    solve,
    solve_and_linearize,
)

N = 5
TIGHT = LMConfig(max_iterations=100, cost_rtol=1e-15, grad_tol=1e-12, step_tol=1e-13)
"""Stops on the gradient tolerance: the solution is a stationary point to float64 rounding."""


def _window(seed: int):
    """``(theta, init)``: the differentiable inputs of a random window and its start."""
    rng = np.random.default_rng(seed)
    g = np.cumsum(rng.normal(0.0, [0.01, 0.01, 0.05], (N, 3)), axis=0)
    X = np.array([0.01, -0.02, 0.3]) + rng.normal(0.0, [0.003, 0.003, 0.05], (N, 3))
    steps = rng.normal(0.0, [0.004, 0.004, 0.04], (N - 1, 3))
    theta = {
        "g_measured": jnp.asarray(g + rng.normal(0.0, [1e-3, 1e-3, 1e-2], (N, 3))),
        "X_map": jnp.asarray(X),
        "steps": jnp.asarray(steps),
        "v_prior": jnp.asarray(rng.normal(0.0, 0.3, (1, 2))),
        "sigma_gp": jnp.asarray([1e-3, 1.5e-3, 2e-2]),
        "sigma_tac": jnp.asarray([3e-3, 2e-3, 0.05]),
        "sigma_step": jnp.asarray([2e-3, 2e-3, 0.03]),
        "sqrt_info": jnp.asarray(np.triu(rng.normal(0.0, 30.0, (5, 5))) + 100.0 * np.eye(5)),
    }
    o = np.asarray(jax.vmap(_compose)(jnp.asarray(g), jnp.asarray(X)))
    init = Values.create(
        se2={"g": g + rng.normal(0.0, 2e-3, g.shape), "o": np.asarray(o) + rng.normal(0.0, 2e-3, o.shape)},
        euclidean={"v": rng.normal(0.0, 0.1, (1, 2))},
    )
    return theta, init


def _compose(a, b):
    c, s = jnp.cos(a[2]), jnp.sin(a[2])
    return jnp.stack([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def _problem(theta, init: Values) -> Problem:
    idx = jnp.arange(N)
    prior = DensePrior.create(init, (("g", 0), ("v", 0)), theta["sqrt_info"])
    prior = prior.__class__(
        mean=(theta["g_measured"][0], theta["v_prior"][0]),
        sqrt_info=prior.sqrt_info,
        offset=prior.offset,
        slots=prior.slots,
        kinds=prior.kinds,
    )
    active = jnp.ones((N, 3)).at[2, 1].set(0.0)  # one row switched off
    return Problem(
        (
            FactorGroup.create(factors.gripper_prior, [("g", idx)], (theta["g_measured"],), theta["sigma_gp"]),
            FactorGroup.create(
                factors.tactile,
                [("g", idx), ("o", idx)],
                (theta["X_map"],),
                theta["sigma_tac"],
                loss="cauchy",
                loss_scale=2.0,
            ),
            FactorGroup.create(
                factors.tactile,
                [("o", idx[:-1]), ("o", idx[1:])],
                (theta["steps"],),
                theta["sigma_step"],
            ),
            FactorGroup.create(
                factors.gripper_prior,
                [("o", idx)],
                (jax.vmap(_compose)(theta["g_measured"], theta["X_map"]),),
                10.0 * theta["sigma_tac"],
                active=active,
            ),
            FactorGroup.create(
                factors.physics_prior, [("v", jnp.array([0]))], (theta["v_prior"],), jnp.array([0.5, 0.5])
            ),
            prior.factor(),
        )
    )


def _loss(weights, config: LMConfig):
    def loss(theta, init):
        values, _ = solve(_problem(theta, init), init, config)
        return jnp.dot(weights, values.flat())

    return loss


def _directions(theta, rng):
    return [jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)) * jnp.abs(a).mean(), theta) for _ in range(3)]


def _dot(a, b):
    return sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _central(f, theta, direction, h: float = 1e-6):
    plus = jax.tree.map(lambda a, d: a + h * d, theta, direction)
    minus = jax.tree.map(lambda a, d: a - h * d, theta, direction)
    return (f(plus) - f(minus)) / (2.0 * h)


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_implicit_gradient_matches_finite_differences(seed):
    with jax.enable_x64(True):
        theta, init = _window(seed)
        rng = np.random.default_rng(100 + seed)
        weights = jnp.asarray(rng.normal(size=init.tangent_dim))
        loss = jax.jit(_loss(weights, TIGHT))
        _, status = solve(_problem(theta, init), init, TIGHT)
        assert int(status.status) == Status.CONVERGED
        grad = jax.grad(loss)(theta, init)
        for direction in _directions(theta, rng):
            fd = _central(lambda t: loss(t, init), theta, direction)
            ad = _dot(grad, direction)
            assert abs(ad - fd) <= 1e-4 * abs(fd), (float(ad), float(fd))


@pytest.mark.slow
def test_implicit_gradient_matches_unrolled():
    with jax.enable_x64(True):
        theta, init = _window(3)
        weights = jnp.asarray(np.random.default_rng(7).normal(size=init.tangent_dim))
        implicit = jax.grad(_loss(weights, TIGHT))(theta, init)
        unrolled_config = LMConfig(
            max_iterations=60,
            cost_rtol=1e-15,
            grad_tol=1e-12,
            step_tol=1e-13,
            backward="unrolled",
            unrolled_iterations=60,
        )
        unrolled = jax.grad(_loss(weights, unrolled_config))(theta, init)
        a, b = solve(_problem(theta, init), init, TIGHT)[0], solve(_problem(theta, init), init, unrolled_config)[0]
        np.testing.assert_allclose(a.flat(), b.flat(), atol=1e-12)
        for name in theta:
            np.testing.assert_allclose(
                implicit[name], unrolled[name], rtol=1e-4, atol=1e-6 * np.abs(unrolled[name]).max()
            )


def test_held_entries_and_linearization_carry_gradients():
    """With ``free``, the held values pass their gradient to ``init`` and move the free ones; the returned
    linearisation (the next window's marginal) differentiates in the inputs and through the solution."""
    with jax.enable_x64(True):
        theta, init = _window(4)
        free = np.ones(init.tangent_dim, bool)
        free[init.slot_indices([("g", 2), ("v", 0)])] = False
        rng = np.random.default_rng(9)
        w_x, w_g = jnp.asarray(rng.normal(size=init.tangent_dim)), jnp.asarray(rng.normal(size=init.tangent_dim))

        def loss(theta, init):
            values, status, lin = solve_and_linearize(_problem(theta, init), init, TIGHT, free=jnp.asarray(free))
            return jnp.dot(w_x, values.flat()) + 1e-3 * jnp.dot(w_g, lin.h @ w_g) + lin.cost

        g_theta, g_init = jax.grad(loss, argnums=(0, 1))(theta, init)
        for direction in _directions(theta, rng)[:2]:
            fd = _central(lambda t: loss(t, init), theta, direction)
            assert abs(_dot(g_theta, direction) - fd) <= 1e-4 * abs(fd)
        d_init = jnp.asarray(rng.normal(size=init.tangent_dim)) * 1e-2
        fd = _central(lambda f: loss(theta, init.from_flat(f)), init.flat(), d_init)
        ad = jnp.dot(g_init.flat(), d_init)
        assert abs(ad - fd) <= 1e-4 * abs(fd)
        assert jnp.all(jnp.where(free, g_init.flat(), 0.0) == 0.0)  # free entries do not depend on the start


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_unconverged_solve_has_zero_gradient():
    """The rule: a solve whose status is not CONVERGED is a constant to the implicit backward pass."""
    theta, init = _window(5)
    config = LMConfig(max_iterations=1, cost_rtol=0.0, grad_tol=0.0, step_tol=0.0)
    _, status = solve(_problem(theta, init), init, config)
    assert int(status.status) == Status.MAX_ITERATIONS
    grad = jax.grad(_loss(jnp.ones(init.tangent_dim), config))(theta, init)
    assert all(bool(jnp.all(leaf == 0.0)) for leaf in jax.tree.leaves(grad))
    converged = jax.grad(_loss(jnp.ones(init.tangent_dim), LMConfig()))(theta, init)
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(converged))
    assert any(bool(jnp.any(leaf != 0.0)) for leaf in jax.tree.leaves(converged))


def test_unknown_backward_is_rejected():
    theta, init = _window(0)
    with pytest.raises(InputError, match="LMConfig.backward"):
        solve(_problem(theta, init), init, LMConfig(backward="adjoint"))


def _square_minus(x, target):
    return x * x - target


def test_saddle_has_zero_gradient():
    """The rule: where the Hessian at the returned values is not positive definite the solution is no smooth
    function of the inputs, and the gradient is zero. ``r(x) = x^2 - t`` started at ``x = 0``: the gradient
    ``2 x r`` vanishes (converged at once), the Hessian ``-2 t`` does not, and is negative for ``t > 0``."""

    def estimate(target, start):
        group = FactorGroup.create(_square_minus, [("x", jnp.zeros(1))], [target.reshape(1, 1)], sigma=(1.0,))
        values, status = solve(Problem((group,)), Values.create(euclidean={"x": jnp.full((1, 1), start)}), LMConfig())
        return values["x"][0, 0], status

    _, status = estimate(jnp.asarray(1.0), 0.0)
    assert int(status.status) == Status.CONVERGED and int(status.iterations) == 0
    assert float(jax.grad(lambda t: estimate(t, 0.0)[0])(jnp.asarray(1.0))) == 0.0
    # Started off the saddle, the solve reaches the minimum x = sqrt(t): dx/dt = 1 / (2 sqrt(t)).
    with jax.enable_x64(True):
        assert abs(float(jax.grad(lambda t: estimate(t, 0.5)[0])(jnp.asarray(4.0))) - 0.25) < 1e-6


def test_implicit_gradient_under_vmap():
    """A batch of windows differentiated under ``vmap`` (the CG loop runs until every member stops) gives
    each window's own gradient."""
    windows = [_window(seed) for seed in (0, 1, 2)]
    stack = lambda *trees: jax.tree.map(lambda *a: jnp.stack(a), *trees)  # noqa: E731
    theta, init = stack(*[w[0] for w in windows]), stack(*[w[1] for w in windows])
    grad = jax.grad(_loss(jnp.ones(windows[0][1].tangent_dim), LMConfig()))
    batched = jax.jit(jax.vmap(grad))(theta, init)
    for i, (theta_i, init_i) in enumerate(windows):
        one = jax.jit(grad)(theta_i, init_i)
        for name in one:
            np.testing.assert_allclose(batched[name][i], one[name], rtol=1e-4, atol=1e-6 * np.abs(one[name]).max())
