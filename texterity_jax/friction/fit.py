"""Fit of the friction parameters ``V = (F_max/M_max, mu)`` to logged trajectories by one-step prediction.

Logs (``FrictionData``) are ``(B, T, 3)`` gripper and object poses and ``(B, T, 2)`` contact points in W
(frames as in the package docstring of ``texterity_jax``), metres and radians, with a ``(B, T)`` validity
mask, so that logs of different lengths fit together once padded. The unknown is
``theta = [log ratio, log mu]`` (``(2,)``; logs, so that both stay positive), one Euclidean variable of the
project's Levenberg-Marquardt solver (``texterity_jax.estimation.solver``) with two factor groups: the
one-step predictions (for each counted step ``t -> t+1`` of each log, the pose that ``model.step``
predicts from the logged state at ``t`` against the logged pose at ``t+1``, ``(3,)``) and the prior
(``(2,)``). The estimator runs the same solver, so the fit needs no optimiser of its own. The std comes
from the solver's Gauss-Newton normal equations at the optimum, widened where the objective is flatter
on one side, since ``mu`` on logs that only stick is bounded from one side only.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.estimation.solver import (
    FactorGroup,
    LMConfig,
    Problem,
    Status,
    Values,
    linearize,
    solve_and_linearize,
)
from texterity_jax.friction.model import FrictionParams, step
from texterity_jax.geometry import Floor, between, transform_points

__all__ = ["FrictionData", "FitStatus", "FitResult", "fit_friction", "lift_onto_floor"]


@jdc.pytree_dataclass
class FrictionData:
    """Logged trajectories for fitting, padded to a common length. Build with ``from_arrays``."""

    gripper: jax.Array
    """``(B, T, 3)`` gripper poses in W."""
    object: jax.Array
    """``(B, T, 3)`` object poses in W (estimated or measured)."""
    contact: jax.Array
    """``(B, T, 2)`` contact points in W."""
    valid: jax.Array
    """``(B, T)`` bool; a step ``t -> t+1`` counts when both ends are valid."""
    hull: jax.Array
    """``(K, 2)`` object hull in the object frame."""
    floor: Floor
    """The floor line."""

    @staticmethod
    def from_arrays(
        gripper,
        object,
        contact,
        hull,
        floor: Floor | None = None,
        valid=None,
    ) -> FrictionData:
        """Validate and pack logs. Entries outside ``valid`` may hold anything (NaN padding included);
        they are replaced by zeros so that masked steps cannot put NaN into gradients.

        Args:
            gripper: ``(B, T, 3)`` gripper poses in W.
            object: ``(B, T, 3)`` object poses in W.
            contact: ``(B, T, 2)`` contact points in W.
            hull: ``(K, 2)`` object hull in the object frame, ``K >= 3``.
            floor: the floor line (default: ``Floor()``, y = 0).
            valid: ``(B, T)`` bool mask (default: all valid).

        Raises:
            InputError: a shape, dtype or value problem; the message names the field.
        """
        floor = Floor() if floor is None else floor
        if not isinstance(floor, Floor):
            raise InputError(f"FrictionData.floor: expected a geometry.Floor, got {type(floor).__name__}")
        g = _as_float("gripper", gripper)
        if g.ndim != 3 or g.shape[-1] != 3:
            raise InputError(f"FrictionData.gripper: expected shape (B, T, 3), got {g.shape}")
        b, t = g.shape[:2]
        if t < 2:
            raise InputError(f"FrictionData.gripper: need T >= 2 steps per log, got shape {g.shape}")
        o = _as_float("object", object)
        c = _as_float("contact", contact)
        for name, arr, width in (("object", o, 3), ("contact", c, 2)):
            if arr.shape != (b, t, width):
                raise InputError(
                    f"FrictionData.{name}: expected shape (B, T, {width}) = {(b, t, width)} to match "
                    f"gripper, got {arr.shape}"
                )
        if valid is None:
            mask = np.ones((b, t), dtype=bool)
        else:
            mask = np.asarray(valid)
            if mask.dtype != np.bool_:
                raise InputError(f"FrictionData.valid: expected a bool array, got dtype {mask.dtype}")
            if mask.shape != (b, t):
                raise InputError(f"FrictionData.valid: expected shape (B, T) = {(b, t)}, got {mask.shape}")
        if not np.any(mask[:, :-1] & mask[:, 1:]):
            raise InputError("FrictionData.valid: no two consecutive valid entries, so no step to fit")
        for name, arr in (("gripper", g), ("object", o), ("contact", c)):
            bad = ~np.isfinite(arr).all(axis=-1) & mask
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise InputError(
                    f"FrictionData.{name}: non-finite value at log {i}, step {j} (marked valid); "
                    "mark it invalid or fix the log"
                )
        h = _as_float("hull", hull)
        if h.ndim != 2 or h.shape[1] != 2 or h.shape[0] < 3:
            raise InputError(f"FrictionData.hull: expected shape (K, 2) with K >= 3, got {h.shape}")
        if not np.isfinite(h).all():
            raise InputError("FrictionData.hull: non-finite vertex")

        def pack(arr):
            return jnp.asarray(np.where(mask[..., None], arr, 0.0))

        return FrictionData(
            gripper=pack(g),
            object=pack(o),
            contact=pack(c),
            valid=jnp.asarray(mask),
            hull=jnp.asarray(h),
            floor=floor,
        )


def _as_float(name: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"FrictionData.{name}: expected a numeric array ({exc})") from exc
    return arr


class FitStatus(enum.IntEnum):
    """How ``fit_friction`` ended (stored as ``int32``): the codes of the solver's ``Status``."""

    CONVERGED = Status.CONVERGED.value
    """The solver met a tolerance: a step below ``xtol``, or a zero gradient."""
    MAX_ITERS = Status.MAX_ITERATIONS.value
    """``max_iters`` Levenberg-Marquardt iterations ran without that."""
    FAILED = Status.FAILED.value
    """The objective at the prior was not finite, or no step lowered it however strongly damped; the
    parameters are then those of the last accepted step (the prior when none was)."""


