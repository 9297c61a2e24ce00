"""Generic Levenberg-Marquardt on SE(2) and Euclidean variables, with sliding-window marginalisation.

The pieces:

- :class:`Values`: named variable groups. An SE(2) group is an ``(N, 3)`` array of poses ``[x, y, theta]``
  updated by ``x (+) delta = x * Exp(delta)`` (right perturbation, jaxlie tangent order
  ``[vx, vy, omega]``, i.e. ``delta`` is expressed in the pose's own frame); a Euclidean group is an
  ``(N, d)`` array updated by ``x + delta``. The tangent vector of the whole problem concatenates the groups
  in the order of :attr:`Values.kinds`, each group row-major (element 0's tangent, then element 1's...).
- :class:`FactorGroup`: ``M`` factors of one type. A factor is a pure residual function
  ``residual(*variables, *data) -> (r,)`` of single (unbatched) variables and data; the group stacks the
  instances and the solver vmaps over them. Residuals are whitened by ``sigma``, optionally passed
  through a robust loss (Huber, Cauchy), and can be switched off per instance by ``active`` without
  changing any shape.
- :func:`solve`: damped Gauss-Newton (Levenberg-Marquardt) inside ``lax.while_loop``: Jacobians by
  forward-mode autodiff in the tangent space, dense normal equations assembled by scatter-add and solved
  by Cholesky, Nielsen's accept/reject rule for the damping. Returns the values and a
  :class:`SolveStatus` record instead of raising.
- :func:`marginalize` and :class:`DensePrior`: when a window slides, the factors on the dropped states
  are linearised and the dropped states eliminated by a Schur complement; what remains is a Gaussian
  prior on a fixed list of variable slots, itself a one-instance :class:`FactorGroup` of the next window.
  :func:`solve_and_linearize` hands back the solver's last linearisation (of the factors :func:`touching`
  the slots to drop) so that :func:`marginalize_linearized` need not trace the factors again.

Everything is fixed-shape: a problem whose data, values, sigmas, active masks or tolerances change
reuses the same compiled :func:`solve`, and a batch of problems of the same structure can be solved with
``jax.vmap``. The compiled program depends only on the *structure*: the residual functions (use
module-level functions; a fresh ``lambda`` per call is a new structure and compiles again), variable
names and kinds, array shapes and loss kinds.

Cost convention (GTSAM's): with ``e = || r / sigma ||`` the whitened norm of one factor instance,
the total cost is ``sum(active * rho(e))`` where ``rho(e) = e^2 / 2`` without a robust loss,
Huber ``rho(e) = e^2/2 if e <= k else k e - k^2/2`` and Cauchy ``rho(e) = k^2/2 log(1 + e^2/k^2)``
(``k = loss_scale``, in whitened units). Robust losses act through IRLS weights ``w(e) = rho'(e)/e`` on
the whole instance (not per residual component), as GTSAM's ``noiseModel.Robust`` does.

References: K. Madsen, H. B. Nielsen, O. Tingleff, "Methods for non-linear least squares problems"
(2004), Sec. 3.2 (damping update); G. Sibley et al., "Sliding window filter with application to
planetary landing", JFR 2010 (marginalisation by Schur complement).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from texterity_jax.errors import InputError
from texterity_jax.geometry import between, retract, transform_points

__all__ = [
    "SE2",
    "EUCLIDEAN",
    "Slot",
    "Status",
    "Values",
    "FactorGroup",
    "Problem",
    "LMConfig",
    "SolveStatus",
    "DensePrior",
    "Linearization",
    "linearize",
    "solve",
    "solve_and_linearize",
    "touching",
    "marginalize",
    "marginalize_linearized",
    "covariance",
    "full_precision",
]

SE2 = "se2"
"""Kind of a variable group of ``(N, 3)`` SE(2) poses ``[x, y, theta]`` (tangent ``[vx, vy, omega]``)."""
EUCLIDEAN = "euclidean"
"""Kind of a variable group of ``(N, d)`` vectors in R^d (tangent = the vector itself)."""

_LOSSES = (None, "huber", "cauchy")

Slot = tuple[str, int]
"""One variable: ``(group name, element index)``, e.g. ``("g", 0)`` for the first gripper pose."""


class Status(enum.IntEnum):
    """Outcome of :func:`solve` (stored as an int32 array in :class:`SolveStatus`)."""

    CONVERGED = 0
    """A tolerance of :class:`LMConfig` was met."""
    MAX_ITERATIONS = 1
    """``max_iterations`` iterations ran without meeting a tolerance."""
    FAILED = 2
    """Non-finite initial cost or linearisation (values returned unchanged), or the damping exceeded
    ``lambda_max`` without finding a step that lowers the cost."""


_RUNNING = -1


def _retract(kind: str, x: jax.Array, delta: jax.Array) -> jax.Array:
    """``x (+) delta`` for ``(..., d)`` elements of one kind (SE(2): ``x * Exp(delta)``)."""
    if kind == SE2:
        return retract(x, delta)
    return x + delta


def _retract_first_order(kind: str, x: jax.Array, delta: jax.Array) -> jax.Array:
    """A retraction equal to :func:`_retract` to first order at ``delta = 0``, used for Jacobians only.

    For SE(2) it moves the translation by ``Rot(theta) [vx, vy]`` and adds ``omega`` to the angle. Its
    derivative at zero is the same as that of ``x * Exp(delta)`` (``Exp``'s translation ``V(omega) v``
    has ``V(0) = I`` and a zero ``omega``-derivative at ``v = 0``), so the Jacobians are the tangent-space
    ones, at a fraction of the compiled size of the exact group operations.
    """
    if kind == SE2:
        xy = transform_points(x, delta[..., :2])
        return jnp.concatenate([xy, x[..., 2:] + delta[..., 2:]], axis=-1)
    return x + delta


def _local(kind: str, x0: jax.Array, x: jax.Array) -> jax.Array:
    """``x (-) x0``, the inverse of :func:`_retract` (SE(2): ``log(x0^-1 x)``)."""
    if kind == SE2:
        return between(x0, x)
    return x - x0


@jdc.pytree_dataclass
class Values:
    """Named variable groups: the unknowns of a :class:`Problem`.

    Attributes:
        arrays: group name -> ``(N, 3)`` poses ``[x, y, theta]`` (kind :data:`SE2`, metres and radians)
            or ``(N, d)`` vectors (kind :data:`EUCLIDEAN`).
        kinds: static ``((name, kind), ...)``; its order is the order of the groups in the tangent vector.
    """

    arrays: dict[str, jax.Array]
    kinds: jdc.Static[tuple[tuple[str, str], ...]]

    @staticmethod
    def create(se2: Mapping[str, jax.Array] | None = None, euclidean: Mapping[str, jax.Array] | None = None) -> Values:
        """Build values from ``{name: (N, 3) poses}`` and ``{name: (N, d) vectors}``.

        The tangent order is the SE(2) groups in the given order, then the Euclidean ones. Arrays are
        cast to the default float dtype (float32 unless x64 is enabled).
        """
        se2, euclidean = dict(se2 or {}), dict(euclidean or {})
        if set(se2) & set(euclidean):
            raise ValueError(f"group names used twice: {sorted(set(se2) & set(euclidean))}")
        arrays, kinds = {}, []
        for kind, groups in ((SE2, se2), (EUCLIDEAN, euclidean)):
            for name, array in groups.items():
                array = jnp.asarray(array, dtype=jnp.result_type(float))
                if array.ndim != 2 or (kind == SE2 and array.shape[1] != 3):
                    raise ValueError(
                        f"group {name!r} ({kind}) must be (N, {3 if kind == SE2 else 'd'}), got {array.shape}"
                    )
                arrays[name] = array
                kinds.append((name, kind))
        return Values(arrays=arrays, kinds=tuple(kinds))

    def __getitem__(self, name: str) -> jax.Array:
        return self.arrays[name]

    def kind(self, name: str) -> str:
        """The kind (:data:`SE2` or :data:`EUCLIDEAN`) of group ``name``."""
        return dict(self.kinds)[name]

    def set(self, **arrays: jax.Array) -> Values:
        """A copy with some groups replaced by arrays of the same shape."""
        for name, array in arrays.items():
            if jnp.shape(array) != self.arrays[name].shape:
                raise ValueError(f"group {name!r}: shape {jnp.shape(array)} != {self.arrays[name].shape}")
        return Values(arrays={**self.arrays, **arrays}, kinds=self.kinds)

    def layout(self) -> dict[str, tuple[int, int]]:
        """Group name -> ``(offset, d)``: element ``i`` of the group owns tangent entries
        ``offset + i*d ... offset + i*d + d - 1`` (static Python ints)."""
        out, offset = {}, 0
        for name, _ in self.kinds:
            n, d = self.arrays[name].shape
            out[name] = (offset, d)
            offset += n * d
        return out

    @property
    def tangent_dim(self) -> int:
        """Length ``D`` of the problem's tangent vector."""
        return sum(a.shape[0] * a.shape[1] for a in self.arrays.values())

    def slot_indices(self, slots: Sequence[Slot]) -> np.ndarray:
        """``(P,)`` tangent indices of the listed slots, in order (static NumPy ints)."""
        layout = self.layout()
        idx = []
        for name, i in slots:
            offset, d = layout[name]
            if not 0 <= i < self.arrays[name].shape[0]:
                raise IndexError(f"slot {(name, i)} out of range for a group of {self.arrays[name].shape[0]}")
            idx.extend(range(offset + i * d, offset + (i + 1) * d))
        return np.asarray(idx, dtype=np.int32)

    def flat(self) -> jax.Array:
        """``(D,)`` every group's coordinates concatenated in the tangent order (an SE(2) pose's
        ``[x, y, theta]`` where its tangent ``[vx, vy, omega]`` sits)."""
        return jnp.concatenate([self.arrays[name].reshape(-1) for name, _ in self.kinds])

    def from_flat(self, x: jax.Array) -> Values:
        """Values of this structure from a ``(D,)`` vector laid out as :meth:`flat`'s."""
        arrays = {}
        for name, (offset, _) in self.layout().items():
            shape = self.arrays[name].shape
            arrays[name] = x[offset : offset + self.arrays[name].size].reshape(shape)
        return Values(arrays=arrays, kinds=self.kinds)

    def retract(self, delta: jax.Array) -> Values:
        """``self (+) delta`` for a ``(D,)`` tangent vector."""
        arrays = {}
        for name, (offset, _) in self.layout().items():
            x = self.arrays[name]
            step = delta[offset : offset + x.size].reshape(x.shape)
            arrays[name] = _retract(self.kind(name), x, step)
        return Values(arrays=arrays, kinds=self.kinds)


