"""Online multi-hypothesis estimation: time per update with K = 2 hypotheses against one, beside GTSAM's iSAM2.

Measured in one run, on the estimator benchmark's friction-model log and lattice front-end
(``benchmarks/estimator.py``: a 5.2 x 1.6 cm hexagon, 6,084-cell discrete filter, synthetic single-shot
evidence, 20 past + 10 future slots, a relative-orientation goal):

- the online update ``control.loop.online_update(frontend, ctrl, hypotheses=...)``, front-end and
  estimator-controller compiled in, with one window (today's single-hypothesis path) and with
  ``control.hypotheses.MultiHypothesis(count=2)`` (two windows planning on both, their estimator steps one
  after another on a CPU: ``k2``) and with ``MultiHypothesis(count=2, vmapped=True)`` (one vmapped step:
  ``k2_vmapped``), replays alternating; median time per update once the window is full (the lowest of 3 replays'
  medians); the same with estimation alone (``plan=False``);
- GTSAM's incremental smoother on the same estimation graph (every factor a ``gtsam.CustomFactor`` evaluated
  by our JAX residual, ``texterity_jax.estimation.gtsam_bridge``, float64):
  ``gtsam.IncrementalFixedLagSmoother`` (iSAM2 with a 20-step lag: it relinearises only the variables whose
  linearisation point moved, and marginalises the dropped step) fed the log step by step; one smoother is
  one hypothesis, two hypotheses cost two.

    python benchmarks/multi_hypothesis.py                    # writes benchmarks/results/multi_hypothesis.json
    python benchmarks/multi_hypothesis.py --out /tmp/m.json  # elsewhere (on a GPU: multi_hypothesis_gpu.json)

The script sizes XLA's CPU intra-op pool to one worker before JAX starts, as ``benchmarks/estimator.py`` does
for the single-hypothesis update it is compared with (the library's online setting,
``texterity_jax.cpu_threads.limit_intra_op_threads``); ``--default-pool`` leaves XLA's one per CPU. The record
names the pool's size.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from texterity_jax.cpu_threads import intra_op_threads, limit_intra_op_threads

if __name__ == "__main__" and "--default-pool" not in sys.argv:
    limit_intra_op_threads(1)  # before anything below starts JAX

import jax  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import estimator as bench  # noqa: E402
from common import machine_info, write_result  # noqa: E402

from texterity_jax.control.hypotheses import MultiHypothesis  # noqa: E402
from texterity_jax.control.loop import empty_state, online_update  # noqa: E402
from texterity_jax.estimation.estimator import Goal  # noqa: E402
from texterity_jax.outputs import write_json  # noqa: E402

ROUNDS = 3


def time_updates(frontend, ctrl, goal, g, evidence, warm: int, plan: bool, rounds: int = ROUNDS) -> dict:
    """Per-update times (ms) of the online update with one window and with two hypotheses (the default
    tracker and the vmapped one), replays of the log alternating; ``median_ms``: the lowest round median of
    each, with the LM iterations of the last."""
    runs = {}
    trackers = (("k1", None), ("k2", MultiHypothesis(count=2)), ("k2_vmapped", MultiHypothesis(count=2, vmapped=True)))
    for name, hyp in trackers:
        bound = online_update(frontend, ctrl, plan, hyp)

        def step(carry, gripper_pose, ev, bound=bound):
            fs, s, _, est = bound(*carry, gripper_pose, ev, goal)
            return (fs, s), est

        runs[name] = (step, (frontend.empty_state(), empty_state(ctrl, hyp)))
    medians = {name: [] for name in runs}
    iterations = {}
    for _ in range(rounds):
        for name, (step, start) in runs.items():
            times, its, _ = bench._replay(step, start, g, evidence, warm)
            medians[name].append(1e3 * statistics.median(times))
            iterations[name] = statistics.median(its)
    return {
        name: {"median_ms": min(m), "round_medians_ms": m, "iterations_median": iterations[name]}
        for name, m in medians.items()
    }


def time_isam2(logs: dict, warm: int) -> dict:
    """``gtsam.IncrementalFixedLagSmoother`` (lag 20) over log 0's estimation graph, fed step by step:
    median time per update after ``warm`` steps, and the iSAM2 settings."""
    import gtsam

    from texterity_jax.estimation.gtsam_bridge import custom_factors, keys_for, to_gtsam_values

    steps = logs["g"].shape[1]
    with jax.enable_x64(True):
        ctrl_log = bench.controller(past=steps, future=0)
        problem, init = bench.estimation_problem(ctrl_log, logs["g"][0], logs["X_noisy"][0])
        keys = keys_for(init)
        by_step: dict[int, list] = {}
        for slots, factor in custom_factors(problem, init, keys):
            by_step.setdefault(max((i for name, i in slots if name != "v"), default=0), []).append(factor)
        params = gtsam.ISAM2Params()
        smoother = gtsam.IncrementalFixedLagSmoother(bench.PAST - 0.5, params)
        times = []
        for t in range(steps):
            graph = gtsam.NonlinearFactorGraph()
            for factor in by_step.get(t, []):
                graph.add(factor)
            slots = [("g", t), ("o", t), ("c", t)] + ([("v", 0)] if t == 0 else [])
            new = to_gtsam_values(init, keys, slots)
            stamps = {keys[s]: float(t) for s in [*slots, ("v", 0)]}
            t0 = time.perf_counter()
            smoother.update(graph, new, stamps)
            smoother.calculateEstimate()
            if t >= warm:
                times.append(time.perf_counter() - t0)
    return {
        "kind": "gtsam.IncrementalFixedLagSmoother (iSAM2, lag 20, default ISAM2Params: relinearise above 0.1, "
        "every 10th update)",
        "median_ms": 1e3 * statistics.median(times),
        "updates": len(times),
        "two_hypotheses_ms": 2e3 * statistics.median(times),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60, help="log length (default 60)")
    parser.add_argument("--no-gtsam", action="store_true", help="skip the iSAM2 comparison")
    parser.add_argument("--default-pool", action="store_true", help="leave XLA's intra-op pool (one per CPU)")
    parser.add_argument("--out", type=Path, help="write the record here instead of benchmarks/results/")
    args = parser.parse_args()
    model = bench.lattice_model()
    logs = bench.make_logs(1, args.steps)
    goal = bench.goal_for(logs)
    evidence = bench.evidence_for(model, logs["X_noisy"][0])
    fe, warm = bench.frontend(model), bench.PAST + 2
    record = {"steps": args.steps, "past": bench.PAST, "future": bench.FUTURE, "intra_op_threads": intra_op_threads()}
    record["plan"] = time_updates(fe, bench.controller(), goal, logs["g"][0], evidence, warm, plan=True)
    record["estimation_only"] = time_updates(
        fe, bench.controller(future=0), Goal.create(), logs["g"][0], evidence, warm, plan=False
    )
    if not args.no_gtsam:
        record["gtsam_isam2"] = time_isam2(logs, warm)
    for part in ("plan", "estimation_only"):
        r = record[part]
        r["ratio_k2_k1"] = r["k2"]["median_ms"] / r["k1"]["median_ms"]
        r["ratio_k2_vmapped_k1"] = r["k2_vmapped"]["median_ms"] / r["k1"]["median_ms"]
        print(
            f"{part}: K=1 {r['k1']['median_ms']:.2f} ms, K=2 {r['k2']['median_ms']:.2f} ms "
            f"(vmapped {r['k2_vmapped']['median_ms']:.2f} ms) per update"
        )
    if "gtsam_isam2" in record:
        print(f"iSAM2 fixed-lag smoother: {record['gtsam_isam2']['median_ms']:.2f} ms per update (one hypothesis)")
    if args.out is None:
        print(f"wrote {write_result('multi_hypothesis', record)}")
    else:
        write_json(args.out, {"machine": machine_info(), **record})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
