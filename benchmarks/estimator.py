"""Continuous estimator-controller: time per receding-horizon update, batched windows, GTSAM on the same graph.

Measured in one run, on friction-model logs (``friction.synthetic_data``: random grasps and gripper
motions of a 5.2 x 1.6 cm hexagon; stick, slide, separation and contact switches all occur) with
proprioception noise (0.1 mm, 1 mrad) and a discrete filter over a full 5 mm / 10 deg lattice of 6,084
cells whose evidence is a synthetic single-shot likelihood (Gaussian, 5 mm / 10 deg, around the true
relative pose plus noise):

- the online update ``control.loop.online_update(frontend, ctrl)``: the tactile front-end (the discrete
  filter over the lattice, the MAP's refinement, the twin choice) and the estimator-controller (20 past + 10
  future slots, a relative-orientation goal, the estimator's default LM settings), compiled with both bound
  in: median time per update once the window is full (the lowest of 3 replays' medians), LM iterations per
  solve; the same updates through ``jax.jit(control.loop.update)``, replays alternating, for the ratio; and
  the estimator's part alone, ``EstimatorController.online_step()`` on the front-end's measurements of the
  same log;
- the same update with no future slots and no planning phase (``plan=False``): the estimation graph alone
  (F_gp, F_tac, F_cp, F_vp, F_fric, F_oc, F_cc over 20 steps, marginalising the dropped step), the
  counterpart of a fixed-lag smoother, with and without the front-end;
- ``jax.vmap`` of ``update`` (front-end and estimator) over independent windows (one batched update of every
  window): windows/s;
- GTSAM 4.3 on the same estimation graph (every factor a ``gtsam.CustomFactor`` evaluated by our JAX
  residual, via ``texterity_jax.estimation.gtsam_bridge``, in float64): ``gtsam.BatchFixedLagSmoother`` with a
  20-step lag (it relinearises every factor of the window and marginalises the dropped step at each
  update) against our estimation-only update, and a batch ``LevenbergMarquardtOptimizer`` on a 20-step
  window against our ``solve`` on the same window from the same initial values. Both optimisers stop
  after 6 iterations or a relative cost decrease below 1e-3 (the estimation solve's settings), with
  Marquardt's diagonal damping.

    python benchmarks/estimator.py            # full: batches of 100 and 1,000 windows (and 10,000 on a GPU)
    python benchmarks/estimator.py --quick    # batch of 64 (1,000 on a GPU), shorter logs
    python benchmarks/estimator.py --batches 1000 10000    # other batch sizes
    python benchmarks/estimator.py --quick --out /tmp/estimator.json    # write the record elsewhere

The script sizes XLA's CPU intra-op pool to one worker before JAX starts
(``texterity_jax.cpu_threads.limit_intra_op_threads``; ``--default-pool`` leaves XLA's one per CPU). On a CPU
the online update is timed in fresh processes, 5 with a pool of one and 5 with XLA's default pool, alternating
(``online_step_processes``; with the default pool of two, a 2-core host runs the update at one of two speeds,
decided per process); ``online_step`` is the median one of the pool of one. (The record keeps the key names
``online_step`` / ``online_step_processes`` / ``batched_step`` that ``benchmarks/tables.py`` reads; they hold
the online update of front-end and estimator.)

Writes ``benchmarks/results/estimator.json`` (``estimator_gpu.json`` on a GPU), or ``--out``.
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
from common import machine_info, sample_times, write_result  # noqa: E402
from discrete import synthetic_grid  # noqa: E402

from texterity_jax import friction as fr  # noqa: E402
from texterity_jax.control.loop import online_update, update  # noqa: E402
from texterity_jax.discrete import DiscreteModel  # noqa: E402
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal  # noqa: E402
from texterity_jax.estimation.factors import ESTIMATION_FACTORS, measured_step  # noqa: E402
from texterity_jax.estimation.solver import DensePrior, Problem, solve  # noqa: E402
from texterity_jax.geometry import Floor, compose, lowest_point, relative  # noqa: E402
from texterity_jax.outputs import write_json  # noqa: E402
from texterity_jax.perception.frontend import FrontendState, TactileFrontend  # noqa: E402

HULL = np.array([[-0.025, -0.005], [0.0, -0.008], [0.025, -0.004], [0.027, 0.005], [0.0, 0.008], [-0.024, 0.006]])
"""The object: a convex hexagon, 5.2 x 1.6 cm, in the object frame (m) (``tests/estimation_helpers.py``'s)."""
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


_update = jax.jit(update)
_estimation_update = jax.jit(functools.partial(update, plan=False))
_batched_update = jax.jit(jax.vmap(update, in_axes=(None, None, 0, 0, 0, 0, None)))


def _replay(step, start, g, inputs, warm: int) -> tuple[list[float], list[int], list[int]]:
    """One replay of a log through ``step(carry, gripper_pose, input) -> (carry, estimate)`` from ``start``:
    wall times of the updates after ``warm`` steps (3 more as warm-up), LM iterations and statuses of the
    timed updates."""
    carry = start
    for t in range(warm):
        carry, _ = step(carry, g[t], inputs[t])
    jax.block_until_ready(carry)
    steps = iter(range(warm, len(g)))
    iterations, statuses = [], []

    def one_update():
        nonlocal carry
        t = next(steps)
        carry, est = step(carry, g[t], inputs[t])
        iterations.append(est.status.iterations)
        statuses.append(est.status.status)
        return carry

    times = sample_times(one_update, repeats=len(g) - warm - 3, warmup=3)
    return times, [int(i) for i in iterations[3:]], [int(st) for st in statuses[3:]]


def _updates(fn, frontend: TactileFrontend, ctrl: EstimatorController, goal: Goal):
    """``fn`` (``update``'s signature) as a ``_replay`` step over ``(front-end state, estimator state)``."""

    def step(carry, gripper_pose, evidence):
        fs, s, _, est = fn(frontend, ctrl, *carry, gripper_pose, evidence, goal)
        return (fs, s), est

    return step


def measurements_for(frontend: TactileFrontend, ctrl: EstimatorController, goal: Goal, g, evidence, plan: bool):
    """The front-end's measurement of every step of a log, as the online update makes them (each with the
    estimator's twin prediction)."""
    step = _update if plan else _estimation_update
    fs, s, out = frontend.empty_state(), ctrl.empty_state(), []
    for t in range(len(g)):
        fs, s, m, _ = step(frontend, ctrl, fs, s, g[t], evidence[t], goal)
        out.append(m)
    return out


def time_online(frontend, ctrl, goal, g, evidence, warm: int, plan: bool = True, rounds: int = ROUNDS) -> dict:
    """Time per update of ``online_update(frontend, ctrl, plan)`` (front-end and estimator compiled in) over
    the updates after ``warm`` steps (the window full); ``plan=False``: the estimation phase alone. The log is
    replayed ``rounds`` times; ``median_ms`` is the lowest of the rounds' medians (a shared host's stolen time
    inflates whole rounds), ``round_medians_ms`` all of them. ``jitted_*``: the same replays through
    ``jax.jit(update)``, which passes the models' arrays on every call, each round right after the bound
    update's. ``estimator_*``: the estimator's part alone, ``ctrl.online_step(plan)`` on the front-end's
    measurements of the same log. Iterations are those of the bound update's last round (every round solves
    the same problems)."""
    bound, estimator = online_update(frontend, ctrl, plan), ctrl.online_step(plan)
    measurements = measurements_for(frontend, ctrl, goal, g, evidence, plan)
    start = (frontend.empty_state(), ctrl.empty_state())
    runs = {
        "bound": (_updates(lambda fe, c, *a: bound(*a), frontend, ctrl, goal), start, evidence),
        "jitted": (_updates(_update if plan else _estimation_update, frontend, ctrl, goal), start, evidence),
        "estimator": (lambda s, gp, m: estimator(s, gp, m, goal), ctrl.empty_state(), measurements),
    }
    replays = {name: [] for name in runs}
    for _ in range(rounds):
        for name, (step, first, inputs) in runs.items():
            replays[name].append(_replay(step, first, g, inputs, warm))
    medians = {name: [1e3 * statistics.median(times) for times, _, _ in r] for name, r in replays.items()}
    _, iterations, statuses = replays["bound"][-1]
    return {
        "timed": "control.loop.online_update(frontend, ctrl): tactile front-end + estimator-controller",
        "median_ms": min(medians["bound"]),
        "round_medians_ms": medians["bound"],
        "min_ms": 1e3 * min(min(times) for times, _, _ in replays["bound"]),
        "jitted_median_ms": min(medians["jitted"]),
        "jitted_round_medians_ms": medians["jitted"],
        "estimator_median_ms": min(medians["estimator"]),
        "estimator_round_medians_ms": medians["estimator"],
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


def _running_frontend_state(frontend: TactileFrontend, batch: int) -> FrontendState:
    """``batch`` front-end states past the first step (the filter steps, it does not start over), with the
    empty state's uniform message."""
    fs = frontend.empty_state()._replace(count=jnp.int32(PAST))
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, *a.shape)), fs)


