"""The same least-squares problem in GTSAM: a :class:`~texterity_jax.estimation.solver.Problem` as a factor graph whose
every factor is a ``gtsam.CustomFactor`` evaluated by its JAX residual function.

For cross-checking the JAX solver against GTSAM's optimisers (tests, benchmarks) and for users who want
GTSAM's tools (iSAM2, fixed-lag smoothers, marginals) on the library's factors. GTSAM is an optional
dependency (``pip install gtsam``), imported here only.

Variable mapping. An SE(2) group element ``[x, y, theta]`` is a ``gtsam.Pose2``; a Euclidean element is a
GTSAM vector. Tangent conventions agree: GTSAM's ``Pose2.retract(v)`` is ``x * Expmap(v)`` with ``v =
[vx, vy, omega]`` (checked in the tests for the installed wheel), the solver's SE(2) update is ``x *
jaxlie.SE2.exp(delta)`` with ``delta = [vx, vy, omega]``: the same right perturbation, in the same order.
A vector is updated by ``x + delta`` in both. The Jacobians handed to GTSAM are derivatives of the
residual along that retraction at ``delta = 0``, computed with ``jax.jacfwd`` through the first-order
retraction ``(t + R(theta) [vx, vy], theta + omega)``, which has the same derivative at zero as ``x *
Exp(delta)`` (the solver linearises the same way).

Factor mapping. Instance ``m`` of a :class:`~texterity_jax.estimation.solver.FactorGroup` becomes one
``CustomFactor`` on the keys of its variables, with ``noiseModel.Diagonal.Sigmas(sigma[m])``, wrapped in
``noiseModel.Robust`` with GTSAM's ``Huber`` / ``Cauchy`` m-estimator of threshold ``loss_scale`` where the
group has a robust loss; the costs are then identical (the solver uses GTSAM's cost convention).
Instances with ``active == 0`` are left out, and of a group with per-row ``active`` (a stacked residual)
each instance's factor holds only its active rows; fractional ``active`` weights have no GTSAM counterpart
and raise. Errors and Jacobians are returned to GTSAM as float64 NumPy arrays: enable JAX's float64 mode
(``jax.enable_x64``) around graph construction *and* optimisation, or GTSAM optimises float32 residuals.

Each GTSAM linearisation of a factor calls back into Python and into one jitted JAX function per factor
group (compiled once per group structure and dtype), so GTSAM's time on these graphs is mostly the
callbacks, not its solver (``benchmarks/README.md``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.estimation.solver import SE2, FactorGroup, Problem, Slot, Values

__all__ = ["GtsamProblem", "keys_for", "to_gtsam_values", "from_gtsam_values", "custom_factors", "to_gtsam"]


def _gtsam():
    try:
        import gtsam
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("texterity_jax.estimation.gtsam_bridge needs GTSAM: pip install gtsam") from exc
    return gtsam


def keys_for(values: Values) -> dict[Slot, int]:
    """``(group, index) -> GTSAM key`` for every variable: consecutive integers in tangent order."""
    keys, next_key = {}, 0
    for name, _ in values.kinds:
        for i in range(values[name].shape[0]):
            keys[(name, i)] = next_key
            next_key += 1
    return keys


def to_gtsam_values(values: Values, keys: dict[Slot, int], slots: Iterable[Slot] | None = None):
    """``gtsam.Values`` holding ``slots`` (default all) of ``values``: ``Pose2`` for SE(2), vectors otherwise."""
    gtsam = _gtsam()
    out = gtsam.Values()
    for name, i in keys if slots is None else slots:
        x = np.asarray(values[name][i], np.float64)
        out.insert(keys[(name, i)], gtsam.Pose2(*x) if values.kind(name) == SE2 else x)
    return out


def from_gtsam_values(result, like: Values, keys: dict[Slot, int]) -> Values:
    """The :class:`Values` of ``like``'s structure read from a ``gtsam.Values`` (float64 NumPy arrays)."""
    arrays = {}
    for name, kind in like.kinds:
        rows = []
        for i in range(like[name].shape[0]):
            key = keys[(name, i)]
            if kind == SE2:
                p = result.atPose2(key)
                rows.append([p.x(), p.y(), p.theta()])
            else:
                rows.append(result.atVector(key))
        arrays[name] = np.asarray(rows, np.float64).reshape(like[name].shape)
    return Values(arrays=arrays, kinds=like.kinds)


def _first_order_retract(kind: str, x: jax.Array, delta: jax.Array) -> jax.Array:
    if kind == SE2:
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        return jnp.stack([x[0] + c * delta[0] - s * delta[1], x[1] + s * delta[0] + c * delta[1], x[2] + delta[2]])
    return x + delta


class _GroupFunctions(NamedTuple):
    error: object
    linearize: object


_CACHE: dict[tuple, _GroupFunctions] = {}


