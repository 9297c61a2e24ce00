"""Tests of the generic Levenberg-Marquardt solver against independent float64 references.

References: SciPy ``least_squares`` on the same residuals written in NumPy in the ``(x, y, theta)``
parametrisation, NumPy IRLS, NumPy Schur complements, GTSAM (skipped when it is not installed).

The SE(2) residuals here are written elementwise, with a cancellation-free ``log`` (``_se2_log``):
jaxlie's ``SE2.log`` computes ``theta/2 * sin(theta) / (cos(theta) - 1)`` as written, which in float32
loses ~1e-3 relative precision for angles of a few milliradians (the size of a residual near an
optimum); with it the float32 solution would sit ~3e-5 from the float64 one for reasons that have nothing
to do with the solver. (Elementwise formulas also compile faster than jaxlie's matrix products.)
"""

from __future__ import annotations

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from estimation_helpers import gtsam_lm_params, pose_error
from hypothesis import given, settings
from hypothesis import strategies as st

from texterity_jax.estimation.solver import (
    DensePrior,
    FactorGroup,
    LMConfig,
    Problem,
    Status,
    Values,
    covariance,
    linearize,
    marginalize,
    solve,
)

TRACES: collections.Counter = collections.Counter()
"""How often each residual function below was traced (Python-executed): a compile counter."""

CONFIG = LMConfig(cost_rtol=1e-9)
"""Tighter than the default (robust losses converge linearly); float32 runs then stop on ``step_tol``."""


# --- residual functions (module level: their identity is part of the compiled structure) -----------------


def _relative(a, b) -> jax.Array:
    """``a^-1 b`` for ``(3,)`` poses ``[x, y, theta]`` (theta not wrapped)."""
    c, s = jnp.cos(a[2]), jnp.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, b[2] - a[2]])


def _se2_log(t) -> jax.Array:
    """``(3,)`` ``[vx, vy, omega]`` of the pose ``t = [x, y, theta]``, without small-angle cancellation."""
    theta = jnp.arctan2(jnp.sin(t[2]), jnp.cos(t[2]))
    half = 0.5 * theta
    small = jnp.abs(half) < 1e-3
    safe = jnp.where(small, 1.0, half)
    a = jnp.where(small, 1.0 - half * half / 3.0, safe / jnp.tan(safe))  # half / tan(half)
    return jnp.stack([a * t[0] + half * t[1], -half * t[0] + a * t[1], theta])


def between_residual(a, b, z):
    """``log(z^-1 a^-1 b)``: relative pose of ``b`` in ``a`` against the measurement ``z``."""
    TRACES["between"] += 1
    return _se2_log(_relative(z, _relative(a, b)))


def pose_prior_residual(x, z):
    """``log(z^-1 x)``."""
    TRACES["pose_prior"] += 1
    return _se2_log(_relative(z, x))


def odometry_residual(a, b, u):
    """Euclidean ``b - a - u``."""
    TRACES["odometry"] += 1
    return b - a - u


def position_residual(x, z):
    """Euclidean ``x - z``."""
    return x - z


def exp_curve_residual(p, t, y):
    """``(1,)``: ``p0 exp(p1 t) + p2 - y``."""
    return (p[0] * jnp.exp(p[1] * t) + p[2] - y)[None]


def line_residual(p, t, y):
    """``(1,)``: ``p0 t + p1 - y``."""
    return (p[0] * t + p[1] - y)[None]


def point_pose_residual(x, v, z):
    """``(2,)``: a point ``v`` (Euclidean) seen from pose ``x`` at ``z`` in the pose's frame; mixes kinds."""
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    d = v - x[:2]
    return jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) - z


# --- NumPy float64 references ---------------------------------------------------------------------------------


def np_compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def np_inverse(a):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def np_log(t):
    theta = np.arctan2(np.sin(t[2]), np.cos(t[2]))
    if abs(theta) < 1e-9:
        a, b = 1.0, 0.5 * theta
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta
    return np.concatenate([np.linalg.solve([[a, -b], [b, a]], t[:2]), [theta]])


def np_between(z, a, b):
    return np_log(np_compose(np_inverse(z), np_compose(np_inverse(a), b)))


# --- a pose graph -----------------------------------------------------------------------------------------------

SIG_ODO = np.array([0.05, 0.05, 0.02])
SIG_PRIOR = np.array([0.01, 0.01, 0.01])


