"""A second run of ``texterity estimate`` on the same object's logs: wall time of the command in fresh
processes, with the disk caches (``texterity_jax.cache``) off (``--no-cache``), then with an empty cache
folder (the first run: JAX compiles and writes its cache, ``prepare`` builds the per-object models and
stores them) and then again with the folder the first run left (the second run: both read back), back to
back, ``--repeats`` times, each repeat with a new empty folder.

The logs come from ``texterity simulate --kinematic`` (made once, with their own cache folder, so that the
first estimate run starts cold). The three runs' estimates are compared: the cache must not change a
result. Whole-process wall times include Python and JAX start-up (measured alone too: ``python -c "import
jax"``), so they are what a user waits for; on a shared machine they vary with the load, so the script
records the load average before and after.

    python benchmarks/cli_cache.py                                   # allen_key, 2 logs x 20 steps, 3 repeats
    python benchmarks/cli_cache.py --object aux --repeats 1 --out /tmp/cli_cache.json

Writes ``benchmarks/results/cli_cache.json`` (``cli_cache_gpu.json`` on a GPU), or ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_result  # noqa: E402

from texterity_jax.outputs import write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str]) -> float:
    """Wall time (s) of ``python -m texterity_jax.apps.cli ARGS`` in a fresh process (which must succeed)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "texterity_jax.apps.cli", *args], env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def _estimates(path: Path) -> list:
    """The per-log estimates of an ``estimate`` JSON (everything but the timings)."""
    logs = json.loads(path.read_text())["logs"]
    return [{k: v for k, v in e.items() if k != "seconds"} for e in logs]


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--object", default="allen_key")
    parser.add_argument("--logs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, help="write the record here instead of benchmarks/results/")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        simulate = ["simulate", "--kinematic", "--object", args.object, "--episodes", str(args.logs)]
        _run([*simulate, "--steps", str(args.steps), "--out", str(tmp / "logs"), "--cache-dir", str(tmp / "sim")])
        files = sorted(str(p) for p in (tmp / "logs").glob("*.npz"))
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"], check=True)
        jax_start_s = time.perf_counter() - t0
        load_before = os.getloadavg()
        runs = {"no_cache": [], "first": [], "second": []}
        sizes = []
        for r in range(args.repeats):
            folder = tmp / f"cache{r}"
            for name, flags in (
                ("no_cache", ["--no-cache"]),
                ("first", ["--cache-dir", str(folder)]),
                ("second", ["--cache-dir", str(folder)]),
            ):
                out = tmp / f"{name}{r}.json"
                runs[name].append(_run(["estimate", *files, "--out", str(out), *flags]))
                print(f"repeat {r}: {name:8s} {runs[name][-1]:6.1f} s", flush=True)
            sizes.append({"jax_mb": _size_mb(folder / "jax"), "prepared_mb": _size_mb(folder / "memo")})
            same = _estimates(tmp / f"first{r}.json") == _estimates(tmp / f"second{r}.json")
            if not (same and _estimates(tmp / f"no_cache{r}.json") == _estimates(tmp / f"first{r}.json")):
                raise SystemExit("cli_cache: the cached run's estimates differ from the uncached run's")
        load_after = os.getloadavg()

    median = {name: statistics.median(times) for name, times in runs.items()}
    record = {
        "command": f"texterity estimate <{args.logs} logs of {args.object}, {args.steps} steps, kinematic>",
        "object": args.object,
        "logs": args.logs,
        "steps": args.steps,
        "repeats": args.repeats,
        "wall_s": runs,
        "median_s": median,
        "second_over_first": median["second"] / median["first"],
        "first_over_no_cache": median["first"] / median["no_cache"],
        "identical_estimates": True,
        "cache_size_mb": sizes[-1],
        "python_jax_start_s": jax_start_s,
        "load_average_before_after": [load_before[0], load_after[0]],
    }
    print(
        f"median wall time: no cache {median['no_cache']:.1f} s, first {median['first']:.1f} s, second "
        f"{median['second']:.1f} s ({record['second_over_first']:.2f} of the first); cache "
        f"{sizes[-1]['jax_mb']:.0f} MB compiled + {sizes[-1]['prepared_mb']:.0f} MB prepared"
    )
    if args.out is None:
        path = write_result("cli_cache", record)
    else:
        path = write_json(args.out, {"machine": machine_info(), **record})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
