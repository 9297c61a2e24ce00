"""Batched offline estimation over log files: grouping, per-log errors, the summary table and JSON."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from texterity_jax.apps.fit_logs import load_fitted
from texterity_jax.apps.pipeline import estimate_continuous, estimate_discrete, log_masks
from texterity_jax.errors import InputError
from texterity_jax.friction.model import PRIOR
from texterity_jax.geometry import relative
from texterity_jax.logs import LogError, load
from texterity_jax.metrics import error_summary
from texterity_jax.outputs import write_json
from texterity_jax.perception.prepare import prepare

__all__ = ["STAGES", "estimate_files"]


def _group_key(path: Path, log) -> str:
    return json.dumps([log.object_ref(path.parent), log.sensor, log.floor], sort_keys=True)


def _models(path: Path, log):
    """The log's object, sensor and floor models; ``LogError`` naming the file for one that cannot be built."""
    try:
        return log.object_model(path.parent), log.sensor_model(), log.floor_model()
    except InputError as exc:
        raise LogError(f"log file {str(path)!r}: {exc}") from exc


STAGES = ("discrete", "continuous")
"""``--stage`` choices: ``discrete`` runs masks -> single shot -> discrete; ``continuous`` adds the
estimator-controller (estimation only) on top."""


def estimate_files(
    paths, *, stage: str = "discrete", backend: str = "native", out: Path, devices=None, friction=None
) -> dict:
    """Load, group by (object, sensor, floor), estimate, and write per-log results to ``out`` (JSON).

    Each group's batch of logs is split over ``devices`` (``sharding.Devices``; default every local device).
    ``friction``: a ``texterity fit-friction`` JSON whose fitted parameters of each group's object are the
    continuous estimator's prior (``apps.fit_logs.load_fitted``; default ``friction.PRIOR``).

    Every log, object, sensor and floor is loaded and checked before any estimation. A log with frames
    whose contact mask is empty (no contact: no tactile evidence there) gives a warning naming it and the
    count; its entry flags those frames' estimates in ``low_confidence``.

    Returns the written payload: ``logs`` (one entry per file: path, steps, per-stage relative-pose
    estimates (gripper frame), ``empty_masks`` (the number of frames without contact), ``low_confidence``
    (``(T,)`` bool, those frames) and, with ground truth, errors; for ``continuous`` also the estimated
    friction parameters and the solver status) and ``summary`` (mean errors per stage).
    """
    if stage not in STAGES:
        raise InputError(f"stage: expected one of {STAGES}, got {stage!r}")
    names = ("single_shot", "discrete") + (("continuous",) if stage == "continuous" else ())
    with tqdm(paths, desc="load logs", unit="log", disable=None) as bar:  # closed before an error is shown
        logs = [(Path(p), load(p)) for p in bar]
    groups: dict[str, list] = {}
    for path, log in logs:
        groups.setdefault(_group_key(path, log), []).append((path, log))
    models = [_models(path, log) for (path, log), *_ in groups.values()]
    priors = [PRIOR if friction is None else load_fitted(friction, obj.name) for obj, _, _ in models]
    masks = {path: log_masks(log) for path, log in logs}
    for path, log in logs:
        if not masks[path].any(axis=(1, 2)).all():
            warnings.warn(
                f"log file {str(path)!r}: {int((~masks[path].any(axis=(1, 2))).sum())} of {log.num_steps} frames "
                "have an empty contact mask (no contact, so no tactile evidence); their estimates are flagged "
                "low_confidence",
                stacklevel=2,
            )
    entries = []
    for members, (obj, sensor, floor), prior in tqdm(
        list(zip(groups.values(), models, priors, strict=True)), desc="estimate", unit="group"
    ):
        member_logs, member_masks = [log for _, log in members], [masks[path] for path, _ in members]
        prep = prepare(obj, sensor, floor)
        estimates = estimate_discrete(prep, member_logs, backend=backend, masks=member_masks, devices=devices)
        continuous = (
            estimate_continuous(prep, member_logs, prior=prior, masks=member_masks, devices=devices)
            if stage == "continuous"
            else None
        )
        for k, ((path, log), est) in enumerate(zip(members, estimates, strict=True)):
            stages = {"single_shot": est.single_shot, "discrete": est.discrete}
            entry = {
                "path": str(path),
                "object": obj.name,
                "steps": log.num_steps,
                "backend": backend,
                "seconds": est.seconds,
                "single_shot": est.single_shot.tolist(),
                "discrete": est.discrete.tolist(),
                "confidence": est.confidence.tolist(),
                "empty_masks": int((~masks[path].any(axis=(1, 2))).sum()),
                "low_confidence": (~masks[path].any(axis=(1, 2))).tolist(),
            }
            if continuous is not None:
                cont = continuous[k]
                stages["continuous"] = cont.relative
                entry["continuous"] = cont.relative.tolist()
                entry["friction"] = {
                    "prior": {"ratio": float(prior.ratio), "mu": float(prior.mu)},
                    "ratio": float(cont.params[-1, 0]),
                    "mu": float(cont.params[-1, 1]),
                }
                entry["half_turn"] = cont.half_turn
                entry["solver"] = {
                    "converged_share": float(cont.converged.mean()),
                    "mean_iterations": float(cont.iterations.mean()),
                    "final_cost_last": float(cont.final_cost[-1]),
                    "seconds": cont.seconds,
                }
            if log.has_ground_truth:
                truth = np.asarray(relative(log.gripper_poses, log.object_poses))
                entry["errors"] = {
                    name: error_summary(X, truth, float(obj.l_obj), symmetries=obj.symmetries)
                    for name, X in stages.items()
                }
            entries.append(entry)
    with_gt = [e for e in entries if "errors" in e]
    summary = (
        {
            name: {k: float(np.mean([e["errors"][name][k] for e in with_gt])) for k in with_gt[0]["errors"][name]}
            for name in names
        }
        if with_gt
        else {}
    )
    payload = {"stage": stage, "backend": backend, "logs": entries, "summary": summary}
    write_json(out, payload)
    print(f"\n{'log':40s} {'object':10s} {'steps':>5s}" + "".join(f" {n:>12s}" for n in names))
    for e in entries:
        err = e.get("errors")
        cols = "".join(f" {err[n]['normalized_error']:12.3f}" if err else f" {'-':>12s}" for n in names)
        print(f"{Path(e['path']).name:40s} {e['object']:10s} {e['steps']:5d}{cols}")
    if summary:
        print(f"{'mean normalized error':57s}" + "".join(f" {summary[n]['normalized_error']:12.3f}" for n in names))
    print(f"wrote {out}")
    return payload
