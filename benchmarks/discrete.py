"""Discrete pose estimator: native JAX Viterbi against PGMax max-product, at the paper's 5k-9k states.

For each grid and T in (10, 30, 100): PGMax per full decode, native per full decode (dense stencil, and
index gathers for grids that are no lattice), native per online step (``filter_step``), a batched native
decode of many logs (T = 100; all vmapped, and ``CHUNK`` logs at a time) and peak memory; the ratio
PGMax / native is measured in the same run. Each case runs in its own subprocess so that its peak memory
(resident ``VmHWM`` on the CPU, the device's ``peak_bytes_in_use`` on a GPU) is its own.

    python benchmarks/discrete.py            # synthetic ~5k and ~9k-cell grids, full run
    python benchmarks/discrete.py --quick    # no PGMax at T = 100, batch of 32, fewer repeats
    python benchmarks/discrete.py --objects allen_key pin   # add built-in objects' real grids

Real grids: ``bench_grid(grid, obj, name)`` takes any PoseGrid-like (``.poses``, ``.neighbors``) and an
ObjectModel (``.hull``) and returns the same rows; ``--objects`` does it for built-in objects.
Evidence and gripper motion are synthetic (random log-likelihoods, a random walk of a few mm and
degrees per step): the timings do not depend on their values.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, median_time, write_result  # noqa: E402

from texterity_jax.discrete import DiscreteModel, decode, decode_batch, filter_step, init  # noqa: E402
from texterity_jax.geometry import Floor  # noqa: E402

STEPS = (10, 30, 100)
CHUNK = 16
"""``batch_size`` of the chunked batched decode (logs decoded at a time)."""
PIN = np.array([[-0.03, -0.004], [0.03, -0.004], [0.032, 0.0], [0.03, 0.004], [-0.03, 0.004]], np.float32)
"""Hull of a 64 x 8 mm pin (object frame, m), the synthetic grids' object."""


def synthetic_grid(num_cells: int, seed: int = 0, keep: float = 0.4, num_angles: int = 36, res: float = 0.005):
    """A 10 deg x 5 mm (angle, x, y) lattice with a random validity mask, exactly ``num_cells`` valid cells.

    ``keep`` is the valid fraction of the bounding box (the built-in objects' grids have 35-50 %).

    Returns ``poses (S, 3)`` float32 relative poses in the gripper frame and ``neighbors (S, 27)`` int32
    (3x3x3 neighbourhood, angle wraps, ``-1`` off the grid or on an invalid cell), as PoseGrid has them.
    """
    side = int(np.ceil(np.sqrt(num_cells / (num_angles * keep))))
    shape = (num_angles, side, side)
    rng = np.random.default_rng(seed)
    mask = np.zeros(np.prod(shape), bool)
    mask[rng.choice(mask.size, num_cells, replace=False)] = True
    mask = mask.reshape(shape)
    index = np.full(shape, -1)
    index[mask] = np.arange(num_cells)
    a, x, y = np.nonzero(mask)
    poses = np.stack([(x - side / 2) * res, (y - side / 2) * res, a * 2 * np.pi / num_angles - np.pi], axis=1)
    columns = []
    for da in (-1, 0, 1):
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                xx, yy = x + dx, y + dy
                inside = (xx >= 0) & (xx < side) & (yy >= 0) & (yy < side)
                nb = index[(a + da) % num_angles, xx.clip(0, side - 1), yy.clip(0, side - 1)]
                columns.append(np.where(inside, nb, -1))
    return poses.astype(np.float32), np.stack(columns, axis=1).astype(np.int32)


def save_problem(path: Path, poses, neighbors, hull, floor: Floor) -> None:
    """Write a benchmark problem (the model's inputs) for the worker processes."""
    np.savez(
        path,
        poses=np.asarray(poses),
        neighbors=np.asarray(neighbors),
        hull=np.asarray(hull),
        floor=np.array([floor.height, floor.normal_angle], np.float64),
    )


def load_model(path: Path, dense_stencil: bool) -> DiscreteModel:
    data = np.load(path)
    floor = Floor(height=float(data["floor"][0]), normal_angle=float(data["floor"][1]))
    return DiscreteModel.create(data["poses"], data["neighbors"], data["hull"], floor, dense_stencil=dense_stencil)


