"""Validation in MuJoCo MJX (``texterity validate``, ``texterity simulate``, ``benchmarks/mjx_validation.py``).

Three parts, each usable alone:

* :func:`simulate_mjx`: open-loop MJX episodes (``sim.rollout.validation_trajectories``: press, pivot,
  slide) of any object, in one batched rollout, as logs with RGB frames and ground truth;
* :func:`estimation_report`: the full offline pipeline on logs (masks reconstructed from the RGB frames ->
  single shot -> discrete MAP -> continuous estimator) and its errors per stage against the truth;
* :func:`closed_loop_report`: closed-loop regrasp episodes with the estimator-controller in the loop and
  MJX as the plant (``control.loop.run_episodes`` on ``sim.plant.MjxPlant``), with domain randomisation,
  scored by goal success and by a simulated insertion at several clearances;
* :func:`friction_report`: ``friction.fit_friction`` on some MJX logs, judged by its one-step predictions
  on held-out logs against the prior's.

:func:`validate` runs the first three and writes ``summary.json`` and PNGs. Errors are relative-pose
errors (object in the gripper frame) against the nearest symmetric twin of the truth (``metrics``):
normalized error ``|e_rot| + e_trn / (l_obj / 2)``, translation in mm, rotation in degrees.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.apps.pipeline import estimate_continuous, estimate_discrete, log_masks
from texterity_jax.control.contact import ContactKeeping
from texterity_jax.control.hypotheses import MultiHypothesis
from texterity_jax.control.loop import Episode, goal_reached, run_episodes
from texterity_jax.errors import InputError
from texterity_jax.estimation.estimator import EstimatorController, Goal
from texterity_jax.friction import PRIOR, FrictionData, FrictionParams, fit_friction
from texterity_jax.friction.fit import lift_onto_floor
from texterity_jax.friction.model import step as friction_step
from texterity_jax.geometry import compose, relative
from texterity_jax.logs import Log, save
from texterity_jax.metrics import error_summary, nearest_twin, normalized_error, rotation_error, translation_error
from texterity_jax.objects import ObjectModel
from texterity_jax.outputs import write_json
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.prepare import Prepared, prepare
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sharding import Devices
from texterity_jax.sim.plant import MjxPlant
from texterity_jax.sim.rollout import validation_logs, validation_starts
from texterity_jax.sim.scene import Scene, SceneParams, build_scene
from texterity_jax.sim.tasks import InsertionTask, Randomization, insertion_errors, insertion_success, regrasp_tasks

__all__ = [
    "STAGES",
    "simulate_mjx",
    "estimation_report",
    "closed_loop_report",
    "friction_report",
    "clearance_label",
    "validate",
    "MJX_ONE_STEP_NOISE",
    "print_summary",
]

STAGES = ("single_shot", "discrete", "continuous")
"""The pipeline's stages, in order."""


MJX_ONE_STEP_NOISE = 3e-4
"""Std of one scaled one-step residual component of the friction model on MJX logs (its mismatch to the
physics, at the true parameters): the fit's ``noise`` for them (the library default, 0.02, is for estimated
poses)."""


def clearance_label(clearance: float) -> str:
    """``1e-3 -> "1mm"``, ``5e-4 -> "0.5mm"`` (the summary's ``insertion_success`` keys)."""
    return f"{1e3 * clearance:g}mm"


