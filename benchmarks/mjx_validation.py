"""Validation on MuJoCo MJX data: the paper's Table I (estimation) and Table II (insertion) analogues, and
the friction model fitted to MJX logs.

Per object (the built-in objects and a user mesh the library has never seen: an L-bracket made with
trimesh, saved as a millimetre STL in a temporary folder and loaded with ``scale=1e-3``):

* Table I: open-loop MJX episodes (``sim.rollout.validation_trajectories``: press, pivot, slide; RGB
  frames rendered and reconstructed) through the full pipeline (single shot -> discrete -> continuous),
  mean normalized error with mm / deg (paper overall: 1.52 / 0.20 / 0.10);
* friction: ``friction.fit_friction`` on the ground truth of half of a separate set of open-loop episodes
  (``--friction-episodes``, the even ones), one-step prediction error of the fitted and of the prior
  parameters on the other half (the odd ones);
* Table II: closed-loop regrasp episodes (the paper's first goal category, ``sim.tasks.regrasp_tasks``) with
  the estimator-controller in the loop (``control.loop.run_episodes``), MJX as the plant
  (``sim.plant.MjxPlant``) and domain randomisation (floor friction, grasp limits, floor height error,
  sensor noise), then an insertion planned from the final estimate into a hole 10 mm deep with 1 mm and
  0.5 mm total clearance (the same episodes scored at both clearances).

Overall = mean over objects (as the paper's), also over the paper's four objects alone.

    python benchmarks/mjx_validation.py            # 8 open-loop x 60 steps, 10 closed-loop x 60 steps
    python benchmarks/mjx_validation.py --quick    # 3 x 30 and 2 x 30, two objects
    python benchmarks/mjx_validation.py --closed-loop-episodes 0                 # Table I + friction only
    python benchmarks/mjx_validation.py --episodes 0 --objects aux pin --merge   # Table II of two objects,
                                                                                 # kept with the rest
    python benchmarks/mjx_validation.py --episodes 0 --friction-episodes 0 --closed-loop-episodes 50 \
        --hypotheses 2 --keep-contact --batch-size 0 --out results/mjx_table_ii_k2_gpu.json  # Table II at scale
    python benchmarks/mjx_validation.py --use-fit --closed-loop-episodes 10      # fit -> use, side by side

Table II rows carry 95 % Wilson intervals of goal success and insertion, the episodes whose final estimate
is a half-turn flip (``wrong_twin``), the steps spent per class (pressing back onto the floor, rolling about
it, off the floor, hypothesis hand-overs) and the closed loop's wall time including compilation (``seconds``).
``--hypotheses K`` tracks K hypotheses (``control.hypotheses``), ``--keep-contact`` keeps the floor contact
(``control.contact``), ``--batch-size 0`` vmaps every closed-loop episode of an object together (one GPU).
``--use-fit`` runs Table I and Table II a second time with the object's friction fit as the estimator's prior
(what ``texterity estimate --friction FILE.json`` does): ``table_i_fitted`` and ``table_ii_fitted`` beside
``table_i`` and ``table_ii``, on the same logs, episodes and plants.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS_DIR, machine_info, wilson_interval, write_result  # noqa: E402

from texterity_jax.apps.pipeline import log_masks  # noqa: E402
from texterity_jax.apps.validate import (  # noqa: E402
    STAGES,
    closed_loop_report,
    estimation_report,
    friction_report,
    simulate_mjx,
)
from texterity_jax.control.contact import ContactKeeping  # noqa: E402
from texterity_jax.control.hypotheses import MultiHypothesis  # noqa: E402
from texterity_jax.friction.model import PRIOR, FrictionParams  # noqa: E402
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel  # noqa: E402
from texterity_jax.outputs import write_json  # noqa: E402
from texterity_jax.perception.prepare import prepare  # noqa: E402
from texterity_jax.sensing.sensor import SensorModel  # noqa: E402
from texterity_jax.sim.scene import build_scene  # noqa: E402

PAPER_TABLE_I = {
    "aux": {"single_shot": 1.02, "discrete": 0.17, "continuous": 0.09},
    "pin": {"single_shot": 2.47, "discrete": 0.22, "continuous": 0.10},
    "stud": {"single_shot": 1.45, "discrete": 0.20, "continuous": 0.08},
    "usb": {"single_shot": 1.14, "discrete": 0.20, "continuous": 0.11},
    "overall": {"single_shot": 1.52, "discrete": 0.20, "continuous": 0.10},
}
USER_NAME = "l_bracket_user_mesh"
PAPER_TABLE_II = {"aux": (10, 9), "pin": (6, 3), "stud": (7, 5), "usb": (7, 6)}
"""Successes out of 10 at 1 mm / 0.5 mm clearance."""


def l_bracket(folder: Path) -> Path:
    """An L-bracket (32 x 6 mm arm, 6 x 18 mm leg, 5 mm thick) as a millimetre STL in ``folder``: its L
    outline extruded by hand (a boolean union of two boxes would need a mesh-boolean backend)."""
    outline = np.array([[-16.0, -9.0], [16.0, -9.0], [16.0, -3.0], [-10.0, -3.0], [-10.0, 9.0], [-16.0, 9.0]])
    n = len(outline)
    vertices = np.concatenate([np.c_[outline, np.full(n, -2.5)], np.c_[outline, np.full(n, 2.5)]])
    cap = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 5], [3, 4, 5]])  # the L's outline is counter-clockwise
    sides = [[i, (i + 1) % n, (i + 1) % n + n] for i in range(n)] + [[i, (i + 1) % n + n, i + n] for i in range(n)]
    mesh = trimesh.Trimesh(vertices, np.concatenate([cap[:, ::-1], cap + n, sides]))
    path = folder / "l_bracket.stl"
    mesh.export(path)
    return path


def evaluate(obj: ObjectModel, args, key: jax.Array) -> dict:
    """Table I row (``args.episodes > 0``), friction fit (and ``args.friction_episodes > 0``) and Table II row
    (``args.closed_loop_episodes > 0``) of one object; with ``args.use_fit`` Table I and Table II again with
    the fitted parameters as the estimator's friction prior (``table_i_fitted``, ``table_ii_fitted``: the same
    logs, episodes and plants)."""
    sensor = SensorModel.create()
    k_prep, k_sim, k_loop = jax.random.split(key, 3)
    t0 = time.perf_counter()
    scene = build_scene(obj)
    prep = prepare(obj, sensor, scene.params.floor, key=k_prep)
    timings = {"prepare_s": time.perf_counter() - t0}
    row = {"object": obj.name, "timings": timings}
    priors = {"": PRIOR}  # row-key suffix -> the estimator's friction prior
    grid = np.asarray(prep.grid.poses)
    if args.episodes > 0 and args.friction_episodes > 0:
        t0 = time.perf_counter()
        # episodes of their own (the Table I logs keep their key): V barely shows in one-step predictions, and
        # the best V depends on which side of the object loads the floor; fitted on 3 or 8 logs, it predicted
        # the next 3 or 8 worse than the prior for the USB plug or the L-bracket
        k_fric = jax.random.fold_in(k_sim, 1)
        _, logs = simulate_mjx(obj, sensor, args.friction_episodes, args.steps, k_fric, scene=scene, grid_poses=grid)
        row["friction"] = friction_report(logs[0::2], logs[1::2] or logs, obj)
        timings["friction_s"] = time.perf_counter() - t0
        if args.use_fit:
            priors["_fitted"] = FrictionParams(row["friction"]["fitted"]["ratio"], row["friction"]["fitted"]["mu"])
    if args.episodes > 0:
        t0 = time.perf_counter()
        _, logs = simulate_mjx(obj, sensor, args.episodes, args.steps, k_sim, scene=scene, grid_poses=grid)
        timings["simulate_s"] = time.perf_counter() - t0
        masks = [log_masks(log) for log in logs]
        for suffix, prior in priors.items():
            t0 = time.perf_counter()
            row["table_i" + suffix], _ = estimation_report(prep, logs, masks=masks, prior=prior)
            row["table_i" + suffix]["sizes"] = {"episodes": args.episodes, "steps": args.steps}
            timings[f"estimate{suffix}_s"] = time.perf_counter() - t0
    if args.closed_loop_episodes > 0:
        options = {
            "batch_size": args.batch_size or None,
            "hypotheses": MultiHypothesis(count=args.hypotheses) if args.hypotheses > 1 else None,
            "keeping": ContactKeeping() if args.keep_contact else None,
        }
        for suffix, prior in priors.items():
            t0 = time.perf_counter()
            closed, _, _ = closed_loop_report(
                scene, prep, args.closed_loop_episodes, args.closed_loop_steps, k_loop, prior=prior, **options
            )
            timings[f"closed_loop{suffix}_s"] = time.perf_counter() - t0
            row["table_ii" + suffix] = {**closed, **table_ii_extras(closed)}
    return row


def table_ii_extras(closed: dict) -> dict:
    """95 % Wilson intervals of goal success and of insertion at each clearance, the wrong-twin episodes and
    the steps spent per class, from a ``closed_loop_report``."""
    rows, n = closed["rows"], closed["episodes"]
    count = lambda flags: int(sum(flags))  # noqa: E731
    wilson = {"goal": wilson_interval(count(r["goal_reached"] for r in rows), n)}
    for k in closed["insertion_success"]:
        wilson[k] = wilson_interval(count(r["inserted"][k] for r in rows), n)
    steps = closed["steps"]
    return {
        "wilson_95": wilson,
        "wrong_twin_episodes": count(r["wrong_twin"] for r in rows),
        "steps_per_class": {
            "pressing_back": count(r["pressing_steps"] for r in rows),
            "pivoting": count(r.get("pivot_steps", 0) for r in rows),
            "off_floor": int(round(sum((1.0 - r["in_contact_share"]) * steps for r in rows))),
            "leader_switches": count(r["leader_switches"] for r in rows),
            "all": n * steps,
        },
        "episodes_off_floor_over_10pct": count(r["in_contact_share"] < 0.9 for r in rows),
    }


def _merge(rows: list[dict], row: dict) -> list[dict]:
    """``rows`` with ``row``'s parts (Table I, friction, Table II, timings) replacing those of its object."""
    for old in rows:
        if old["object"] == row["object"]:
            timings = {**old.get("timings", {}), **row["timings"]}
            old.update(row)
            old["timings"] = timings
            return rows
    return [*rows, row]


