"""``texterity control``: one closed-loop episode on the friction-model plant, with figures and a summary.

The goal comes from ``control.goals.GOALS`` (by index, or the first configuration of a category, preferring one
made for the object); its start grasp and objective are applied to the given object. The plant's friction
parameters are drawn around ``control.goals.PLANT_NOMINAL`` by up to ``spread``; the estimator starts from the
library's friction prior (``friction.PRIOR``) unless ``prior`` is given.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from texterity_jax.apps.plots import animate_silhouettes, plot_error_series, plot_silhouettes
from texterity_jax.control.contact import ContactKeeping
from texterity_jax.control.goals import run_goals, select
from texterity_jax.control.hypotheses import MultiHypothesis
from texterity_jax.control.loop import episode_summary
from texterity_jax.errors import ArgumentError, InputError
from texterity_jax.friction.model import PRIOR, FrictionParams
from texterity_jax.geometry import Floor, compose, relative
from texterity_jax.metrics import nearest_twin, normalized_error
from texterity_jax.objects import ObjectModel
from texterity_jax.outputs import write_json
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel, render_mask

__all__ = ["run_control"]


def run_control(
    obj: ObjectModel,
    goal: str,
    out: Path,
    steps: int = 80,
    seed: int = 0,
    spread: float = 0.3,
    gif: bool = False,
    prior: FrictionParams = PRIOR,
    hypotheses: MultiHypothesis | None = None,
    keeping: ContactKeeping | None = None,
) -> dict:
    """Run one episode of goal ``goal`` (category name or index) on ``obj``; write ``silhouettes.png``
    (gripper pad, true and estimated object, goal, in W), ``errors.png`` (normalized error per step of the
    continuous, discrete and single-shot estimates), with ``gif`` also ``silhouettes.gif`` (the same over
    time), and ``summary.json`` under ``out``; print a table and return the summary. ``hypotheses``,
    ``keeping``: the closed loop's multi-hypothesis tracker and contact keeping (``control.loop.run_episodes``)."""
    if steps < 2:
        raise ArgumentError(f"--steps must be >= 2, got {steps}")
    try:
        configs = select(goal)
    except InputError as e:
        raise ArgumentError(f"--goal: {e}") from None
    own = [gc for gc in configs if gc.object == obj.name]
    gc = (own or configs)[0]._replace(object=obj.name)
    sensor, floor = SensorModel.create(), Floor()
    if not bool(render_mask(sensor, obj, np.asarray(gc.start, np.float32)).any()):
        raise InputError(f"{obj.name!r} at the start grasp {gc.start} of goal {goal!r} does not touch the sensor pad")
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    prep = prepare(obj, sensor, floor, key=jax.random.fold_in(key, 0))
    prepare_s = time.perf_counter() - t0
    run = run_goals(
        prep, prior, [gc], 1, steps, jax.random.fold_in(key, 1), spread=spread, hypotheses=hypotheses, keeping=keeping
    )
    ep = jax.tree.map(lambda a: a[0], run.episodes)
    target = run.goals[0]
    summary = {
        "object": obj.name,
        "goal": gc.name,
        "category": gc.category.value,
        "plant": {"ratio": float(run.plants.ratio[0]), "mu": float(run.plants.mu[0])},
        "prior": {"ratio": float(prior.ratio), "mu": float(prior.mu)},
        "hypotheses": 1 if hypotheses is None else hypotheses.count,
        "keep_contact": keeping is not None,
        "pressing_steps": int(np.sum(ep.pressing)),
        "pivot_steps": int(np.sum(ep.pivoting)),
        **episode_summary(ep, target, obj, floor),
        "final_params": {"ratio": float(ep.params[-1, 0]), "mu": float(ep.params[-1, 1])},
        "timings": {"prepare_s": prepare_s, "episode_s": run.run_s},
    }
    out.mkdir(parents=True, exist_ok=True)
    g = np.asarray(ep.gripper)
    world = {"truth": np.asarray(ep.object), "estimate": np.asarray(ep.estimate_object)}
    goal_pose = None
    if float(np.sum(target.relative_mask)) > 0:
        goal_pose = lambda t: np.asarray(compose(g[t], target.relative))  # noqa: E731
    plot_silhouettes(out / "silhouettes.png", obj, sensor, g, world, floor_y=float(floor.height), goal=goal_pose)
    if gif:
        animate_silhouettes(
            out / "silhouettes.gif", obj, sensor, g, world, floor_y=float(floor.height), goal=goal_pose, every=2
        )
    truth = relative(ep.gripper, ep.object)
    l_obj = float(obj.l_obj)
    series = {
        name: np.asarray(normalized_error(X, nearest_twin(X, truth, l_obj, obj.symmetries), l_obj)) + 1e-3
        for name, X in (("continuous", ep.estimate), ("discrete", ep.discrete), ("single_shot", ep.single_shot))
    }
    plot_error_series(out / "errors.png", series, title=f"{gc.name}: normalized error per step")
    write_json(out / "summary.json", summary)

    e = summary["errors"]
    print(f"\n{gc.name}, {steps} steps, plant F/M {summary['plant']['ratio']:.0f} mu {summary['plant']['mu']:.2f}")
    print(
        f"{'success':>8s} {'trn mm':>7s} {'rot deg':>7s} {'W deg':>6s} {'c mm':>5s}   normalized: cont / disc / single"
    )
    print(
        f"{str(summary['success']):>8s} {summary['final_relative_trn_mm']:7.2f} "
        f"{summary['final_relative_rot_deg']:7.2f} "
        f"{summary['final_orientation_deg']:6.2f} {summary['final_contact_mm']:5.2f}   "
        f"{e['continuous']['normalized_error']:.3f} / {e['discrete']['normalized_error']:.3f} / "
        f"{e['single_shot']['normalized_error']:.3f}"
    )
    print(f"time: prepare {prepare_s:.1f} s, episode {run.run_s:.1f} s (compilation included); outputs in {out}/")
    return summary