def make_pose_graph(seed: int, n: int = 8, closures=((0, 4), (2, 7), (1, 6))):
    """A chain of ``n`` poses with odometry, loop closures and a prior on pose 0, noisy data and init."""
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for _ in range(n - 1):
        truth.append(np_compose(truth[-1], np.array([1.0, 0.1 * rng.normal(), 0.5 + 0.1 * rng.normal()])))
    truth = np.array(truth)
    pairs = [(i, i + 1) for i in range(n - 1)] + list(closures)
    meas = np.array(
        [np_compose(np_compose(np_inverse(truth[i]), truth[j]), rng.normal(size=3) * SIG_ODO) for i, j in pairs]
    )
    prior = truth[0] + rng.normal(size=3) * SIG_PRIOR
    init = truth + rng.normal(size=truth.shape) * np.array([0.2, 0.2, 0.1])
    return {"pairs": pairs, "meas": meas, "prior": prior, "init": init, "n": n}


def pose_graph_problem(graph, active=None) -> tuple[Problem, Values]:
    ia, ib = np.array(graph["pairs"]).T
    problem = Problem(
        (
            FactorGroup.create(between_residual, [("x", ia), ("x", ib)], (graph["meas"],), SIG_ODO, active=active),
            FactorGroup.create(pose_prior_residual, [("x", [0])], (graph["prior"][None],), SIG_PRIOR),
        )
    )
    return problem, Values.create(se2={"x": graph["init"]})


def scipy_pose_graph(graph) -> np.ndarray:
    """float64 solution of the same pose graph by SciPy on ``(x, y, theta)``."""

    def residuals(p):
        p = p.reshape(-1, 3)
        r = [np_between(z, p[i], p[j]) / SIG_ODO for z, (i, j) in zip(graph["meas"], graph["pairs"], strict=True)]
        r.append(np_log(np_compose(np_inverse(graph["prior"]), p[0])) / SIG_PRIOR)
        return np.concatenate(r)

    sol = scipy.optimize.least_squares(
        residuals, graph["init"].ravel(), jac="3-point", method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15
    )
    return sol.x.reshape(-1, 3)


@pytest.fixture(scope="module")
def graph():
    return make_pose_graph(1)


@pytest.fixture(scope="module")
def graph_reference(graph):
    return scipy_pose_graph(graph)


# --- tests -------------------------------------------------------------------------------------------------------


