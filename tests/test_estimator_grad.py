"""Gradients of the sliding-window estimator (``EstimatorController.step`` over a log) with respect to its
parameters, against float64 central finite differences and the unrolled backward pass: three steps (window
filling) and seven (three slides, the marginal prior's gradient).

The log slides on the floor throughout (seed 2 of ``synthetic_data``): every step's friction mode is clear of
its boundaries, so the estimate is a smooth function of the parameters. Where a step sits on a mode boundary
(a contact that barely loads, stick against separate), the window's cost has a kink at the optimum; the
implicit gradient is then the active mode's one-sided derivative and central differences straddle both
(``test_mode_boundary_gradients_are_finite`` runs such a log: its gradients stay finite)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import HULL, PRIOR, TRUTH, noisy_measurements, tactile_measurement

from texterity_jax import friction as fr
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal
from texterity_jax.estimation.solver import LMConfig, Status
from texterity_jax.geometry import Floor

STEPS = 7
"""Past the fourth step the window (4 past slots) is full: three slides carry the marginal prior's gradient."""
SLIDING, BOUNDARY = 2, 0
"""Seeds of ``synthetic_data``: a log sliding throughout, and one alternating stick and separate."""


def _log(steps: int, seed: int = SLIDING):
    data, truth = fr.synthetic_data(seed, TRUTH, HULL, 1, steps)
    g_measured, X_map = noisy_measurements(np.random.default_rng(1), data.gripper[0], truth.object[0])
    return g_measured, X_map, np.asarray(truth.object[0])


def _run(params, ctrl: EstimatorController, g_measured, X_map):
    """Per-step estimates of the log with the estimator's ``sigma_tac``, ``sigma_gp`` and friction prior
    ``v_prior`` replaced by ``params``."""
    config = dataclasses.replace(ctrl.config, sigma_tac=params["sigma_tac"], sigma_gp=params["sigma_gp"])
    ctrl = dataclasses.replace(ctrl, config=config, v_prior=params["v_prior"])

    def body(s, xs):
        g, X = xs
        s, est = ctrl.step(s, g, tactile_measurement(X), Goal.create(), plan=False)
        return s, (est.object, est.params.ratio, est.status.status)

    dtype = jnp.result_type(float)  # float64 inside enable_x64: the empty state's float32 leaves follow it
    empty = jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, ctrl.empty_state())
    return jax.lax.scan(body, empty, (g_measured, X_map))[1]


@pytest.mark.slow
@pytest.mark.parametrize("steps", [3, STEPS])
def test_step_gradients_match_finite_differences(steps):
    with jax.enable_x64(True):
        g_measured, X_map, truth = _log(steps)
        lm = LMConfig(max_iterations=200, cost_rtol=1e-14, grad_tol=1e-6, step_tol=1e-11)
        ctrl = EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=4, future=2, lm=lm))
        params = {
            "sigma_tac": jnp.asarray(ctrl.config.sigma_tac, jnp.float64),
            "sigma_gp": jnp.asarray(ctrl.config.sigma_gp, jnp.float64),
            "v_prior": jnp.asarray(ctrl.v_prior, jnp.float64),
        }
        weights = jnp.asarray(np.random.default_rng(2).normal(size=(steps, 3)))

        def loss_of(params, ctrl):
            objects, ratio, _ = _run(params, ctrl, g_measured, X_map)
            return jnp.sum(weights * (objects - truth) * jnp.array([1e3, 1e3, 10.0])) + 1e-3 * jnp.sum(ratio)

        loss = jax.jit(lambda p: loss_of(p, ctrl))

        statuses = jax.jit(lambda p: _run(p, ctrl, g_measured, X_map)[2])(params)
        assert np.all(np.asarray(statuses) == Status.CONVERGED)
        grad = jax.jit(jax.grad(loss))(params)
        unrolled = dataclasses.replace(ctrl.config, lm=dataclasses.replace(lm, max_iterations=300, backward="unrolled"))
        unrolled_ctrl = dataclasses.replace(ctrl, config=unrolled)
        grad_unrolled = jax.jit(jax.grad(lambda p: loss_of(p, unrolled_ctrl)))(params)
        rng = np.random.default_rng(3)
        for name in params:
            direction = jnp.asarray(rng.normal(size=params[name].shape)) * jnp.abs(params[name]).mean()
            h = 1e-5
            fd = (
                loss({**params, name: params[name] + h * direction})
                - loss({**params, name: params[name] - h * direction})
            ) / (2 * h)
            ad = jnp.vdot(grad[name], direction)
            assert abs(ad - fd) <= 1e-4 * abs(fd) + 1e-9, (name, float(ad), float(fd))
            np.testing.assert_allclose(grad_unrolled[name], grad[name], rtol=1e-4, atol=1e-9 * abs(float(fd)))


@pytest.mark.slow
def test_mode_boundary_gradients_are_finite():
    """On a log whose contact alternates between sticking and separating, the gradient is the active modes'
    (finite, not zeroed: every solve converges)."""
    with jax.enable_x64(True):
        g_measured, X_map, truth = _log(8, BOUNDARY)
        lm = LMConfig(max_iterations=200, cost_rtol=1e-14, grad_tol=1e-6, step_tol=1e-11)
        ctrl = EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=4, future=2, lm=lm))
        params = {
            name: jnp.asarray(value, jnp.float64)
            for name, value in (
                ("sigma_tac", ctrl.config.sigma_tac),
                ("sigma_gp", ctrl.config.sigma_gp),
                ("v_prior", ctrl.v_prior),
            )
        }
        objects = lambda p: _run(p, ctrl, g_measured, X_map)[0]  # noqa: E731
        grad = jax.jit(jax.grad(lambda p: jnp.sum((objects(p) - truth) ** 2)))(params)
        assert all(np.all(np.isfinite(g)) and np.any(g != 0) for g in jax.tree.leaves(grad))