def synthetic_log(key: jax.Array, batch: tuple[int, ...], steps: int, cells: int):
    """Random evidence ``(*batch, T, S)`` and gripper random walks ``(*batch, T, 3)``, made on the device.

    The logs of a batch share one evidence draw, shifted by a per-log constant (one allocation of the
    batch, so the peak memory is the decode's, not the random generator's); their gripper walks differ.
    """
    k1, k2 = jax.random.split(key)
    shift = jnp.arange(int(np.prod(batch)), dtype=jnp.float32).reshape(*batch, 1, 1)
    evidence = 2.0 * jax.random.normal(k1, (steps, cells), jnp.float32) + shift
    walk = jnp.cumsum(jax.random.normal(k2, (*batch, steps, 3)) * jnp.array([0.002, 0.002, 0.05]), axis=-2)
    return evidence, walk


def _peak_rss_mb() -> float:
    """This process's peak resident memory (MB): ``VmHWM`` on Linux (``ru_maxrss`` would include the
    parent's memory at the fork), ``ru_maxrss`` elsewhere."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _peak_memory_mb() -> dict:
    out = {"peak_rss_mb": _peak_rss_mb()}
    stats = jax.devices()[0].memory_stats()
    if stats and "peak_bytes_in_use" in stats:
        out["device_peak_mb"] = stats["peak_bytes_in_use"] / 2**20
    return out


def run_case(problem: Path, case: str, steps: int, batch: int, repeats: int) -> dict:
    """One measurement in this process.

    ``case``: ``native`` / ``gather`` (decode with the dense stencil / with index gathers), ``step`` /
    ``step_gather`` (one ``filter_step``), ``batch`` / ``batch_chunked`` (``decode_batch`` of ``batch``
    logs, all vmapped / ``CHUNK`` at a time), ``pgmax`` (``decode_pgmax``, graph built once).
    """
    baseline = _peak_rss_mb()
    model = load_model(problem, dense_stencil=not case.endswith("gather"))
    cells = model.num_cells
    row = {"case": case, "cells": cells, "steps": steps, "lattice": model.lattice is not None}
    row["lattice_points"] = int(np.prod(model.lattice.shape)) if model.lattice is not None else None
    key = jax.random.PRNGKey(0)
    if case in ("native", "gather"):
        evidence, poses = synthetic_log(key, (), steps, cells)
        t0 = time.perf_counter()
        jax.block_until_ready(decode(model, evidence, poses))
        row["first_call_s"] = time.perf_counter() - t0
        row["time_s"] = median_time(lambda: decode(model, evidence, poses), repeats=repeats, warmup=1)
    elif case in ("step", "step_gather"):
        evidence, poses = synthetic_log(key, (), 2, cells)
        e1, g1 = evidence[1], poses[1]
        state = init(model, evidence[0], poses[0])
        row["time_s"] = median_time(lambda: filter_step(model, state, e1, g1), repeats=repeats, warmup=5)
    elif case in ("batch", "batch_chunked"):
        evidence, poses = synthetic_log(key, (batch,), steps, cells)
        size = None if case == "batch" else CHUNK
        row.update(batch=batch, batch_size=size, input_mb=evidence.nbytes / 2**20)
        t0 = time.perf_counter()
        jax.block_until_ready(decode_batch(model, evidence, poses, batch_size=size))
        row["first_call_s"] = time.perf_counter() - t0
        row["time_s"] = median_time(
            lambda: decode_batch(model, evidence, poses, batch_size=size), repeats=repeats, warmup=0
        )
    elif case == "pgmax":
        from texterity_jax.discrete.pgmax_backend import build_chain, decode_pgmax

        evidence, poses = synthetic_log(key, (), steps, cells)
        t0 = time.perf_counter()
        chain = build_chain(model, steps)
        row["build_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = jax.block_until_ready(decode_pgmax(model, evidence, poses, chain))
        row["first_call_s"] = time.perf_counter() - t0
        row["time_s"] = median_time(lambda: decode_pgmax(model, evidence, poses, chain), repeats=repeats, warmup=0)
        native = decode(model, evidence, poses)
        row["same_path_as_native"] = bool(jnp.array_equal(result.path, native.path))
        row["score_diff"] = float(jnp.abs(result.score - native.score))
    else:
        raise ValueError(f"case: unknown {case!r}")
    return {**row, **_peak_memory_mb(), "baseline_rss_mb": baseline, "load1": os.getloadavg()[0]}


def _spawn(problem: Path, case: str, steps: int, batch: int, repeats: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", str(problem), case, str(steps), str(batch), str(repeats)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        return {"case": case, "steps": steps, "error": out.stderr.strip().splitlines()[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_problem(name: str, problem: Path, quick: bool) -> list[dict]:
    """All cases for one saved problem; each row carries ``name``."""
    batch, few = (32, 3) if quick else (256, 5)
    plan = []
    for steps in STEPS:
        plan += [("native", steps, 0, 20 if steps < 100 else 10), ("gather", steps, 0, few)]
        if not (quick and steps == 100):
            plan.append(("pgmax", steps, 0, few if steps < 100 else 2))
    plan += [("step", 1, 0, 500), ("step_gather", 1, 0, 200)]
    plan += [("batch", 100, batch, 1 if quick else 2), ("batch_chunked", 100, batch, 1 if quick else 2)]
    rows = []
    for case, steps, size, repeats in plan:
        row = {"grid": name, **_spawn(problem, case, steps, size, repeats)}
        print(_format(row), flush=True)
        rows.append(row)
    return rows


def bench_grid(grid, obj, name: str, floor: Floor | None = None, quick: bool = False) -> list[dict]:
    """Benchmark a real grid: ``grid`` PoseGrid-like (``.poses``, ``.neighbors``), ``obj`` with ``.hull``."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "problem.npz"
        save_problem(path, grid.poses, grid.neighbors, obj.hull, floor or Floor(height=-0.04))
        return bench_problem(name, path, quick)