def test_values_layout_and_right_perturbation():
    v = Values.create(se2={"g": [[1.0, 2.0, np.pi / 2], [0.0, 0.0, 0.0]]}, euclidean={"V": [[1.0, 2.0]]})
    assert v.kinds == (("g", "se2"), ("V", "euclidean"))
    assert v.layout() == {"g": (0, 3), "V": (6, 2)}
    assert v.tangent_dim == 8
    assert list(v.slot_indices((("V", 0), ("g", 1)))) == [6, 7, 3, 4, 5]
    # delta = [vx, vy, omega] in the pose's own frame: vx moves a pose turned by 90 deg along +y of W.
    moved = v.retract(jnp.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.1, 1.0, -1.0]))
    np.testing.assert_allclose(moved["g"][0], [1.0, 2.5, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(moved["g"][1], [0.0, 0.0, 0.1], atol=1e-7)
    np.testing.assert_allclose(moved["V"], [[2.0, 1.0]])
    np.testing.assert_array_equal(v.set(V=jnp.zeros((1, 2)))["V"], 0.0)
    # flat: the coordinates where the tangent entries sit (slot_indices), and back
    flat = v.flat()
    np.testing.assert_array_equal(flat[v.slot_indices((("g", 1), ("V", 0)))], [0.0, 0.0, 0.0, 1.0, 2.0])
    np.testing.assert_array_equal(flat, np.concatenate([np.ravel(v["g"]), np.ravel(v["V"])]))
    back = v.from_flat(flat + 1.0)
    assert back.kinds == v.kinds
    np.testing.assert_array_equal(back["g"], v["g"] + 1.0)
    np.testing.assert_array_equal(back["V"], v["V"] + 1.0)
    with pytest.raises(ValueError):
        v.set(V=jnp.zeros((2, 2)))
    with pytest.raises(ValueError):
        Values.create(se2={"g": np.zeros((3, 2))})


@jax.jit
def _whitened(problem: Problem, values: Values) -> tuple[jax.Array, jax.Array]:
    """``(R,)`` whitened residuals of all factors and their ``(R, D)`` Jacobian along the exact retraction
    ``values (+) delta``, built without the solver's machinery (plain vmap, jacfwd and stacking)."""

    def whitened(delta):
        moved = values.retract(delta)
        rows = []
        for fg in problem.factors:
            args = [moved[name][idx] for name, idx in zip(fg.variables, fg.indices, strict=True)]
            rows.append((jax.vmap(fg.residual)(*args, *fg.data) / fg.sigma).ravel())
        return jnp.concatenate(rows)

    zero = jnp.zeros(values.tangent_dim)
    return whitened(zero), jax.jacfwd(whitened)(zero)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_linearization_matches_an_independent_jacobian(seed):
    """Cost, ``g = J^T W r`` and ``H = J^T W J`` against a Jacobian of the stacked whitened residuals along
    the exact retraction, with NumPy Huber weights: checks the tangent layout, the right-perturbation
    Jacobians of both kinds, the robust weights and the scatter-add assembly."""
    rng = np.random.default_rng(seed)
    poses = rng.normal(size=(3, 3)) * np.array([1.0, 1.0, 2.0])
    values = Values.create(se2={"x": poses}, euclidean={"p": rng.normal(size=(2, 2))})
    k = 1.0
    problem = Problem(
        (
            FactorGroup.create(
                point_pose_residual,
                [("x", [0, 1, 2, 2]), ("p", [0, 1, 0, 1])],
                (rng.normal(size=(4, 2)),),
                [0.5, 0.2],
                loss="huber",
                loss_scale=k,
            ),
            FactorGroup.create(pose_prior_residual, [("x", [0, 2])], (poses[[1, 0]],), [0.3, 0.2, 0.1]),
        )
    )
    cost, g, h = linearize(problem, values)
    r, jac = (np.asarray(a, np.float64) for a in _whitened(problem, values))
    e = np.linalg.norm(r[:8].reshape(4, 2), axis=1)
    w = np.r_[np.repeat(np.minimum(1.0, k / e), 2), np.ones(6)]
    rho = np.where(e <= k, 0.5 * e**2, k * e - 0.5 * k**2)
    np.testing.assert_allclose(cost, rho.sum() + 0.5 * np.sum(r[8:] ** 2), rtol=1e-5)
    np.testing.assert_allclose(g, jac.T @ (w * r), rtol=1e-4, atol=1e-5 * np.abs(g).max())
    np.testing.assert_allclose(h, jac.T @ (w[:, None] * jac), rtol=1e-4, atol=1e-5 * np.abs(h).max())


def test_pose_graph_matches_float64_scipy(graph, graph_reference):
    problem, init = pose_graph_problem(graph)
    values, status = solve(problem, init, CONFIG)
    assert int(status.status) == Status.CONVERGED
    assert pose_error(values["x"], graph_reference) < 1e-5
    assert float(status.final_cost) < float(status.initial_cost)


def test_pose_graph_float64_mode(graph, graph_reference):
    """The solver follows the default float dtype: with x64 on, the same problem is solved in float64."""
    with jax.enable_x64(True):
        problem, init = pose_graph_problem(graph)
        values, status = solve(problem, init, LMConfig(cost_rtol=1e-14))
        assert values["x"].dtype == jnp.float64
        assert int(status.status) == Status.CONVERGED
        assert pose_error(values["x"], graph_reference) < 1e-7


def test_curve_fit_matches_scipy():
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 2.0, 40)
    truth = np.array([1.5, -1.2, 0.3])
    y = truth[0] * np.exp(truth[1] * t) + truth[2] + rng.normal(0.0, 0.01, t.shape)
    sigma = 0.01
    problem = Problem((FactorGroup.create(exp_curve_residual, [("p", np.zeros(40, int))], (t, y), [sigma]),))
    p0 = np.array([1.0, -0.5, 0.0])
    values, status = solve(problem, Values.create(euclidean={"p": p0[None]}), CONFIG)
    ref = scipy.optimize.least_squares(
        lambda p: (p[0] * np.exp(p[1] * t) + p[2] - y) / sigma, p0, xtol=1e-15, ftol=1e-15, gtol=1e-15
    ).x
    assert int(status.status) == Status.CONVERGED
    np.testing.assert_allclose(values["p"][0], ref, atol=2e-5)
    np.testing.assert_allclose(
        float(status.final_cost), 0.5 * np.sum(((ref[0] * np.exp(ref[1] * t) + ref[2] - y) / sigma) ** 2), rtol=1e-4
    )


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_scalar_residuals_match_scipy(loss):
    """For scalar residuals GTSAM's per-factor loss and SciPy's per-residual loss coincide."""
    rng = np.random.default_rng(4)
    t = np.linspace(-1.0, 1.0, 36)
    y = 0.7 * t - 0.2 + rng.normal(0.0, 0.05, t.shape)
    y[::6] += rng.choice([-1.0, 1.0], 6) * rng.uniform(0.5, 1.5, 6)  # outliers
    sigma, k = 0.05, 1.5
    problem = Problem(
        (FactorGroup.create(line_residual, [("p", np.zeros(36, int))], (t, y), [sigma], loss=loss, loss_scale=k),)
    )
    p0 = np.array([0.5, 0.0])
    values, status = solve(problem, Values.create(euclidean={"p": p0[None]}), CONFIG)
    ref = scipy.optimize.least_squares(
        lambda p: (p[0] * t + p[1] - y) / sigma, p0, loss=loss, f_scale=k, xtol=1e-15, ftol=1e-15, gtol=1e-15
    )
    assert int(status.status) == Status.CONVERGED
    np.testing.assert_allclose(values["p"][0], ref.x, atol=1e-5)
    np.testing.assert_allclose(float(status.final_cost), ref.cost, rtol=1e-5)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_vector_residuals_match_numpy_irls(loss):
    """The loss acts on the whitened norm of each 2-D factor (GTSAM's noiseModel.Robust), checked against an
    IRLS fixed point in float64."""
    rng = np.random.default_rng(5)
    z = rng.normal([1.0, -2.0], 0.1, size=(20, 2))
    z[:6] = rng.uniform(-5.0, 5.0, size=(6, 2))
    sigma, k = 0.1, 1.345
    problem = Problem(
        (
            FactorGroup.create(
                position_residual, [("p", np.zeros(20, int))], (z,), [sigma, sigma], loss=loss, loss_scale=k
            ),
        )
    )
    x = np.median(z, axis=0)
    values, status = solve(problem, Values.create(euclidean={"p": x[None]}), CONFIG)
    for _ in range(500):
        e = np.linalg.norm(x - z, axis=1) / sigma
        w = np.minimum(1.0, k / np.maximum(e, 1e-300)) if loss == "huber" else 1.0 / (1.0 + (e / k) ** 2)
        x = (w[:, None] * z).sum(0) / w.sum()
    assert int(status.status) == Status.CONVERGED
    np.testing.assert_allclose(values["p"][0], x, atol=1e-5)


def test_vmap_over_problems_equals_loop():
    graphs = [make_pose_graph(seed) for seed in range(8)]
    built = [pose_graph_problem(g) for g in graphs]
    problems = jax.tree.map(lambda *a: jnp.stack(a), *[p for p, _ in built])
    inits = jax.tree.map(lambda *a: jnp.stack(a), *[v for _, v in built])
    batch_values, batch_status = jax.vmap(solve, in_axes=(0, 0, None))(problems, inits, CONFIG)
    assert batch_values["x"].shape == (8, 8, 3)
    for k, (problem, init) in enumerate(built):
        values, status = solve(problem, init, CONFIG)
        assert pose_error(batch_values["x"][k], values["x"]) < 1e-5
        assert int(batch_status.status[k]) == int(status.status) == Status.CONVERGED
        np.testing.assert_allclose(batch_status.final_cost[k], status.final_cost, rtol=1e-4)


def test_jit_does_not_recompile_when_data_values_or_tolerances_change(graph):
    problem, init = pose_graph_problem(graph)
    solve(problem, init, CONFIG)
    before = (TRACES["between"], TRACES["pose_prior"])
    other = make_pose_graph(11)
    problem2, init2 = pose_graph_problem(other, active=np.r_[np.ones(9), 0.0])
    odo = problem2.factors[0]
    problem2 = Problem((dataclasses.replace(odo, sigma=odo.sigma * 2), problem2.factors[1]))
    for p, v, c in [(problem2, init2, CONFIG), (problem, init2, LMConfig(max_iterations=3, cost_rtol=1e-3))]:
        jax.block_until_ready(solve(p, v, c))
    assert (TRACES["between"], TRACES["pose_prior"]) == before


def test_status_converged_max_iterations_and_failed(graph):
    problem, init = pose_graph_problem(graph)
    _, status = solve(problem, init, CONFIG)
    assert int(status.status) == Status.CONVERGED and 0 < int(status.iterations) < 50
    far = Values.create(se2={"x": np.zeros((graph["n"], 3))})
    values, status = solve(problem, far, LMConfig(max_iterations=1))
    assert int(status.status) == Status.MAX_ITERATIONS and int(status.iterations) == 1
    assert float(status.final_cost) < float(status.initial_cost)
    bad = np.array(graph["init"])
    bad[3, 1] = np.nan
    values, status = solve(problem, Values.create(se2={"x": bad}), CONFIG)
    assert int(status.status) == Status.FAILED and int(status.iterations) == 0
    assert np.isnan(float(status.initial_cost))
    np.testing.assert_array_equal(np.asarray(values["x"]), bad.astype(np.float32))


def linear_residual(x, a, b):
    return (a @ x - b)[None]


def test_a_step_predicted_to_gain_under_the_tolerance_is_not_evaluated():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(30, 3))
    b = a @ np.array([0.5, -1.0, 2.0]) + rng.normal(0.0, 0.1, 30)
    problem = Problem((FactorGroup.create(linear_residual, [("x", np.zeros(30, int))], (a, b), [0.1]),))
    init = Values.create(euclidean={"x": np.zeros((1, 3))})
    # one (barely damped) Gauss-Newton step solves a linear problem; the next one is predicted to gain
    # about lambda^2 = 1e-8 of the first (~1e-4), under 1e-5 of the cost (~15): the solve ends without it
    values, status = solve(problem, init, LMConfig(cost_rtol=1e-5))
    assert int(status.status) == Status.CONVERGED and int(status.iterations) == 1
    np.testing.assert_allclose(values["x"][0], np.linalg.lstsq(a, b, rcond=None)[0], atol=1e-3)
    _, status = solve(problem, init, LMConfig(cost_rtol=0.0, max_iterations=5))
    assert int(status.iterations) > 1  # no tolerance: the next step is taken