class FitResult(NamedTuple):
    """Result record of ``fit_friction`` (never raises for a bad fit: read ``status``)."""

    params: FrictionParams
    """The fitted parameters (posterior mode)."""
    std: FrictionParams
    """Standard deviation of each parameter in its own units, from the curvature of the objective (data and
    prior) at the optimum: Gauss-Newton (the solver's normal equations), widened along a parameter whose
    objective is flatter on one side (probed at +-2 std; a one-sided bound such as ``mu`` on stick-only
    logs). ``std = value * std_log`` (delta method on the log parametrisation). It assumes residuals of std
    ``noise``."""
    identified: FrictionParams
    """Bool leaves: ``std / value < identified_rel_std``. A parameter the data do not inform keeps about
    ``prior_log_std`` relative spread (1 by default), far above the threshold."""
    loss_history: jax.Array
    """``(2,)`` objective at the prior (the start) and at the fitted parameters (the solver records no
    per-iteration costs)."""
    status: jax.Array
    """``()`` int32 ``FitStatus``."""
    iterations: jax.Array
    """``()`` int32 Levenberg-Marquardt iterations run, accepted and rejected (one evaluation of residuals and
    Jacobians each; the evaluation at the prior and the four probes for ``std`` come on top)."""
    residual_rms: jax.Array
    """``()`` RMS of the scaled residual components over the counted steps at the optimum (compare with
    ``noise``)."""
    steps: jax.Array
    """``()`` int32 steps counted: valid, and not on a face (``face_tol``)."""


def _on_face(obj: jax.Array, hull: jax.Array, floor: Floor, face_tol, face_len) -> jax.Array:
    """``(B, T)`` bool: the object pose lies on a face, i.e. a hull vertex at least ``face_len`` from the
    lowest one is within ``face_tol`` of its height above the floor."""
    pts = transform_points(obj[..., None, :], hull)  # (B, T, K, 2)
    height = floor.signed_distance(pts)
    low = jnp.take_along_axis(pts, jnp.argmin(height, axis=-1)[..., None, None], axis=-2)
    far = jnp.sum((pts - low) ** 2, axis=-1) > face_len**2
    near = height - jnp.min(height, axis=-1, keepdims=True) < face_tol
    return jnp.any(far & near, axis=-1)


def _prediction(theta, g_prev, o_prev, c_prev, g_next, o_next, hull, floor) -> jax.Array:
    """One-step-prediction residual ``(3,)``: ``log(o_pred^-1 o_next)`` (jaxlie order ``[vx, vy, omega]``),
    ``o_pred = step(g_prev, o_prev, c_prev, g_next, V(theta)).o_next`` from the contact lifted onto the floor
    (:func:`lift_onto_floor`); ``floor`` is ``[height, normal_angle]``."""
    floor = Floor(height=floor[0], normal_angle=floor[1])
    pred = step(g_prev, o_prev, lift_onto_floor(c_prev, floor), g_next, FrictionParams.from_log(theta), hull, floor)
    return between(pred.o_next, o_next)


