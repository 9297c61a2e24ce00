"""The estimator's estimation windows solved by our LM against GTSAM's LM on the same factor graph.

The windows are the estimator's own (``EstimatorController.window_problem`` with ``future=0``: past steps only)
with the paper's estimation factors F_gp, F_tac (Cauchy-robust, sigma scaled by the MAP confidence),
F_cp, F_vp, F_fric, F_oc, F_cc and the estimator's default sigmas, on friction-model trajectories with
proprioception and tactile-MAP noise. GTSAM gets them through ``texterity_jax.estimation.gtsam_bridge``: every factor
instance a ``gtsam.CustomFactor`` whose error and Jacobians come from the same JAX residual function
(``jax.jacfwd``), the friction factor included; ``g`` and ``o`` are ``Pose2``, ``c`` and ``V`` vectors.

Tangent conventions (checked in the first test): GTSAM's ``Pose2.retract(v)`` in this wheel is ``x *
Pose2.Expmap(v)``, ``v = [vx, vy, omega]``, and ``localCoordinates`` is its ``Logmap``; the solver's SE(2)
update is ``x * jaxlie.SE2.exp(delta)`` with ``delta = [vx, vy, omega]``. Same right perturbation, same
order, so a Jacobian handed to GTSAM is the solver's and the two optimisers move in the same coordinates.
Vectors are ``x + delta`` in both.

The comparison runs in float64 (inside ``jax.enable_x64``: GTSAM needs float64 residuals, and float64
lets both optimisers converge to ~1e-9 of each other). Our float32 solve (the library's default dtype)
is then checked against the same GTSAM solutions: it agrees to ~1e-6.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import HULL, PRIOR, TRUTH, gtsam_lm_params, measured_state, noisy_measurements, pose_gaps

from texterity_jax import friction as fr
from texterity_jax.estimation import factors
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController
from texterity_jax.estimation.factors import ESTIMATION_FACTORS
from texterity_jax.estimation.gtsam_bridge import custom_factors, from_gtsam_values, keys_for, to_gtsam, to_gtsam_values
from texterity_jax.estimation.solver import LMConfig, Status, Values, linearize, solve
from texterity_jax.geometry import Floor, between, transform_points

WINDOWS, STEPS = 20, 20

TIGHT = LMConfig(max_iterations=300, cost_rtol=1e-15, step_tol=1e-13, grad_tol=0.0, lambda_max=1e14)
"""Our LM run to its limits (the estimator's own setting stops after 15 iterations)."""
FLOAT32 = LMConfig(max_iterations=300, cost_rtol=1e-9)
"""The same in float32, where the cost's rounding ends the solve near 1e-9 relative decrease."""


def _controller(steps: int) -> EstimatorController:
    """The estimator over ``steps`` past slots and no future ones."""
    return EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=steps, future=0))


def _windows(seed: int, count: int = WINDOWS) -> list[dict]:
    """``count`` windows of ``STEPS`` steps in the smooth regime of the friction model, with measurement
    noise, 10 % of the MAPs off by a whole grid cell (5 mm or 10 deg: the Cauchy loss's regime), MAP
    confidences in [0.3, 1] and 10 % of the steps without a MAP.

    Random grasps and gripper motions of ``friction.synthetic_data``, always pressing (the normal step
    is 0.1-1 mm into the floor), keeping the trajectories whose truth sticks or slides at every step
    (~75 % / 25 %) and never separates, switches contact or has a second hull vertex within 1 mm of the
    floor. Elsewhere the window cost is not smooth at its minimum: a lifting step puts it on the kink
    between separation and contact (a complementarity condition), and a face near the floor makes it
    jump where the lowest vertex (F_oc) or the contact vertex (F_fric) changes. Two LM implementations
    then stop at different points of a kink or in different pieces, so there is no single LM solution to
    compare. (On 20 unfiltered windows 14 ended so, 2e-5 to 0.16 rad apart; in two of them our LM stopped
    at a far higher cost than GTSAM's, 582 and 11,070 against 20 and 17: from a poor start its damping
    schedule, x2, x4, x8, ... on consecutive rejections, jumped from 3.3 to 210 past the damping around 1
    at which GTSAM's x10 schedule found a productive first step, and then crept into a discontinuity.)"""
    data, truth = fr.synthetic_data(seed, TRUTH, HULL, 5 * count, STEPS, lift=-0.1)
    hull = jnp.asarray(HULL)
    heights = np.sort(np.asarray(jax.vmap(jax.vmap(lambda o: transform_points(o, hull)))(truth.object))[..., 1], -1)
    modes = np.asarray(truth.mode)[:, 1:]
    smooth = (
        np.all(modes <= fr.Mode.SLIDE_NEG, 1)
        & ~np.asarray(truth.switched).any(1)
        & np.all(heights[..., 1] - heights[..., 0] > 1e-3, 1)
    )
    rng = np.random.default_rng(seed)
    out = []
    for b in np.flatnonzero(smooth)[:count]:
        g_meas, X_map = noisy_measurements(rng, data.gripper[b], truth.object[b])
        for t in np.flatnonzero(rng.random(STEPS) < 0.1):
            axis = rng.integers(0, 3)
            X_map[t, axis] += rng.choice([-1.0, 1.0]) * (5e-3 if axis < 2 else np.deg2rad(10.0))
        weight = np.where(rng.random(STEPS) < 0.1, 0.0, rng.uniform(0.3, 1.0, STEPS))
        out.append({"g": g_meas, "X": X_map, "w": weight, "modes": modes[b]})
    assert len(out) == count
    return out


