"""Closed loop on the friction-model plant: the 18 goal configurations of ``texterity_jax.control.goals`` x seeds.

Per seed the plant's friction parameters (``control.plants.FrictionPlant``) are off ``goals.PLANT_NOMINAL``,
which the estimator takes as its prior here, by up to 30 % (each of ``F_max/M_max`` and ``mu`` times a factor
drawn in [0.7, 1.3]) and the measurement noise differs. The episodes of one object run as one vmapped, jitted
batch (``control.loop.run_episodes``: one compilation per object). Success: the final
true relative pose within 2 mm / 3 deg of the goal (and world angle within 3 deg, contact within 2 mm
where the goal has them). Estimation: mean normalized error of the continuous, discrete and single-shot
estimates over each episode (paper: 0.10 / 0.20 / 1.52).

    python -m benchmarks.closed_loop [--quick] [--seeds N] [--steps T] [--objects NAME ...] [--jobs J]
        [--hypotheses K] [--keep-contact] [--out FILE]

``--hypotheses 2`` runs the multi-hypothesis tracker (``control.hypotheses``), ``--keep-contact`` contact keeping
(``control.contact``); a wrong-twin episode ends with its continuous estimate over 90 deg from the truth.

In-graph friction: each episode's final estimate of ``F_max/M_max`` and ``mu`` (the window's ``v``) against its
plant, and whether the motion excited each parameter: the Cramer-Rao relative std of its log, from the Fisher
information of the episode's true motion (``friction.excite.fisher_information``, the relative poses with the
estimator's ``sigma_fric`` as their one-step noise), below 10 %. That bound assumes the object's motion
observed to ``sigma_fric``; the estimator sees it only through the tactile factors, so each episode also
records the estimator's own posterior std of the log parameters at its last step
(``EstimatorController.friction_log_std``): a parameter is identified in-graph where that is below 10 %.
The record counts, per parameter, the excited and the identified episodes, those of each whose estimate
ends within 10 % of the plant, and how often the error lies within two posterior stds (calibration).
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from benchmarks.common import machine_info, write_result
from texterity_jax.control.contact import ContactKeeping
from texterity_jax.control.goals import GOALS, PLANT_NOMINAL, GoalConfig, run_goals
from texterity_jax.control.hypotheses import MultiHypothesis
from texterity_jax.control.loop import episode_summary
from texterity_jax.estimation.estimator import EstimatorConfig
from texterity_jax.friction.excite import fisher_information
from texterity_jax.geometry import Floor
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel
from texterity_jax.outputs import write_json
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel

PAPER = {"continuous": 0.10, "discrete": 0.20, "single_shot": 1.52}


def evaluate_object(
    name: str,
    configs: list[tuple[int, GoalConfig]],
    seeds: int,
    steps: int,
    key: jax.Array,
    hypotheses: int = 1,
    keep_contact: bool = False,
) -> tuple[list[dict], dict]:
    """Run every (goal, seed) episode of one object as one batch (``hypotheses`` tracked, contact kept or
    not); returns per-episode rows and timings."""
    obj, sensor, floor = ObjectModel.builtin(name), SensorModel.create(), Floor()
    t0 = time.perf_counter()
    k_prep, k_run = jax.random.split(key)
    prep = prepare(obj, sensor, floor, key=k_prep)
    prepare_s = time.perf_counter() - t0
    options = {
        "hypotheses": MultiHypothesis(count=hypotheses) if hypotheses > 1 else None,
        "keeping": ContactKeeping() if keep_contact else None,
    }
    run = run_goals(prep, PLANT_NOMINAL, [gc for _, gc in configs], seeds, steps, k_run, timed=True, **options)
    index = {gc: i for i, gc in configs}
    rows = []
    for b, (gc, seed) in enumerate(run.cases):
        ep = jax.tree.map(lambda a, b=b: a[b], run.episodes)
        row = {"goal_index": index[gc], "goal": gc.name, "object": name, "category": gc.category.value, "seed": seed}
        row["plant"] = {"ratio": float(run.plants.ratio[b]), "mu": float(run.plants.mu[b])}
        row.update(episode_summary(ep, run.goals[b], obj, floor))
        row["wrong_twin"] = row["final_estimate_error"]["rotation_error_deg"] > 90.0
        row["pressing_steps"] = int(np.sum(ep.pressing))
        row["pivot_steps"] = int(np.sum(ep.pivoting))
        row["leader_switches"] = int(np.sum(np.diff(np.asarray(ep.leader)) != 0))
        row["time_s"] = run.run_s / len(run.cases)
        row["friction"] = _in_graph_friction(ep, row["plant"], obj, floor)
        rows.append(row)
    timing = {"prepare_s": prepare_s, "compile_s": run.compile_s, "run_s": run.run_s, "episodes": len(run.cases)}
    return rows, timing


SIGMA_FRIC = np.asarray(EstimatorConfig().sigma_fric)
_information = jax.jit(fisher_information)


def _in_graph_friction(ep, plant: dict, obj: ObjectModel, floor: Floor) -> dict:
    """The episode's final in-graph friction estimate against its plant, and which parameters its motion
    excited (module doc)."""
    names = ("ratio", "mu")
    truth = np.array([plant[n] for n in names])
    info = _information(
        ep.gripper,
        ep.object[0],
        ep.contact[0],
        np.log(truth),
        obj.hull,
        floor,
        SIGMA_FRIC[2],
        SIGMA_FRIC[0] / SIGMA_FRIC[2],
    )
    # A ridge far below any excited direction's information: an unexcited parameter gets a huge std, not 0.
    rel_std = np.sqrt(np.diag(np.linalg.inv(np.asarray(info, np.float64) + 1e-9 * np.eye(len(names)))))
    estimate = np.asarray(ep.params[-1], np.float64)
    error = np.abs(estimate / truth - 1.0)
    posterior = np.asarray(ep.final_params_log_std, np.float64)
    named = lambda a: dict(zip(names, np.asarray(a).tolist(), strict=True))  # noqa: E731
    return {
        "estimated": named(estimate),
        "relative_error": named(error),
        "crlb_relative_std": named(rel_std),
        "excited": named(rel_std < 0.1),
        "posterior_log_std": named(posterior),
        "identified": named(posterior < 0.1),
        "within_2_std": named(np.abs(np.log(estimate / truth)) <= 2.0 * posterior),
    }


def _friction_shares(rows: list[dict]) -> dict:
    """Per parameter: episodes whose motion excited it and episodes that identified it in-graph (module doc),
    those of each ending within 10 % of the plant, and the share of errors within two posterior stds."""
    out = {}
    for name in ("ratio", "mu"):
        close = lambda rs, name=name: int(sum(r["friction"]["relative_error"][name] < 0.1 for r in rs))  # noqa: E731
        excited = [r for r in rows if r["friction"]["excited"][name]]
        identified = [r for r in rows if r["friction"]["identified"][name]]
        out[name] = {
            "excited": len(excited),
            "within_10pct": close(excited),
            "share": close(excited) / len(excited) if excited else None,
            "identified": len(identified),
            "identified_within_10pct": close(identified),
            "identified_share": close(identified) / len(identified) if identified else None,
            "within_10pct_all_episodes": close(rows) / len(rows),
            "within_2_std_share": float(np.mean([r["friction"]["within_2_std"][name] for r in rows])),
            "median_posterior_log_std": float(np.median([r["friction"]["posterior_log_std"][name] for r in rows])),
        }
    return out


def _object_job(job: tuple[str, int, int, int, int, bool]) -> tuple[list[dict], dict]:
    name, seeds, steps, seed, hypotheses, keep_contact = job
    configs = [(i, gc) for i, gc in enumerate(GOALS) if gc.object == name]
    key = jax.random.fold_in(jax.random.PRNGKey(seed), BUILTIN_OBJECTS.index(name))
    return evaluate_object(name, configs, seeds, steps, key, hypotheses, keep_contact)


def _overall(rows: list[dict]) -> dict:
    mean = lambda key, stage: float(np.mean([r["errors"][stage][key] for r in rows]))  # noqa: E731
    return {
        "episodes": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "normalized_error": {s: mean("normalized_error", s) for s in PAPER},
        "translation_error_mm": {s: mean("translation_error_mm", s) for s in PAPER},
        "rotation_error_deg": {s: mean("rotation_error_deg", s) for s in PAPER},
        "final_relative_trn_mm": float(np.mean([r["final_relative_trn_mm"] for r in rows])),
        "final_relative_rot_deg": float(np.mean([r["final_relative_rot_deg"] for r in rows])),
        "non_finite_episodes": int(sum(not r["finite"] for r in rows)),
        "wrong_twin_episodes": int(sum(r["wrong_twin"] for r in rows)),
        "pressing_steps": int(sum(r["pressing_steps"] for r in rows)),
        "pivot_steps": int(sum(r["pivot_steps"] for r in rows)),
        "in_graph_friction": _friction_shares(rows),
    }


def print_table(rows: list[dict]) -> None:
    """One line per goal (seeds aggregated), then per category and overall."""
    head = f"{'#':>2s} {'goal':46s} {'succ':>5s} {'trn mm':>7s} {'rot deg':>7s} {'cont':>6s} {'disc':>6s} {'ss':>6s}"
    print("\n" + head)
    for i in sorted({r["goal_index"] for r in rows}):
        rs = [r for r in rows if r["goal_index"] == i]
        err = lambda s, rs=rs: np.mean([r["errors"][s]["normalized_error"] for r in rs])  # noqa: E731
        print(
            f"{i:2d} {rs[0]['goal']:46s} {sum(r['success'] for r in rs):2d}/{len(rs):<2d} "
            f"{np.mean([r['final_relative_trn_mm'] for r in rs]):7.2f} "
            f"{np.mean([r['final_relative_rot_deg'] for r in rs]):7.2f} "
            f"{err('continuous'):6.3f} {err('discrete'):6.3f} {err('single_shot'):6.3f}"
        )
    for cat in sorted({r["category"] for r in rows}):
        o = _overall([r for r in rows if r["category"] == cat])
        print(f"   {cat:46s} {o['success_rate']:5.0%} {'':15s} {o['normalized_error']['continuous']:6.3f}")
    o = _overall(rows)
    ne = o["normalized_error"]
    print(
        f"   {'overall':46s} {o['success_rate']:5.0%} {'':15s} {ne['continuous']:6.3f} {ne['discrete']:6.3f} "
        f"{ne['single_shot']:6.3f}   (paper {PAPER['continuous']} / {PAPER['discrete']} / {PAPER['single_shot']})"
    )
    for name, f in o["in_graph_friction"].items():
        print(
            f"   in-graph {name}: within 10 % of the plant on {f['within_10pct']} of {f['excited']} excited and "
            f"{f['identified_within_10pct']} of {f['identified']} identified episodes; posterior std "
            f"{f['median_posterior_log_std']:.2f} (median), error within 2 std on {f['within_2_std_share']:.0%}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="1 seed, 40 steps")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--objects", nargs="*", default=list(BUILTIN_OBJECTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=1, help="objects run in parallel processes (default 1)")
    parser.add_argument("--hypotheses", type=int, default=1, help="hypotheses tracked (default 1)")
    parser.add_argument("--keep-contact", action="store_true", help="press back onto the floor where contact opened")
    parser.add_argument("--out", type=Path, help="write the record here instead of benchmarks/results/")
    args = parser.parse_args()
    seeds = args.seeds or (1 if args.quick else 3)
    steps = args.steps or (40 if args.quick else 80)
    jobs = [(name, seeds, steps, args.seed, args.hypotheses, args.keep_contact) for name in args.objects]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(tqdm(pool.map(_object_job, jobs), total=len(jobs), desc="objects"))
    else:
        results = [_object_job(job) for job in tqdm(jobs, desc="objects")]
    rows = [row for obj_rows, _ in results for row in obj_rows]
    timings = {name: timing for (name, *_), (_, timing) in zip(jobs, results, strict=True)}
    print_table(rows)
    record = {
        "seeds": seeds,
        "steps": steps,
        "hypotheses": args.hypotheses,
        "keep_contact": args.keep_contact,
        "prior": {"ratio": float(PLANT_NOMINAL.ratio), "mu": float(PLANT_NOMINAL.mu)},
        "plant_spread": 0.3,
        "overall": _overall(rows),
        "timings": timings,
        "episodes": rows,
    }
    if args.out is None:
        write_result("closed_loop", record)
    else:
        write_json(args.out, {"machine": machine_info(), **record})


if __name__ == "__main__":
    main()