@jdc.pytree_dataclass
class FactorGroup:
    """``M`` factors of one type: residual function, variables, data, noise, robust loss, on/off mask.

    Attributes:
        residual: static pure function ``residual(*variables, *data) -> (r,)`` for *one* instance: each
            variable is one element of its group (``(3,)`` pose or ``(d,)`` vector), each data argument
            one row of the arrays in ``data``. Keep it a module-level function (its identity is part of
            the compiled structure).
        variables: static group name of each variable argument, e.g. ``("g", "g")`` for a between factor.
        indices: ``(M,)`` int32 element index per variable argument (same order as ``variables``); they
            must be in range (JAX clamps an out-of-range gather instead of raising).
        data: arrays with leading axis ``M``, passed after the variables.
        sigma: ``(M, r)`` standard deviations (residual units); residuals are divided by them.
        active: ``(M,)`` weight of each instance, 1 = on, 0 = off (an off instance contributes nothing, even
            when its residual is not finite), or ``(M, r)`` of each residual row, for a residual that stacks
            several factors (an off row contributes nothing, even when not finite; least squares only, since
            a robust loss weighs the instance's whole residual at once).
        loss: static ``None`` (least squares), ``"huber"`` or ``"cauchy"``.
        loss_scale: ``()`` robust-loss threshold ``k`` in whitened units (ignored without a loss).
    """

    residual: jdc.Static[Callable[..., jax.Array]]
    variables: jdc.Static[tuple[str, ...]]
    indices: tuple[jax.Array, ...]
    data: tuple[jax.Array, ...]
    sigma: jax.Array
    active: jax.Array
    loss: jdc.Static[str | None]
    loss_scale: jax.Array

    @staticmethod
    def create(
        residual: Callable[..., jax.Array],
        variables: Sequence[tuple[str, jax.Array]],
        data: Sequence[jax.Array] = (),
        sigma: jax.Array | Sequence[float] = (1.0,),
        loss: str | None = None,
        loss_scale: float | jax.Array = 1.0,
        active: jax.Array | None = None,
    ) -> FactorGroup:
        """Build a group from ``[(group name, (M,) indices), ...]``, data ``(M, ...)`` arrays and ``sigma``
        of shape ``(r,)`` (shared by all instances) or ``(M, r)``; ``active`` ``(M,)`` or ``(M, r)`` defaults
        to all on."""
        if loss not in _LOSSES:
            raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")
        if not variables:
            raise ValueError("a factor needs at least one variable")
        names = tuple(name for name, _ in variables)
        indices = tuple(jnp.asarray(idx, dtype=jnp.int32).reshape(-1) for _, idx in variables)
        m = indices[0].shape[0]
        if any(idx.shape != (m,) for idx in indices):
            raise ValueError("all index arrays of a factor group must have the same length M")
        fdt = jnp.result_type(float)
        data = tuple(jnp.asarray(a) for a in data)
        if any(a.ndim == 0 or a.shape[0] != m for a in data):
            raise ValueError(f"every data array needs leading axis M={m}")
        sigma = jnp.asarray(sigma, dtype=fdt)
        if sigma.ndim not in (1, 2):
            raise ValueError(f"sigma must be (r,) or (M, r), got {sigma.shape}")
        sigma = jnp.broadcast_to(sigma, (m, sigma.shape[-1]))
        if active is None:
            active = jnp.ones(m, fdt)
        else:
            active = jnp.asarray(active, dtype=fdt)
            if active.ndim == 2 and active.shape != sigma.shape:
                raise ValueError(f"per-row active must have sigma's shape (M, r) = {sigma.shape}, got {active.shape}")
            if active.ndim == 2 and loss is not None:
                raise ValueError(f"per-row active needs least squares (loss=None), got loss={loss!r}")
            active = active if active.ndim == 2 else active.reshape(m)
        return FactorGroup(
            residual=residual,
            variables=names,
            indices=indices,
            data=data,
            sigma=sigma,
            active=active,
            loss=loss,
            loss_scale=jnp.asarray(loss_scale, dtype=fdt),
        )

    @property
    def num_factors(self) -> int:
        """``M``."""
        return int(self.indices[0].shape[0])