def _overall(rows: list[dict], names) -> dict:
    out = {}
    est = [r for r in rows if r["object"] in names and "table_i" in r]
    if est:
        out = {
            m: {s: float(np.mean([r["table_i"][m][s] for r in est])) for s in STAGES}
            for m in ("normalized_error", "translation_error_mm", "rotation_error_deg")
        }
        out["objects"] = [r["object"] for r in est]
    closed = [r["table_ii"] for r in rows if r["object"] in names and "table_ii" in r]
    if closed:
        out["goal_success_rate"] = float(np.mean([c["goal_success_rate"] for c in closed]))
        out["insertion_success"] = {
            k: float(np.mean([c["insertion_success"][k] for c in closed])) for k in closed[0]["insertion_success"]
        }
        out["closed_loop_objects"] = [r["object"] for r in rows if r["object"] in names and "table_ii" in r]
    for part, value in (
        ("table_i", lambda t: t["normalized_error"]["continuous"]),
        ("table_ii", lambda t: t["goal_success_rate"]),
    ):
        both = [r for r in rows if r["object"] in names and f"{part}_fitted" in r]
        if both:
            out.setdefault("fit_use", {})[part] = {
                "objects": [r["object"] for r in both],
                **{
                    k: float(np.mean([value(r[part + s]) for r in both]))
                    for k, s in (("prior", ""), ("fitted", "_fitted"))
                },
            }
    return out


