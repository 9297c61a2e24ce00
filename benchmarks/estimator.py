"""Continuous estimator-controller: time per receding-horizon update, batched windows, GTSAM on the same graph.

Measured in one run, on friction-model logs (``friction.synthetic_data``: random grasps and gripper
motions of a 5.2 x 1.6 cm hexagon; stick, slide, separation and contact switches all occur) with
proprioception noise (0.1 mm, 1 mrad) and a discrete filter over a full 5 mm / 10 deg lattice of 6,084
cells whose evidence is a synthetic single-shot likelihood (Gaussian, 5 mm / 10 deg, around the true
relative pose plus noise):

- ``EstimatorController.online_step`` (the step with the controller compiled in; 20 past + 10 future slots, a
  relative-orientation goal, the estimator's default LM settings): median time per update once the window is
  full (the lowest of 3 replays' medians), LM iterations per solve; the same updates through
  ``jax.jit(EstimatorController.step)``, replays alternating, for the ratio;
- the same step with no future slots and no planning phase (``plan=False``): the estimation graph alone
  (F_gp, F_tac, F_cp, F_vp, F_fric, F_oc, F_cc over 20 steps, marginalising the dropped step), the
  counterpart of a fixed-lag smoother;
- ``jax.vmap`` of the step over independent windows (one batched update of every window): windows/s;
- GTSAM 4.3 on the same estimation graph (every factor a ``gtsam.CustomFactor`` evaluated by our JAX
  residual, via ``texterity_jax.estimation.gtsam_bridge``, in float64): ``gtsam.BatchFixedLagSmoother`` with a
  20-step lag (it relinearises every factor of the window and marginalises the dropped step at each
  update) against our estimation-only step, and a batch ``LevenbergMarquardtOptimizer`` on a 20-step
  window against our ``solve`` on the same window from the same initial values. Both optimisers stop
  after 6 iterations or a relative cost decrease below 1e-3 (the estimation solve's settings), with
  Marquardt's diagonal damping.

    python benchmarks/estimator.py            # full: batches of 100 and 1,000 windows (and 10,000 on a GPU)
    python benchmarks/estimator.py --quick    # batch of 64 (1,000 on a GPU), shorter logs
    python benchmarks/estimator.py --batches 1000 10000    # other batch sizes

The script sizes XLA's CPU intra-op pool to one worker before JAX starts
(``texterity_jax.cpu_threads.limit_intra_op_threads``; ``--default-pool`` leaves XLA's one per CPU). On a CPU
the online update is timed in fresh processes, 5 with a pool of one and 5 with XLA's default pool, alternating
(``online_step_processes``; with the default pool of two, a 2-core host runs the update at one of two speeds,
decided per process); ``online_step`` is the median one of the pool of one.

Writes ``benchmarks/results/estimator.json`` (``estimator_gpu.json`` on a GPU).
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from texterity_jax.cpu_threads import intra_op_threads, limit_intra_op_threads

if __name__ == "__main__" and "--default-pool" not in sys.argv:
    limit_intra_op_threads(1)  # before anything below starts JAX

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import sample_times, write_result  # noqa: E402
from discrete import synthetic_grid  # noqa: E402

from texterity_jax import friction as fr  # noqa: E402
from texterity_jax.discrete import DiscreteModel  # noqa: E402
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal  # noqa: E402
from texterity_jax.estimation.factors import ESTIMATION_FACTORS, measured_step  # noqa: E402
from texterity_jax.estimation.solver import DensePrior, Problem, solve  # noqa: E402
from texterity_jax.geometry import Floor, compose, lowest_point, relative  # noqa: E402
from texterity_jax.perception.frontend import TactileFrontend  # noqa: E402

HULL = np.array([[-0.025, -0.005], [0.0, -0.008], [0.025, -0.004], [0.027, 0.005], [0.0, 0.008], [-0.024, 0.006]])
"""The object: a convex hexagon, 5.2 x 1.6 cm, in the object frame (m) (``tests/test_friction.py``'s)."""
TRUTH = fr.FrictionParams(150.0, 0.5)
PRIOR = fr.FrictionParams(100.0, 0.35)
GRIPPER_NOISE = np.array([1e-4, 1e-4, 1e-3])
MAP_NOISE = np.array([2.5e-3, 2.5e-3, 0.08])
EVIDENCE_SIGMA = np.array([5e-3, 5e-3, np.deg2rad(10.0)])
PAST, FUTURE = 20, 10
ROUNDS = 3
"""Replays of the log per online timing (the best round's median is reported)."""
LM = EstimatorConfig().lm
"""The estimator's LM settings of its estimation solve (6 iterations, relative cost decrease 1e-3)."""


def make_logs(n_logs: int, steps: int, seed: int = 0) -> dict:
    """``n_logs`` friction-model logs of ``steps`` steps: measured gripper poses ``(B, T, 3)``, noisy tactile
    relative poses ``(B, T, 3)`` (the centre of the synthetic evidence) and the true ones."""
    data, truth = fr.synthetic_data(seed, TRUTH, HULL, n_logs, steps)
    rng = np.random.default_rng(seed)
    gripper = np.asarray(data.gripper, np.float64)
    X = np.asarray(jax.vmap(relative)(data.gripper, truth.object), np.float64)
    return {
        "g": (gripper + rng.standard_normal(gripper.shape) * GRIPPER_NOISE).astype(np.float32),
        "X_noisy": (X + rng.standard_normal(X.shape) * MAP_NOISE).astype(np.float32),
        "X": X,
        "modes": np.asarray(truth.mode[:, 1:]),
    }


def lattice_model() -> DiscreteModel:
    """The discrete model over a full 13 x 13 x 36 lattice (5 mm, 10 deg): 6,084 cells."""
    poses, neighbors = synthetic_grid(13 * 13 * 36, keep=1.0)
    return DiscreteModel.create(poses, neighbors, HULL, Floor())


def evidence_for(model: DiscreteModel, X_noisy: np.ndarray) -> np.ndarray:
    """``(..., S)`` synthetic single-shot log-likelihoods: a Gaussian around each ``(..., 3)`` noisy pose."""
    cells = np.asarray(model.poses, np.float64)
    d = cells[None] - np.asarray(X_noisy, np.float64).reshape(-1, 1, 3)
    d[..., 2] = (d[..., 2] + np.pi) % (2 * np.pi) - np.pi
    ll = -0.5 * np.sum((d / EVIDENCE_SIGMA) ** 2, axis=-1)
    return ll.reshape(*np.shape(X_noisy)[:-1], len(cells)).astype(np.float32)


def controller(past: int = PAST, future: int = FUTURE) -> EstimatorController:
    return EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=past, future=future))


