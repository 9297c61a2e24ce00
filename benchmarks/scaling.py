"""Scaling of the sharded batch axis (``texterity_jax.sharding``) over 1, 2, 4 and 8 devices.

Two batched workloads, each split over the first ``n`` local devices (``devices=n``; the batch padded to
a multiple of ``n``):

* ``texterity estimate`` (discrete stage, ``pipeline.estimate_discrete``): logs/s of the whole call
  (per-log single-shot evidence, then the sharded batched Viterbi decode) and of the sharded decode alone;
  with ``--continuous`` also ``pipeline.estimate_continuous`` (the estimator-controller over each log);
* ``texterity validate`` / ``simulate`` (the batched MJX rollout, ``sim.rollout.rollout``): episodes/s.

Scaling efficiency at ``n`` devices = throughput(n) / (n x throughput(1)). Medians of repeats after a
warm-up call (which compiles; its time is reported as ``first_call_s``).

On a machine without several accelerators the script runs on forced CPU host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=8``, 16 with ``--continuous``, set here before JAX
starts unless XLA_FLAGS already names a count): all of them share the host's CPU cores, so the numbers
show the sharding's overhead and correctness, not a speed-up. The results say which (``devices.kind``).
The continuous stage needs more host devices than it uses: jaxlib 0.10's batched LAPACK (the LM solver's
Cholesky) waits on XLA:CPU's intra-op pool, which has one thread per host device (``sharding`` module).

    python benchmarks/scaling.py            # 16 logs x 20 steps, 8 MJX episodes x 10 control steps
    python benchmarks/scaling.py --quick    # 8 logs x 10 steps, 8 episodes x 4 steps, counts 1 2 4
    python benchmarks/scaling.py --continuous
"""

from __future__ import annotations

import argparse
import os
import sys

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    _host = 16 if "--continuous" in sys.argv else 8
    _flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={_host}"
    os.environ["XLA_FLAGS"] = _flags.strip()

import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_result  # noqa: E402

from texterity_jax.apps.pipeline import estimate_continuous, estimate_discrete  # noqa: E402
from texterity_jax.geometry import Floor  # noqa: E402
from texterity_jax.logs import Log, sensor_to_dict  # noqa: E402
from texterity_jax.objects import ObjectModel  # noqa: E402
from texterity_jax.perception.grid import PoseGrid  # noqa: E402
from texterity_jax.perception.prepare import prepare  # noqa: E402
from texterity_jax.sensing.sensor import SensorModel, render_masks  # noqa: E402
from texterity_jax.sim.kinematic import kinematic_episode  # noqa: E402
from texterity_jax.sim.rollout import rollout, validation_starts, validation_trajectories  # noqa: E402
from texterity_jax.sim.scene import build_scene  # noqa: E402


def kinematic_logs(prep, n: int, steps: int, key: jax.Array) -> tuple[list[Log], list[np.ndarray]]:
    """``n`` kinematic episodes of ``steps`` steps (``texterity simulate --kinematic``) as logs with their
    ``(T, rows, cols)`` contact masks (rendered: the RGB reconstruction is not part of what is sharded)."""
    logs, masks = [], []
    for i in range(n):
        ep = kinematic_episode(prep.obj, prep.sensor, prep.floor, jax.random.fold_in(key, i), steps, prep.grid.poses)
        m = np.asarray(render_masks(prep.sensor, prep.obj, jnp.asarray(ep.relative, jnp.float32)))
        floor = {"height": float(prep.floor.height), "normal_angle": float(prep.floor.normal_angle)}
        log = Log(
            timestamps=0.1 * np.arange(steps, dtype=np.float64),
            gripper_poses=ep.gripper,
            object={"name": prep.obj.name},
            sensor=sensor_to_dict(prep.sensor),
            floor=floor,
            masks=m,
            object_poses=ep.object,
        )
        logs.append(log.validate())
        masks.append(m)
    return logs, masks