def lift_onto_floor(contact: jax.Array, floor: Floor) -> jax.Array:
    """``(..., 2)`` contact points in W, those below the floor moved onto it along its normal.

    A logged contact below the floor is a compliant floor's penetration (in MuJoCo a loaded contact sinks by
    a fraction of a millimetre), not a gap the next step should close; one-step predictions of logs start
    from the lifted contact."""
    return contact - jnp.minimum(floor.signed_distance(contact), 0.0)[..., None] * floor.normal()


def _prior(theta, mean) -> jax.Array:
    """Prior residual ``(D,)``: ``theta - mean`` (log parameters)."""
    return theta - mean


def _problem(theta_prior, data: FrictionData, counted, noise, prior_log_std, length_scale) -> Problem:
    """The fit as a solver problem over the one-element variable group ``"theta"`` ``(1, 2)``: the
    ``B (T-1)`` prediction residuals (``active`` = ``counted``), sigma ``noise * [length_scale,
    length_scale, 1]``, and the prior, sigma ``prior_log_std``."""
    b, t = data.valid.shape
    m = b * (t - 1)

    def steps(x, start):
        return x[:, start : start + t - 1].reshape(m, x.shape[-1])

    dtype = data.object.dtype
    floor = jnp.stack([jnp.asarray(data.floor.height, dtype), jnp.asarray(data.floor.normal_angle, dtype)])
    prediction = FactorGroup.create(
        _prediction,
        [("theta", jnp.zeros(m, jnp.int32))],
        data=(
            steps(data.gripper, 0),
            steps(data.object, 0),
            steps(data.contact, 0),
            steps(data.gripper, 1),
            steps(data.object, 1),
            jnp.broadcast_to(data.hull, (m, *data.hull.shape)),
            jnp.broadcast_to(floor, (m, 2)),
        ),
        sigma=noise * jnp.stack([length_scale, length_scale, jnp.ones_like(length_scale)]),
        active=counted.reshape(m),
    )
    prior = FactorGroup.create(
        _prior,
        [("theta", jnp.zeros(1, jnp.int32))],
        data=(theta_prior[None],),
        sigma=jnp.full(theta_prior.shape[-1], prior_log_std),
    )
    return Problem((prediction, prior))


def _probe_offsets(hess: jax.Array) -> jax.Array:
    """``(2 D, D)``: ``+2 std_j e_j`` then ``-2 std_j e_j`` with the Gauss-Newton std of ``hess``."""
    steps = 2.0 * jnp.sqrt(jnp.diag(jnp.linalg.inv(hess)))
    return jnp.concatenate([jnp.diag(steps), -jnp.diag(steps)])


def _one_sided_std(hess: jax.Array, rise: jax.Array) -> jax.Array:
    """``(D,)`` std of the log-parameters: Gauss-Newton, widened where the objective is flatter on one side.

    A parameter the data bound from one side only (``mu`` on logs that only stick, fitted from a prior
    below the truth, ends on the edge ``mu = max |beta|``) has a steep Gauss-Newton curvature from the
    bounding side and none from the other. With ``rise`` the objective's rise at ``+-2`` Gauss-Newton std
    along each axis, where the flatter side's secant curvature is below ``H_jj`` the std grows by
    ``sqrt(H_jj / secant)``; for a quadratic objective nothing changes.
    """
    std_gn = jnp.sqrt(jnp.diag(jnp.linalg.inv(hess)))
    d = hess.shape[0]
    secant = 2.0 * jnp.minimum(rise[:d], rise[d:]) / (2.0 * std_gn) ** 2
    flatter = jnp.diag(hess) / jnp.maximum(secant, jnp.finfo(secant.dtype).tiny)
    return std_gn * jnp.sqrt(jnp.maximum(flatter, 1.0))


