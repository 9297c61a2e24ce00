"""Single-shot estimator per built-in object: grid size, build times, evaluation speed, accuracy.

For each object (default sensor, 5 mm / 10 deg grid):

- the PoseGrid's valid cell count and dense (angle, x, y) shape (the paper's grids have 5k-9k poses);
- wall time of ``PoseGrid.build`` and ``SingleShotModel.build``, first call (compilation included) and a
  second call, with the JAX compile time (trace + lowering + XLA) spent inside each;
- median time of ``log_likelihood`` on one mask and on a batch of 64 masks (after warm-up);
- reconstruction IoU of ``reconstruct_mask(render_rgb(...))`` against ``render_mask`` at sensor noise
  0.01 / 0.04 / 0.08, over random poses inside random valid cells whose rendered mask is non-empty;
- the single-shot MAP's normalized error (and mm, deg), top-1 cell accuracy and the share whose true
  cell is in the MAP's 3x3x3 neighbourhood, on fresh simulated frames, with the temperature calibrated by
  ``calibrate_temperature`` on a separate set of simulated frames (default sensor noise). The MAP pose
  is the MAP cell's centre. Nothing is tuned here: the ambiguity of a long object seen through a small
  pad shows as it is. The paper's single-shot row (TEXterity, Table I) is printed next to ours.

    python benchmarks/single_shot.py                     # 50 IoU poses per noise level, 200 + 200 frames
    python benchmarks/single_shot.py --quick             # 20 IoU poses per level, 40 + 40 frames
    python benchmarks/single_shot.py --objects pin stud  # a subset

Writes ``benchmarks/results/single_shot.json`` (with the machine record).
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, median_time, write_result  # noqa: E402

from texterity_jax.metrics import error_summary, nearest_twin, normalized_error  # noqa: E402
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel  # noqa: E402
from texterity_jax.perception.grid import PoseGrid  # noqa: E402
from texterity_jax.perception.single_shot import (  # noqa: E402
    SingleShotModel,
    calibrate_temperature,
    log_likelihood,
    log_posterior,
    map_cell,
    simulate_observations,
)
from texterity_jax.sensing.reconstruct import reconstruct_mask  # noqa: E402
from texterity_jax.sensing.sensor import (  # noqa: E402
    SensorModel,
    reference_image,
    render_depth,
    render_masks,
    render_rgb,
)

NOISE_LEVELS = (0.01, 0.04, 0.08)
BATCH = 64
PAPER_SINGLE_SHOT = {"aux": 1.02, "pin": 2.47, "stud": 1.45, "usb": 1.14}
PAPER_OVERALL = 1.52
"""TEXterity Table I, single-shot normalized error (their grids: 5k-9k cells, real GelSlim data)."""
STAGES = 6

_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_compile_seconds = [0.0]


def _on_event(event: str, duration: float, **_kwargs) -> None:
    if event in _COMPILE_EVENTS:
        _compile_seconds[0] += duration


jax.monitoring.register_event_duration_secs_listener(_on_event)


@contextmanager
def timed(out: dict, name: str):
    """Record ``out[name + '_s']`` (wall) and ``out[name + '_compile_s']`` (JAX compile time inside)."""
    c0, t0 = _compile_seconds[0], time.perf_counter()
    yield
    out[f"{name}_s"] = time.perf_counter() - t0
    out[f"{name}_compile_s"] = _compile_seconds[0] - c0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def contact_poses(grid: PoseGrid, obj: ObjectModel, sensor: SensorModel, rng: np.random.Generator, num: int):
    """``num`` poses uniform inside random valid cells whose rendered mask is non-empty (and the number
    of drawn poses rejected because their mask was empty)."""
    half = np.array([grid.trans_res, grid.trans_res, grid.rot_res]) / 2
    centres = np.asarray(grid.poses)
    kept, rejected = [], 0
    while sum(len(k) for k in kept) < num:
        cells = rng.integers(0, grid.num_cells, 2 * num)
        poses = (centres[cells] + rng.uniform(-1, 1, (2 * num, 3)) * half * 0.999).astype(np.float32)
        nonempty = np.asarray(render_masks(sensor, obj, jnp.asarray(poses))).reshape(len(poses), -1).any(axis=1)
        rejected += int((~nonempty).sum())
        kept.append(poses[nonempty])
    return np.concatenate(kept)[:num], rejected


def reconstruction_iou(grid, obj, sensor, key, num: int) -> dict:
    """IoU of the RGB -> mask reconstruction against the rendered mask, per noise level."""
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
    poses, rejected = contact_poses(grid, obj, sensor, rng, num)
    truth = np.asarray(render_masks(sensor, obj, jnp.asarray(poses)))
    reference = np.asarray(reference_image(sensor))
    render = jax.jit(jax.vmap(lambda s, x, k: render_rgb(s, render_depth(s, obj, x, fine=True), k), (None, 0, 0)))
    out = {"poses": num, "rejected_empty": rejected, "mean_true_area_px": float(truth.sum(axis=(1, 2)).mean())}
    for j, noise in enumerate(NOISE_LEVELS):
        noisy = jdc.replace(sensor, noise_std=jnp.asarray(noise, dtype=jnp.asarray(sensor.noise_std).dtype))
        keys = jax.random.split(jax.random.fold_in(key, j), num)
        rgb = np.asarray(render(noisy, jnp.asarray(poses), keys))
        rec = reconstruct_mask(rgb, reference, rgb_upsample=sensor.rgb_upsample)
        scores = np.array([iou(r, t) for r, t in zip(rec, truth, strict=True)])
        out[str(noise)] = {
            "mean": float(scores.mean()),
            "min": float(scores.min()),
            "share_below_0.5": float(np.mean(scores < 0.5)),
            "share_reconstructed_empty": float(np.mean(~rec.reshape(num, -1).any(axis=1))),
        }
    return out


def single_shot_accuracy(grid, obj, sensor, model, key, calib_frames: int, eval_frames: int) -> tuple:
    """Calibrate the temperature on one set of simulated frames, evaluate the MAP on a fresh set."""
    k_cal, k_eval = jax.random.split(key)
    _, cal_cells, cal_masks = simulate_observations(grid, obj, sensor, k_cal, calib_frames)
    model, report = calibrate_temperature(model, cal_masks, cal_cells)
    poses, cells, masks = simulate_observations(grid, obj, sensor, k_eval, eval_frames)
    best = np.asarray(map_cell(model, jnp.asarray(masks)))
    estimate = np.asarray(grid.poses)[best]
    post = np.asarray(log_posterior(model, jnp.asarray(masks)))
    neighbours = np.asarray(grid.neighbors)[best]
    twins = nearest_twin(jnp.asarray(estimate), jnp.asarray(poses), obj.l_obj, obj.symmetries)
    e_norm = np.asarray(normalized_error(jnp.asarray(estimate), twins, obj.l_obj))
    out = {
        **error_summary(estimate, poses, obj.l_obj, symmetries=obj.symmetries),
        "median_normalized_error": float(np.median(e_norm)),
        "top1": float(np.mean(best == cells)),
        "top1_neighbourhood": float(np.mean((neighbours == cells[:, None]).any(axis=1))),
        "eval_nll": float(-np.mean(post[np.arange(len(cells)), cells])),
        "eval_mean_p_map": float(np.mean(np.exp(post.max(axis=1)))),
        "empty_observed_masks": float(np.mean(~masks.reshape(len(masks), -1).any(axis=1))),
        "frames": int(eval_frames),
        "temperature": float(report["temperature"]),
        "calibration": {k: float(v) if isinstance(v, float) else v for k, v in report.items()},
    }
    return model, masks, out


def bench_object(name: str, sensor: SensorModel, key: jax.Array, args, bar: tqdm) -> dict:
    obj = ObjectModel.builtin(name)
    row: dict = {"object": name, "l_obj_mm": 1e3 * float(obj.l_obj)}

    def stage(label: str) -> None:
        bar.set_postfix_str(f"{name}: {label}")

    stage("grid")
    with timed(row, "grid_first"):
        grid = PoseGrid.build(obj, sensor)
    with timed(row, "grid_second"):
        grid = PoseGrid.build(obj, sensor)
    row["cells"], row["dense_shape"] = grid.num_cells, list(grid.dense_shape)
    row["dense_cells"] = int(np.prod(grid.dense_shape))
    bar.update()

    stage("single-shot model")
    with timed(row, "model_first"):
        model = jax.block_until_ready(SingleShotModel.build(grid, obj, sensor))
    with timed(row, "model_second"):
        model = jax.block_until_ready(SingleShotModel.build(grid, obj, sensor))
    bar.update()

    k_iou, k_ss = jax.random.split(key)
    stage("reconstruction IoU")
    row["iou"] = reconstruction_iou(grid, obj, sensor, k_iou, args.iou_poses)
    bar.update()

    stage("single-shot accuracy")
    model, masks, row["single_shot"] = single_shot_accuracy(
        grid, obj, sensor, model, k_ss, args.calib_frames, args.eval_frames
    )
    bar.update()

    stage("evaluation timing")
    one = jnp.asarray(masks[0])
    batch = jnp.asarray(np.resize(masks, (BATCH, *masks.shape[1:])))
    row["loglik_1_s"] = median_time(lambda: log_likelihood(model, one), repeats=args.repeats, warmup=3)
    bar.update()
    row["loglik_64_s"] = median_time(lambda: log_likelihood(model, batch), repeats=args.repeats, warmup=3)
    bar.update()
    return row


def overall(rows: list[dict], label: str) -> dict:
    """Mean over objects of the per-object quantities (IoU 'min': the worst frame over all objects)."""
    mean = lambda get: float(np.mean([get(r) for r in rows]))  # noqa: E731
    worst = lambda get: float(np.min([get(r) for r in rows]))  # noqa: E731
    ss_keys = (
        "normalized_error",
        "translation_error_mm",
        "rotation_error_deg",
        "median_normalized_error",
        "top1",
        "top1_neighbourhood",
        "empty_observed_masks",
    )
    out = {
        "object": label,
        "objects": [r["object"] for r in rows],
        "cells": mean(lambda r: r["cells"]),
        **{k: mean(lambda r, k=k: r[k]) for k in rows[0] if k.endswith("_s")},
        "iou": {
            str(n): {
                "mean": mean(lambda r, n=n: r["iou"][str(n)]["mean"]),
                "min": worst(lambda r, n=n: r["iou"][str(n)]["min"]),
            }
            for n in NOISE_LEVELS
        },
        "single_shot": {k: mean(lambda r, k=k: r["single_shot"][k]) for k in ss_keys},
    }
    return out


def _ms(t: float) -> str:
    return f"{t * 1e3:8.3f}" if t < 1 else f"{t * 1e3:8.0f}"


def print_tables(rows: list[dict]) -> None:
    print("\nGrid and timing (s unless noted; 'comp' = JAX compile time inside the call)")
    print(
        f"{'object':>14} {'cells':>7} {'dense (A,x,y)':>14} {'grid 1st':>9} {'(comp)':>7} {'grid 2nd':>9}"
        f" {'model 1st':>9} {'(comp)':>7} {'model 2nd':>9} {'(comp)':>7} {'LL 1 ms':>8} {'LL 64 ms':>8}"
    )
    for r in rows:
        dense = "x".join(str(n) for n in r["dense_shape"]) if "dense_shape" in r else "-"
        cells = f"{r['cells']:7d}" if isinstance(r["cells"], int) else f"{r['cells']:7.0f}"
        print(
            f"{r['object']:>14} {cells} {dense:>14} {r['grid_first_s']:9.2f} {r['grid_first_compile_s']:7.2f}"
            f" {r['grid_second_s']:9.2f} {r['model_first_s']:9.2f} {r['model_first_compile_s']:7.2f}"
            f" {r['model_second_s']:9.2f} {r['model_second_compile_s']:7.2f}"
            f" {_ms(r['loglik_1_s'])} {_ms(r['loglik_64_s'])}"
        )

    print("\nReconstruction IoU vs rendered mask, mean / min, by sensor noise std")
    print(f"{'object':>14} " + " ".join(f"{'noise ' + str(n):>15}" for n in NOISE_LEVELS))
    for r in rows:
        cols = " ".join(f"{r['iou'][str(n)]['mean']:7.3f}/{r['iou'][str(n)]['min']:<7.3f}" for n in NOISE_LEVELS)
        print(f"{r['object']:>14} {cols}")

    print("\nSingle shot (MAP cell centre) on fresh simulated frames; temperature calibrated on separate frames")
    print(
        f"{'object':>14} {'e_norm':>7} {'paper':>6} {'median':>7} {'mm':>7} {'deg':>7} {'top1':>6}"
        f" {'top1 3x3x3':>10} {'empty obs':>9} {'beta':>9}"
    )
    for r in rows:
        s = r["single_shot"]
        paper = PAPER_SINGLE_SHOT.get(r["object"])
        if r["object"].startswith("overall"):
            paper = PAPER_OVERALL if r["objects"] == list(PAPER_SINGLE_SHOT) else None
        beta = f"{s['temperature']:.3g}" if "temperature" in s else "-"
        paper_s = f"{paper:6.2f}" if paper is not None else f"{'-':>6}"
        print(
            f"{r['object']:>14} {s['normalized_error']:7.3f} {paper_s} {s['median_normalized_error']:7.3f}"
            f" {s['translation_error_mm']:7.2f} {s['rotation_error_deg']:7.2f} {s['top1']:6.3f}"
            f" {s['top1_neighbourhood']:10.3f} {s['empty_observed_masks']:9.3f} {beta:>9}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="20 IoU poses per noise level, 40 + 40 frames")
    parser.add_argument("--objects", nargs="+", default=list(BUILTIN_OBJECTS), choices=BUILTIN_OBJECTS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.iou_poses, args.calib_frames, args.eval_frames, args.repeats = (
        (20, 40, 40, 20) if args.quick else (50, 200, 200, 50)
    )
    print(f"machine: {machine_info()}")
    sensor = SensorModel.create()
    base = jax.random.PRNGKey(args.seed)
    rows = []
    with tqdm(total=STAGES * len(args.objects), desc="single_shot", unit="stage") as bar:
        for i, name in enumerate(args.objects):
            rows.append(bench_object(name, sensor, jax.random.fold_in(base, i), args, bar))
    summary = [overall(rows, "overall")]
    paper_rows = [r for r in rows if r["object"] in PAPER_SINGLE_SHOT]
    if len(paper_rows) == len(PAPER_SINGLE_SHOT) and len(rows) > len(paper_rows):
        summary.append(overall(paper_rows, "overall_paper4"))
    print_tables(rows + summary)
    print(
        f"\npaper single shot: overall {PAPER_OVERALL} ("
        + ", ".join(f"{k} {v}" for k, v in PAPER_SINGLE_SHOT.items())
        + "); 'overall_paper4' is our mean over"
        " those four objects, 'overall' over all objects run"
    )
    path = write_result(
        "single_shot",
        {
            "quick": args.quick,
            "seed": args.seed,
            "settings": {
                "trans_res_m": 5e-3,
                "rot_res_deg": 10.0,
                "sensor_shape": list(sensor.shape),
                "sensor_noise_std": float(sensor.noise_std),
                "iou_noise_levels": list(NOISE_LEVELS),
                "iou_poses_per_level": args.iou_poses,
                "calibration_frames": args.calib_frames,
                "eval_frames": args.eval_frames,
                "loglik_batch": BATCH,
                "timing_repeats": args.repeats,
            },
            "paper_single_shot": {**PAPER_SINGLE_SHOT, "overall": PAPER_OVERALL},
            "rows": rows,
            "overall": summary,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