def simulate_mjx(
    obj: ObjectModel,
    sensor: SensorModel,
    episodes: int,
    steps: int,
    key: jax.Array,
    *,
    scene: Scene | None = None,
    grid_poses: np.ndarray | None = None,
    object_ref: dict | None = None,
    out: Path | None = None,
    progress: bool = True,
    devices: Devices = None,
) -> tuple[Scene, list[Log]]:
    """``episodes`` open-loop MJX validation episodes of ``steps`` control steps, one batched rollout call.

    Start poses: ``sim.rollout.validation_starts`` over ``grid_poses`` (default the ``PoseGrid`` cells of
    ``obj`` and ``sensor``). With ``out`` the logs are written (atomically, ``logs.save``) as
    ``out/episode_NNNN.npz``. The rollout's batch of episodes is split over ``devices``
    (``sharding.Devices``; default every local device). Returns the scene (built with ``SceneParams()``
    unless given) and the logs.
    """
    if episodes < 1 or steps < 3:
        raise InputError(f"simulate_mjx: expected episodes >= 1 and steps >= 3, got {episodes}, {steps}")
    from tqdm import tqdm

    scene = build_scene(obj) if scene is None else scene
    if grid_poses is None:
        grid_poses = np.asarray(PoseGrid.build(obj, sensor).poses)
    k_start, k_sim = jax.random.split(key)
    starts = validation_starts(obj, sensor, k_start, episodes, grid_poses)
    logs, _ = validation_logs(
        scene, obj, sensor, starts, steps, k_sim, object_ref=object_ref, progress=progress, devices=devices
    )
    if out is not None:
        for i, log in enumerate(tqdm(logs, desc="write logs", unit="log", disable=not progress)):
            save(log, Path(out) / f"episode_{i:04d}.npz")
    return scene, logs


def _stage_errors(estimates: dict[str, np.ndarray], truth: np.ndarray, obj: ObjectModel) -> dict:
    """Per-stage mean errors (``metrics.error_summary``) and ``(T,)`` per-step normalized errors."""
    l_obj = float(obj.l_obj)
    summary = {s: error_summary(X, truth, l_obj, symmetries=obj.symmetries) for s, X in estimates.items()}
    series = {
        s: np.asarray(normalized_error(X, nearest_twin(X, truth, l_obj, obj.symmetries), l_obj))
        for s, X in estimates.items()
    }
    return {"summary": summary, "series": series}


def _mean_over(entries: list[dict]) -> dict:
    """``{metric: {stage: mean over entries}}`` from per-entry ``{stage: error_summary}`` dicts."""
    metrics = ("normalized_error", "translation_error_mm", "rotation_error_deg")
    return {m: {s: float(np.mean([e[s][m] for e in entries])) for s in entries[0]} for m in metrics}


def estimation_report(
    prep: Prepared,
    logs: list[Log],
    masks: list[np.ndarray] | None = None,
    devices: Devices = None,
    prior: FrictionParams = PRIOR,
) -> tuple[dict, list]:
    """Run single shot, discrete and continuous estimation on logs with ground truth and score them.

    Args:
        prep: the shared models (``perception.prepare.prepare``) of the logs' object, sensor and floor.
        logs: logs with ``object_poses``.
        masks: optional precomputed ``apps.pipeline.log_masks`` per log (else reconstructed from the RGB frames).
        devices: the batch of logs is split over these (``sharding.Devices``; default every local device).
        prior: the continuous estimator's friction prior.

    Returns:
        ``(report, per_log)``: ``report`` holds the mean over logs of each stage's mean errors
        (``normalized_error`` / ``translation_error_mm`` / ``rotation_error_deg``, each ``{stage: value}``),
        the per-step mean normalized error ``series`` ``{stage: [T]}`` (logs of equal length), the number
        of ``logs`` and of ``steps`` in all, the estimators' wall ``seconds`` per log, the continuous solver's
        ``converged_share``, the share of logs whose continuous estimate took the other half-turn
        (``half_turn_share``, ``apps.pipeline.estimate_continuous``) and ``per_log`` start poses, errors and
        ``half_turn``; ``per_log`` holds, per log, the
        estimates ``{stage: (T, 3)}``, the truth ``(T, 3)`` (relative poses, gripper frame) and the errors.
    """
    if not logs or any(not log.has_ground_truth for log in logs):
        raise ValueError("estimation_report: needs logs, every one with object_poses (ground truth)")
    masks = [log_masks(log) for log in logs] if masks is None else masks
    disc = estimate_discrete(prep, logs, masks=masks, devices=devices)
    cont = estimate_continuous(prep, logs, prior=prior, masks=masks, devices=devices)
    per_log = []
    for log, d, c in zip(logs, disc, cont, strict=True):
        truth = np.asarray(relative(log.gripper_poses, log.object_poses))
        estimates = {"single_shot": d.single_shot, "discrete": d.discrete, "continuous": c.relative}
        per_log.append({"estimates": estimates, "truth": truth, **_stage_errors(estimates, truth, prep.obj)})
    report = _mean_over([p["summary"] for p in per_log])
    lengths = {len(p["truth"]) for p in per_log}
    if len(lengths) == 1:
        report["series"] = {s: np.mean([p["series"][s] for p in per_log], axis=0).tolist() for s in STAGES}
    report["logs"] = len(logs)
    report["steps"] = int(sum(len(p["truth"]) for p in per_log))
    report["seconds_per_log"] = {"discrete": float(disc[0].seconds), "continuous": float(cont[0].seconds)}
    report["continuous_converged_share"] = float(np.mean([c.converged.mean() for c in cont]))
    report["per_log"] = [
        {"start": p["truth"][0].tolist(), "errors": p["summary"], "half_turn": c.half_turn}
        for p, c in zip(per_log, cont, strict=True)
    ]
    report["half_turn_share"] = float(np.mean([c.half_turn for c in cont]))
    return report, per_log