def _functions(fg: FactorGroup, kinds: tuple[str, ...]) -> _GroupFunctions:
    """Jitted ``error(xs, data) -> r`` and ``linearize(xs, data) -> (r, [J_x for each variable])`` of one
    instance of the group (cached per residual function and variable kinds)."""
    key = (fg.residual, kinds)
    if key not in _CACHE:

        def error(xs, data):
            return fg.residual(*xs, *data)

        def linearize(xs, data):
            def moved(deltas):
                return fg.residual(
                    *(_first_order_retract(k, x, d) for k, x, d in zip(kinds, xs, deltas, strict=True)), *data
                )

            zeros = tuple(jnp.zeros_like(x) for x in xs)
            return error(xs, data), jax.jacfwd(moved)(zeros)

        _CACHE[key] = _GroupFunctions(jax.jit(error), jax.jit(linearize))
    return _CACHE[key]


def _noise_model(fg: FactorGroup, sigma: np.ndarray):
    gtsam = _gtsam()
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, np.float64))
    if fg.loss is None:
        return base
    k = float(fg.loss_scale)
    estimator = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[fg.loss]
    return gtsam.noiseModel.Robust.Create(estimator.Create(k), base)


def custom_factors(problem: Problem, values: Values, keys: dict[Slot, int]) -> list[tuple[tuple[Slot, ...], object]]:
    """Every active factor instance of ``problem`` as ``(slots, gtsam.CustomFactor)`` (slots: the instance's
    variables, in argument order), in group order. ``values`` gives the variable kinds only."""
    gtsam = _gtsam()
    dtype = jnp.result_type(float)
    out = []
    for fg in problem.factors:
        kinds = tuple(values.kind(name) for name in fg.variables)
        fns = _functions(fg, kinds)
        active = np.asarray(fg.active)
        if np.any((active != 0) & (active != 1)):
            raise ValueError(f"{getattr(fg.residual, '__name__', fg.residual)}: fractional active weights")
        indices = [np.asarray(idx) for idx in fg.indices]
        sigma = np.asarray(fg.sigma, np.float64)
        data = [np.asarray(a) for a in fg.data]
        rows_on = np.broadcast_to(active if active.ndim == 2 else active[:, None], sigma.shape) != 0
        for m in np.flatnonzero(rows_on.any(axis=1)):
            slots = tuple((name, int(idx[m])) for name, idx in zip(fg.variables, indices, strict=True))
            row = tuple(jnp.asarray(a[m], dtype if np.issubdtype(a.dtype, np.floating) else a.dtype) for a in data)
            rows = np.flatnonzero(rows_on[m])
            noise = _noise_model(fg, sigma[m, rows])
            out.append((slots, _custom_factor(gtsam, fns, kinds, [keys[s] for s in slots], row, rows, noise)))
    return out


def _custom_factor(gtsam, fns: _GroupFunctions, kinds: tuple[str, ...], keys: list[int], data, rows, noise):
    """One instance as a ``gtsam.CustomFactor`` of the residual's ``rows`` (its active ones)."""

    def read(values) -> tuple[jax.Array, ...]:
        xs = []
        for kind, key in zip(kinds, keys, strict=True):
            if kind == SE2:
                p = values.atPose2(key)
                xs.append(np.array([p.x(), p.y(), p.theta()]))
            else:
                xs.append(values.atVector(key))
        return tuple(xs)

    def evaluate(_, values, jacobians):
        xs = read(values)
        if jacobians is None:
            return np.asarray(fns.error(xs, data), np.float64)[rows]
        r, jac = fns.linearize(xs, data)
        for i, j in enumerate(jac):
            jacobians[i] = np.asarray(j, np.float64)[rows]
        return np.asarray(r, np.float64)[rows]

    return gtsam.CustomFactor(noise, keys, evaluate)


class GtsamProblem(NamedTuple):
    """A problem in GTSAM form."""

    graph: object
    """``gtsam.NonlinearFactorGraph`` of every active factor instance."""
    initial: object
    """``gtsam.Values`` of the initial values."""
    keys: dict[Slot, int]
    """``(group, index) -> key``."""


def to_gtsam(problem: Problem, values: Values) -> GtsamProblem:
    """``problem`` at initial ``values`` as a GTSAM graph and values (see the module doc for the mapping).

    Solve with e.g. ``gtsam.LevenbergMarquardtOptimizer(p.graph, p.initial, params).optimize()`` and read
    the result back with :func:`from_gtsam_values`; ``p.graph.error(v)`` is the solver's cost at ``v``.
    """
    gtsam = _gtsam()
    keys = keys_for(values)
    graph = gtsam.NonlinearFactorGraph()
    for _, factor in custom_factors(problem, values, keys):
        graph.add(factor)
    return GtsamProblem(graph, to_gtsam_values(values, keys), keys)