def frontend(model: DiscreteModel) -> TactileFrontend:
    """The tactile front-end of the lattice model: synthetic evidence, no masks (no registration)."""
    return TactileFrontend.create(model)


def goal_for(logs: dict, b: int = 0) -> Goal:
    """Turn the object by 0.2 rad in the grasp (relative angle only)."""
    X0 = logs["X"][b, 0]
    return Goal.create(relative=X0 + np.array([0.0, 0.0, 0.2]), relative_mask=(0.0, 0.0, 1.0))


_step = jax.jit(EstimatorController.step)
_estimation_step = jax.jit(functools.partial(EstimatorController.step, plan=False))
_batched_step = jax.jit(jax.vmap(EstimatorController.step, in_axes=(None, 0, 0, 0, None)))


def _replay(step, ctrl, goal, g, evidence, warm: int) -> tuple[list[float], list[int], list[int]]:
    """One replay of a log: wall times of the updates after ``warm`` steps (3 more as warm-up), LM iterations
    and statuses of the timed updates."""
    s = ctrl.empty_state()
    for t in range(warm):
        s, _ = step(ctrl, s, g[t], evidence[t], goal)
    jax.block_until_ready(s)
    steps = iter(range(warm, len(g)))
    iterations, statuses = [], []

    def update():
        nonlocal s
        t = next(steps)
        s, est = step(ctrl, s, g[t], evidence[t], goal)
        iterations.append(est.status.iterations)
        statuses.append(est.status.status)
        return s

    times = sample_times(update, repeats=len(g) - warm - 3, warmup=3)
    return times, [int(i) for i in iterations[3:]], [int(st) for st in statuses[3:]]