def closed_loop_report(
    scene: Scene,
    prep: Prepared,
    episodes: int,
    steps: int,
    key: jax.Array,
    *,
    randomization: Randomization = Randomization(),  # noqa: B008 - frozen
    task: InsertionTask = InsertionTask(),  # noqa: B008 - immutable
    prior: FrictionParams = PRIOR,
    batch_size: int | None = 1,
    devices: Devices = None,
    hypotheses: MultiHypothesis | None = None,
    keeping: ContactKeeping | None = None,
) -> tuple[dict, Episode, Goal]:
    """Closed-loop regrasp episodes on the MJX plant (``sim.plant.MjxPlant`` in ``control.loop``), scored.

    Each episode: a regrasp goal of the paper's first category (``sim.tasks.regrasp_tasks``), conditions
    drawn from ``randomization`` around ``scene.params``, the estimator-controller built on ``prep`` with
    the friction ``prior``, the nominal floor and the object's symmetries, ``steps`` control steps. Then an
    insertion planned from the final continuous estimate (``sim.tasks.insertion_errors``) at each of
    ``task.clearances``. Episodes run ``batch_size`` at a time (rounded up to a multiple of the number of
    ``devices``), each chunk split over ``devices`` (``control.loop.run_episodes``, with its
    ``hypotheses`` and ``keeping``).

    Returns:
        ``(report, episodes, goals)``: ``report`` with ``goal_success_rate`` (``control.loop.goal_reached``:
        final relative angle within 3 deg of the goal), ``insertion_success`` ``{"1mm": rate, ...}``,
        ``insertion`` (depth and per-clearance limits, mm / deg), the closed-loop estimation errors per
        stage, per-episode ``rows`` (start, goal, final errors, conditions, flags) and timings; the
        :class:`~texterity_jax.control.loop.Episode` batch and the :class:`Goal` batch.
    """
    obj, sensor = prep.obj, prep.sensor
    k_task, k_params, k_run = jax.random.split(key, 3)
    goals, g0s, X0s = regrasp_tasks(obj, sensor, k_task, episodes, np.asarray(prep.grid.poses))
    params = randomization.sample(k_params, episodes, scene.params)
    ctrl = EstimatorController.create(obj.hull, prep.floor, prior, symmetries=obj.symmetries)
    t0 = time.perf_counter()
    sim = jax.block_until_ready(
        run_episodes(
            MjxPlant.create(scene, obj, sensor),
            prep.frontend(),
            ctrl,
            goals,
            params,
            g0s,
            X0s,
            steps,
            jax.random.split(k_run, episodes),
            batch_size=batch_size,
            devices=devices,
            hypotheses=hypotheses,
            keeping=keeping,
        )
    )
    seconds = time.perf_counter() - t0
    truth = np.asarray(relative(sim.gripper, sim.object))
    lateral, angle = insertion_errors(sim.estimate[:, -1], truth[:, -1], sim.gripper[:, -1], obj, prep.floor)
    inserted = {clearance_label(c): np.asarray(ok) for c, ok in insertion_success(lateral, angle, task).items()}
    rows, errors = [], []
    for b in range(episodes):
        ep, goal = jax.tree.map(lambda a, b=b: a[b], (sim, goals))
        reached = goal_reached(ep, goal, prep.floor, symmetries=prep.obj.symmetries)
        est = {"single_shot": ep.single_shot, "discrete": ep.discrete, "continuous": ep.estimate}
        err = _stage_errors({k: np.asarray(v) for k, v in est.items()}, truth[b], obj)
        errors.append(err["summary"])
        # the final estimate over a quarter turn from the truth's nearest symmetric twin: a half-turn flip
        final = error_summary(np.asarray(ep.estimate[-1:]), truth[b, -1:], float(obj.l_obj), symmetries=obj.symmetries)
        rows.append(
            {
                "start": np.asarray(X0s[b]).tolist(),
                "goal": np.asarray(goal.relative).tolist(),
                "goal_reached": bool(reached["success"]),
                "final_relative_rot_deg": float(np.rad2deg(reached["relative_rot"])),
                "initial_relative_rot_deg": float(np.rad2deg(abs(float(truth[b, 0, 2] - goal.relative[2])))),
                "insertion_lateral_mm": 1e3 * float(lateral[b]),
                "insertion_angle_deg": float(np.rad2deg(angle[b])),
                "inserted": {k: bool(v[b]) for k, v in inserted.items()},
                "conditions": {k: np.asarray(v[b]).tolist() for k, v in params._asdict().items()},
                # the estimator's in-graph friction variables at the end, beside the plant's grasp ratio
                "friction": {
                    "plant_ratio": float(params.F_max[b] / params.M_max[b]),
                    "plant_mu": float(params.floor_mu[b]),
                    "estimated_ratio": float(ep.params[-1, 0]),
                    "estimated_mu": float(ep.params[-1, 1]),
                },
                "in_contact_share": float(np.mean(ep.in_contact)),
                "wrong_twin": bool(final["rotation_error_deg"] > 90.0),
                "pressing_steps": int(np.sum(ep.pressing)),
                "pivot_steps": int(np.sum(ep.pivoting)),
                "leader_switches": int(np.sum(np.diff(np.asarray(ep.leader)) != 0)),
                "finite": bool(np.all(np.isfinite(np.asarray(ep.estimate)))),
                "errors": err["summary"],
            }
        )
    report = {
        "episodes": episodes,
        "steps": steps,
        "goal_success_rate": float(np.mean([r["goal_reached"] for r in rows])),
        "hypotheses": 1 if hypotheses is None else hypotheses.count,
        "keep_contact": keeping is not None,
        "wrong_twin_share": float(np.mean([r["wrong_twin"] for r in rows])),
        "insertion_success": {k: float(np.mean(v)) for k, v in inserted.items()},
        "insertion": {
            "depth_mm": 1e3 * task.depth,
            "limits": {
                clearance_label(c): {
                    "lateral_mm": 1e3 * c / 2,
                    "angle_deg": float(np.rad2deg(np.arctan(c / task.depth))),
                }
                for c in task.clearances
            },
        },
        "estimation": _mean_over(errors),
        "randomization": dataclasses.asdict(randomization),
        "friction_prior": {"ratio": float(prior.ratio), "mu": float(prior.mu)},
        "seconds": seconds,
        "rows": rows,
    }
    return report, sim, goals