def timed(fn, repeats: int) -> tuple[float, list[float], list]:
    """``(first call s, wall s of each later call, results of the later calls)``; each call blocks on its
    results."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times, results = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        results.append(jax.block_until_ready(fn()))
        times.append(time.perf_counter() - t0)
    return first, times, results


def with_efficiency(rows: list[dict], keys: tuple[str, ...]) -> list[dict]:
    """Add ``<key>_efficiency`` = value(n) / (n value(1)) for each throughput key (rows start at n = 1)."""
    base = next(r for r in rows if r["devices"] == 1)
    for r in rows:
        for k in keys:
            r[f"{k}_efficiency"] = r[k] / (r["devices"] * base[k])
    return rows


def bench_estimate(prep, logs, masks, counts, repeats: int, continuous: bool) -> list[dict]:
    rows = []
    reference = None
    for n in counts:
        first, times, ests = timed(lambda n=n: estimate_discrete(prep, logs, masks=masks, devices=n), repeats)
        run = float(np.median(times))
        decode = float(np.median([len(logs) * est[0].seconds for est in ests]))  # the sharded decode's wall time
        cells = np.concatenate([e.cells for e in ests[-1]])
        reference = cells if reference is None else reference
        row = {
            "devices": n,
            "logs": len(logs),
            "padded_logs": -(-len(logs) // n) * n,
            "first_call_s": first,
            "run_s": run,
            "logs_per_s": len(logs) / run,
            "decode_s": decode,
            "decode_logs_per_s": len(logs) / decode,
            "same_cells_as_1_device": bool(np.array_equal(cells, reference)),
        }
        if continuous:
            c_first, c_times, _ = timed(
                lambda n=n: estimate_continuous(prep, logs, masks=masks, devices=n), max(1, repeats // 2)
            )
            row["continuous_first_call_s"] = c_first
            row["continuous_run_s"] = float(np.median(c_times))
            row["continuous_logs_per_s"] = len(logs) / row["continuous_run_s"]
        rows.append(row)
        extra = f" {row['continuous_logs_per_s']:14.2f}" if continuous else ""
        print(
            f"{n:>7} {first:9.1f} {run:8.3f} {row['logs_per_s']:9.2f} {row['decode_logs_per_s']:12.1f}{extra}",
            flush=True,
        )
    keys = ("logs_per_s", "decode_logs_per_s") + (("continuous_logs_per_s",) if continuous else ())
    return with_efficiency(rows, keys)


def bench_mjx(scene, obj, sensor, grid_poses, episodes: int, steps: int, counts, repeats: int) -> list[dict]:
    key = jax.random.PRNGKey(1)
    starts = validation_starts(obj, sensor, key, episodes, grid_poses)
    gripper = validation_trajectories(obj, starts, steps, jax.random.fold_in(key, 1), scene.params.floor)
    rows = []
    reference = None
    for n in counts:
        first, times, results = timed(lambda n=n: rollout(scene, gripper, starts, devices=n), repeats)
        run = float(np.median(times))
        obj_poses = np.asarray(results[-1].object)
        reference = obj_poses if reference is None else reference
        row = {
            "devices": n,
            "episodes": episodes,
            "padded_episodes": -(-episodes // n) * n,
            "control_steps": steps,
            "first_call_s": first,
            "run_s": run,
            "episodes_per_s": episodes / run,
            "physics_steps_per_s": episodes * steps * scene.params.substeps / run,
            "max_object_pose_gap_to_1_device": float(np.abs(obj_poses - reference).max()),
        }
        rows.append(row)
        print(f"{n:>7} {first:9.1f} {run:8.3f} {row['episodes_per_s']:12.2f}", flush=True)
    return with_efficiency(rows, ("episodes_per_s",))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 logs x 10 steps, 8 episodes x 4 steps, 1 2 4")
    parser.add_argument("--counts", type=int, nargs="*", default=None, help="device counts (default 1 2 4 8)")
    parser.add_argument("--logs", type=int, default=None, help="logs per estimate call (default 16)")
    parser.add_argument("--steps", type=int, default=None, help="steps per log (default 20)")
    parser.add_argument("--episodes", type=int, default=None, help="MJX episodes per rollout call (default 8)")
    parser.add_argument("--mjx-steps", type=int, default=None, help="control steps per MJX episode (default 10)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per point (default 5)")
    parser.add_argument("--continuous", action="store_true", help="also the continuous stage (compiles minutes)")
    args = parser.parse_args()
    q = args.quick
    counts = args.counts or ([1, 2, 4] if q else [1, 2, 4, 8])
    n_logs, steps = args.logs or (8 if q else 16), args.steps or (10 if q else 20)
    episodes, mjx_steps = args.episodes or 8, args.mjx_steps or (4 if q else 10)
    repeats = args.repeats or (3 if q else 5)
    local = jax.local_devices()
    skipped = [n for n in counts if n > len(local)]
    counts = sorted({1, *(n for n in counts if n <= len(local))})
    forced = local[0].platform == "cpu"
    devices = {
        "kind": "forced CPU host devices" if forced else f"{len(local)} {local[0].device_kind}",
        "local": len(local),
        "platform": local[0].platform,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "note": (
            f"{len(local)} XLA host devices forced on a CPU with {os.cpu_count()} cores: every device shares those "
            "cores, so more devices cannot run faster; these numbers measure the sharding's overhead, not scaling"
            if forced
            else "one accelerator per device"
        ),
        "counts": counts,
        "skipped_counts": skipped,
    }
    print(f"machine: {machine_info()}\ndevices: {devices['kind']} ({len(local)}), counts {counts}")
    load = os.getloadavg()

    obj = ObjectModel.builtin("aux")
    sensor = SensorModel.create()
    t0 = time.perf_counter()
    prep = prepare(obj, sensor, Floor())
    logs, masks = kinematic_logs(prep, n_logs, steps, jax.random.PRNGKey(0))
    setup = time.perf_counter() - t0
    print(f"\nestimate: {n_logs} {obj.name} logs x {steps} steps, {len(prep.grid.poses)} cells (setup {setup:.0f} s)")
    header = f"{'devices':>7} {'first s':>9} {'run s':>8} {'logs/s':>9} {'decode log/s':>12}"
    print(header + (f" {'contin. log/s':>14}" if args.continuous else ""))
    estimate_rows = bench_estimate(prep, logs, masks, counts, repeats, args.continuous)

    pin = ObjectModel.builtin("pin")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = build_scene(pin)
    grid_poses = np.asarray(PoseGrid.build(pin, sensor).poses)
    print(f"\nMJX validation rollout: {episodes} {pin.name} episodes x {mjx_steps} control steps")
    print(f"{'devices':>7} {'first s':>9} {'run s':>8} {'episodes/s':>12}")
    mjx_rows = bench_mjx(scene, pin, sensor, grid_poses, episodes, mjx_steps, counts, repeats)

    path = write_result(
        "scaling",
        {
            "quick": q,
            "devices": devices,
            "load_average_at_start": list(load),
            "load_average_at_end": list(os.getloadavg()),
            "estimate": {
                "object": obj.name,
                "cells": int(len(prep.grid.poses)),
                "logs": n_logs,
                "steps": steps,
                "repeats": repeats,
                "rows": estimate_rows,
            },
            "mjx": {
                "object": pin.name,
                "episodes": episodes,
                "control_steps": mjx_steps,
                "substeps": scene.params.substeps,
                "repeats": repeats,
                "rows": mjx_rows,
            },
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