def time_batched(frontend, ctrl, goal, logs, model, batch: int) -> dict:
    """One vmapped ``update`` (front-end and estimator) of ``batch`` independent full windows (each absorbs
    its next frame)."""
    g, X = jnp.asarray(logs["g"][:batch, :PAST]), jnp.asarray(logs["X_noisy"][:batch, :PAST])
    state = (_running_frontend_state(frontend, batch), _batched_measured_state(ctrl, g, X))
    evidence = [evidence_for(model, logs["X_noisy"][:batch, t]) for t in range(PAST, PAST + 5)]
    out = iter(range(5))
    iterations = []

    def one_update():
        nonlocal state
        k = next(out)
        g_k, e_k = jnp.asarray(logs["g"][:batch, PAST + k]), jnp.asarray(evidence[k])
        fs, s, _, est = _batched_update(frontend, ctrl, *state, g_k, e_k, goal)
        state = (fs, s)
        iterations.append(np.asarray(est.status.iterations))
        return state

    times = sample_times(one_update, repeats=3, warmup=2)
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
        frontend(model),
        controller(future=0),
        Goal.create(),
        logs["g"][0],
        evidence_for(model, logs["X_noisy"][0]),
        PAST + 2,
        plan=False,
    )

    # batch LM on 20-step windows, same initial values
    ctrl0 = controller(future=0)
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
        ctrl0_64 = controller(future=0)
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
        ctrl_log = controller(past=steps, future=0)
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
    parser.add_argument("--out", type=Path, help="write the record here instead of benchmarks/results/")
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
        online = time_online(frontend(model), controller(), goal, logs["g"][0], evidence0, PAST + 2)
        online["intra_op_threads"] = intra_op_threads()
        if args.online_only:
            print(json.dumps(online))
            return
    else:  # a process's pool decides its speed: time in fresh ones, report the median one of a pool of one
        processes = online_in_processes(args.quick)
        for name, runs in processes.items():
            medians = ", ".join(f"{r['median_ms']:.2f}" for r in runs)
            workers = runs[0]["intra_op_threads"]
            print(f"update in {len(runs)} fresh processes, {name} ({workers} workers): {medians} ms")
        pool_of_one = sorted(processes["pool_of_one"], key=lambda r: r["median_ms"])
        online = pool_of_one[len(pool_of_one) // 2]
    print(
        f"online_update (front-end + estimator, 20 past + 10 future): {online['median_ms']:.2f} ms median "
        f"(jitted update {online['jitted_median_ms']:.2f} ms; the estimator alone {online['estimator_median_ms']:.2f}"
        f" ms), {online['iterations_median']} iterations (intra-op pool of {online['intra_op_threads']})"
    )
    batched = [time_batched(frontend(model), controller(), goal, logs, model, b) for b in batches]
    for r in batched:
        print(f"vmapped update, {r['batch']} windows: {r['median_s']:.3f} s, {r['windows_per_s']:.0f} windows/s")
    try:
        import gtsam  # noqa: F401

        comparison = time_gtsam(model, logs, 4 if args.quick else 8)
    except ImportError:
        comparison = None
        print("gtsam not installed: no GTSAM comparison")

    rows = [
        (
            "online_update (front-end + estimator), 20 + 10",
            f"{online['median_ms']:.2f} ms",
            online["iterations_median"],
            "",
        ),
        (
            "jax.jit(update), same updates",
            f"{online['jitted_median_ms']:.2f} ms",
            online["iterations_median"],
            f"{online['jitted_median_ms'] / online['median_ms']:.2f}x",
        ),
        (
            "ctrl.online_step() alone, same measurements",
            f"{online['estimator_median_ms']:.2f} ms",
            online["iterations_median"],
            f"{online['estimator_median_ms'] / online['median_ms']:.2f}x",
        ),
    ]
    for r in batched:
        rows.append(
            (f"vmapped update, {r['batch']} windows", f"{r['windows_per_s']:.0f} windows/s", r["iterations_median"], "")
        )
    if comparison:
        c = comparison
        ours = c["ours_estimation_step"]
        ratio_lag = c["gtsam_fixed_lag"]["median_ms"] / ours["median_ms"]
        ratio_lag_estimator = c["gtsam_fixed_lag"]["median_ms"] / ours["estimator_median_ms"]
        ratio_lm = c["gtsam_batch_lm"]["median_ms"] / c["ours_batch_lm"]["median_ms"]
        c["ratio_fixed_lag"], c["ratio_batch_lm"] = ratio_lag, ratio_lm
        c["ratio_fixed_lag_estimator"] = ratio_lag_estimator
        rows += [
            (
                "ours: estimation-only update (20 past)",
                f"{ours['median_ms']:.2f} ms",
                ours["iterations_median"],
                "",
            ),
            (
                "ours: the estimator alone, same",
                f"{ours['estimator_median_ms']:.2f} ms",
                ours["iterations_median"],
                "",
            ),
            (
                "GTSAM BatchFixedLagSmoother, lag 20",
                f"{c['gtsam_fixed_lag']['median_ms']:.2f} ms",
                c["gtsam_fixed_lag"]["iterations_median"],
                f"{ratio_lag:.1f}x / {ratio_lag_estimator:.1f}x ours",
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
    record = {
        "quick": args.quick,
        "log": {"steps": steps, "modes": np.bincount(logs["modes"].ravel(), minlength=5).tolist()},
        "discrete_cells": model.num_cells,
        "online_step": online,
        "online_step_processes": processes,
        "batched_step": batched,
        "gtsam": comparison,
    }
    if args.out is None:
        path = write_result("estimator", record)
    else:
        path = write_json(args.out, {"machine": machine_info(), **record})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
