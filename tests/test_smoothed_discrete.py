"""The smoothed discrete stage (``discrete.smoothed``): sum-product marginals against a dense float64 NumPy
forward-backward, its MAP limit against Viterbi, gradients against central finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
from test_discrete import (
    DEFAULT,
    SMALL,
    dense_log_transitions,
    heights_np,
    log_normal_np,
    make_model,
    random_log,
    unaries_np,
)

from texterity_jax.discrete import decode, smoothed

STEPS = 7


def _forward_backward_np(neighbors, poses, evidence, gripper_poses, config=DEFAULT):
    """Textbook float64 sum-product with dense ``S x S`` tables: ``(T, S)`` marginals and the log-evidence."""
    h = heights_np(poses, gripper_poses)
    e = unaries_np(evidence, h, config)
    trans = [dense_log_transitions(neighbors, h[t - 1], h[t], config.height_sigma) for t in range(1, len(e))]
    alpha = [log_normal_np(h[0], config.prior_sigma) + e[0]]
    for t in range(1, len(e)):
        alpha.append(np.logaddexp.reduce(alpha[-1][:, None] + trans[t - 1], axis=0) + e[t])
    beta = [np.zeros(len(poses))]
    for t in range(len(e) - 1, 0, -1):
        beta.insert(0, np.logaddexp.reduce(trans[t - 1] + (e[t] + beta[0])[None, :], axis=1))
    joint = np.array(alpha) + np.array(beta)
    return np.exp(joint - np.logaddexp.reduce(joint, axis=1, keepdims=True)), np.logaddexp.reduce(alpha[-1])


def test_sum_product_marginals_match_dense_reference():
    model, neighbors = make_model(**SMALL, dense_stencil=False)
    evidence, gripper = random_log(model.num_cells, STEPS, seed=3)
    result = smoothed(model, evidence, gripper)
    marginals, log_z = _forward_backward_np(neighbors, np.asarray(model.poses), evidence, gripper)
    np.testing.assert_allclose(result.marginals, marginals, atol=2e-5)
    np.testing.assert_allclose(result.log_partition, log_z, rtol=1e-5)
    np.testing.assert_allclose(result.marginals.sum(axis=1), 1.0, atol=1e-5)


def test_small_temperature_is_viterbi():
    model, _ = make_model(**SMALL)
    valid = jnp.asarray(np.arange(STEPS + 2) < STEPS)  # two padding steps at the end
    for seed in range(3):
        evidence, gripper = random_log(model.num_cells, STEPS + 2, seed=seed)
        exact = decode(model, evidence, gripper, valid)
        limit = smoothed(model, evidence, gripper, valid, temperature=1e-3)
        np.testing.assert_array_equal(np.argmax(limit.marginals[:STEPS], axis=1), exact.path[:STEPS])
        np.testing.assert_allclose(limit.log_partition, exact.score, rtol=1e-4)
        np.testing.assert_array_equal(limit.marginals[STEPS:], 0.0)


def test_gradients_match_finite_differences():
    """Of a loss on the expected poses and the log-evidence, with respect to the evidence, the transition's
    and the environment's sigmas, and the temperature (float64)."""
    with jax.enable_x64(True):
        model, _ = make_model(**SMALL, dense_stencil=False)
        model = jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, model)
        evidence, gripper = random_log(model.num_cells, STEPS, seed=5)
        evidence, gripper = evidence.astype(jnp.float64), gripper.astype(jnp.float64)
        weights = jnp.asarray(np.random.default_rng(0).normal(size=(STEPS, 3)))

        def loss(theta):
            config = jdc.replace(
                model.config,
                height_sigma=theta["height_sigma"],
                prior_sigma=theta["prior_sigma"],
                contact_sigma=theta["contact_sigma"],
            )
            out = smoothed(jdc.replace(model, config=config), theta["evidence"], gripper, temperature=theta["tau"])
            return jnp.sum(weights * out.expected * jnp.array([100.0, 100.0, 1.0])) + 0.1 * out.log_partition

        theta = {
            "evidence": evidence,
            "height_sigma": jnp.float64(0.003),
            "prior_sigma": jnp.float64(0.005),
            "contact_sigma": jnp.float64(0.004),
            "tau": jnp.float64(0.7),
        }
        grad = jax.grad(loss)(theta)
        rng = np.random.default_rng(1)
        for name, value in theta.items():
            direction = jnp.asarray(rng.normal(size=np.shape(value))) * jnp.abs(value).mean()
            h = 1e-6
            fd = (loss({**theta, name: value + h * direction}) - loss({**theta, name: value - h * direction})) / (2 * h)
            ad = jnp.vdot(grad[name], direction)
            assert abs(ad - fd) <= 1e-5 * abs(fd) + 1e-10, (name, float(ad), float(fd))