def test_gtsam_pose2_chart_and_custom_factor_jacobians_match_the_solver():
    """GTSAM's Pose2 retract / local are the solver's ``x * Exp(v)`` / ``log(x^-1 y)`` (tangent ``[vx, vy,
    omega]``), and the Jacobians the bridge hands GTSAM are the central differences of the factor's error
    through GTSAM's own retract, for a friction factor (poses, contact vectors and V mixed)."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        x = rng.normal(size=(5, 3)) * [0.1, 0.1, 2.0]
        v = rng.normal(size=(5, 3)) * [0.05, 0.05, 0.5]
        ours = Values.create(se2={"x": x}).retract(jnp.asarray(v.ravel()))["x"]
        for i in range(5):
            moved = gtsam.Pose2(*x[i]).retract(v[i])
            np.testing.assert_allclose([moved.x(), moved.y(), moved.theta()], ours[i], atol=1e-12)
            local = gtsam.Pose2(*x[i]).localCoordinates(moved)
            np.testing.assert_allclose(local, between(jnp.asarray(x[i]), ours[i]), atol=1e-12)

        window = _windows(1)[0]
        ctrl = _controller(STEPS)
        state = measured_state(ctrl, window["g"], window["X"], window["w"])
        problem = ctrl.window_problem(state)
        keys = keys_for(state.values)
        (slots, factor), *_ = [(sl, f) for sl, f in custom_factors(problem, state.values, keys) if len(sl) == 7]
        assert [name for name, _ in slots] == ["g", "o", "c", "g", "o", "c", "v"]  # F_fric and F_cc of step 0 -> 1
        (sigma,) = [fg.sigma[0, :4] for fg in problem.factors if fg.residual is factors.measured_step]
        values = to_gtsam_values(state.values, keys, slots)
        jac, _ = factor.linearize(values).jacobian()  # whitened, columns in the order of the slots
        eps, col = 1e-7, 0
        for name, i in slots:
            key, se2 = keys[(name, i)], state.values.kind(name) == "se2"
            for k in range(3 if se2 else 2):
                err = []
                for sign in (1.0, -1.0):
                    d = np.zeros(3 if se2 else 2)
                    d[k] = sign * eps
                    shifted = gtsam.Values(values)
                    shifted.update(key, values.atPose2(key).retract(d) if se2 else values.atVector(key) + d)
                    err.append(factor.unwhitenedError(shifted))
                fd = (err[0] - err[1]) / (2 * eps) / np.asarray(sigma)
                np.testing.assert_allclose(jac[:, col], fd, rtol=1e-5, atol=1e-6 * np.abs(jac).max())
                col += 1
        assert col == jac.shape[1] == 18 and jac.shape[0] == 4  # the tie's rows are off


def _friction_modes(problem, values) -> np.ndarray:
    """``(M,)`` contact mode of every F_fric instance of ``problem`` at ``values``."""
    (fg,) = [f for f in problem.factors if f.residual is factors.measured_step]
    modes = []
    for m in range(fg.num_factors):
        g0, o0, c0, g1, _, _, v = (
            values[name][int(idx[m])] for name, idx in zip(fg.variables, fg.indices, strict=True)
        )
        floor = Floor(height=fg.data[1][m][0], normal_angle=fg.data[1][m][1])
        modes.append(int(fr.step(g0, o0, c0, g1, fr.FrictionParams.from_log(v), fg.data[0][m], floor).mode))
    return np.asarray(modes)


SMOOTH_GRADIENT = 1e-2
"""``max |g|`` below which a solution is a smooth minimum (cost per tangent unit; with the ~1e7
information of a 0.2 mm factor that is a position error of ~1e-9 m)."""


@pytest.mark.slow
def test_estimation_windows_match_gtsam_levenberg_marquardt():
    """On every window whose minimum is smooth, our LM and GTSAM's agree within 1e-4 m / 1e-4 rad (they do
    to ~1e-9) and reach the same cost. On the others (8 of these 20) the minimum lies on the boundary
    between sticking and sliding of some step of F_fric: the friction map is continuous there but its
    derivative jumps (and ``friction.step`` accepts a stick up to ``CONSISTENCY_RTOL`` outside the cone,
    so the map also jumps a little, ~1e-4 rad here). Gauss-Newton steps then keep leaving the boundary,
    both optimisers stop on it, at different points (up to ~5e-3 rad apart): there is no single LM
    solution to compare. The test checks that explanation for every such window (a 1e-12 step down our
    gradient flips that step's mode and raises the cost) and that at least half the windows are smooth."""
    gtsam = pytest.importorskip("gtsam")
    windows = _windows(0)
    rows, refs = [], []
    with jax.enable_x64(True):
        ctrl = _controller(STEPS)
        for b, window in enumerate(windows):
            state = measured_state(ctrl, window["g"], window["X"], window["w"])
            problem = ctrl.window_problem(state)
            active = {fg.residual: float(np.sum(fg.active)) for fg in problem.factors}
            assert all(active.get(f, 0.0) > 0 for f in ESTIMATION_FACTORS)

            values, status = solve(problem, state.values, TIGHT)
            assert int(status.status) == Status.CONVERGED, f"window {b}: {status}"
            cost, grad, _ = linearize(problem, values)
            smooth = float(jnp.max(jnp.abs(grad))) < SMOOTH_GRADIENT
            if not smooth:  # stopped on a stick / slide boundary of F_fric: the way down crosses it
                nudged = values.retract(-1e-12 * grad / jnp.linalg.norm(grad))
                flipped = np.flatnonzero(_friction_modes(problem, values) != _friction_modes(problem, nudged))
                assert flipped.size > 0 and float(linearize(problem, nudged)[0]) > float(cost), f"window {b}"

            gp = to_gtsam(problem, state.values)
            optimizer = gtsam.LevenbergMarquardtOptimizer(gp.graph, gp.initial, gtsam_lm_params(gtsam, True))
            result = optimizer.optimize()
            ref = from_gtsam_values(result, state.values, gp.keys)

            g_trn, g_rot = pose_gaps(values["g"], ref["g"])
            o_trn, o_rot = pose_gaps(values["o"], ref["o"])
            refs.append(ref)
            rows.append(
                {
                    "smooth": smooth,
                    "trn": max(g_trn, o_trn, float(np.abs(np.asarray(values["c"]) - ref["c"]).max())),
                    "rot": max(g_rot, o_rot),
                    "v": float(np.abs(np.asarray(values["v"]) - ref["v"]).max()),
                    "cost": float(gp.graph.error(to_gtsam_values(values, gp.keys))),
                    "cost_gtsam": float(gp.graph.error(result)),
                    "initial": float(gp.graph.error(gp.initial)),
                    "iterations": (int(status.iterations), int(optimizer.iterations())),
                    "modes": np.bincount(window["modes"], minlength=5).tolist(),
                }
            )
    print(
        f"\n{'window':>6s} {'smooth':>6s} {'d trn [m]':>10s} {'d rot [rad]':>11s} {'d logV':>9s} "
        f"{'cost':>10s} {'GTSAM':>10s}"
    )
    for b, r in enumerate(rows):
        print(
            f"{b:6d} {r['smooth']!s:>6s} {r['trn']:10.2e} {r['rot']:11.2e} {r['v']:9.2e} {r['cost']:10.5f} "
            f"{r['cost_gtsam']:10.5f} iterations {r['iterations']}, true modes {r['modes'][:3]}"
        )
    # float32 (the default dtype), run to convergence, on the smooth windows
    ctrl = _controller(STEPS)
    for window, r, ref in zip(windows, rows, refs, strict=True):
        if r["smooth"]:
            state = measured_state(ctrl, window["g"], window["X"], window["w"])
            values, status = solve(ctrl.window_problem(state), state.values, FLOAT32)
            assert values["o"].dtype == jnp.float32 and int(status.status) == Status.CONVERGED
            r["float32"] = max(*pose_gaps(values["g"], ref["g"]), *pose_gaps(values["o"], ref["o"]))
    print("float32 against GTSAM, smooth windows: largest difference", max(r.get("float32", 0.0) for r in rows))
    assert sum(r["smooth"] for r in rows) >= WINDOWS // 2
    for b, r in enumerate(rows):
        assert r["cost"] < 0.01 * r["initial"], f"window {b}: the solve did not get anywhere"
        if r["smooth"]:
            assert r["trn"] < 1e-4 and r["rot"] < 1e-4, f"window {b}: {r}"
            assert r["v"] < 1e-4, f"window {b}: {r}"
            assert abs(r["cost"] - r["cost_gtsam"]) <= 1e-9 * r["cost_gtsam"], f"window {b}: {r}"
            assert r["float32"] < 1e-4, f"window {b}: {r}"
