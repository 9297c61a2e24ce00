"""End-to-end tuning on MJX logs: the estimator's noise levels, friction prior and single-shot temperature
fitted by gradient (``apps.tune.tune``) on training logs of each object, judged on held-out logs.

Per object: ``--train`` and ``--held-out`` open-loop MJX validation episodes of ``--log-steps`` control steps
(``apps.validate.simulate_mjx``, the Table I episodes, domain randomised; the held-out ones from another
key), ``--tune-steps`` Adam steps on the training logs, the values kept those of the step (hand-set
included) with the lowest error on ``--validation`` further logs, then the held-out logs' mean continuous
normalized error with the hand-set and with the tuned values (``apps.pipeline.estimate_continuous``, the offline
estimator as ``texterity estimate`` runs it). Writes ``results/tuning.json`` and ``results/tuning.png``
(each object's training loss per step).

    python benchmarks/tuning.py [--objects aux pin ...] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS_DIR, write_result  # noqa: E402

from texterity_jax.apps.plots import plot_error_series  # noqa: E402
from texterity_jax.apps.tune import tune  # noqa: E402
from texterity_jax.apps.validate import simulate_mjx  # noqa: E402
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel  # noqa: E402
from texterity_jax.perception.prepare import prepare  # noqa: E402
from texterity_jax.sensing.sensor import SensorModel  # noqa: E402
from texterity_jax.sim.scene import SceneParams, build_scene  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", nargs="+", default=list(BUILTIN_OBJECTS), choices=list(BUILTIN_OBJECTS))
    parser.add_argument("--train", type=int, default=8, help="training logs per object")
    parser.add_argument("--validation", type=int, default=4, help="logs per object that choose the step")
    parser.add_argument("--held-out", type=int, default=8, help="held-out logs per object")
    parser.add_argument("--log-steps", type=int, default=40, help="control steps per log")
    parser.add_argument("--tune-steps", type=int, default=20, help="Adam steps")
    parser.add_argument("--learning-rate", type=float, default=0.05)
    parser.add_argument("--quick", action="store_true", help="2 + 1 + 2 logs of 12 steps, 3 Adam steps, aux only")
    args = parser.parse_args()
    if args.quick:
        args.objects, args.train, args.validation, args.held_out = ["aux"], 2, 1, 2
        args.log_steps, args.tune_steps = 12, 3

    sensor = SensorModel.create()
    rows = []
    for i, name in enumerate(args.objects):
        obj = ObjectModel.builtin(name)
        scene = build_scene(obj, SceneParams())
        t0 = time.perf_counter()
        prep = prepare(obj, sensor, scene.params.floor, key=jax.random.PRNGKey(100 + i))
        _, train = simulate_mjx(obj, sensor, args.train, args.log_steps, jax.random.PRNGKey(i), scene=scene)
        _, held = simulate_mjx(obj, sensor, args.held_out, args.log_steps, jax.random.PRNGKey(1000 + i), scene=scene)
        val = []
        if args.validation:
            val = simulate_mjx(obj, sensor, args.validation, args.log_steps, jax.random.PRNGKey(2000 + i), scene=scene)[
                1
            ]
        t1 = time.perf_counter()
        report = tune(prep, train, held, args.tune_steps, args.learning_rate, validation=val or None)[0]
        t2 = time.perf_counter()
        row = {
            "object": name,
            "held_out_hand_set": report.held_out_before,
            "held_out_tuned": report.held_out_after,
            "change": report.held_out_after / report.held_out_before - 1.0,
            "hand_set": report.hand_set,
            "tuned": report.tuned,
            "loss": report.loss,
            "validation": report.validation_errors,
            "chosen_step": report.chosen_step,
            "seconds": {"prepare_and_simulate": t1 - t0, "tune_and_judge": t2 - t1},
        }
        rows.append(row)
        print(
            f"{name}: held-out normalized error {row['held_out_hand_set']:.4f} hand-set -> "
            f"{row['held_out_tuned']:.4f} tuned ({100 * row['change']:+.1f} %, step {report.chosen_step}), "
            f"{t2 - t1:.0f} s",
            flush=True,
        )

    print(f"\n{'object':<10} {'hand-set':>9} {'tuned':>9} {'change':>8} {'step':>5}")
    for row in rows:
        print(
            f"{row['object']:<10} {row['held_out_hand_set']:>9.4f} {row['held_out_tuned']:>9.4f} "
            f"{100 * row['change']:>+7.1f}% {row['chosen_step']:>5d}"
        )
    result = {
        "logs": {
            "train": args.train,
            "validation": args.validation,
            "held_out": args.held_out,
            "steps": args.log_steps,
        },
        "tune_steps": args.tune_steps,
        "learning_rate": args.learning_rate,
        "objects": rows,
        "lowered_on_every_object": bool(all(r["held_out_tuned"] < r["held_out_hand_set"] for r in rows)),
    }
    name = "tuning_quick" if args.quick else "tuning"
    print(write_result(name, result))
    if not args.quick:
        series = {row["object"]: np.asarray(row["loss"]) for row in rows}
        plot_error_series(RESULTS_DIR / "tuning.png", series, ylabel="training loss", title="tuning (Adam steps)")


if __name__ == "__main__":
    main()
