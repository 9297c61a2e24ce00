"""``texterity demo``: estimation by touch on the built-in Allen key, end to end.

A synthetic episode (the key slides in the grasp while its tip stays on the floor) is rendered to RGB
tactile frames, reconstructed to contact masks, and estimated by the single-shot likelihood and the
discrete Viterbi filter. It prints a table and writes PNGs and an animated GIF of the silhouettes.

The key starts held near its bend, as in the paper's Fig. 1 task (the grasp a regrasp would lengthen):
the L-shaped imprint tells the key's two ends apart. Held by the long arm alone, the imprint is a plain
strip that looks the same after a half turn, and the floor is then the only witness of which end is down.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from texterity_jax.geometry import Floor, compose, relative
from texterity_jax.metrics import error_summary, nearest_twin, normalized_error
from texterity_jax.objects import ObjectModel
from texterity_jax.outputs import write_json
from texterity_jax.pipeline import estimate_discrete, prepare
from texterity_jax.plots import animate_silhouettes, plot_error_series, plot_silhouettes
from texterity_jax.sim.kinematic import episode_log, kinematic_episode
from texterity_jax.tactile.sensor import SensorModel

__all__ = ["run_demo"]


def run_demo(out: Path, key: jax.Array, steps: int = 80) -> dict:
    """Run the demo, write its figures and ``summary.json`` under ``out``, return the summary."""
    timings = {}
    t0 = time.perf_counter()
    obj, sensor, floor = ObjectModel.builtin("allen_key"), SensorModel.create(), Floor()
    k_prep, k_ep, k_obs = jax.random.split(key, 3)
    prep = prepare(obj, sensor, floor, key=k_prep)
    timings["prepare_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    area = np.asarray(prep.grid.masks).reshape(prep.grid.num_cells, -1).sum(axis=1)
    near_bend = np.asarray(prep.grid.poses)[area >= np.percentile(area, 75)]  # both arms in the imprint
    episode = kinematic_episode(obj, sensor, floor, k_ep, steps, near_bend)
    log = episode_log(episode, obj, sensor, floor, k_obs)
    timings["simulate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    (est,) = estimate_discrete(prep, [log])
    timings["estimate_s"] = time.perf_counter() - t0

    truth = np.asarray(relative(log.gripper_poses, log.object_poses))
    l_obj = float(obj.l_obj)
    stages = {"single_shot": est.single_shot, "discrete": est.discrete}
    errors = {name: error_summary(X, truth, l_obj, symmetries=obj.symmetries) for name, X in stages.items()}
    summary = {
        "object": obj.name,
        "steps": steps,
        "grid_cells": prep.grid.num_cells,
        "single_shot_temperature": prep.calibration["temperature"],
        "errors": errors,
        "timings": timings,
    }
    out.mkdir(parents=True, exist_ok=True)
    g = np.asarray(log.gripper_poses)
    world = {"truth": np.asarray(log.object_poses)}
    world.update({name: np.asarray(compose(g, X)) for name, X in stages.items()})
    plot_silhouettes(out / "silhouettes.png", obj, sensor, g, world, floor_y=float(floor.height))
    series = {
        name: np.asarray(normalized_error(X, nearest_twin(X, truth, l_obj, obj.symmetries), l_obj)) + 1e-3
        for name, X in stages.items()
    }
    plot_error_series(out / "errors.png", series, title="Allen key: normalized error per step")
    animate_silhouettes(out / "silhouettes.gif", obj, sensor, g, world, floor_y=float(floor.height), every=2)
    write_json(out / "summary.json", summary)

    print(f"\nAllen key, {steps} steps, {prep.grid.num_cells} grid cells")
    print(f"{'stage':12s} {'normalized':>10s} {'mm':>7s} {'deg':>7s}   (paper: single shot 1.52, discrete 0.20)")
    for name, e in errors.items():
        mm, deg = e["translation_error_mm"], e["rotation_error_deg"]
        print(f"{name:12s} {e['normalized_error']:10.3f} {mm:7.2f} {deg:7.2f}")
    print("time: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in timings.items()))
    return summary