@jdc.pytree_dataclass
class Problem:
    """A nonlinear least-squares problem: a tuple of factor groups over the variables of a :class:`Values`."""

    factors: tuple[FactorGroup, ...]


@jdc.pytree_dataclass
class LMConfig:
    """Levenberg-Marquardt settings, all traced (changing any of them, ``max_iterations`` included, reuses the
    compiled solver; ``lax.while_loop`` needs no static trip count).

    Attributes:
        max_iterations: cap on iterations (one damped solve + one candidate evaluation each).
        cost_rtol: converged when an accepted step lowers the cost by less than ``cost_rtol * cost``, or
            when the next step's predicted decrease is below that (it is then not evaluated). In float32,
            values much below 1e-7 are under the rounding of the cost: ``step_tol`` then ends the solve.
            Robust losses converge linearly, so tighten this for them when accuracy matters more than
            iterations.
        cost_atol: converged when an accepted step reaches a cost below this.
        grad_tol: converged when ``max |g|`` of the gradient at the current values is below this.
        step_tol: converged when a computed step (accepted or not) has
            ``max |delta| <= step_tol * (max |values| + step_tol)``: relative to the largest stored
            coordinate, since a float32 step much below ``eps * |values|`` cannot change anything.
        lambda_init: initial damping.
        lambda_up: the damping's factor (> 1) on a first rejected step (Nielsen's ``nu``; it doubles with each
            further rejection in a row and resets on an accepted step): 2 tries steps between the full
            Gauss-Newton step and a damped one finely, a larger value reaches a strong damping in fewer
            rejections.
        lambda_min: floor of the damping.
        lambda_max: failure when the damping grows past this (no step lowers the cost).
        min_diagonal: floor of the Marquardt scaling ``diag(H)`` (keeps unconstrained directions damped).
        backward: static, how :func:`solve` is differentiated (the forward result is the same either way):
            ``"implicit"``, by the implicit function theorem at the returned values (see :func:`solve`), or
            ``"unrolled"``, by reverse mode through ``unrolled_iterations`` iterations of the same loop.
        unrolled_iterations: static trip count of the unrolled loop (iterations past a stop leave the state
            unchanged, so at least ``max_iterations`` gives the results of the implicit mode's loop).
    """

    max_iterations: int | jax.Array = 50
    cost_rtol: float | jax.Array = 1e-6
    cost_atol: float | jax.Array = 0.0
    grad_tol: float | jax.Array = 1e-10
    step_tol: float | jax.Array = 1e-6
    lambda_init: float | jax.Array = 1e-4
    lambda_up: float | jax.Array = 2.0
    lambda_min: float | jax.Array = 1e-12
    lambda_max: float | jax.Array = 1e10
    min_diagonal: float | jax.Array = 1e-6
    backward: jdc.Static[str] = "implicit"
    unrolled_iterations: jdc.Static[int] = 50


@jdc.pytree_dataclass
class SolveStatus:
    """What :func:`solve` did (all fields are arrays, batched under ``vmap``).

    Attributes:
        status: int32 :class:`Status` code.
        iterations: int32 iterations run (accepted and rejected steps).
        accepted: int32 accepted steps among them (a rejected step raises the damping and tries again).
        initial_cost, final_cost: cost at the initial and at the returned values.
        lambda_final: damping at exit.
        gradient_norm: ``max |g|`` at the returned values.
    """

    status: jax.Array
    iterations: jax.Array
    accepted: jax.Array
    initial_cost: jax.Array
    final_cost: jax.Array
    lambda_final: jax.Array
    gradient_norm: jax.Array


