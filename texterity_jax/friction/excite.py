"""Excitation: a short gripper motion that makes the next steps informative about the friction parameters.

A log that only sticks says little about ``mu`` and a grasp that slips one way little about the grasp
ratio, so a fit of such logs returns the prior. Because the step model is differentiable, a motion can be
designed for the fit: the gripper's next ``steps`` increments ``(steps, 3)`` (W, metres and radians, each
bounded by ``max_step``) maximise the D-optimality ``log det I(V)`` of the one-step predictions' Fisher
information ``I = J^T J / noise^2 + I_prior`` with ``J = d(rolled-out object poses) / d(log V)``, at the
prior and at points a factor ``exp(spread)`` either side of it in each parameter (the truth is what the
motion is for, so no single value of it is assumed), combined by a soft minimum so that the motion informs
every plausible truth rather than the prior's best case. Optimised by Adam (``optax``) through
``model.rollout`` from a press along the floor normal, drags and turns both ways and random starts, all in
one jitted program. The motion also keeps the contact loaded (a step without floor force carries no
information), the object within ``max_slip`` of its start in the grasp, and its increments smooth.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from texterity_jax.errors import InputError
from texterity_jax.friction.model import FrictionParams, Mode, rollout
from texterity_jax.geometry import Floor, relative

__all__ = ["Excitation", "excite", "fisher_information"]


class Excitation(NamedTuple):
    """A designed motion and what the model expects of it."""

    gripper: jax.Array
    """``(steps + 1, 3)`` gripper poses in W, from the start pose."""
    information: jax.Array
    """``(D, D)`` Fisher information of ``log V`` (``[log ratio, log mu]``, then ``log(p - 1)`` for a p-norm
    surface) at the prior, prior included."""
    std: jax.Array
    """``(D,)`` the relative std of each parameter the information implies (``sqrt(diag(I^-1))``)."""
    prior_std: jax.Array
    """``(D,)`` the same for the start motion (a press): what the design gained."""


def fisher_information(gripper, o0, c0, theta, hull, floor: Floor, noise, length_scale) -> jax.Array:
    """``(D, D)`` Fisher information of ``theta`` (log parameters) in the rolled-out relative poses.

    Args:
        gripper: ``(T, 3)`` gripper poses in W.
        o0, c0: ``(3,)`` object pose and ``(2,)`` contact point in W at ``gripper[0]``.
        theta: ``(D,)`` log parameters (see ``Excitation.information``).
        hull, floor: the object's hull and the floor.
        noise: std of one scaled residual component (as ``fit.fit_friction``'s).
        length_scale: metres per radian of the residual.
    """

    def poses(th):
        out = rollout(gripper, o0, c0, FrictionParams.from_log(th), hull, floor)
        rel = jax.vmap(relative)(gripper[1:], out.object[1:])
        return (rel * jnp.stack([1.0 / length_scale, 1.0 / length_scale, 1.0])).reshape(-1)

    jac = jax.jacfwd(poses)(theta)
    return jac.T @ jac / noise**2


@jax.jit
def _design(g0, o0, c0, draws, prior_info, hull, floor, bounds, noise, length_scale, max_slip, key, iterations):
    steps = bounds.shape[0]
    n, t = floor.normal(), floor.tangent()
    X0 = relative(g0, o0)
    # Starts: a press, drags along the floor both ways, turns both ways (each with a light press), and
    # random ones. The information about mu is flat until the contact slides (a mode change), so gradient
    # ascent from a press alone never finds a drag; the starts cover each regime.
    trn, rot = bounds[0, 0], bounds[0, 2]
    down = jnp.concatenate([-0.3 * trn * n, jnp.zeros(1)])
    moves = jnp.stack(
        [
            down,
            down + jnp.concatenate([trn * t, jnp.zeros(1)]),
            down - jnp.concatenate([trn * t, jnp.zeros(1)]),
            down + jnp.array([0.0, 0.0, 1.0]) * rot,
            down - jnp.array([0.0, 0.0, 1.0]) * rot,
        ]
    )
    structured = jnp.broadcast_to(jnp.arctanh(jnp.clip(moves / bounds[0], -0.95, 0.95))[:, None], (5, steps, 3))

    def trajectory(z):
        return jnp.concatenate([g0[None], g0 + jnp.cumsum(jnp.tanh(z) * bounds, axis=0)])

    def objective(z):
        traj = trajectory(z)

        def one(theta):
            info = fisher_information(traj, o0, c0, theta, hull, floor, noise, length_scale) + prior_info
            out = rollout(traj, o0, c0, FrictionParams.from_log(theta), hull, floor)
            slip = jax.vmap(relative)(traj, out.object) - X0
            over = jnp.maximum(jnp.abs(slip[:, :2]).max() - max_slip, 0.0) / max_slip
            opened = jnp.mean(out.mode[1:] == Mode.SEPARATE)
            return jnp.linalg.slogdet(info)[1] - 10.0 * over**2 - 10.0 * opened

        # soft minimum over the points: a motion must inform whichever of them is the truth (a drag that
        # slides at the prior's mu may stick at a larger one, and then tells nothing about mu)
        worst = -jax.nn.logsumexp(-jax.vmap(one)(draws))
        jerk = jnp.sum(jnp.diff(jnp.tanh(z), axis=0) ** 2) / steps
        return -worst + jerk

    starts = jnp.concatenate([structured, 0.5 * jax.random.normal(key, (3, steps, 3))], axis=0)
    opt = optax.adam(0.05)

    def run(z):
        """Adam from ``z``, keeping the best motion seen: the objective jumps where modes change, and a
        step across such a jump can lose a drag's information for good."""

        def body(_, carry):
            z, state, best_z, best = carry
            value, grad = jax.value_and_grad(objective)(z)
            better = value < best
            best_z, best = jnp.where(better, z, best_z), jnp.where(better, value, best)
            grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
            update, state = opt.update(grad, state)
            return optax.apply_updates(z, update), state, best_z, best

        z, _, best_z, best = jax.lax.fori_loop(0, iterations, body, (z, opt.init(z), z, jnp.inf))
        last = objective(z)
        return jnp.where(last < best, z, best_z), jnp.minimum(last, best)

    zs, values = jax.vmap(run)(starts)
    best = jnp.argmin(jnp.where(jnp.isfinite(values), values, jnp.inf))
    return trajectory(zs[best]), trajectory(structured[0])


def excite(
    g0,
    o0,
    c0,
    prior: FrictionParams,
    hull,
    floor: Floor | None = None,
    *,
    steps: int = 10,
    max_step: tuple[float, float] = (1e-3, float(np.deg2rad(3.0))),
    max_slip: float = 3e-3,
    noise: float = 3e-4,
    prior_log_std: float = 1.0,
    spread: float = 0.7,
    iterations: int = 150,
    seed: int = 0,
) -> Excitation:
    """Design an excitation motion from the current state (see the module doc).

    Args:
        g0: ``(3,)`` gripper pose in W now.
        o0: ``(3,)`` object pose in W now (an estimate is enough).
        c0: ``(2,)`` contact point in W now, on the floor.
        prior: the parameters around which to design; ``prior.exponent`` set adds the p-norm exponent.
        hull: ``(K, 2)`` object hull in the object frame.
        floor: the floor line (default level at height 0).
        steps: number of gripper steps to design.
        max_step: per-step bound on each translation component (m) and on the rotation (rad).
        max_slip: bound (m) on the predicted in-grasp displacement, so that the object stays held.
        noise: std of one scaled one-step residual component (as ``fit.fit_friction``'s).
        prior_log_std: std of the prior on each log parameter.
        spread: the design must inform the prior and each log parameter ``spread`` above and below it (a
            factor 2 by default: ``2 D + 1`` points combined by a soft minimum).
        iterations: Adam iterations per start (8 starts).
        seed: PRNG seed of the random starts.

    Raises:
        InputError: a non-finite pose, a non-positive bound or parameter, fewer than 2 steps.
    """
    g0, o0, c0 = (jnp.asarray(a, jnp.float32) for a in (g0, o0, c0))
    for name, value, shape in (("g0", g0, (3,)), ("o0", o0, (3,)), ("c0", c0, (2,))):
        if value.shape != shape or not bool(jnp.all(jnp.isfinite(value))):
            raise InputError(f"excite: {name} must be a finite array of shape {shape}, got shape {value.shape}")
    if steps < 2:
        raise InputError(f"excite: steps must be >= 2, got {steps}")
    if not (min(max_step) > 0 and max_slip > 0 and noise > 0 and prior_log_std > 0 and spread >= 0):
        raise InputError("excite: max_step, max_slip, noise and prior_log_std must be positive, spread >= 0")
    floor = Floor() if floor is None else floor
    hull = jnp.asarray(hull, jnp.float32)
    theta = prior.to_log().astype(jnp.float32)
    if not bool(jnp.all(jnp.isfinite(theta))):
        raise InputError(f"excite: prior must have positive finite ratio and mu and an exponent above 1, got {prior}")
    offsets = spread * jnp.eye(theta.shape[0])
    samples = jnp.concatenate([theta[None], theta + offsets, theta - offsets])
    prior_info = jnp.eye(theta.shape[0]) / prior_log_std**2
    length_scale = 0.5 * jnp.max(jnp.linalg.norm(hull[:, None] - hull[None], axis=-1))
    bounds = jnp.broadcast_to(jnp.asarray([max_step[0], max_step[0], max_step[1]], jnp.float32), (steps, 3))
    gripper, pressed = _design(
        g0,
        o0,
        c0,
        samples,
        prior_info,
        hull,
        floor,
        bounds,
        noise,
        length_scale,
        max_slip,
        jax.random.PRNGKey(seed),
        iterations,
    )

    def report(traj):
        info = fisher_information(traj, o0, c0, theta, hull, floor, noise, length_scale) + prior_info
        return info, jnp.sqrt(jnp.diag(jnp.linalg.inv(info)))

    information, std = report(gripper)
    return Excitation(gripper=gripper, information=information, std=std, prior_std=report(pressed)[1])