def test_inactive_factor_is_the_same_as_no_factor(graph, graph_reference):
    """``active = 0`` removes an instance exactly, even one whose data is NaN; an active NaN fails cleanly."""
    n_pairs = len(graph["pairs"])
    poisoned = dict(graph, meas=np.array(graph["meas"]))
    poisoned["meas"][-1] = np.nan
    masked, status = solve(*pose_graph_problem(poisoned, active=np.r_[np.ones(n_pairs - 1), 0.0]), CONFIG)
    assert int(status.status) == Status.CONVERGED
    without = scipy_pose_graph(dict(graph, pairs=graph["pairs"][:-1], meas=graph["meas"][:-1]))
    assert pose_error(masked["x"], without) < 1e-5
    assert pose_error(without, graph_reference) > 1e-3  # the dropped closure mattered
    _, status = solve(*pose_graph_problem(poisoned), CONFIG)
    assert int(status.status) == Status.FAILED


def between_and_prior_residual(a, b, z, prior):
    """(6,): :func:`between_residual` stacked with :func:`pose_prior_residual` on ``a``."""
    return jnp.concatenate([between_residual(a, b, z), pose_prior_residual(a, prior)])


def test_per_row_active_switches_the_rows_of_a_stacked_residual(graph, graph_reference):
    """One group of stacked (between, prior on its first pose) residuals with per-row ``active``: the prior rows
    on for one instance at pose 0 only, the last closure's between rows off, and NaN data in every off row.
    The solution is the pose graph without that closure (SciPy): an off row contributes nothing, and its NaN
    never reaches the solve. A robust loss or a wrong shape is refused."""
    pairs = np.array(graph["pairs"])
    m = len(pairs)
    first_at_0 = int(np.flatnonzero(pairs[:, 0] == 0)[0])
    meas, prior = np.array(graph["meas"]), np.full((m, 3), np.nan)
    meas[-1] = np.nan
    prior[first_at_0] = graph["prior"]
    active = np.ones((m, 6))
    active[:, 3:] = 0.0
    active[first_at_0, 3:] = 1.0
    active[-1, :3] = 0.0
    sigma = np.concatenate([np.broadcast_to(SIG_ODO, 3), np.broadcast_to(SIG_PRIOR, 3)])
    variables = [("x", pairs[:, 0]), ("x", pairs[:, 1])]
    group = FactorGroup.create(between_and_prior_residual, variables, (meas, prior), sigma, active=active)
    values, status = solve(Problem((group,)), Values.create(se2={"x": graph["init"]}), CONFIG)
    assert int(status.status) == Status.CONVERGED
    without = scipy_pose_graph(dict(graph, pairs=graph["pairs"][:-1], meas=graph["meas"][:-1]))
    assert pose_error(values["x"], without) < 1e-5
    assert pose_error(without, graph_reference) > 1e-3  # the switched-off closure mattered
    with pytest.raises(ValueError, match="least squares"):
        FactorGroup.create(between_and_prior_residual, variables, (meas, prior), sigma, "huber", active=active)
    with pytest.raises(ValueError, match="sigma's shape"):
        FactorGroup.create(between_and_prior_residual, variables, (meas, prior), sigma, active=active[:, :5])


