"""Record the library's estimates and plans on fixed problems, or check them against a recording.

Run before and after a change that must not change results (a refactor):

    python benchmarks/behaviour.py --record   # writes benchmarks/results/behaviour.npz
    python benchmarks/behaviour.py            # recomputes and compares, prints the largest differences

The problems (small, so a 2-core CPU runs them in minutes): the estimator benchmark's friction-model logs
(online receding-horizon updates with plans, 3 logs x 40 steps), the friction-model closed loop (every goal
of two objects, one seed, 30 steps), MJX Table I logs (aux, 2 episodes x 30 steps: single shot, discrete and
continuous estimates) and MJX Table II episodes (aux, 2 episodes x 20 steps).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import estimator as bench_estimator  # noqa: E402
from common import RESULTS_DIR  # noqa: E402

from texterity_jax.control.goals import GOALS, PLANT_NOMINAL, run_goals  # noqa: E402
from texterity_jax.control.loop import update  # noqa: E402
from texterity_jax.geometry import Floor  # noqa: E402
from texterity_jax.objects import ObjectModel  # noqa: E402
from texterity_jax.perception.prepare import prepare  # noqa: E402
from texterity_jax.sensing.sensor import SensorModel  # noqa: E402

PATH = RESULTS_DIR / "behaviour.npz"


def _flat(prefix: str, tree) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {prefix + jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def estimator_logs() -> dict[str, np.ndarray]:
    """Online updates with plans on the estimator benchmark's logs (front-end and estimator, no masks)."""
    logs = bench_estimator.make_logs(3, 40)
    model = bench_estimator.lattice_model()
    frontend, ctrl = bench_estimator.frontend(model), bench_estimator.controller()
    step = jax.jit(update)
    out = {}
    for b in range(3):
        goal = bench_estimator.goal_for(logs, b)
        evidence = bench_estimator.evidence_for(model, logs["X_noisy"][b])
        fs, s, rows = frontend.empty_state(), ctrl.empty_state(), []
        for t in range(logs["g"].shape[1]):
            fs, s, _, est = step(frontend, ctrl, fs, s, logs["g"][b, t], evidence[t], goal)
            rows.append((est.relative, est.object, est.contact, est.plan, est.params.ratio, est.params.mu))
        names = ("relative", "object", "contact", "plan", "ratio", "mu")
        for name, arr in zip(names, zip(*rows, strict=True), strict=True):
            out[f"estimator/{b}/{name}"] = np.stack([np.asarray(a) for a in arr])
    return out


def friction_closed_loop() -> dict[str, np.ndarray]:
    """The friction-model closed loop of ``benchmarks/closed_loop.py`` on two objects, one seed."""
    out = {}
    for name in ("pin", "aux"):
        obj, sensor, floor = ObjectModel.builtin(name), SensorModel.create(), Floor()
        key = jax.random.PRNGKey(3)
        k_prep, k_run = jax.random.split(key)
        prep = prepare(obj, sensor, floor, key=k_prep)
        configs = [gc for gc in GOALS if gc.object == name]
        run = run_goals(prep, PLANT_NOMINAL, configs, 1, 30, k_run)
        ep = run.episodes
        for field in ("gripper", "object", "contact", "estimate", "discrete", "single_shot", "params"):
            out[f"closed_loop/{name}/{field}"] = np.asarray(getattr(ep, field))
    return out


def mjx_tables() -> dict[str, np.ndarray]:
    """MJX Table I estimates and Table II closed-loop episodes of the aux connector."""
    from texterity_jax.apps.validate import closed_loop_report, estimation_report, simulate_mjx
    from texterity_jax.sim.scene import build_scene

    obj, sensor = ObjectModel.builtin("aux"), SensorModel.create()
    key = jax.random.PRNGKey(5)
    k_prep, k_sim, k_loop = jax.random.split(key, 3)
    scene = build_scene(obj)
    prep = prepare(obj, sensor, scene.params.floor, key=k_prep)
    _, logs = simulate_mjx(obj, sensor, 2, 30, k_sim, scene=scene, grid_poses=np.asarray(prep.grid.poses))
    _, per_log = estimation_report(prep, logs)
    out = {}
    for i, p in enumerate(per_log):
        for stage, est in p["estimates"].items():
            out[f"table_i/{i}/{stage}"] = np.asarray(est)
    _, sim, _ = closed_loop_report(scene, prep, 2, 20, k_loop)
    for field in ("gripper", "object", "contact", "estimate", "discrete", "single_shot", "params", "in_contact"):
        out[f"table_ii/{field}"] = np.asarray(getattr(sim, field))
    return out


def compute(parts: list[str]) -> dict[str, np.ndarray]:
    runs = {"estimator": estimator_logs, "closed_loop": friction_closed_loop, "mjx": mjx_tables}
    out = {}
    for part in parts:
        print(f"computing {part} ...", flush=True)
        out.update(runs[part]())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--record", action="store_true", help=f"write {PATH.name} instead of comparing")
    parser.add_argument("--parts", nargs="*", default=["estimator", "closed_loop", "mjx"])
    args = parser.parse_args()
    results = compute(args.parts)
    if args.record:
        old = dict(np.load(PATH)) if PATH.exists() else {}
        old.update(results)
        np.savez_compressed(PATH, **old)
        print(f"recorded {len(results)} arrays -> {PATH}")
        return
    ref = np.load(PATH)
    worst = 0.0
    identical = 0
    for name, new in results.items():
        old = ref[name]
        if old.shape != new.shape:
            print(f"{name}: shape {old.shape} -> {new.shape}")
            worst = np.inf
            continue
        diff = float(np.max(np.abs(old.astype(np.float64) - new.astype(np.float64)))) if old.size else 0.0
        identical += int(np.array_equal(old, new))
        worst = max(worst, diff)
        if diff > 0:
            print(f"{name}: max |diff| {diff:.3g}")
    print(f"{identical} of {len(results)} arrays bit-identical; largest difference {worst:.3g}")
    sys.exit(0 if worst <= 1e-4 else 1)


if __name__ == "__main__":
    main()