@jax.jit
def _fit(theta_prior, data, counted, noise, prior_log_std, length_scale, xtol, rel_std, max_iters) -> FitResult:
    """Levenberg-Marquardt from the prior (``solve_and_linearize``), then four probes of the objective
    around the optimum for ``_one_sided_std``; every argument traced, so tolerances and ``max_iters`` do
    not recompile."""
    problem = _problem(theta_prior, data, counted, noise, prior_log_std, length_scale)
    values = Values.create(euclidean={"theta": theta_prior[None]})
    dtype = values["theta"].dtype
    # cost_rtol = 0: in float32 a tiny relative cost decrease ends noisy fits short of the optimum, so the
    # step tolerance ends the solve.
    config = LMConfig(max_iterations=max_iters, step_tol=xtol, cost_rtol=0.0)
    # The data factors alone in the returned linearisation: their cost is the residual RMS without cancellation.
    select = (jnp.ones(problem.factors[0].num_factors, dtype), jnp.zeros(1, dtype))
    solved, status, lin = solve_and_linearize(problem, values, config, select)
    theta = solved["theta"][0]
    hess = lin.h + jnp.eye(theta.shape[0], dtype=dtype) / prior_log_std**2  # the prior's (linear) factor added back

    def cost(probe):
        return linearize(problem, solved.set(theta=probe[None]))[0]

    rise = jax.vmap(cost)(theta + _probe_offsets(hess)) - status.final_cost
    std_log = _one_sided_std(hess, rise)
    params = FrictionParams.from_log(theta)
    value = jnp.exp(theta)
    std = FrictionParams(ratio=value[0] * std_log[0], mu=value[1] * std_log[1])
    if params.exponent is not None:  # p - 1 = exp(theta_2)
        std = FrictionParams(ratio=std.ratio, mu=std.mu, exponent=value[2] * std_log[2])
    identified = jax.tree.map(lambda sd, v: sd / v < rel_std, std, params)
    return FitResult(
        params=params,
        std=std,
        identified=identified,
        loss_history=jnp.stack([status.initial_cost, status.final_cost]),
        status=status.status.astype(jnp.int32),  # FitStatus has the solver's Status codes
        iterations=status.iterations.astype(jnp.int32),
        residual_rms=jnp.sqrt(2.0 * noise**2 * lin.cost / (3 * jnp.sum(counted))),
        steps=jnp.sum(counted).astype(jnp.int32),
    )


@jax.jit
def _fit_per_log(theta_prior, data, counted, *settings) -> FitResult:
    """:func:`_fit` of each log on its own, vmapped over the logs: every leaf gets a leading ``(B,)``."""

    def one(gripper, obj, contact, valid, counted_one):
        single = FrictionData(gripper[None], obj[None], contact[None], valid[None], data.hull, data.floor)
        return _fit(theta_prior, single, counted_one[None], *settings)

    return jax.vmap(one)(data.gripper, data.object, data.contact, data.valid, counted)


