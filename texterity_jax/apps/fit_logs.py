"""Fitting the friction parameters ``V = (F_max/M_max, mu)`` to log files (``texterity fit-friction``).

Every log must hold ``object_poses`` ``(T, 3)`` and ``contacts`` ``(T, 2)`` (W frame, metres and radians:
ground truth, or estimates written back into a log) besides its ``gripper_poses`` ``(T, 3)``; the fit is
the one-step prediction of ``friction.fit_friction`` on those trajectories.

Grouping: the grasp ratio depends on the object and ``mu`` on the object and the floor, so logs are
grouped by (object, floor) and each group gets its own fit, one parameter set per group. Objects compare
by their log entry with mesh paths resolved against the log's folder (``Log.object_ref``), floors by
``height`` and ``normal_angle``. Within a group the logs are padded to the longest one (NaN padding, marked
invalid in ``FrictionData.valid``), so logs of different lengths fit together.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from texterity_jax.errors import InputError
from texterity_jax.friction import PRIOR, FitStatus, FrictionData, FrictionParams, fit_friction
from texterity_jax.logs import LogError, load
from texterity_jax.outputs import write_json

__all__ = ["fit_files", "load_fitted"]


def _load_for_fit(path: Path):
    """Load one log and check what the fit needs; ``LogError`` names the file and the field."""
    log = load(path)
    missing = [name for name in ("object_poses", "contacts") if getattr(log, name) is None]
    if missing:
        fields = " and ".join(f"'{name}'" for name in missing)
        raise LogError(
            f"log file {str(path)!r} lacks the field {fields}: fitting friction needs object poses and contact "
            "points (ground truth or estimates) in every log"
        )
    if log.num_steps < 2:
        raise LogError(
            f"log file {str(path)!r}: field 'gripper_poses' has {log.num_steps} step; fitting friction needs at "
            "least 2 steps per log"
        )
    return log


def _group_key(path: Path, log) -> str:
    floor = log.floor_model()
    return json.dumps(
        {
            "object": log.object_ref(path.parent),
            "floor": {"height": float(floor.height), "normal_angle": float(floor.normal_angle)},
        },
        sort_keys=True,
    )


def _padded(logs) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The group's logs padded to ``T_max`` steps: ``({"gripper": (B, T_max, 3), "object": (B, T_max, 3),
    "contact": (B, T_max, 2)}, valid (B, T_max) bool)``, W frame, NaN past each log's end and invalid there."""
    t_max = max(log.num_steps for log in logs)
    b = len(logs)
    arrays = {"gripper": np.full((b, t_max, 3), np.nan), "object": np.full((b, t_max, 3), np.nan)}
    arrays["contact"] = np.full((b, t_max, 2), np.nan)
    valid = np.zeros((b, t_max), dtype=bool)
    for i, log in enumerate(logs):
        t = log.num_steps
        arrays["gripper"][i, :t] = log.gripper_poses
        arrays["object"][i, :t] = log.object_poses
        arrays["contact"][i, :t] = log.contacts
        valid[i, :t] = True
    return arrays, valid


def _param_entry(prior: float, fitted, std, identified) -> dict:
    return {"prior": float(prior), "fitted": float(fitted), "std": float(std), "identified": bool(identified)}


