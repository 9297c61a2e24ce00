"""The library inside your own jitted JAX code: jit + vmap + grad through the friction model.

A user's function rolls the friction model out for a batch of gripper trajectories under different
parameters (vmap), scores the final object orientation against a target, and differentiates that score
with respect to the parameters (grad), all under one ``jax.jit``. The gradient is checked against central
finite differences.

    python examples/jax_pipeline.py
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.friction import FrictionParams, rollout, synthetic_data
from texterity_jax.geometry import Floor, wrap_angle
from texterity_jax.objects import ObjectModel


def main(fast: bool = True) -> dict:
    """Return the analytic and finite-difference gradients of the user's loss (they must agree)."""
    hull = ObjectModel.builtin("allen_key").hull
    floor = Floor()
    data, truth = synthetic_data(1, FrictionParams(ratio=80.0, mu=0.5), hull, n_logs=4, n_steps=30)
    g, o0, c0 = data.gripper, truth.object[:, 0], truth.contact[:, 0]
    target = truth.object[:, -1, 2] + 0.05  # the user wants each object turned a little further

    @jax.jit
    def loss(log_params: jax.Array) -> jax.Array:
        params = FrictionParams.from_log(log_params)

        def one(g_b, o_b, c_b, target_b):
            final = rollout(g_b, o_b, c_b, params, hull, floor).object[-1]
            return wrap_angle(final[2] - target_b) ** 2

        return jnp.mean(jax.vmap(one)(g, o0, c0, target))

    theta = jnp.log(jnp.array([80.0, 0.5]))
    grad = np.asarray(jax.jit(jax.grad(loss))(theta))
    h = 1e-3
    fd = np.array([(loss(theta.at[i].add(h)) - loss(theta.at[i].add(-h))) / (2 * h) for i in range(2)])
    print(f"loss {float(loss(theta)):.5f}; grad (log ratio, log mu) {grad}; finite differences {fd}")
    return {"grad": grad, "finite_difference": fd}


if __name__ == "__main__":
    main()