def sqrt_residual(p):
    """``(1,)``: ``sqrt(p) + p - 1``, NaN for ``p < 0``; zero at ``p = ((sqrt(5) - 1) / 2)^2``."""
    return jnp.sqrt(p) + p - 1.0


@pytest.mark.parametrize(("lambda_up", "rejections"), [(2.0, 4), (10.0, 3)])
def test_non_finite_candidates_are_rejected_and_damping_recovers(lambda_up, rejections):
    """From ``p = 9`` the Gauss-Newton step lands at ``p < 0`` where the residual is NaN: the step is rejected,
    the damping grows until a step stays in the domain, and the solve still converges.

    By hand: the damped step is ``-r / (J (1 + lambda))`` with ``r = 11``, ``J = 7/6``, so it stays in the domain
    once ``1 + lambda > 9.43 / 9``, ``lambda > 0.048``. From 1e-4 a rejection multiplies lambda by 2, 4, 8, 16
    (``lambda_up`` 2): 1e-4, 2e-4, 8e-4, 6.4e-3 are rejected, 0.102 is the first accepted step, and every step
    after it is taken. With ``lambda_up`` 10 the factors are 10, 20, 40: 1e-4, 1e-3, 0.02 are rejected, 0.8 is
    taken."""
    p0 = 9.0
    assert p0 - (np.sqrt(p0) + p0 - 1.0) / (0.5 / np.sqrt(p0) + 1.0) < 0.0  # the first step would be NaN
    problem = Problem((FactorGroup.create(sqrt_residual, [("p", [0])], (), [1.0]),))
    config = dataclasses.replace(CONFIG, lambda_up=lambda_up)
    values, status = solve(problem, Values.create(euclidean={"p": [[p0]]}), config)
    assert int(status.status) == Status.CONVERGED
    assert CONFIG.lambda_init == 1e-4
    assert int(status.iterations) - int(status.accepted) == rejections
    np.testing.assert_allclose(values["p"][0, 0], ((np.sqrt(5.0) - 1.0) / 2.0) ** 2, rtol=1e-5)


