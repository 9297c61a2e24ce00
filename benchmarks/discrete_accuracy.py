"""Discrete vs single-shot accuracy on synthetic kinematic episodes of every built-in object.

Each episode: the object slides in the grasp while its lowest point stays on the floor; frames are
rendered to RGB with sensor noise and reconstructed to masks (the path a user's log takes); the
single-shot MAP and the discrete Viterbi MAP are scored with the paper's normalized error.

    python benchmarks/discrete_accuracy.py [--quick] [--episodes N] [--steps T]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from tqdm import tqdm

from benchmarks.common import write_result
from texterity_jax.apps.pipeline import estimate_discrete
from texterity_jax.geometry import Floor, relative
from texterity_jax.metrics import error_summary
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sim.kinematic import episode_log, kinematic_episode

PAPER = {"aux": (1.02, 0.17), "pin": (2.47, 0.22), "stud": (1.45, 0.20), "usb": (1.14, 0.20)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--objects", nargs="*", default=list(BUILTIN_OBJECTS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    episodes = args.episodes or (3 if args.quick else 16)
    steps = args.steps or (40 if args.quick else 100)
    sensor, floor = SensorModel.create(), Floor()
    rows = []
    for name in tqdm(args.objects, desc="objects"):
        obj = ObjectModel.builtin(name)
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), BUILTIN_OBJECTS.index(name))
        k_prep, k_eps = jax.random.split(key)
        prep = prepare(obj, sensor, floor, key=k_prep)
        logs = []
        for i in range(episodes):
            k_ep, k_obs = jax.random.split(jax.random.fold_in(k_eps, i))
            ep = kinematic_episode(obj, sensor, floor, k_ep, steps, np.asarray(prep.grid.poses))
            logs.append(episode_log(ep, obj, sensor, floor, k_obs))
        t0 = time.perf_counter()
        est = estimate_discrete(prep, logs)
        seconds = time.perf_counter() - t0
        truth = [np.asarray(relative(log.gripper_poses, log.object_poses)) for log in logs]
        row = {
            "object": name,
            "cells": prep.grid.num_cells,
            "episodes": episodes,
            "steps": steps,
            "estimate_s": seconds,
        }
        for stage in ("single_shot", "discrete"):
            per = [
                error_summary(getattr(e, stage), t, float(obj.l_obj), symmetries=obj.symmetries)
                for e, t in zip(est, truth, strict=True)
            ]
            row[stage] = {k: float(np.mean([p[k] for p in per])) for k in per[0]}
            row[stage]["median_normalized_error"] = float(np.median([p["normalized_error"] for p in per]))
        row["paper"] = dict(zip(("single_shot", "discrete"), PAPER[name], strict=True)) if name in PAPER else None
        rows.append(row)
    stages = ("single_shot", "discrete")
    overall = {stage: float(np.mean([r[stage]["normalized_error"] for r in rows])) for stage in stages}
    print(f"\n{'object':10s} {'cells':>6s} {'single shot':>12s} {'discrete':>9s} {'(mm / deg)':>16s} {'paper':>12s}")
    for r in rows:
        d = r["discrete"]
        paper = f"{r['paper']['single_shot']:.2f} / {r['paper']['discrete']:.2f}" if r["paper"] else "-"
        mm_deg = f"{d['translation_error_mm']:7.2f} / {d['rotation_error_deg']:6.2f}"
        print(
            f"{r['object']:10s} {r['cells']:6d} {r['single_shot']['normalized_error']:12.3f} "
            f"{d['normalized_error']:9.3f} {mm_deg} {paper:>12s}"
        )
    print(
        f"{'overall':10s} {'':6s} {overall['single_shot']:12.3f} {overall['discrete']:9.3f} {'':16s} "
        f"{'1.52 / 0.20':>12s}"
    )
    write_result("discrete_accuracy", {"quick": args.quick, "rows": rows, "overall": overall})


if __name__ == "__main__":
    main()