def fit_files(paths, prior: FrictionParams | None = None, *, out: str | Path | None = None, **fit_options) -> dict:
    """Load logs, group them by (object, floor), fit ``V`` per group, print a table, optionally write JSON.

    Args:
        paths: log files (``.npz``, ``texterity_jax.logs`` format), each with ``object_poses`` and ``contacts``.
        prior: prior and start point of every group's fit (default ``friction.PRIOR``).
        out: JSON file to write the returned payload to (atomically); ``None`` writes nothing.
        **fit_options: keyword arguments of ``friction.fit_friction`` (``noise``, ``prior_log_std``,
            ``face_tol``, ...); recorded in the payload.

    Raises:
        LogError: a log that does not load, lacks ``object_poses`` or ``contacts``, has fewer than 2 steps,
            or names an object that cannot be built; the message names the file and the field.
        InputError: a non-positive prior, or a group with no step left to fit (the message names the group).

    Returns:
        The payload: ``prior`` (``ratio``, ``mu``), ``fit_options`` and ``groups``, in order of first
        appearance, each with ``object`` (name), ``object_ref`` and ``floor`` (the group key), ``logs``
        (paths), ``n_logs``, ``logged_steps`` (steps ``t -> t+1`` in the logs), ``fitted_steps`` (those
        counted, see ``fit_friction``'s ``face_tol``), ``ratio`` and ``mu`` (each ``prior``, ``fitted``,
        ``std``, ``identified``; ratio in 1/m), ``status`` (``"converged"``, ``"max_iters"`` or ``"failed"``),
        ``iterations``, ``final_loss`` (the objective at the optimum) and ``residual_rms``.
    """
    prior = PRIOR if prior is None else prior
    for name in ("ratio", "mu"):
        value = float(getattr(prior, name))
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"prior {name}: must be positive and finite, got {value}")
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("fit_files: no log files given")
    groups: dict[str, list] = {}
    with tqdm(paths, desc="load logs", unit="log", disable=None) as bar:  # closed before an error is shown
        for path in bar:
            log = _load_for_fit(path)
            groups.setdefault(_group_key(path, log), []).append((path, log))

    objects = {}
    for key, ((first_path, first), *_) in groups.items():  # every object built before any fit
        try:
            objects[key] = first.object_model(first_path.parent)
        except InputError as exc:
            raise LogError(f"log file {str(first_path)!r}: field 'object' {first.object!r}: {exc}") from exc

    results = []
    for key, members in tqdm(list(groups.items()), desc="fit friction", unit="group"):
        (first_path, first), obj = members[0], objects[key]
        logs = [log for _, log in members]
        arrays, valid = _padded(logs)
        data = FrictionData.from_arrays(
            arrays["gripper"], arrays["object"], arrays["contact"], obj.hull, first.floor_model(), valid
        )
        try:
            fit = fit_friction(data, prior, **fit_options)
        except InputError as exc:
            raise InputError(f"object {obj.name} ({len(members)} logs from {str(first_path)!r}): {exc}") from exc
        group = json.loads(key)
        results.append(
            {
                "object": obj.name,
                "object_ref": group["object"],
                "floor": group["floor"],
                "logs": [str(p) for p, _ in members],
                "n_logs": len(members),
                "logged_steps": sum(log.num_steps - 1 for log in logs),
                "fitted_steps": int(fit.steps),
                "ratio": _param_entry(prior.ratio, fit.params.ratio, fit.std.ratio, fit.identified.ratio),
                "mu": _param_entry(prior.mu, fit.params.mu, fit.std.mu, fit.identified.mu),
                "status": FitStatus(int(fit.status)).name.lower(),
                "iterations": int(fit.iterations),
                "final_loss": float(np.asarray(fit.loss_history)[-1]),
                "residual_rms": float(fit.residual_rms),
            }
        )
    payload = {
        "prior": {"ratio": float(prior.ratio), "mu": float(prior.mu)},
        "fit_options": dict(fit_options),
        "groups": results,
    }
    if out is not None:
        write_json(out, payload)
    _print_table(results)
    if out is not None:
        print(f"wrote {out}")
    return payload


def load_fitted(path: str | Path, object_name: str | None = None) -> FrictionParams:
    """The fitted parameters of ``object_name`` from a ``fit_files`` JSON (``texterity fit-friction --out``),
    for use as the estimator's prior (``--friction FILE.json``).

    A file with one group needs no name; with several, the group of ``object_name`` (one per object, else the
    name is ambiguous). A parameter the fit did not identify is still returned (it is the fit's best value,
    usually the prior it started from).

    Raises:
        InputError: a missing, unreadable or malformed file, no group of that object, several groups of it, or
            non-positive values; the message names the file.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"--friction {str(path)!r}: is a directory, expected the JSON file of texterity fit-friction")
    try:
        payload = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"--friction {str(path)!r}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"--friction {str(path)!r}: not a readable JSON file ({exc})") from None
    groups = payload.get("groups") if isinstance(payload, dict) else None
    if not isinstance(groups, list) or not groups:
        raise InputError(f"--friction {str(path)!r}: expected the output of texterity fit-friction (a 'groups' list)")
    if object_name is not None and len(groups) > 1:
        groups = [g for g in groups if g.get("object") == object_name]
    if len(groups) != 1:
        names = ", ".join(sorted({str(g.get("object")) for g in payload["groups"]}))
        what = "no group" if not groups else "several groups"
        raise InputError(f"--friction {str(path)!r}: {what} of object {object_name!r} (the file has: {names})")
    try:
        ratio, mu = float(groups[0]["ratio"]["fitted"]), float(groups[0]["mu"]["fitted"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"--friction {str(path)!r}: a group lacks ratio.fitted or mu.fitted") from None
    if not (np.isfinite(ratio) and ratio > 0 and np.isfinite(mu) and mu > 0):
        raise InputError(f"--friction {str(path)!r}: fitted ratio and mu must be positive, got {ratio}, {mu}")
    return FrictionParams(ratio=ratio, mu=mu)


def _print_table(results) -> None:
    for g in results:
        print(
            f"\n{g['object']}: {g['n_logs']} logs, {g['fitted_steps']} of {g['logged_steps']} steps fitted, "
            f"{g['status']} after {g['iterations']} iterations, final loss {g['final_loss']:.4g}"
        )
        print(f"  {'parameter':12s} {'prior':>10s} {'fitted':>10s} {'std':>10s} {'identified':>11s}")
        for name, label in (("ratio", "ratio (1/m)"), ("mu", "mu")):
            p = g[name]
            print(
                f"  {label:12s} {p['prior']:10.4g} {p['fitted']:10.4g} {p['std']:10.4g} "
                f"{'yes' if p['identified'] else 'no':>11s}"
            )