# --- marginalisation ----------------------------------------------------------------------------------------------


def chain_window(x0, u, z, z_on, prior: DensePrior) -> tuple[Problem, Values]:
    """A linear window over ``len(x0)`` 2-D states: odometry ``u`` (W-1, 2), measurements ``z`` (W, 2)
    switched by ``z_on``, and a dense prior."""
    w = len(x0)
    problem = Problem(
        (
            FactorGroup.create(
                odometry_residual, [("x", np.arange(w - 1)), ("x", np.arange(1, w))], (u,), [0.05, 0.05]
            ),
            FactorGroup.create(position_residual, [("x", np.arange(w))], (z,), [0.2, 0.2], active=z_on),
            prior.factor(),
        )
    )
    return problem, Values.create(euclidean={"x": x0})


def linear_chain_lstsq(u, z, z_on, mean0, sigma0) -> np.ndarray:
    """float64 full-batch solution of the linear chain of :func:`chain_window` (prior on state 0)."""
    n = len(z)
    rows, rhs = [], []
    for i in range(n - 1):
        row = np.zeros((2, 2 * n))
        row[:, 2 * i : 2 * i + 2], row[:, 2 * i + 2 : 2 * i + 4] = -np.eye(2), np.eye(2)
        rows.append(row / 0.05)
        rhs.append(u[i] / 0.05)
    for i in np.flatnonzero(z_on):
        row = np.zeros((2, 2 * n))
        row[:, 2 * i : 2 * i + 2] = np.eye(2)
        rows.append(row / 0.2)
        rhs.append(z[i] / 0.2)
    row = np.zeros((2, 2 * n))
    row[:, :2] = np.eye(2)
    rows.append(row / sigma0)
    rhs.append(mean0 / sigma0)
    return np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0].reshape(n, 2)


def test_marginal_prior_is_the_schur_complement_and_exact_for_a_linear_chain():
    rng = np.random.default_rng(7)
    steps, w = 10, 8
    truth = np.cumsum(rng.normal(0.3, 0.2, (steps, 2)), axis=0)
    u = np.diff(truth, axis=0) + rng.normal(0.0, 0.05, (steps - 1, 2))
    z = truth + rng.normal(0.0, 0.2, truth.shape)
    z_on = (np.arange(steps) % 3 == 0).astype(float)
    first = Values.create(euclidean={"x": np.tile(z[:1], (w, 1))})
    start_prior = DensePrior.create(first, (("x", 0),), sqrt_info=np.eye(2) / 0.1)  # x0 ~ N(z0, 0.1^2)

    full = linear_chain_lstsq(u, z, z_on, z[0], 0.1)

    problem, init = chain_window(np.zeros((w, 2)), u[: w - 1], z[:w], z_on[:w], start_prior)
    values, _ = solve(problem, init, CONFIG)
    traced = TRACES["odometry"]
    for start in range(1, steps - w + 1):
        prior = marginalize(problem, values, drop=(("x", 0),), keep=(("x", 1),))
        if start == 1:  # R^T R and R^T b against the dense NumPy Schur complement of the dropped factors
            a = np.zeros((6, 4))
            a[0:2, 0:2], a[2:4, 0:2], a[2:4, 2:4] = np.eye(2) / 0.1, -np.eye(2) / 0.05, np.eye(2) / 0.05
            a[4:6, 0:2] = np.eye(2) / 0.2 * z_on[0]
            x01 = np.asarray(values["x"][:2], np.float64).ravel()
            r = np.r_[(x01[:2] - z[0]) / 0.1, (x01[2:] - x01[:2] - u[0]) / 0.05, (x01[:2] - z[0]) / 0.2 * z_on[0]]
            h, g = a.T @ a, a.T @ r
            h_schur = h[2:, 2:] - h[2:, :2] @ np.linalg.solve(h[:2, :2], h[:2, 2:])
            g_schur = g[2:] - h[2:, :2] @ np.linalg.solve(h[:2, :2], g[:2])
            rr, bb = np.asarray(prior.sqrt_info, np.float64), np.asarray(prior.offset, np.float64)
            np.testing.assert_allclose(rr.T @ rr, h_schur, rtol=1e-4)
            np.testing.assert_allclose(rr.T @ bb, g_schur, atol=1e-3 * np.abs(h_schur).max())
        prior = prior.with_slots((("x", 0),))
        x_init = np.concatenate([np.asarray(values["x"][1:]), np.asarray(values["x"][-1:]) + u[start + w - 2]])
        sl = slice(start, start + w)
        problem, init = chain_window(x_init, u[start : start + w - 1], z[sl], z_on[sl], prior)
        values, status = solve(problem, init, CONFIG)
        assert int(status.status) == Status.CONVERGED
    # The last window (steps 2..9) has seen, through its prior, every factor of the full batch.
    np.testing.assert_allclose(values["x"], full[steps - w :], atol=1e-5)
    assert TRACES["odometry"] == traced  # every window, and every marginalisation, reused one compilation