def time_online(ctrl, goal, g, evidence, warm: int, plan: bool = True, rounds: int = ROUNDS) -> dict:
    """Time per update of ``ctrl.online_step(plan)`` (the step with the controller compiled in) over the updates
    after ``warm`` steps (the window full); ``plan=False``: the estimation phase alone. The log is replayed
    ``rounds`` times; ``median_ms`` is the lowest of the rounds' medians (a shared host's stolen time inflates
    whole rounds), ``round_medians_ms`` all of them. ``jitted_*``: the same replays through
    ``jax.jit(EstimatorController.step)``, which passes the controller's arrays on every call, each round right
    after the bound step's. Iterations are those of the last round (every round solves the same problems)."""
    bound = ctrl.online_step(plan)
    steps = {"bound": lambda c, s, gp, e, go: bound(s, gp, e, go), "jitted": _step if plan else _estimation_step}
    replays = {name: [] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            replays[name].append(_replay(step, ctrl, goal, g, evidence, warm))
    medians = {name: [1e3 * statistics.median(times) for times, _, _ in r] for name, r in replays.items()}
    _, iterations, statuses = replays["bound"][-1]
    return {
        "median_ms": min(medians["bound"]),
        "round_medians_ms": medians["bound"],
        "min_ms": 1e3 * min(min(times) for times, _, _ in replays["bound"]),
        "jitted_median_ms": min(medians["jitted"]),
        "jitted_round_medians_ms": medians["jitted"],
        "updates": len(iterations),
        "iterations_median": statistics.median(iterations),
        "iterations_max": max(iterations),
        "max_iterations_hit": int(np.sum(np.asarray(statuses) == 1)),
    }


def measured_state(ctrl: EstimatorController, g, X):
    """The state of a full window of measured steps ``(P, 3)`` (zero prior, values initialised as ``step``
    initialises a new slot: ``o = g X``, ``c`` its lowest point; future slots repeat the last)."""
    P, F = ctrl.config.past, ctrl.config.future
    g, X = jnp.asarray(g, jnp.result_type(float)), jnp.asarray(X, jnp.result_type(float))
    o = compose(g, X)
    c = jax.vmap(lambda p: lowest_point(p, ctrl.hull, ctrl.floor)[1])(o).astype(g.dtype)
    src = np.concatenate([np.arange(P), np.full(F, P - 1)])
    s = ctrl.empty_state()
    values = s.values.set(g=g[src], o=o[src], c=c[src])
    prior_slots = tuple(s.prior.slots)
    return s._replace(
        values=values,
        g_measured=g,
        X_map=X,
        map_weight=jnp.ones(P, g.dtype),
        filled=jnp.ones(P, bool),
        first_slot=jnp.int32(0),
        prior=DensePrior.create(values, prior_slots),
        count=jnp.int32(P),
    )


_batched_measured_state = jax.jit(jax.vmap(measured_state, in_axes=(None, 0, 0)))


def time_batched(ctrl, goal, logs, model, batch: int) -> dict:
    """One vmapped ``step`` of ``batch`` independent full windows (each absorbs its next measurement)."""
    g, X = jnp.asarray(logs["g"][:batch, :PAST]), jnp.asarray(logs["X_noisy"][:batch, :PAST])
    s = _batched_measured_state(ctrl, g, X)
    evidence = [evidence_for(model, logs["X_noisy"][:batch, t]) for t in range(PAST, PAST + 5)]
    out = iter(range(5))
    iterations = []

    def update():
        nonlocal s
        k = next(out)
        s, est = _batched_step(ctrl, s, jnp.asarray(logs["g"][:batch, PAST + k]), jnp.asarray(evidence[k]), goal)
        iterations.append(np.asarray(est.status.iterations))
        return s

    times = sample_times(update, repeats=3, warmup=2)
    t = statistics.median(times)
    return {
        "batch": batch,
        "median_s": t,
        "windows_per_s": batch / t,
        "iterations_median": float(np.median(np.concatenate(iterations[2:]))),
        "iterations_max": int(np.max(np.concatenate(iterations[2:]))),
    }


def estimation_problem(ctrl0: EstimatorController, g, X) -> tuple[Problem, object]:
    """The estimation factors of a window of measured steps (``ctrl0`` has no future slots)."""
    state = measured_state(ctrl0, g, X)
    problem = Problem(tuple(fg for fg in ctrl0.window_problem(state).factors if fg.residual in ESTIMATION_FACTORS))
    (steps,) = [fg for fg in problem.factors if fg.residual is measured_step]
    assert not np.any(steps.active[:, 4:]), "a measured window has no tie"
    return problem, state.values


def gtsam_params(gtsam):
    """GTSAM's LM with the estimator's stopping rules and Marquardt (diagonal) damping like ours."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(LM.max_iterations))
    params.setRelativeErrorTol(float(LM.cost_rtol))
    params.setAbsoluteErrorTol(0.0)
    params.setDiagonalDamping(True)
    params.setlambdaUpperBound(1e10)
    return params


def time_gtsam(model, logs, n_windows: int) -> dict:
    """GTSAM's fixed-lag smoother over one log and batch LM on ``n_windows`` windows, against ours on the
    same estimation graph; ours in float32 (default), GTSAM's callbacks in float64."""
    import gtsam

    from texterity_jax.estimation.gtsam_bridge import custom_factors, keys_for, to_gtsam, to_gtsam_values

    steps = logs["g"].shape[1]
    ours_online = time_online(
        controller(model, future=0),
        Goal.create(),
        logs["g"][0],
        evidence_for(model, logs["X_noisy"][0]),
        PAST + 2,
        plan=False,
    )

    # batch LM on 20-step windows, same initial values
    ctrl0 = controller(model, future=0)
    windows = [estimation_problem(ctrl0, logs["g"][b, :PAST], logs["X_noisy"][b, :PAST]) for b in range(n_windows)]
    order = iter(list(range(n_windows)) * 4)
    ours_iterations = []

    def ours_batch():
        problem, init = windows[next(order)]
        values, status = solve(problem, init, LM)
        ours_iterations.append(int(status.iterations))
        return values

    ours_batch_times = sample_times(ours_batch, repeats=2 * n_windows, warmup=n_windows)

    with jax.enable_x64(True):
        ctrl0_64 = controller(model, future=0)
        graphs = []
        for b in range(n_windows):
            problem, init = estimation_problem(ctrl0_64, logs["g"][b, :PAST], logs["X_noisy"][b, :PAST])
            graphs.append(to_gtsam(problem, init))
        gtsam_iterations = []

        def gtsam_batch(b):
            gp = graphs[b]
            optimizer = gtsam.LevenbergMarquardtOptimizer(gp.graph, gp.initial, gtsam_params(gtsam))
            result = optimizer.optimize()
            gtsam_iterations.append(optimizer.iterations())
            return result

        gtsam_batch(0)  # compiles the factors' callbacks
        order_g = iter(list(range(n_windows)) * 2)
        gtsam_batch_times = sample_times(lambda: gtsam_batch(next(order_g)), repeats=n_windows, warmup=n_windows)

        # fixed-lag smoother over log 0: the factors of the whole log, fed step by step
        ctrl_log = controller(model, past=steps, future=0)
        problem, init = estimation_problem(ctrl_log, logs["g"][0], logs["X_noisy"][0])
        keys = keys_for(init)
        by_step: dict[int, list] = {}
        for slots, factor in custom_factors(problem, init, keys):
            by_step.setdefault(max((i for name, i in slots if name != "v"), default=0), []).append(factor)
        # one Python -> JAX callback: linearising a single step's (F_fric, F_cc) and slot's (F_gp, F_oc) factor
        (step_slots, step_factor), *_ = [(sl, f) for sl, f in custom_factors(problem, init, keys) if len(sl) == 7]
        (slot_slots, slot_factor), *_ = [(sl, f) for sl, f in custom_factors(problem, init, keys) if len(sl) == 3]
        callback_us = {
            name: 1e6 * statistics.median(sample_times(lambda f=f, v=v: f.linearize(v), repeats=200, warmup=5))
            for name, f, v in (
                ("measured_step", step_factor, to_gtsam_values(init, keys, step_slots)),
                ("measured_slot", slot_factor, to_gtsam_values(init, keys, slot_slots)),
            )
        }

        smoother = gtsam.BatchFixedLagSmoother(PAST - 0.5, gtsam_params(gtsam))
        smoother_times, smoother_iterations = [], []
        for t in range(steps):
            graph = gtsam.NonlinearFactorGraph()
            for factor in by_step.get(t, []):
                graph.add(factor)
            slots = [("g", t), ("o", t), ("c", t)] + ([("v", 0)] if t == 0 else [])
            new = to_gtsam_values(init, keys, slots)
            stamps = {keys[s]: float(t) for s in [*slots, ("v", 0)]}
            t0 = time.perf_counter()
            result = smoother.update(graph, new, stamps)
            smoother.calculateEstimate()
            elapsed = time.perf_counter() - t0
            if t >= PAST + 2:
                smoother_times.append(elapsed)
                smoother_iterations.append(result.getIterations())

    return {
        "ours_estimation_step": ours_online,
        "ours_batch_lm": {
            "median_ms": 1e3 * statistics.median(ours_batch_times),
            "iterations_median": statistics.median(ours_iterations),
        },
        "gtsam_batch_lm": {
            "median_ms": 1e3 * statistics.median(gtsam_batch_times),
            "iterations_median": statistics.median(gtsam_iterations),
        },
        "gtsam_fixed_lag": {
            "kind": "gtsam.BatchFixedLagSmoother (relinearises every factor of the window each update)",
            "median_ms": 1e3 * statistics.median(smoother_times),
            "updates": len(smoother_times),
            "iterations_median": statistics.median(smoother_iterations),
        },
        "factors_per_window": sum(len(by_step.get(t, [])) for t in range(PAST)),
        "callback_linearize_us": callback_us,
    }


POOL_PROCESSES = 5
"""Fresh processes per intra-op pool in which the online update is timed (CPU only)."""


def online_in_processes(quick: bool, n: int = POOL_PROCESSES) -> dict[str, list[dict]]:
    """:func:`time_online`'s record of the online update from ``n`` fresh processes of this script
    (``--online-only``) per pool, a pool of one and XLA's default alternating (so a host that gets busier
    or quieter meanwhile weighs on both alike)."""
    runs = {"pool_of_one": [], "default_pool": []}
    for _ in range(n):
        for name, flags in (("pool_of_one", []), ("default_pool", ["--default-pool"])):
            command = [sys.executable, __file__, "--online-only", *flags] + ["--quick"] * quick
            out = subprocess.run(command, capture_output=True, text=True, check=True)
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="batch of 64 on a CPU (1,000 on a GPU), shorter logs")
    parser.add_argument("--batches", type=int, nargs="+", help="the vmapped batch sizes (instead of the defaults)")
    parser.add_argument(
        "--default-pool", action="store_true", help="XLA's intra-op pool as it comes (one worker per CPU), not one"
    )
    parser.add_argument(
        "--online-only", action="store_true", help="print the online update's record as JSON and stop (no file)"
    )
    args = parser.parse_args()
    gpu = jax.default_backend() == "gpu"
    batches = ([1000] if gpu else [64]) if args.quick else [100, 1000] + ([10000] if gpu else [])
    batches = args.batches or batches
    steps = 40 if args.quick else 60
    model = lattice_model()
    logs = make_logs(max(batches), steps)
    goal = goal_for(logs)

    processes = None
    if gpu or args.online_only:
        evidence0 = evidence_for(model, logs["X_noisy"][0])
        online = time_online(controller(model), goal, logs["g"][0], evidence0, PAST + 2)
        online["intra_op_threads"] = intra_op_threads()
        if args.online_only:
            print(json.dumps(online))
            return
    else:  # a process's pool decides its speed: time in fresh ones, report the median one of a pool of one
        processes = online_in_processes(args.quick)
        for name, runs in processes.items():
            medians = ", ".join(f"{r['median_ms']:.2f}" for r in runs)
            print(f"step in {len(runs)} fresh processes, {name} ({runs[0]['intra_op_threads']} workers): {medians} ms")
        pool_of_one = sorted(processes["pool_of_one"], key=lambda r: r["median_ms"])
        online = pool_of_one[len(pool_of_one) // 2]
    print(
        f"online_step (20 past + 10 future): {online['median_ms']:.2f} ms median (jitted step "
        f"{online['jitted_median_ms']:.2f} ms), {online['iterations_median']} iterations (intra-op pool of "
        f"{online['intra_op_threads']})"
    )
    batched = [time_batched(controller(model), goal, logs, model, b) for b in batches]
    for r in batched:
        print(f"vmapped step, {r['batch']} windows: {r['median_s']:.3f} s, {r['windows_per_s']:.0f} windows/s")
    try:
        import gtsam  # noqa: F401

        comparison = time_gtsam(model, logs, 4 if args.quick else 8)
    except ImportError:
        comparison = None
        print("gtsam not installed: no GTSAM comparison")

    rows = [
        (
            "EstimatorController.online_step, 20 past + 10 future",
            f"{online['median_ms']:.2f} ms",
            online["iterations_median"],
            "",
        ),
        (
            "jax.jit(EstimatorController.step), same updates",
            f"{online['jitted_median_ms']:.2f} ms",
            online["iterations_median"],
            f"{online['jitted_median_ms'] / online['median_ms']:.2f}x",
        ),
    ]
    for r in batched:
        rows.append(
            (f"vmapped step, {r['batch']} windows", f"{r['windows_per_s']:.0f} windows/s", r["iterations_median"], "")
        )
    if comparison:
        c = comparison
        ratio_lag = c["gtsam_fixed_lag"]["median_ms"] / c["ours_estimation_step"]["median_ms"]
        ratio_lm = c["gtsam_batch_lm"]["median_ms"] / c["ours_batch_lm"]["median_ms"]
        c["ratio_fixed_lag"], c["ratio_batch_lm"] = ratio_lag, ratio_lm
        rows += [
            (
                "ours: estimation-only step (20 past)",
                f"{c['ours_estimation_step']['median_ms']:.2f} ms",
                c["ours_estimation_step"]["iterations_median"],
                "",
            ),
            (
                "GTSAM BatchFixedLagSmoother, lag 20",
                f"{c['gtsam_fixed_lag']['median_ms']:.2f} ms",
                c["gtsam_fixed_lag"]["iterations_median"],
                f"{ratio_lag:.1f}x ours",
            ),
            (
                "ours: solve, 20-step window",
                f"{c['ours_batch_lm']['median_ms']:.2f} ms",
                c["ours_batch_lm"]["iterations_median"],
                "",
            ),
            (
                "GTSAM LevenbergMarquardt, same window",
                f"{c['gtsam_batch_lm']['median_ms']:.2f} ms",
                c["gtsam_batch_lm"]["iterations_median"],
                f"{ratio_lm:.1f}x ours",
            ),
        ]
    print(f"\n{'case':48s} {'time':>18s} {'LM its':>7s}  ratio")
    for name, t, its, ratio in rows:
        print(f"{name:48s} {t:>18s} {its!s:>7s}  {ratio}")
    if comparison:
        us = comparison["callback_linearize_us"]
        print(
            f"GTSAM: {comparison['factors_per_window']} CustomFactors per window; one linearisation (Python -> JAX "
            f"callback) {us['measured_step']:.0f} us (a step: F_fric, F_cc), {us['measured_slot']:.0f} us (a slot: "
            "F_gp, F_oc)"
        )
    path = write_result(
        "estimator",
        {
            "quick": args.quick,
            "log": {"steps": steps, "modes": np.bincount(logs["modes"].ravel(), minlength=5).tolist()},
            "discrete_cells": model.num_cells,
            "online_step": online,
            "online_step_processes": processes,
            "batched_step": batched,
            "gtsam": comparison,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