def print_tables(rows: list[dict], overall: dict) -> None:
    print("\nTable I analogue (MJX): normalized error (mm / deg); paper in brackets")
    print(f"{'object':20s}" + "".join(f" {s:>26s}" for s in STAGES))
    table_i = [r for r in rows if "table_i" in r]
    for r in table_i + ([{"object": "overall", "table_i": overall["all"]}] if table_i else []):
        t = r["table_i"]
        paper = PAPER_TABLE_I.get(r["object"], {})
        cells = []
        for s in STAGES:
            ref = f" [{paper[s]:.2f}]" if s in paper else ""
            cells.append(
                f" {t['normalized_error'][s]:6.3f} ({t['translation_error_mm'][s]:4.1f} / "
                f"{t['rotation_error_deg'][s]:5.1f}){ref:>7s}"
            )
        print(f"{r['object']:20s}" + "".join(cells))
    print(
        "\nFriction fit on MJX logs: held-out one-step prediction error, normalized x 1e3 (mm / deg), "
        "all steps | slipping steps"
    )

    def cell(e: dict) -> str:
        return f"{1e3 * e['normalized_error']:.2f} ({e['translation_error_mm']:.3f} / {e['rotation_error_deg']:.3f})"

    for r in [r for r in rows if "friction" in r]:
        f = r["friction"]
        cells = []
        for which in ("prior", "fitted"):
            a, b = f["heldout_one_step"][which], f.get("heldout_one_step_slipping", {}).get(which)
            slipping = f" | {cell(b)}" if b else ""
            cells.append(f"{which} (ratio {f[which]['ratio']:.0f}, mu {f[which]['mu']:.2f}) {cell(a)}{slipping}")
        print(f"{r['object']:20s} " + "   ".join(cells))
    fitted = [r for r in rows if "table_i_fitted" in r or "table_ii_fitted" in r]
    if fitted:
        print("\nFit -> use: the estimator's friction prior, the library's -> the fit's (same logs and episodes)")
        print(f"{'object':20s} {'Table I continuous':>22s} {'Table II goal':>16s} {'1 mm':>14s}")
        for r in fitted:
            cont = [r[k]["normalized_error"]["continuous"] for k in ("table_i", "table_i_fitted") if k in r]
            goal = [r[k]["goal_success_rate"] for k in ("table_ii", "table_ii_fitted") if k in r]
            mm = [r[k]["insertion_success"]["1mm"] for k in ("table_ii", "table_ii_fitted") if k in r]
            cells = [
                " -> ".join(f"{v:{f}}" for v in vals) if len(vals) == 2 else "-"
                for vals, f in ((cont, ".3f"), (goal, ".0%"), (mm, ".0%"))
            ]
            print(f"{r['object']:20s} {cells[0]:>22s} {cells[1]:>16s} {cells[2]:>14s}")
    closed = [r for r in rows if "table_ii" in r]
    if closed:
        print("\nTable II analogue (MJX closed loop): insertion successes / attempts; paper in brackets")
        print(f"{'object':20s} {'goal':>8s} {'1 mm':>12s} {'0.5 mm':>12s}")
        for r in closed:
            c = r["table_ii"]
            n = c["episodes"]
            ref = PAPER_TABLE_II.get(r["object"])
            cells = [
                f"{round(c['insertion_success'][k] * n):2d}/{n}" + (f" [{ref[i]}]" if ref else "")
                for i, k in enumerate(("1mm", "0.5mm"))
            ]
            print(f"{r['object']:20s} {round(c['goal_success_rate'] * n):4d}/{n:<3d} {cells[0]:>12s} {cells[1]:>12s}")
            if "wilson_95" in c:
                lo, hi = c["wilson_95"]["goal"]
                cls = c["steps_per_class"]
                print(
                    f"{'':20s} goal 95 % [{lo:.0%}, {hi:.0%}], wrong twin {c['wrong_twin_episodes']}, steps pressing "
                    f"back {cls['pressing_back']}, pivoting {cls.get('pivoting', 0)}, "
                    f"off the floor {cls['off_floor']} of {cls['all']}, {c['seconds']:.0f} s incl. compilation"
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3 x 30 open-loop, 2 x 30 closed-loop, aux + user mesh")
    parser.add_argument("--episodes", type=int, default=None, help="open-loop episodes per object (default 8)")
    parser.add_argument("--steps", type=int, default=None, help="open-loop steps (default 60)")
    parser.add_argument(
        "--friction-episodes", type=int, default=None, help="open-loop episodes for the friction fit (default 32)"
    )
    parser.add_argument("--closed-loop-episodes", type=int, default=None, help="per object (default 10)")
    parser.add_argument("--closed-loop-steps", type=int, default=None, help="default 60")
    parser.add_argument("--objects", nargs="*", default=None, help="built-in names and/or 'user' (default all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--merge", action="store_true", help="update the objects' parts in the existing results file, keep the rest"
    )
    parser.add_argument("--hypotheses", type=int, default=1, help="closed-loop hypotheses tracked (default 1)")
    parser.add_argument("--keep-contact", action="store_true", help="press back onto the floor where contact opened")
    parser.add_argument(
        "--batch-size", type=int, default=1, help="closed-loop episodes vmapped together (default 1; 0: all)"
    )
    parser.add_argument(
        "--use-fit",
        action="store_true",
        help="Table I and II again with the friction fit as the estimator's prior, side by side (needs the fit)",
    )
    parser.add_argument("--out", type=Path, help="write the record here instead of benchmarks/results/")
    args = parser.parse_args()
    defaults = (3, 30, 4, 2, 30) if args.quick else (8, 60, 32, 10, 60)
    fields = ("episodes", "steps", "friction_episodes", "closed_loop_episodes", "closed_loop_steps")
    for name, value in zip(fields, defaults, strict=True):
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.use_fit and (args.episodes < 1 or args.friction_episodes < 1):
        parser.error("--use-fit: needs the friction fit, i.e. --episodes and --friction-episodes above 0")
    names = args.objects or (["aux", "user"] if args.quick else [*BUILTIN_OBJECTS, "user"])
    key = jax.random.PRNGKey(args.seed)
    default = RESULTS_DIR / ("mjx_validation_gpu.json" if jax.default_backend() == "gpu" else "mjx_validation.json")
    previous = args.out or default
    rows = json.loads(previous.read_text())["objects"] if args.merge and previous.exists() else []
    payload = {
        "hypotheses": args.hypotheses,
        "keep_contact": args.keep_contact,
        "insertion_depth_mm": 10.0,
        "paper": {"table_i": PAPER_TABLE_I, "table_ii": PAPER_TABLE_II},
    }
    all_names = [*BUILTIN_OBJECTS, USER_NAME]
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            if name == "user":
                obj = ObjectModel.from_mesh(l_bracket(Path(tmp)), scale=1e-3, name=USER_NAME)
            else:
                obj = ObjectModel.builtin(name)
            print(f"\n=== {obj.name} ===", flush=True)
            index = all_names.index(obj.name)
            rows = _merge(rows, evaluate(obj, args, jax.random.fold_in(key, index)))
            overall = {"all": _overall(rows, all_names), "paper_objects": _overall(rows, PAPER_TABLE_II)}
            record = {**payload, "objects": rows, "overall": overall}
            if args.out is None:
                write_result("mjx_validation", record)
            else:
                write_json(args.out, {"machine": machine_info(), **record})
    print_tables(rows, overall)


if __name__ == "__main__":
    main()