def se2_chain(steps, seed):
    rng = np.random.default_rng(seed)
    truth = [np.array([0.0, 0.0, 0.3])]
    for _ in range(steps - 1):
        truth.append(np_compose(truth[-1], np.array([0.5, 0.05 * rng.normal(), 0.2 + 0.1 * rng.normal()])))
    truth = np.array(truth)
    meas = np.array(
        [
            np_compose(np_compose(np_inverse(truth[i]), truth[i + 1]), rng.normal(size=3) * SIG_ODO)
            for i in range(steps - 1)
        ]
    )
    absolute = truth + rng.normal(size=truth.shape) * 0.1
    init = truth + rng.normal(size=truth.shape) * np.array([0.05, 0.05, 0.02])
    return meas, absolute, init


def scipy_se2_chain(meas, absolute, init) -> np.ndarray:
    """float64 full-batch solution of the chain of :func:`se2_window` by SciPy."""

    def residuals(p):
        p = p.reshape(-1, 3)
        r = [np_between(z, p[i], p[i + 1]) / SIG_ODO for i, z in enumerate(meas)]
        r += [np_log(np_compose(np_inverse(a), x)) / 0.1 for a, x in zip(absolute, p, strict=True)]
        return np.concatenate(r)

    sol = scipy.optimize.least_squares(residuals, init.ravel(), jac="3-point", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return sol.x.reshape(-1, 3)


def se2_window(x0, meas, absolute, prior: DensePrior) -> tuple[Problem, Values]:
    w = len(x0)
    return Problem(
        (
            FactorGroup.create(between_residual, [("x", np.arange(w - 1)), ("x", np.arange(1, w))], (meas,), SIG_ODO),
            FactorGroup.create(pose_prior_residual, [("x", np.arange(w))], (absolute,), [0.1, 0.1, 0.1]),
            prior.factor(),
        )
    ), Values.create(se2={"x": x0})


def test_marginalisation_on_a_nonlinear_se2_chain_is_close_to_the_full_batch():
    """Linearised once at the window's solution, the marginal prior is not exact for SE(2). On this chain
    (poses 0.5 m apart, 0.2 rad turns, odometry sigmas 0.05 m / 0.02 rad, absolute sigmas 0.1) the last of
    three slides is 2.4e-5 from the float64 full batch when the solver runs in float64 and 2.8e-5 in float32:
    the linearisation, not the arithmetic, sets the gap. Tolerance 1e-4."""
    steps, w = 11, 8
    meas, absolute, init = se2_chain(steps, 8)
    uninformative = DensePrior.create(Values.create(se2={"x": init[:w]}), (("x", 0),))
    full = scipy_se2_chain(meas, absolute, init)
    problem, values = se2_window(init[:w], meas[: w - 1], absolute[:w], uninformative)
    values, _ = solve(problem, values, CONFIG)
    for start in range(1, steps - w + 1):
        prior = marginalize(problem, values, drop=(("x", 0),), keep=(("x", 1),)).with_slots((("x", 0),))
        x_init = np.concatenate([np.asarray(values["x"][1:]), init[start + w - 1 : start + w]])
        problem, values = se2_window(x_init, meas[start : start + w - 1], absolute[start : start + w], prior)
        values, status = solve(problem, values, CONFIG)
        assert int(status.status) == Status.CONVERGED
    assert pose_error(values["x"], full[steps - w :]) < 1e-4


def weak_link_residual(p, x):
    """``(1,)``: a scalar parameter ``p`` against the first coordinate of a 2-D state."""
    return p - x[:1]


def test_marginalize_keeps_weak_and_absent_information_and_covariance_matches_numpy():
    """Kept slots with information 1e9 times apart in float32: the weak parameter keeps its information (the
    decomposition is equilibrated), a slot no dropped factor touches gets exactly none (not NaN), and the
    covariance of the linear problem is the block of ``(A^T A)^-1``."""
    x = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 0.0]])
    u = np.array([[1.0, 0.4], [1.1, -0.4]]) + 0.01
    s_odo, s_link, s_prior = 1e-3, 30.0, 1e-3
    values = Values.create(euclidean={"x": x, "p": [[0.5]]})
    prior = DensePrior.create(values, (("x", 0),), np.eye(2) / s_prior)
    problem = Problem(
        (
            FactorGroup.create(odometry_residual, [("x", [0, 1]), ("x", [1, 2])], (u,), [s_odo, s_odo]),
            FactorGroup.create(weak_link_residual, [("p", [0]), ("x", [0])], (), [s_link]),
            prior.factor(),
        )
    )
    marg = marginalize(problem, values, drop=(("x", 0),), keep=(("x", 1), ("p", 0), ("x", 2)))
    r, b = np.asarray(marg.sqrt_info, np.float64), np.asarray(marg.offset, np.float64)
    assert np.all(np.isfinite(r)) and np.all(np.isfinite(b))
    np.testing.assert_array_equal(r[:, 3:], 0.0)  # x2: no dropped factor touches it
    # Dense NumPy reference. Tangent order: x0, x1, x2 (2 each), then p.
    a = np.zeros((7, 7))
    a[0:2, 0:2], a[0:2, 2:4] = -np.eye(2) / s_odo, np.eye(2) / s_odo
    a[2:4, 2:4], a[2:4, 4:6] = -np.eye(2) / s_odo, np.eye(2) / s_odo
    a[4, 6], a[4, 0] = 1.0 / s_link, -1.0 / s_link
    a[5:7, 0:2] = np.eye(2) / s_prior
    dropped = [0, 1, 4, 5, 6]  # the rows of the factors that touch x0
    h = a[dropped].T @ a[dropped]
    d, k = [0, 1], [2, 3, 6]
    h_schur = h[np.ix_(k, k)] - h[np.ix_(k, d)] @ np.linalg.solve(h[np.ix_(d, d)], h[np.ix_(d, k)])
    np.testing.assert_allclose((r.T @ r)[:3, :3], h_schur, rtol=1e-3, atol=1e-3 / s_link**2)
    np.testing.assert_allclose((r.T @ r)[2, 2], 1.0 / s_link**2, rtol=1e-3)  # weak, and still there
    cov = covariance(problem, values, (("p", 0), ("x", 2)))
    ref = np.linalg.inv(a.T @ a)[np.ix_([6, 4, 5], [6, 4, 5])]
    np.testing.assert_allclose(cov, ref, rtol=1e-3, atol=1e-3 * s_odo**2)