def friction_report(
    train: list[Log],
    test: list[Log],
    obj: ObjectModel,
    prior: FrictionParams = PRIOR,
    slip: tuple[float, float] = (1e-4, float(np.deg2rad(0.2))),
    **fit_options,
) -> dict:
    """Fit ``V = (F_max/M_max, mu)`` to ``train`` logs (ground-truth object poses and contacts) and compare
    the one-step predictions ``friction.step(g_t, o_t, c_t, g_t+1, V).o_next`` of the fitted and the prior
    parameters with the logged ``o_t+1`` over every step of the held-out ``test`` logs, and over the
    held-out steps where the object slips in the grasp (the logged relative pose ``X = g^-1 o`` changes by
    more than ``slip = (m, rad)``: where the parameters matter; a step that sticks in the grasp is carried
    rigidly whatever they are). ``fit_options`` go to ``friction.fit_friction`` (``noise`` defaults to
    :data:`MJX_ONE_STEP_NOISE`).

    Returns:
        ``prior`` and ``fitted`` parameters (``ratio`` in 1/m, ``mu``; the fit's ``std``, ``identified``,
        ``status``), ``heldout_one_step`` and ``heldout_one_step_slipping``, each ``{"prior": errors,
        "fitted": errors}`` with the mean ``translation_error_mm``, ``rotation_error_deg`` and
        ``normalized_error`` of the predicted object pose in W, and the step counts.
    """
    floor = train[0].floor_model()
    arrays = lambda logs, name: np.stack([getattr(log, name) for log in logs])  # noqa: E731
    data = FrictionData.from_arrays(
        arrays(train, "gripper_poses"), arrays(train, "object_poses"), arrays(train, "contacts"), obj.hull, floor
    )
    fit = fit_friction(data, prior, **{"noise": MJX_ONE_STEP_NOISE, **fit_options})
    g, o, c = (jnp.asarray(arrays(test, n), jnp.float32) for n in ("gripper_poses", "object_poses", "contacts"))
    l_obj = float(obj.l_obj)

    X = relative(g, o)
    slipping = (translation_error(X[:, 1:], X[:, :-1]) > slip[0]) | (rotation_error(X[:, 1:], X[:, :-1]) > slip[1])

    def errors(params: FrictionParams, where: jax.Array) -> dict:
        pred = _predict(g, o, c, params, obj.hull, floor)
        w = where.astype(jnp.float32)
        mean = lambda e: float(jnp.sum(e * w) / jnp.maximum(jnp.sum(w), 1.0))  # noqa: E731
        return {
            "translation_error_mm": 1e3 * mean(translation_error(pred, o[:, 1:])),
            "rotation_error_deg": float(np.rad2deg(mean(rotation_error(pred, o[:, 1:])))),
            "normalized_error": mean(normalized_error(pred, o[:, 1:], l_obj)),
        }

    fitted = FrictionParams(float(fit.params.ratio), float(fit.params.mu))
    return {
        "train_logs": len(train),
        "test_logs": len(test),
        "fitted_steps": int(fit.steps),
        "heldout_steps": int(o.shape[0] * (o.shape[1] - 1)),
        "heldout_slipping_steps": int(jnp.sum(slipping)),
        "prior": {"ratio": float(prior.ratio), "mu": float(prior.mu)},
        "fitted": {
            "ratio": fitted.ratio,
            "mu": fitted.mu,
            "std": {"ratio": float(fit.std.ratio), "mu": float(fit.std.mu)},
            "identified": {"ratio": bool(fit.identified.ratio), "mu": bool(fit.identified.mu)},
            "status": int(fit.status),
        },
        "heldout_one_step": {
            "prior": errors(prior, jnp.ones_like(slipping)),
            "fitted": errors(fitted, jnp.ones_like(slipping)),
        },
        "heldout_one_step_slipping": {"prior": errors(prior, slipping), "fitted": errors(fitted, slipping)},
    }