def fit_friction(
    data: FrictionData,
    prior: FrictionParams,
    *,
    per_log: bool = False,
    pooled_log_std: float | None = None,
    prior_log_std: float = 1.0,
    noise: float = 0.02,
    length_scale: float | None = None,
    max_iters: int = 100,
    xtol: float = 1e-5,
    identified_rel_std: float = 0.1,
    face_tol: float | None = 2e-3,
    face_len: float = 3e-3,
) -> FitResult:
    """Fit ``V = (F_max/M_max, mu)`` (and the limit surface's exponent) to logged trajectories by one-step
    prediction, pooled over the logs or per log.

    Objective (a negative log-posterior in ``theta = [log ratio, log mu]``, so both stay positive; with
    ``prior.exponent`` set, the p-norm surface and ``theta = [log ratio, log mu, log(p - 1)]``)::

        0.5 * sum_counted |r_bt / noise|^2 + 0.5 * |(theta - theta_prior) / prior_log_std|^2,
        r_bt = log(step(g_bt, o_bt, c_bt, g_b,t+1).o_next^-1 o_b,t+1)  with [vx, vy] / length_scale.

    Dividing translation by ``length_scale`` (default ``l_obj / 2`` from the hull, as in the paper's
    normalised error ``e_rot + e_trn / (l_obj / 2)``) makes a rotation error of one radian and a
    displacement of half the object weigh the same. It is minimised by the project's Levenberg-Marquardt
    solver (``estimation.solver``, forward-mode Jacobians, Nielsen damping) started at the prior; the
    residuals are only piecewise smooth in ``theta`` where modes switch, and the damping's accept/reject
    rule copes with that (the same optimum from priors 20x off the truth, without a gradient warm-up).
    Then ``2 D`` probes of the objective give the std (see ``FitResult.std``); all in one jitted program.
    This function validates its arguments on the host and is not itself jittable.

    ``per_log=True`` fits each log's own parameters in one vmapped solve (the grasp and the floor may
    differ from log to log); every ``FitResult`` leaf then has a leading ``(B,)``. With ``pooled_log_std``
    the per-log fits are pooled under a shared prior: first one fit of all logs together, then each log
    from that fit with prior std ``pooled_log_std`` (an empirical-Bayes prior; a log that does not inform
    a parameter keeps the pooled value instead of the library's prior).

    ``identified`` uses ``std / value < identified_rel_std`` (default 0.1: the data pin the value to 10 %
    at one std); with the default weak prior a parameter the data do not inform reports about 100 %.

    Args:
        data: the logs (``FrictionData.from_arrays``).
        prior: prior parameters (also the start point); ``prior.exponent`` chooses the surface.
        per_log: fit each log on its own (vmapped) instead of one set for all.
        pooled_log_std: with ``per_log``, centre the per-log priors on the pooled fit with this std.
        prior_log_std: prior std of each log-parameter (1.0: weak, a factor e).
        noise: std of one scaled residual component (radians, or length_scale units), e.g. 0.02 for about
            1 deg / 0.4 mm on a 4 cm object; it weighs the data against the prior and scales ``std``.
        length_scale: metres per radian in the residual (default ``l_obj / 2``).
        max_iters: Levenberg-Marquardt iteration limit (``LMConfig.max_iterations``).
        xtol: step tolerance (``LMConfig.step_tol``): converged once a step changes no log-parameter by more
            than ``xtol * (max |theta| + xtol)``.
        identified_rel_std: a parameter is ``identified`` when ``std / value`` is below this.
        face_tol, face_len: leave out steps where the logged object lies on a face at either end (a hull
            vertex at least ``face_len`` (m) from the lowest one within ``face_tol`` (m) of its height);
            ``None`` counts every valid step. There the point contact holds only through the geometric
            projection of ``StepResult.switched``, not through friction, and pose noise there biases the
            fitted ratio (``benchmarks/README.md``).

    Raises:
        InputError: a non-positive or non-finite prior, an exponent not above 1, or no step left to count.

    Returns:
        ``FitResult``.
    """
    for name in ("ratio", "mu"):
        value = np.asarray(getattr(prior, name))
        if not (np.all(np.isfinite(value)) and np.all(value > 0)):
            raise InputError(f"fit_friction: prior.{name} must be positive and finite, got {value}")
    if prior.exponent is not None and not (np.isfinite(prior.exponent) and prior.exponent > 1):
        raise InputError(f"fit_friction: prior.exponent must be a finite number above 1, got {prior.exponent}")
    if pooled_log_std is not None and not (per_log and np.isfinite(pooled_log_std) and pooled_log_std > 0):
        raise InputError("fit_friction: pooled_log_std needs per_log=True and a positive finite value")
    if length_scale is None:
        hull = data.hull
        length_scale = 0.5 * jnp.max(jnp.linalg.norm(hull[:, None] - hull[None], axis=-1))
    counted = data.valid[:, :-1] & data.valid[:, 1:]
    if face_tol is not None:
        face = _on_face(data.object, data.hull, data.floor, face_tol, face_len)
        counted = counted & ~face[:, :-1] & ~face[:, 1:]
    if not bool(jnp.any(counted)):
        raise InputError(
            "fit_friction: no valid step off a face is left to fit; check data.valid or pass face_tol=None"
        )
    dtype = data.object.dtype
    theta_prior = prior.to_log()
    settings = (
        jnp.asarray(noise, dtype),
        jnp.asarray(prior_log_std, dtype),
        jnp.asarray(length_scale, dtype),
        jnp.asarray(xtol, dtype),
        jnp.asarray(identified_rel_std, dtype),
        jnp.asarray(max_iters, jnp.int32),
    )
    theta_prior = theta_prior.astype(dtype)
    if not per_log:
        return _fit(theta_prior, data, counted, *settings)
    if pooled_log_std is not None:
        pooled = _fit(theta_prior, data, counted, *settings)
        theta_prior = pooled.params.to_log()
        settings = (settings[0], jnp.asarray(pooled_log_std, dtype), *settings[2:])
    return _fit_per_log(theta_prior, data, counted, *settings)
