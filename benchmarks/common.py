"""Shared benchmark plumbing: machine record, median timing after warm-up, atomic JSON results."""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import jax

from texterity_jax.outputs import write_json

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def machine_info() -> dict:
    """CPU, core count, JAX version and the default device (with the GPU's name where there is one)."""
    dev = jax.devices()[0]
    info = {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": dev.device_kind,
    }
    if dev.platform == "gpu":
        try:
            import subprocess

            out = (
                subprocess.run(
                    ["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
                    capture_output=True,
                    text=True,
                    timeout=10,
                )
                .stdout.strip()
                .splitlines()[0]
            )
            info["gpu"], info["driver"] = (s.strip() for s in out.split(","))
        except Exception:  # noqa: BLE001 - the record is informative only
            pass
    return info


def sample_times(fn: Callable[[], object], repeats: int = 20, warmup: int = 3) -> list[float]:
    """Wall times (s) of ``repeats`` calls of ``fn()`` after ``warmup`` calls; blocks on JAX outputs."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times


def median_time(fn: Callable[[], object], repeats: int = 20, warmup: int = 3) -> float:
    """Median wall time (s) of ``fn()`` after ``warmup`` calls."""
    return statistics.median(sample_times(fn, repeats, warmup))


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a success rate (``z``: 95 % by default), ``(lower, upper)``; ``(0, 1)`` for
    ``n = 0``. Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def write_result(name: str, payload: dict) -> Path:
    """Write ``benchmarks/results/<name>.json`` (``<name>_gpu.json`` when JAX runs on a GPU) atomically,
    with the machine record added, so that CPU and GPU runs of one script sit side by side."""
    suffix = "_gpu" if jax.default_backend() == "gpu" else ""
    return write_json(RESULTS_DIR / f"{name}{suffix}.json", {"machine": machine_info(), **payload})