@jax.jit
def _predict(g, o, c, params, hull, floor):
    """``(B, T, 3)`` / ``(B, T, 2)`` logs -> ``(B, T-1, 3)`` one-step predicted object poses in W (from the
    contacts lifted onto the floor, as the fit predicts)."""
    one = lambda g0, o0, c0, g1: friction_step(g0, o0, c0, g1, params, hull, floor).o_next  # noqa: E731
    return jax.vmap(jax.vmap(one))(g[:, :-1], o[:, :-1], lift_onto_floor(c[:, :-1], floor), g[:, 1:])


def _plots(out: Path, prep: Prepared, logs: list[Log], per_log: list, report: dict, sim: Episode, goals: Goal):
    from texterity_jax.apps.plots import plot_error_series, plot_silhouettes

    obj, sensor, floor_y = prep.obj, prep.sensor, float(prep.floor.height)
    g = np.asarray(logs[0].gripper_poses)
    poses = {"truth": np.asarray(logs[0].object_poses)}
    poses.update({s: np.asarray(compose(g, per_log[0]["estimates"][s])) for s in ("continuous", "discrete")})
    plot_silhouettes(out / "silhouettes.png", obj, sensor, g, poses, floor_y=floor_y)
    if "series" in report:
        plot_error_series(out / "errors.png", report["series"], title=f"{obj.name}: open-loop MJX episodes")
    g = np.asarray(sim.gripper[0])
    poses = {"truth": np.asarray(sim.object[0]), "continuous": np.asarray(sim.estimate_object[0])}
    X_goal = np.asarray(goals.relative[0])
    plot_silhouettes(
        out / "closed_loop_silhouettes.png",
        obj,
        sensor,
        g,
        poses,
        floor_y=floor_y,
        goal=lambda t: np.asarray(compose(jnp.asarray(g[t]), jnp.asarray(X_goal))),
    )
    truth = np.asarray(relative(sim.gripper, sim.object))
    series = {}
    for name, est in (("single_shot", sim.single_shot), ("discrete", sim.discrete), ("continuous", sim.estimate)):
        est = np.asarray(est)
        twin = nearest_twin(est, truth, float(obj.l_obj), obj.symmetries)
        series[name] = np.asarray(normalized_error(est, twin, float(obj.l_obj))).mean(axis=0)
    plot_error_series(out / "closed_loop_errors.png", series, title=f"{obj.name}: closed-loop MJX episodes")


