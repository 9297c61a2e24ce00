"""Batched offline estimation over log files: grouping, per-log errors, the summary table and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from texterity_jax.geometry import relative
from texterity_jax.logs import load
from texterity_jax.metrics import error_summary
from texterity_jax.outputs import write_json
from texterity_jax.pipeline import estimate_discrete, log_masks, prepare

__all__ = ["estimate_files"]


def _group_key(path: Path, log) -> str:
    return json.dumps([log.object_ref(path.parent), log.sensor, log.floor], sort_keys=True)


def estimate_files(paths, *, stage: str = "discrete", backend: str = "native", out: Path) -> dict:
    """Load, group by (object, sensor, floor), estimate, and write per-log results to ``out`` (JSON).

    Returns the written payload: ``logs`` (one entry per file: path, steps, per-stage relative-pose
    estimates and, with ground truth, errors) and ``summary`` (mean errors per stage).
    """
    if stage != "discrete":
        raise ValueError(f"stage: expected 'discrete', got {stage!r}")
    logs = [(Path(p), load(p)) for p in tqdm(paths, desc="load logs", unit="log")]
    groups: dict[str, list] = {}
    for path, log in logs:
        groups.setdefault(_group_key(path, log), []).append((path, log))
    entries = []
    for members in tqdm(list(groups.values()), desc="estimate", unit="group"):
        first_path, first = members[0]
        obj = first.object_model(first_path.parent)
        prep = prepare(obj, first.sensor_model(), first.floor_model())
        masks = [log_masks(log) for _, log in members]
        estimates = estimate_discrete(prep, [log for _, log in members], backend=backend, masks=masks)
        for (path, log), est in zip(members, estimates, strict=True):
            entry = {
                "path": str(path),
                "object": obj.name,
                "steps": log.num_steps,
                "backend": backend,
                "seconds": est.seconds,
                "single_shot": est.single_shot.tolist(),
                "discrete": est.discrete.tolist(),
                "confidence": est.confidence.tolist(),
            }
            if log.has_ground_truth:
                truth = np.asarray(relative(log.gripper_poses, log.object_poses))
                entry["errors"] = {
                    name: error_summary(getattr(est, name), truth, float(obj.l_obj), symmetries=obj.symmetries)
                    for name in ("single_shot", "discrete")
                }
            entries.append(entry)
    with_gt = [e for e in entries if "errors" in e]
    summary = (
        {
            name: {k: float(np.mean([e["errors"][name][k] for e in with_gt])) for k in with_gt[0]["errors"][name]}
            for name in ("single_shot", "discrete")
        }
        if with_gt
        else {}
    )
    payload = {"stage": stage, "backend": backend, "logs": entries, "summary": summary}
    write_json(out, payload)
    print(f"\n{'log':40s} {'object':10s} {'steps':>5s} {'single-shot':>12s} {'discrete':>9s}")
    for e in entries:
        err = e.get("errors")
        ss = f"{err['single_shot']['normalized_error']:.3f}" if err else "-"
        dd = f"{err['discrete']['normalized_error']:.3f}" if err else "-"
        print(f"{Path(e['path']).name:40s} {e['object']:10s} {e['steps']:5d} {ss:>12s} {dd:>9s}")
    if summary:
        print(
            f"{'mean normalized error':57s} {summary['single_shot']['normalized_error']:12.3f} "
            f"{summary['discrete']['normalized_error']:9.3f}"
        )
    print(f"wrote {out}")
    return payload