def full_precision(fn: Callable) -> Callable:
    """``fn`` traced with full float32 matmuls (``jax.default_matmul_precision("highest")``; no effect on a
    CPU). The GPU default, TF32, keeps 10 of float32's 23 mantissa bits (relative error ~1e-3), coarser than
    the tolerances of the residuals, Jacobians and normal equations it would multiply."""

    @functools.wraps(fn)
    def traced(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return traced


def _robust(loss: str | None, k: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(rho, w)`` for squared whitened norms ``s = e^2``: the loss ``rho(e)`` and IRLS weight ``rho'(e)/e``."""
    if loss is None:
        return 0.5 * s, jnp.ones_like(s)
    k2 = k * k
    if loss == "huber":
        inside = s <= k2
        e = jnp.sqrt(jnp.where(inside, k2, s))  # the outer branch only, so no sqrt(0) gradient
        return jnp.where(inside, 0.5 * s, k * e - 0.5 * k2), jnp.where(inside, 1.0, k / e)
    return 0.5 * k2 * jnp.log1p(s / k2), 1.0 / (1.0 + s / k2)


def _whiten(fg: FactorGroup, r: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(on, rw, cost_m, w)`` of a group's ``(M, r)`` residuals: the on mask ``(M, r)`` or ``(M, 1)``, the
    whitened residuals, the ``(M,)`` cost per instance and the IRLS weights times ``active``."""
    rows = fg.active if fg.active.ndim == 2 else fg.active[:, None]  # (M, r) or (M, 1)
    on = rows != 0
    rw = jnp.where(on, r / fg.sigma, 0.0)
    if fg.active.ndim == 2:  # least squares, each row weighted
        cost_m = 0.5 * jnp.sum(rows * rw * rw, axis=-1)
        w = rows
    else:
        rho, w = _robust(fg.loss, fg.loss_scale, jnp.sum(rw * rw, axis=-1))
        cost_m = jnp.where(on[:, 0], fg.active * rho, 0.0)
        w = jnp.where(on, (fg.active * w)[:, None], 0.0)
    return on, rw, cost_m, w


def _moved(values: Values, delta: jax.Array) -> Values:
    """``values`` moved by the ``(D,)`` tangent ``delta`` with :func:`_retract_first_order` (the solver's
    Jacobians' retraction: the same first derivative as :meth:`Values.retract`)."""
    arrays = {}
    for name, (offset, _) in values.layout().items():
        x = values[name]
        arrays[name] = _retract_first_order(values.kind(name), x, delta[offset : offset + x.size].reshape(x.shape))
    return Values(arrays=arrays, kinds=values.kinds)


def _cost_at(problem: Problem, values: Values, delta: jax.Array) -> jax.Array:
    """``()`` the problem's cost at ``values`` moved by the tangent ``delta`` (:func:`_moved`): the function
    whose tangent gradient and Hessian the implicit backward pass of :func:`solve` takes."""
    moved = _moved(values, delta)
    total = jnp.zeros((), delta.dtype)
    for fg in problem.factors:
        xs = tuple(moved[name][idx] for name, idx in zip(fg.variables, fg.indices, strict=True))
        r = jax.vmap(lambda x_args, data, fg=fg: fg.residual(*x_args, *data))(xs, fg.data)
        total = total + jnp.sum(_whiten(fg, r)[2])
    return total


def _group_terms(fg: FactorGroup, values: Values) -> tuple[jax.Array, ...]:
    """Linearise one factor group at ``values``.

    Returns:
        ``(cost, cost_m, cols, blocks, grads)``: the group's cost ``()`` and ``(M,)`` per instance,
        ``(M, Dk)`` tangent indices of the
        instance's variables, ``(M, Dk, Dk)`` weighted ``J^T W J`` and ``(M, Dk)`` ``J^T W r`` blocks
        (``Dk`` = sum of the argument tangent dims, whitened residuals, IRLS weights and ``active``).
    """
    layout = values.layout()
    kinds = [values.kind(name) for name in fg.variables]
    dims = [layout[name][1] for name in fg.variables]
    splits = list(np.cumsum(dims)[:-1])
    xs = tuple(values[name][idx] for name, idx in zip(fg.variables, fg.indices, strict=True))
    dtype = xs[0].dtype

    def one(x_args, data):
        def residual_at(delta):
            parts = jnp.split(delta, splits)
            moved = (_retract_first_order(k, x, p) for k, x, p in zip(kinds, x_args, parts, strict=True))
            r = fg.residual(*moved, *data)
            return r, r

        jac, r = jax.jacfwd(residual_at, has_aux=True)(jnp.zeros(sum(dims), dtype))
        return r, jac

    r, jac = jax.vmap(one)(xs, fg.data)
    on, rw, cost_m, w = _whiten(fg, r)
    jw = jnp.where(on[..., None], jac / fg.sigma[..., None], 0.0)
    jw_weighted = jw * w[..., None]
    # Products and sums rather than batched ``dot`` ops: with a few residuals per instance they are tiny, and
    # XLA fuses these with the weighting (on a CPU each unfused kernel costs microseconds of overhead).
    blocks = jnp.sum(jw_weighted[:, :, :, None] * jw[:, :, None, :], axis=1)
    grads = jnp.sum(jw_weighted * rw[:, :, None], axis=1)
    return jnp.sum(cost_m), cost_m, _columns(fg, layout), blocks, grads


def _columns(fg: FactorGroup, layout: dict[str, tuple[int, int]]) -> jax.Array:
    """``(M, Dk)`` tangent indices of each instance's variables (:meth:`Values.layout`'s ``layout``)."""
    return jnp.concatenate(
        [
            layout[name][0] + idx[:, None] * layout[name][1] + jnp.arange(layout[name][1])
            for name, idx in zip(fg.variables, fg.indices, strict=True)
        ],
        axis=1,
    )


class Linearization(NamedTuple):
    """Gauss-Newton normal equations of (a selection of) a problem's factors at some values."""

    cost: jax.Array
    """``()`` cost of the selected factors."""
    g: jax.Array
    """``(D,)`` gradient ``J^T W r``."""
    h: jax.Array
    """``(D, D)`` ``J^T W J``."""


@jax.jit
def _normal_equations(
    problem: Problem, values: Values, select: tuple[jax.Array, ...] | None = None
) -> tuple[Linearization, Linearization | None]:
    """The whole problem's normal equations and, when ``select`` is given (one ``(M,)`` weight per group,
    multiplying ``active``), those of the selected instances, from one linearisation of every group.
    Jitted, so the solver's loop and :func:`marginalize` share one trace (both are :func:`full_precision`, as
    its every caller must be to share it)."""
    dim = values.tangent_dim
    dtype = jnp.result_type(float)
    terms = [_group_terms(fg, values) for fg in problem.factors]
    # One scatter-add per array for all groups together (not one per group): fewer, larger kernels.
    g_index = jnp.concatenate([cols.reshape(-1) for _, _, cols, _, _ in terms])
    h_index = jnp.concatenate([(cols[:, :, None] * dim + cols[:, None, :]).reshape(-1) for _, _, cols, _, _ in terms])

    def assemble(weights: Sequence[jax.Array | None]) -> Linearization:
        cost, grads, blocks = jnp.zeros((), dtype), [], []
        for w, (c, cost_m, _, bl, gr) in zip(weights, terms, strict=True):
            if w is not None:
                w = jnp.asarray(w, dtype)
                c, bl, gr = jnp.sum(w * cost_m), bl * w[:, None, None], gr * w[:, None]
            cost, grads, blocks = cost + c, [*grads, gr.reshape(-1)], [*blocks, bl.reshape(-1)]
        g = jnp.zeros(dim, dtype).at[g_index].add(jnp.concatenate(grads))
        h = jnp.zeros(dim * dim, dtype).at[h_index].add(jnp.concatenate(blocks)).reshape(dim, dim)
        return Linearization(cost, g, h)

    full = assemble([None] * len(terms))
    return full, None if select is None else assemble(select)


@jax.jit
@full_precision
def linearize(problem: Problem, values: Values) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Cost and Gauss-Newton normal equations at ``values``.

    Returns:
        ``(cost, g, H)``: the cost ``()``, gradient ``g = J^T W r`` ``(D,)`` and ``H = J^T W J`` ``(D, D)``
        (tangent coordinates of :meth:`Values.layout`; ``W`` = whitening, IRLS weights and ``active``).
    """
    return tuple(_normal_equations(problem, values)[0])


class _LMState(NamedTuple):
    # Values travel as ``Values.flat`` vectors: one array each, so one kernel selects or steps them all.
    values: jax.Array  # current (accepted) values
    cost: jax.Array
    g: jax.Array
    h: jax.Array
    candidate: jax.Array  # the values the next body call evaluates
    delta: jax.Array  # the step that made ``candidate`` (zero for the initial values)
    delta_ok: jax.Array  # False when the Cholesky of that step failed (``candidate`` = ``values``)
    predicted: jax.Array  # the decrease the damped quadratic model predicts for ``delta``
    initial_cost: jax.Array
    lam: jax.Array
    nu: jax.Array
    evaluations: jax.Array  # body calls so far; iterations = evaluations - 1
    accepted: jax.Array  # accepted steps so far
    status: jax.Array
    selected: Linearization | None  # the selected factors' normal equations at ``values``


@jax.jit
def solve(problem: Problem, init: Values, config: LMConfig | None = None) -> tuple[Values, SolveStatus]:
    """Minimise the problem's cost from ``init`` by Levenberg-Marquardt.

    Each iteration solves ``(H + lambda * D) delta = -g`` by Cholesky, with Marquardt scaling
    ``D = diag(max(diag(H), min_diagonal))``, and evaluates ``values (+) delta``. The step is accepted
    when it lowers the cost (once the predicted decrease is below ``sqrt(eps) * cost``, where float32
    cost differences are mostly rounding, the decrease is measured from the gradients at both ends of the
    step instead); the damping then follows Nielsen's rule ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``
    (``rho`` = actual / predicted decrease), and a rejected step (including a failed Cholesky or a
    non-finite candidate) multiplies it by ``nu = 2, 4, 8, ...``. It stops on the first tolerance of
    :class:`LMConfig` met, on ``max_iterations``, or with ``FAILED`` when ``lambda > lambda_max``.

    Args:
        problem: the factors (structure static, everything else traced).
        init: initial values.
        config: settings (default :class:`LMConfig`).

    Returns:
        ``(values, status)``. A non-finite initial cost or linearisation gives ``Status.FAILED`` after 0
        iterations with the values of ``init``. Under ``vmap`` every problem of the batch keeps its own
        status and stops changing once it has stopped.

    Gradients (``config.backward == "implicit"``, the default): by the implicit function theorem at the
    returned values ``x*``, where the tangent gradient of the cost vanishes. A cotangent ``b`` on ``x*`` is
    mapped to ``u = H^-1 b`` (``H`` the exact tangent Hessian, by conjugate gradients on Hessian-vector
    products preconditioned by the last Gauss-Newton matrix) and the problem's inputs (measurements,
    sigmas, factor data, priors) receive ``-d(u . grad cost)/d(input)``; ``init`` receives nothing on the
    free entries. The gradient is zero where it would not be valid: a solve that did not converge
    (``Status.MAX_ITERATIONS`` or ``FAILED``), a Hessian that is not positive definite at ``x*``, or a
    non-finite result. A solve stopped on a fixed iteration budget (a real-time plan) is differentiated
    with ``backward="unrolled"`` instead.
    """
    values, status, _ = _solve(problem, init, config, None, None)
    return values, status


@jax.jit
def solve_and_linearize(
    problem: Problem,
    init: Values,
    config: LMConfig | None = None,
    select: tuple[jax.Array, ...] | None = None,
    free: jax.Array | None = None,
) -> tuple[Values, SolveStatus, Linearization]:
    """:func:`solve`, also returning the normal equations at the returned values (no extra linearisation:
    the solver's own last accepted one).

    Args:
        problem, init, config: as for :func:`solve`.
        select: optional ``(M,)`` weight per factor group (e.g. :func:`touching`); the returned
            :class:`Linearization` then holds only the selected instances (their ``active`` times the
            weight), as :func:`marginalize_linearized` needs. ``None``: every factor.
        free: optional ``(D,)`` bool over the tangent vector: only these entries move (the others keep
            their ``init`` values: the problem is solved conditioned on them). ``None``: all free.

    Returns:
        ``(values, status, linearization)``; the linearisation of a solve that failed at its initial
        values is that of ``init`` (possibly non-finite).
    """
    return _solve(problem, init, config, select, free)


@full_precision
def _solve(
    problem: Problem,
    init: Values,
    config: LMConfig | None,
    select: tuple[jax.Array, ...] | None,
    free: jax.Array | None,
):
    """:func:`solve` and :func:`solve_and_linearize`, differentiated as ``config.backward`` says; returns
    ``(values, status, lin)``."""
    config = LMConfig() if config is None else config
    if config.backward not in _BACKWARDS:
        raise InputError(f"LMConfig.backward: expected one of {_BACKWARDS}, got {config.backward!r}")
    if config.backward == "unrolled":
        x, status, lin = _outputs(_lm(problem, init, config, select, free, unrolled=True), select)
    else:
        x, status, lin = _implicit_lm(problem, init, config, select, free)
    return init.from_flat(x), status, lin


def _outputs(state: _LMState, select) -> tuple[jax.Array, SolveStatus, Linearization]:
    """``(flat values, status, linearisation)`` of a final LM state."""
    lin = Linearization(state.cost, state.g, state.h) if select is None else state.selected
    return state.values, _summary(state), lin


def _lm(
    problem: Problem,
    init: Values,
    config: LMConfig,
    select: tuple[jax.Array, ...] | None,
    free: jax.Array | None,
    unrolled: bool,
) -> _LMState:
    """The LM loop: ``lax.while_loop`` until a stop, or (``unrolled``) ``lax.scan`` over a static number of
    iterations whose stopped ones keep the state, so that reverse mode can pass it."""
    dtype = jnp.result_type(float)
    dim = init.tangent_dim
    sqrt_eps = float(np.sqrt(np.finfo(dtype).eps))

    def stopped(status, evaluations):
        return (status != _RUNNING) | (evaluations > config.max_iterations)

    # One linearisation site (the candidate's, in the loop body) keeps the compiled program small: the
    # first body call evaluates ``init`` itself and always takes it.
    def cond(s: _LMState) -> jax.Array:
        return ~stopped(s.status, s.evaluations)

    def body(s: _LMState) -> _LMState:
        first = s.evaluations == 0
        lin_c, selected_c = _normal_equations(problem, init.from_flat(s.candidate), select)
        cost_c, g_c, h_c = lin_c
        finite = jnp.isfinite(cost_c) & jnp.all(jnp.isfinite(g_c))  # a non-finite J in an active row reaches g
        predicted = s.predicted
        # Near the optimum the cost difference drowns in rounding (in float32 the cost of a pose window
        # carries a relative error ~1e-5..1e-4); there the decrease is measured by the trapezoid rule on
        # the directional derivatives at both ends, -(g + g_c) . delta / 2: exact for a quadratic and free
        # of cancellation (g_c . delta is the derivative of t -> cost(values (+) t delta) at t = 1 in the
        # candidate's right-perturbation tangent). A cost rise beyond the rounding level still rejects.
        noise = sqrt_eps * jnp.abs(s.cost)
        difference = s.cost - cost_c
        gain = jnp.where(predicted <= noise, -0.5 * jnp.dot(s.g + g_c, s.delta), difference)
        accept = finite & (first | ((gain > 0) & (difference > -noise)))
        rho = gain / jnp.where(predicted > 0, predicted, 1.0)
        lam = jnp.where(accept, s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), s.lam * s.nu)
        lam = jnp.where(first, s.lam, jnp.maximum(lam, config.lambda_min))
        nu = jnp.where(accept, config.lambda_up, 2.0 * s.nu)
        values = jnp.where(accept, s.candidate, s.values)
        take = accept | first  # a non-finite ``init`` keeps its values but reports its cost
        cost = jnp.where(take, cost_c, s.cost)
        g = jnp.where(take, g_c, s.g)
        h = jnp.where(take, h_c, s.h)
        selected = jax.tree.map(lambda a, b: jnp.where(take, a, b), selected_c, s.selected)

        small_decrease = accept & ((gain <= config.cost_rtol * s.cost) | (cost_c <= config.cost_atol))
        step_bound = config.step_tol * (jnp.max(jnp.abs(s.values)) + config.step_tol)
        small_step = s.delta_ok & (jnp.max(jnp.abs(s.delta)) <= step_bound)
        g_free = g if free is None else jnp.where(free, g, 0.0)
        converged = (jnp.max(jnp.abs(g_free)) <= config.grad_tol) | (~first & (small_decrease | small_step))
        failed = jnp.where(first, ~finite, lam > config.lambda_max)
        status = jnp.where(converged & ~failed, Status.CONVERGED, jnp.where(failed, Status.FAILED, _RUNNING))

        damping = lam * jnp.maximum(jnp.diagonal(h), config.min_diagonal)

        def damped_step(_):
            h_f, g_f = h, g
            if free is not None:  # frozen entries: identity rows, zero gradient, so their step is zero
                h_f = jnp.where(free[:, None] & free[None, :], h, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
                g_f = jnp.where(free, g, 0.0)
            return -cho_solve(cho_factor(h_f + jnp.diag(damping), lower=True), g_f)

        # No step after the last evaluation (under vmap both branches run, and nothing is lost).
        more = (status == _RUNNING) & (s.evaluations < config.max_iterations)
        delta = jax.lax.cond(more, damped_step, jnp.zeros_like, g)
        # A failed Cholesky (NaN step) is a rejected step: evaluate the current values again, which cannot
        # lower the cost, so the damping grows.
        delta_ok = jnp.all(jnp.isfinite(delta))
        delta = jnp.where(delta_ok, delta, 0.0)
        predicted = 0.5 * jnp.dot(delta, damping * delta - g)
        # A step whose predicted decrease is under the tolerance would end the solve once taken: stop before it.
        negligible = more & delta_ok & (predicted <= config.cost_rtol * cost)
        status = jnp.where(negligible, Status.CONVERGED, status)
        delta = jnp.where(negligible, 0.0, delta)
        return _LMState(
            values=values,
            cost=cost,
            g=g,
            h=h,
            candidate=init.from_flat(values).retract(delta).flat(),
            delta=delta,
            delta_ok=delta_ok,
            predicted=predicted,
            initial_cost=jnp.where(first, cost_c, s.initial_cost),
            lam=lam,
            nu=nu,
            evaluations=s.evaluations + 1,
            accepted=s.accepted + (accept & ~first).astype(jnp.int32),
            status=status.astype(jnp.int32),
            selected=selected,
        )

    state = _LMState(
        values=init.flat(),
        cost=jnp.asarray(jnp.inf, dtype),
        g=jnp.zeros(dim, dtype),
        h=jnp.zeros((dim, dim), dtype),
        candidate=init.flat(),
        delta=jnp.zeros(dim, dtype),
        delta_ok=jnp.asarray(True),
        predicted=jnp.zeros((), dtype),
        initial_cost=jnp.asarray(jnp.nan, dtype),
        lam=jnp.asarray(config.lambda_init, dtype),
        nu=jnp.asarray(config.lambda_up, dtype),
        evaluations=jnp.zeros((), jnp.int32),
        accepted=jnp.zeros((), jnp.int32),
        status=jnp.asarray(_RUNNING, jnp.int32),
        selected=None
        if select is None
        else Linearization(jnp.zeros((), dtype), jnp.zeros(dim, dtype), jnp.zeros((dim, dim), dtype)),
    )
    if not unrolled:
        return jax.lax.while_loop(cond, body, state)

    def step(s: _LMState, _) -> tuple[_LMState, None]:
        return jax.tree.map(lambda a, b: jnp.where(cond(s), a, b), body(s), s), None

    return jax.lax.scan(step, state, None, length=config.unrolled_iterations + 1)[0]


_BACKWARDS = ("implicit", "unrolled")


def _zero_cotangent(tree):
    """Zero cotangents of a pytree's leaves (``float0`` for integer and bool leaves)."""

    def zero(x):
        x = jnp.asarray(x)
        return jnp.zeros_like(x) if jnp.issubdtype(x.dtype, jnp.inexact) else np.zeros(x.shape, jax.dtypes.float0)

    return jax.tree.map(zero, tree)


@jax.custom_vjp
def _implicit_lm(problem, init, config, select, free):
    return _outputs(_lm(problem, init, config, select, free, unrolled=False), select)


def _implicit_fwd(problem, init, config, select, free):
    state = _lm(problem, init, config, select, free, unrolled=False)
    out = _outputs(state, select)
    return out, (problem, init, config, select, free, state.values, state.h, out[1].status)


def _solve_hessian(
    problem: Problem, base: Values, h_gn: jax.Array, mask: jax.Array, b: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """``u = H^-1 b`` on the free entries of ``mask`` (zero on the held ones), ``H`` the exact tangent Hessian
    of the cost at ``base``, by conjugate gradients on Hessian-vector products (one forward-over-reverse pass
    each) preconditioned by the Cholesky factor of the forward pass's Gauss-Newton matrix ``h_gn``. Where the
    residuals are small ``H`` is close to ``h_gn`` and a few products suffice: the ``(D, D)`` Hessian (one
    pass per tangent direction of a factor) is never formed.

    Returns:
        ``(u, ok)``: ``(D,)`` and ``()`` bool, False where CG met non-positive curvature (``H`` not positive
        definite: a saddle or a flat direction) or did not reach ``sqrt(eps)`` relative residual in ``D``
        iterations.
    """
    dim, dtype = b.shape[0], b.dtype
    zero = jnp.zeros(dim, dtype)
    both = mask[:, None] & mask[None, :]
    # A relative jitter keeps the preconditioner's factor finite where Gauss-Newton alone is singular.
    jitter = jnp.finfo(dtype).eps * jnp.maximum(jnp.max(jnp.abs(jnp.diag(h_gn))), 1.0)
    factor = cho_factor(jnp.where(both, h_gn, 0.0) + jnp.diag(jnp.where(mask, jitter, 1.0)), lower=True)

    def hvp(v: jax.Array) -> jax.Array:
        hv = jax.jvp(lambda d: jax.grad(_cost_at, argnums=2)(problem, base, d), (zero,), (jnp.where(mask, v, 0.0),))
        return jnp.where(mask, hv[1], 0.0)

    def precondition(r: jax.Array) -> jax.Array:
        return jnp.where(mask, cho_solve(factor, r), 0.0)

    b = jnp.where(mask, b, 0.0)
    target = jnp.sqrt(jnp.finfo(dtype).eps) * jnp.linalg.norm(b)
    z = precondition(b)

    def running(state):
        _, r, _, _, k, curved = state
        return (k < dim) & curved & (jnp.linalg.norm(r) > target)

    def iteration(state):
        u, r, p, rz, k, _ = state
        hp = hvp(p)
        curvature = jnp.dot(p, hp)
        alpha = rz / jnp.where(curvature > 0, curvature, 1.0)
        u, r = u + alpha * p, r - alpha * hp
        z = precondition(r)
        rz_next = jnp.dot(r, z)
        return u, r, z + rz_next / rz * p, rz_next, k + 1, curvature > 0

    u, r, _, _, _, curved = jax.lax.while_loop(running, iteration, (zero, b, z, jnp.dot(b, z), 0, jnp.bool_(True)))
    return u, curved & (jnp.linalg.norm(r) <= target)


@full_precision
def _implicit_bwd(res, cts):
    """The implicit backward pass of :func:`solve` (its docstring states the rule)."""
    problem, init, config, select, free, x, h_gn, status = res
    ct_x, _, ct_lin = cts
    zero = jnp.zeros(x.shape[0], x.dtype)
    mask = jnp.ones(x.shape[0], bool) if free is None else free

    def lin_vjp(_):
        """The returned linearisation depends on the problem directly and through the values."""
        _, vjp = jax.vjp(lambda p, xf: _normal_equations(p, init.from_flat(xf), select)[select is not None], problem, x)
        return vjp(Linearization(*ct_lin))

    def implicit(_):
        # Most callers discard the linearisation (a plan's, the last update's): its VJP runs only when used.
        used = jnp.any(jnp.stack([jnp.any(a != 0) for a in ct_lin]))
        ct_p_lin, ct_x_lin = jax.lax.cond(used, lin_vjp, lambda _: (_zero_cotangent(problem), zero), None)
        base = init.from_flat(x)
        ct_d = jnp.where(mask, jax.vjp(lambda d: _moved(base, d).flat(), zero)[1](ct_x + ct_x_lin)[0], 0.0)
        u, ok = _solve_hessian(problem, base, h_gn, mask, ct_d)

        def stationarity(p: Problem, xf: jax.Array) -> jax.Array:
            """``u . gradient`` of the cost at ``xf``: a directional derivative (one forward pass)."""
            return jax.jvp(lambda d: _cost_at(p, init.from_flat(xf), d), (zero,), (u,))[1]

        # The free values move by -H^-1 d(gradient)/d(input): the inputs' cotangent is -d(u . gradient)/d(input).
        ct_p_imp, ct_x_imp = jax.vjp(stationarity, problem, x)[1](jnp.ones((), x.dtype))
        ct_problem = jax.tree.map(lambda a, b: a if a.dtype == jax.dtypes.float0 else a - b, ct_p_lin, ct_p_imp)
        ct_init = init.from_flat(jnp.where(mask, 0.0, ct_x + ct_x_lin - ct_x_imp))  # held entries pass through
        floats = [a for a in jax.tree.leaves((ct_problem, ct_init)) if a.dtype != jax.dtypes.float0]
        valid = ok & jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in floats]))
        return jax.tree.map(
            lambda a: a if a.dtype == jax.dtypes.float0 else jnp.where(valid, a, 0.0), (ct_problem, ct_init)
        )

    ct_problem, ct_init = jax.lax.cond(
        status == Status.CONVERGED, implicit, lambda _: _zero_cotangent((problem, init)), None
    )
    return ct_problem, ct_init, _zero_cotangent(config), _zero_cotangent(select), _zero_cotangent(free)


_implicit_lm.defvjp(_implicit_fwd, _implicit_bwd)


def _summary(state: _LMState) -> SolveStatus:
    """The :class:`SolveStatus` of an LM state (a still running one counts as ``MAX_ITERATIONS``)."""
    return SolveStatus(
        status=jnp.where(state.status == _RUNNING, Status.MAX_ITERATIONS, state.status).astype(jnp.int32),
        iterations=jnp.maximum(state.evaluations - 1, 0),
        accepted=state.accepted,
        initial_cost=state.initial_cost,
        final_cost=state.cost,
        lambda_final=state.lam,
        gradient_norm=jnp.max(jnp.abs(state.g)),
    )


@dataclasses.dataclass(frozen=True)
class _PriorResidual:
    """Residual ``R [x_1 (-) mean_1; ...; x_P (-) mean_P] + b`` of a :class:`DensePrior` (hashable by value,
    so a prior rebuilt at every slide keeps the compiled structure)."""

    kinds: tuple[str, ...]

    def __call__(self, *args: jax.Array) -> jax.Array:
        n = len(self.kinds)
        xs, means, (sqrt_info, offset) = args[:n], args[n : 2 * n], args[2 * n :]
        err = jnp.concatenate([_local(k, m, x) for k, m, x in zip(self.kinds, means, xs, strict=True)])
        return sqrt_info @ err + offset


@jdc.pytree_dataclass
class DensePrior:
    """Gaussian prior ``0.5 || R (x_s (-) mean) + b ||^2`` on a fixed list of variable slots ``s``.

    Its quadratic part is ``0.5 dx^T (R^T R) dx + (R^T b)^T dx`` in the tangent ``dx`` at ``mean``: the
    information matrix and gradient of the marginalised factors. A prior with ``R = 0`` carries no
    information and has the same structure, so the first window of a sliding estimator can use it and
    every window compiles once.

    Attributes:
        mean: per slot, the linearisation point in the group's storage form (``(3,)`` pose or ``(d,)``).
        sqrt_info: ``(P, P)`` square-root information ``R`` (``P`` = sum of the slots' tangent dims).
        offset: ``(P,)`` ``b``.
        slots: static ``((group, index), ...)`` the prior applies to.
        kinds: static kind of each slot.
    """

    mean: tuple[jax.Array, ...]
    sqrt_info: jax.Array
    offset: jax.Array
    slots: jdc.Static[tuple[Slot, ...]]
    kinds: jdc.Static[tuple[str, ...]]

    @staticmethod
    def create(values: Values, slots: Sequence[Slot], sqrt_info: jax.Array | None = None) -> DensePrior:
        """A prior about ``values`` at ``slots`` with square-root information ``sqrt_info`` ``(P, P)``
        (default zero: no information) and zero offset."""
        slots = tuple((str(name), int(i)) for name, i in slots)
        dim = len(values.slot_indices(slots))
        dtype = jnp.result_type(float)
        sqrt_info = jnp.zeros((dim, dim), dtype) if sqrt_info is None else jnp.asarray(sqrt_info, dtype)
        return DensePrior(
            mean=tuple(values[name][i] for name, i in slots),
            sqrt_info=sqrt_info,
            offset=jnp.zeros(dim, dtype),
            slots=slots,
            kinds=tuple(values.kind(name) for name, _ in slots),
        )

    def with_slots(self, slots: Sequence[Slot]) -> DensePrior:
        """The same prior applied to other slots (same kinds and sizes), e.g. ``("g", 1) -> ("g", 0)``
        when the next window starts one step later."""
        slots = tuple((str(name), int(i)) for name, i in slots)
        if len(slots) != len(self.slots):
            raise ValueError(f"{len(slots)} slots given for a prior on {len(self.slots)}")
        return dataclasses.replace(self, slots=slots)

    def factor(self) -> FactorGroup:
        """This prior as a one-instance :class:`FactorGroup` (unit sigmas, no robust loss)."""
        return FactorGroup.create(
            _PriorResidual(self.kinds),
            [(name, jnp.array([i])) for name, i in self.slots],
            data=(*(m[None] for m in self.mean), self.sqrt_info[None], self.offset[None]),
            sigma=jnp.ones_like(self.offset),
        )


def _psd_eigen(a: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Equilibrated eigen-decomposition of a symmetric PSD matrix: ``a = S^-1 U diag(l) U^T S^-1``.

    ``S = diag(1/sqrt(diag(a)))`` (1 where the diagonal is zero) brings the diagonal to one first, so
    variables of very different information (a pose known to 1 mm next to a poorly known parameter) keep
    their small eigenvalues in float32. Returns ``(l, U, s, keep)``, ``s`` the diagonal of ``S`` and
    ``keep`` the eigenvalues above ``size * eps * max(l)`` (the others are treated as zero).
    """
    d = jnp.diagonal(a)
    s = jnp.where(d > 0, 1.0 / jnp.sqrt(jnp.where(d > 0, d, 1.0)), 1.0)
    scaled = s[:, None] * a * s[None, :]
    evals, evecs = jnp.linalg.eigh(0.5 * (scaled + scaled.T))
    tol = a.shape[0] * jnp.finfo(a.dtype).eps * jnp.maximum(jnp.max(evals), jnp.finfo(a.dtype).tiny)
    return evals, evecs, s, evals > tol


def touching(problem: Problem, drop: Sequence[Slot]) -> tuple[jax.Array, ...]:
    """Per factor group, the ``(M,)`` bool mask of the instances that touch a ``drop`` slot (the
    ``select`` of :func:`solve_and_linearize` for a later :func:`marginalize_linearized`)."""
    dropped_by_group: dict[str, list[int]] = {}
    for name, i in drop:
        dropped_by_group.setdefault(name, []).append(i)
    masks = []
    for fg in problem.factors:
        hit = jnp.zeros(fg.num_factors, bool)
        for name, idx in zip(fg.variables, fg.indices, strict=True):
            if name in dropped_by_group:
                hit = hit | jnp.isin(idx, jnp.asarray(dropped_by_group[name]))
        masks.append(hit)
    return tuple(masks)


@functools.partial(jax.jit, static_argnames=("drop", "keep"))
@full_precision
def marginalize(problem: Problem, values: Values, drop: tuple[Slot, ...], keep: tuple[Slot, ...]) -> DensePrior:
    """Eliminate the ``drop`` slots into a :class:`DensePrior` on the ``keep`` slots.

    The factors of ``problem`` that touch a dropped slot (:func:`touching`) are linearised at ``values``
    and eliminated by :func:`marginalize_linearized`. Exact for linear-Gaussian factors; otherwise a
    linearisation at ``values``.

    Args:
        problem: the current window's factors.
        values: the linearisation point (normally the current window's solution).
        drop: static slots to eliminate.
        keep: static slots of the prior: every variable that a factor touching ``drop`` also touches must
            be listed here (information to any other variable is lost).

    Returns:
        The prior about ``values`` at ``keep``; move it with :meth:`DensePrior.with_slots` to the slots of
        the next window and add :meth:`DensePrior.factor` to its problem.
    """
    # The masked problem has the structure of ``problem``, so this reuses the solver's traced linearisation.
    masked = tuple(
        dataclasses.replace(fg, active=jnp.where(hit if fg.active.ndim == 1 else hit[:, None], fg.active, 0.0))
        for fg, hit in zip(problem.factors, touching(problem, drop), strict=True)
    )
    lin, _ = _normal_equations(Problem(masked), values, None)
    return marginalize_linearized(lin, values, drop, keep)


@full_precision
def marginalize_linearized(
    lin: Linearization, values: Values, drop: Sequence[Slot], keep: Sequence[Slot]
) -> DensePrior:
    """The Schur step of :func:`marginalize` on given normal equations: ``lin`` must hold exactly the
    factors that touch ``drop``, linearised at ``values`` (e.g. from :func:`solve_and_linearize` with
    ``select=touching(problem, drop)``, which saves tracing the factors a second time).

    The dropped block is eliminated by the Schur complement ``H' = H_kk - H_kd H_dd^+ H_dk``,
    ``g' = g_k - H_kd H_dd^+ g_d`` (``+``: pseudo-inverse, so an unconstrained dropped direction does
    not produce NaN). The prior's square root comes from the equilibrated eigen-decomposition
    ``H' = S^-1 U diag(l) U^T S^-1`` (``S`` scales the diagonal to one): ``R = diag(sqrt(l)) U^T S^-1``,
    ``b = diag(1/sqrt(l)) U^T S g'`` (zero rows where ``l`` is numerically zero), so ``R^T R = H'`` and
    ``R^T b = g'`` even when a kept slot received no information and while kept slots differ in
    information by many orders of magnitude.
    """
    g, h = lin.g, lin.h
    di, ki = values.slot_indices(drop), values.slot_indices(keep)
    h_dd, h_dk, h_kk = h[np.ix_(di, di)], h[np.ix_(di, ki)], h[np.ix_(ki, ki)]
    h_dd_pinv = _psd_pinv(h_dd)
    h_marg = h_kk - h_dk.T @ h_dd_pinv @ h_dk
    g_marg = g[ki] - h_dk.T @ h_dd_pinv @ g[di]
    sqrt_info, offset = _square_root(h_marg, g_marg)
    prior = DensePrior.create(values, keep)
    return dataclasses.replace(prior, sqrt_info=sqrt_info, offset=offset)


# The eigen-decompositions of the Schur step are differentiated by custom rules: an eigenvector's derivative
# is unbounded where eigenvalues repeat (they do: x and y of a pose often carry the same information),
# while the quantities the next window uses are smooth.
@jax.custom_jvp
def _psd_pinv(a: jax.Array) -> jax.Array:
    """The pseudo-inverse of a symmetric PSD matrix (:func:`_psd_eigen`), differentiated at constant rank:
    ``-a^+ da a^+ + a^+^2 da (I - P) + (I - P) da a^+^2`` with ``P = a^+ a`` (Golub and Pereyra, 1973)."""
    evals, evecs, s, ok = _psd_eigen(a)
    inv_evals = jnp.where(ok, 1.0 / jnp.where(ok, evals, 1.0), 0.0)
    return s[:, None] * ((evecs * inv_evals) @ evecs.T) * s[None, :]


@_psd_pinv.defjvp
def _psd_pinv_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    pinv = _psd_pinv(a)
    null = jnp.eye(a.shape[0], dtype=a.dtype) - pinv @ a
    square = pinv @ pinv
    return pinv, -pinv @ da @ pinv + square @ da @ null + null @ da @ square


def _root(h: jax.Array, g: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(R, b, W)``: a prior's ``R``, ``b`` with ``R^T R = h``, ``R^T b = g`` (:func:`marginalize_linearized`)
    and ``W = R^+T``."""
    evals, evecs, s, ok = _psd_eigen(h)
    root = jnp.sqrt(jnp.where(ok, evals, 1.0))
    sqrt_info = jnp.where(ok[:, None], root[:, None] * evecs.T / s[None, :], 0.0)
    offset = jnp.where(ok, (evecs.T @ (s * g)) / root, 0.0)
    return sqrt_info, offset, jnp.where(ok[:, None], evecs.T * s[None, :] / root[:, None], 0.0)


@jax.custom_jvp
def _square_root(h: jax.Array, g: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(R, b)`` of :func:`_root`. ``R`` is unique only up to a rotation, and what a prior does depends only
    on ``R^T R``, ``R^T b`` and ``|b|``: the derivative is the one with ``dR = W dh (I - P / 2)``,
    ``db = W (dg - dR^T b)`` (``P = W^T R`` the projector on the range of ``h``), which moves those exactly
    while ``h`` keeps its rank and ``g`` its range (as a marginal of fewer residual rows than slots does)."""
    return _root(h, g)[:2]


@_square_root.defjvp
def _square_root_jvp(primals, tangents):
    (h, g), (dh, dg) = primals, tangents
    sqrt_info, offset, w = _root(h, g)
    d_sqrt_info = w @ dh - 0.5 * (w @ dh @ w.T) @ sqrt_info
    return (sqrt_info, offset), (d_sqrt_info, w @ (dg - d_sqrt_info.T @ offset))


@functools.partial(jax.jit, static_argnames=("slots",))
@full_precision
def covariance(problem: Problem, values: Values, slots: tuple[Slot, ...]) -> jax.Array:
    """``(P, P)`` marginal covariance of ``slots`` in tangent coordinates: the block of ``H^-1`` at
    ``values`` (Laplace approximation; right-perturbation tangent, so an SE(2) slot's covariance is in its
    own frame, order ``[vx, vy, omega]``). NaN when ``H`` is singular (a gauge freedom left open).

    ``H`` is equilibrated to a unit diagonal before its Cholesky factorisation, so that its rounding is
    relative to each variable's own information: an estimation window's diagonal spans eight orders of
    magnitude (4e8 for a 5e-5 m hinge, 4 for a log parameter of prior std 0.5)."""
    _, _, h = linearize(problem, values)
    idx = values.slot_indices(slots)
    scale = jax.lax.rsqrt(jnp.maximum(jnp.diag(h), jnp.finfo(h.dtype).tiny))  # S = diag(h)^-1/2
    selector = jnp.eye(h.shape[0], dtype=h.dtype)[:, idx] * scale[:, None]
    return scale[idx, None] * cho_solve(cho_factor(scale[:, None] * h * scale[None, :], lower=True), selector)[idx]