def validate(
    obj: ObjectModel,
    out: str | Path,
    *,
    episodes: int = 4,
    steps: int = 60,
    closed_loop_steps: int = 80,
    key: jax.Array | None = None,
    sensor: SensorModel | None = None,
    object_ref: dict | None = None,
    batch_size: int | None = 1,
    progress: bool = True,
    devices: Devices = None,
    prior: FrictionParams = PRIOR,
    hypotheses: MultiHypothesis | None = None,
    keeping: ContactKeeping | None = None,
) -> dict:
    """Simulate, estimate and control in MJX; write ``out/summary.json``, PNGs and the open-loop logs.

    Args:
        obj: the object (built-in or any mesh).
        out: output folder: ``summary.json``, ``silhouettes.png`` / ``errors.png`` (open-loop episode 0 and
            the per-step mean normalized error of each stage), ``closed_loop_silhouettes.png`` /
            ``closed_loop_errors.png`` (closed-loop episode 0 with its goal, and the per-step errors) and
            ``logs/episode_NNNN.npz``.
        episodes: number of open-loop episodes, and of closed-loop episodes.
        steps: control steps of each open-loop episode (>= 3).
        closed_loop_steps: control steps of each closed-loop episode.
        key: PRNG key (default ``PRNGKey(0)``).
        sensor: the tactile sensor (default ``SensorModel.create()``).
        object_ref: the logs' object entry (default the scene's).
        batch_size: closed-loop episodes vmapped together (``control.loop.run_episodes``).
        progress: progress bars.
        devices: the batches of episodes and logs are split over these (``sharding.Devices``; default every
            local device); the closed loop's ``batch_size`` is rounded up to a multiple of their number.
        prior: the estimator's friction prior, open and closed loop (``--friction``: a fit's parameters).
        hypotheses, keeping: the closed loop's multi-hypothesis tracker and contact keeping
            (:func:`closed_loop_report`; default neither).

    Returns:
        The summary: ``object``, ``episodes``, ``normalized_error`` / ``translation_error_mm`` /
        ``rotation_error_deg`` (each ``{single_shot, discrete, continuous}``, open-loop episodes),
        ``goal_success_rate``, ``insertion_success`` ``{"1mm", "0.5mm"}`` (closed-loop episodes), and
        extras: ``steps``, ``series``, ``closed_loop`` (the :func:`closed_loop_report` without its rows'
        bulk moved to ``closed_loop_rows``), ``scene`` parameters and ``seconds`` per phase.
    """
    out = Path(out)
    key = jax.random.PRNGKey(0) if key is None else key
    sensor = SensorModel.create() if sensor is None else sensor
    k_prep, k_sim, k_loop = jax.random.split(key, 3)
    seconds = {}
    t0 = time.perf_counter()
    scene = build_scene(obj, SceneParams())
    prep = prepare(obj, sensor, scene.params.floor, key=k_prep)
    seconds["prepare"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, logs = simulate_mjx(
        obj,
        sensor,
        episodes,
        steps,
        k_sim,
        scene=scene,
        grid_poses=np.asarray(prep.grid.poses),
        object_ref=object_ref,
        out=out / "logs",
        progress=progress,
        devices=devices,
    )
    seconds["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report, per_log = estimation_report(prep, logs, devices=devices, prior=prior)
    seconds["estimate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    closed, sim, goals = closed_loop_report(
        scene,
        prep,
        episodes,
        closed_loop_steps,
        k_loop,
        prior=prior,
        batch_size=batch_size,
        devices=devices,
        hypotheses=hypotheses,
        keeping=keeping,
    )
    seconds["closed_loop"] = time.perf_counter() - t0
    _plots(out, prep, logs, per_log, report, sim, goals)
    rows = closed.pop("rows")
    summary = {
        "object": obj.name,
        "episodes": episodes,
        "normalized_error": report["normalized_error"],
        "translation_error_mm": report["translation_error_mm"],
        "rotation_error_deg": report["rotation_error_deg"],
        "goal_success_rate": closed["goal_success_rate"],
        "insertion_success": closed["insertion_success"],
        "steps": steps,
        "series": report.get("series"),
        "estimation_seconds_per_log": report["seconds_per_log"],
        "closed_loop": closed,
        "closed_loop_rows": rows,
        "scene": dataclasses.asdict(scene.params),
        "calibration": {k: float(v) for k, v in prep.calibration.items() if np.ndim(v) == 0},
        "seconds": seconds,
    }
    write_json(out / "summary.json", summary)
    return summary


def print_summary(summary: dict) -> None:
    """The summary as a short table on stdout."""
    print(f"\n{summary['object']}: {summary['episodes']} MJX episodes")
    print(f"  {'stage':12s} {'e_norm':>8s} {'trn mm':>8s} {'rot deg':>8s}")
    for s in STAGES:
        print(
            f"  {s:12s} {summary['normalized_error'][s]:8.3f} {summary['translation_error_mm'][s]:8.2f} "
            f"{summary['rotation_error_deg'][s]:8.2f}"
        )
    ins = ", ".join(f"{k} {v:.0%}" for k, v in summary["insertion_success"].items())
    print(f"  closed loop: goal success {summary['goal_success_rate']:.0%}, insertion success {ins}")