def _format(row: dict) -> str:
    if "error" in row:
        return f"{row['grid']:>10} {row['case']:>12} T={row['steps']:<4} ERROR {row['error']}"
    t = row["time_s"]
    shown = f"{t * 1e3:10.3f} ms" if t < 1 else f"{t:10.2f} s "
    mem = f"peak {row['peak_rss_mb']:7.0f} MB (base {row['baseline_rss_mb']:4.0f}) load {row['load1']:.1f}"
    if "device_peak_mb" in row:
        mem += f" device {row['device_peak_mb']:7.0f} MB"
    extra = f" B={row['batch']} batch_size={row['batch_size']} input {row['input_mb']:.0f} MB" if "batch" in row else ""
    return f"{row['grid']:>10} {row['case']:>12} S={row['cells']:<5} T={row['steps']:<4}{shown} {mem}{extra}"


def summary(rows: list[dict]) -> list[dict]:
    """PGMax / native per full decode, per (grid, T)."""
    out = []
    for grid in dict.fromkeys(r["grid"] for r in rows):
        for steps in STEPS:
            found = {r["case"]: r for r in rows if r["grid"] == grid and r["steps"] == steps and "time_s" in r}
            if "native" in found:
                entry = {"grid": grid, "steps": steps, "native_s": found["native"]["time_s"]}
                if "pgmax" in found:
                    entry["pgmax_s"] = found["pgmax"]["time_s"]
                    entry["pgmax_over_native"] = entry["pgmax_s"] / entry["native_s"]
                out.append(entry)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="no PGMax at T = 100, batch of 32, fewer repeats")
    parser.add_argument("--cells", type=int, nargs="*", default=[5000, 9000], help="synthetic grid sizes")
    parser.add_argument("--objects", nargs="*", default=[], help="built-in objects whose PoseGrid to add")
    args = parser.parse_args()
    print(f"machine: {machine_info()}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cells in args.cells:
            path = Path(tmp) / f"synthetic_{cells}.npz"
            poses, neighbors = synthetic_grid(cells)
            save_problem(path, poses, neighbors, PIN, Floor(height=-0.04))
            rows += bench_problem(f"synth{cells}", path, args.quick)
    if args.objects:
        from texterity_jax.objects import ObjectModel
        from texterity_jax.perception.grid import PoseGrid
        from texterity_jax.sensing.sensor import SensorModel

        sensor = SensorModel.create()
        for name in args.objects:
            obj = ObjectModel.builtin(name)
            rows += bench_grid(PoseGrid.build(obj, sensor), obj, name, Floor(), args.quick)
    table = summary(rows)
    print(f"\n{'grid':>10} {'T':>4} {'native ms':>10} {'PGMax s':>9} {'PGMax/native':>13}")
    for e in table:
        pg = f"{e['pgmax_s']:9.2f} {e['pgmax_over_native']:13.0f}" if "pgmax_s" in e else f"{'-':>9} {'-':>13}"
        print(f"{e['grid']:>10} {e['steps']:>4} {e['native_s'] * 1e3:10.2f} {pg}")
    path = write_result("discrete", {"quick": args.quick, "rows": rows, "summary": table})
    print(f"wrote {path}")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        problem, case, steps, batch, repeats = sys.argv[2:7]
        print(json.dumps(run_case(Path(problem), case, int(steps), int(batch), int(repeats))))
    else:
        main()