def test_against_gtsam_levenberg_marquardt(graph):
    """Same pose graph, sigmas and Huber loss on the loop closures as GTSAM's LM (float64)."""
    gtsam = pytest.importorskip("gtsam")
    n, pairs, meas = graph["n"], graph["pairs"], graph["meas"]
    odo, loops = pairs[: n - 1], pairs[n - 1 :]
    k = 1.0
    fg = gtsam.NonlinearFactorGraph()
    base = gtsam.noiseModel.Diagonal.Sigmas(SIG_ODO)
    robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    for (i, j), zij in zip(pairs, meas, strict=True):
        fg.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*zij), base if (i, j) in odo else robust))
    fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*graph["prior"]), gtsam.noiseModel.Diagonal.Sigmas(SIG_PRIOR)))
    initial = gtsam.Values()
    for i, p in enumerate(graph["init"]):
        initial.insert(i, gtsam.Pose2(*p))
    result = gtsam.LevenbergMarquardtOptimizer(fg, initial, gtsam_lm_params(gtsam)).optimize()
    ref = np.array([[result.atPose2(i).x(), result.atPose2(i).y(), result.atPose2(i).theta()] for i in range(n)])

    ia, ib = np.array(odo).T
    la, lb = np.array(loops).T
    problem = Problem(
        (
            FactorGroup.create(between_residual, [("x", ia), ("x", ib)], (meas[: n - 1],), SIG_ODO),
            FactorGroup.create(
                between_residual, [("x", la), ("x", lb)], (meas[n - 1 :],), SIG_ODO, loss="huber", loss_scale=k
            ),
            FactorGroup.create(pose_prior_residual, [("x", [0])], (graph["prior"][None],), SIG_PRIOR),
        )
    )
    values, status = solve(problem, Values.create(se2={"x": graph["init"]}), CONFIG)
    assert int(status.status) == Status.CONVERGED
    assert pose_error(values["x"], ref) < 1e-5
    np.testing.assert_allclose(float(status.final_cost), fg.error(result), rtol=1e-4)
