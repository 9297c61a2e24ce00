"""End-to-end fitting of the estimator's parameters to logs with ground truth, by gradient descent (optax).

What is fitted, in log space: the noise levels ``sigma_tac``, ``sigma_gp`` and ``sigma_fric`` of
``EstimatorConfig`` and the friction prior ``v_prior`` (log ``[F_max/M_max, mu]``), against the continuous
stage's normalized error (the paper's ``|e_rot| + e_trn / (l_obj / 2)``, with a smooth norm) over the
training logs, its gradient through every window update of the offline estimator (implicit gradients of the
LM solves, marginal priors included); and the single-shot temperature, against the normalized error of the
smoothed discrete stage's expected pose (``discrete.smoothed``: the Viterbi path the continuous stage takes
has no gradient in the evidence). Judged on held-out logs: their continuous normalized error with the
hand-set and with the tuned values, by ``apps.pipeline.estimate_continuous``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import optax
from tqdm import tqdm

from texterity_jax.apps.pipeline import _run_estimator, estimate_continuous, log_masks, pad_logs
from texterity_jax.discrete.smoothed import smoothed
from texterity_jax.discrete.viterbi import decode_batch
from texterity_jax.errors import InputError
from texterity_jax.estimation.estimator import OFFLINE_LM, EstimatorConfig, EstimatorController, Goal
from texterity_jax.friction.model import PRIOR, FrictionParams
from texterity_jax.geometry import wrap_angle
from texterity_jax.logs import Log
from texterity_jax.metrics import error_summary, nearest_twin
from texterity_jax.perception.prepare import Prepared
from texterity_jax.perception.single_shot import log_likelihood

__all__ = ["TuneReport", "tune", "continuous_loss"]

SIGMAS = ("sigma_tac", "sigma_gp", "sigma_fric")


class TuneReport(NamedTuple):
    """``hand_set`` / ``tuned``: ``{name: list}`` of the fitted parameters (sigmas in m and rad, ``v_prior``
    log ``[F_max/M_max, mu]``, ``temperature``); ``held_out_before`` / ``held_out_after``: the held-out logs'
    mean continuous normalized error with each; ``loss``: the training loss per step; ``validation_errors``:
    ``[[step, error], ...]`` the validation logs' error at each checked step (empty without them);
    ``chosen_step``: the Adam step whose values are returned (0: the hand-set ones)."""

    hand_set: dict
    tuned: dict
    held_out_before: float
    held_out_after: float
    loss: list
    validation_errors: list
    chosen_step: int


def _truth(logs: list[Log], what: str) -> list[np.ndarray]:
    out = []
    for log in logs:
        if log.object_poses is None:
            raise InputError(f"tune: log {what} holds no object poses (ground truth is needed)")
        g, o = np.asarray(log.gripper_poses, np.float64), np.asarray(log.object_poses, np.float64)
        c, s = np.cos(g[:, 2]), np.sin(g[:, 2])
        d = o[:, :2] - g[:, :2]
        out.append(np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], o[:, 2] - g[:, 2]], 1))
    return out


def _smooth_error(estimate: jax.Array, truth: jax.Array, l_obj, symmetries: jax.Array) -> jax.Array:
    """The normalized error against the truth's symmetric twin nearest to the estimate (as Table I scores it),
    with ``sqrt(d^2 + eps^2)`` for the norm (finite gradient at zero error)."""
    truth = nearest_twin(estimate, truth, l_obj, symmetries)
    d = estimate[..., :2] - truth[..., :2]
    return jnp.abs(wrap_angle(estimate[..., 2] - truth[..., 2])) + jnp.sqrt(jnp.sum(d * d, -1) + 1e-12) / (0.5 * l_obj)


def _controller(base: EstimatorController, theta: dict) -> EstimatorController:
    sigmas = {name: jnp.exp(theta[name]) for name in SIGMAS}
    return dataclasses.replace(base, config=dataclasses.replace(base.config, **sigmas), v_prior=theta["v_prior"])


def continuous_loss(theta: dict, base: EstimatorController, frontend, batch: dict) -> jax.Array:
    """Mean smooth normalized error of the offline continuous stage over a padded batch of logs, with the
    estimator's sigmas ``exp(theta[name])`` and prior ``theta["v_prior"]``; differentiable in ``theta``.
    ``batch``: ``gripper (B, T, 3)``, ``evidence (B, T, S)``, ``masks``, ``valid (B, T)``, ``path`` (the Viterbi
    decode), ``truth (B, T, 3)`` relative poses, ``l_obj`` and the object's ``(M, 3)`` ``symmetries``."""
    out = _run_estimator(
        frontend,
        _controller(base, theta),
        Goal.create(),
        batch["gripper"],
        batch["evidence"],
        batch["masks"],
        batch["valid"],
        batch["path"],
    )
    err = _smooth_error(out[0], batch["truth"], batch["l_obj"], batch["symmetries"])
    return jnp.sum(jnp.where(batch["valid"], err, 0.0)) / jnp.sum(batch["valid"])


def _batch(prep: Prepared, logs: list[Log], masks, truth) -> dict:
    fe = prep.frontend()
    evidence = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
    ev, valid = pad_logs(evidence)
    gp, _ = pad_logs([np.asarray(log.gripper_poses, np.float32) for log in logs])
    mk, _ = pad_logs([np.asarray(m, bool) for m in masks])
    tr, _ = pad_logs([t.astype(np.float32) for t in truth])
    path = decode_batch(fe.discrete, ev, gp, valid)
    return {
        "gripper": gp,
        "evidence": ev,
        "masks": mk,
        "valid": valid,
        "path": path,
        "truth": tr,
        "l_obj": prep.obj.l_obj,
        "symmetries": prep.obj.symmetries,
    }


def _discrete_loss(log_beta, prep: Prepared, batch: dict) -> jax.Array:
    """Mean normalized error of the smoothed discrete stage's expected pose at single-shot temperature
    ``exp(log_beta)``."""
    ss = jdc.replace(prep.single_shot, temperature=jnp.exp(log_beta))
    evidence = log_likelihood(ss, batch["masks"].reshape(-1, *batch["masks"].shape[2:]))
    evidence = evidence.reshape(*batch["masks"].shape[:2], -1)
    run = jax.vmap(lambda e, g, v: smoothed(prep.discrete, e, g, v).expected)
    expected = run(evidence, batch["gripper"], batch["valid"])
    err = _smooth_error(expected, batch["truth"], batch["l_obj"], batch["symmetries"])
    return jnp.sum(jnp.where(batch["valid"], err, 0.0)) / jnp.sum(batch["valid"])


def _tuned(prep: Prepared, config: EstimatorConfig, theta: dict) -> tuple[Prepared, FrictionParams, EstimatorConfig]:
    """``(prep, prior, config)`` with the values of ``theta``: the single shot's temperature, the friction
    prior and the sigmas."""
    tuned_prep = prep._replace(single_shot=jdc.replace(prep.single_shot, temperature=jnp.exp(theta["log_temperature"])))
    tuned_config = dataclasses.replace(config, **{name: jnp.exp(theta[name]) for name in SIGMAS})
    return tuned_prep, FrictionParams.from_log(theta["v_prior"]), tuned_config


def _mean_error(prep, prior, config, logs, masks, truth) -> float:
    """The logs' mean continuous normalized error over every step (symmetric twins as Table I scores them)."""
    est = estimate_continuous(prep, logs, prior=prior, masks=masks, config=config)
    estimates = np.concatenate([np.asarray(e.relative) for e in est])
    summary = error_summary(estimates, np.concatenate(truth), prep.obj.l_obj, symmetries=prep.obj.symmetries)
    return summary["normalized_error"]


def tune(
    prep: Prepared,
    train: list[Log],
    held_out: list[Log],
    steps: int = 20,
    learning_rate: float = 0.05,
    prior: FrictionParams | None = None,
    config: EstimatorConfig | None = None,
    validation: list[Log] | None = None,
    check_every: int = 5,
) -> tuple[TuneReport, EstimatorConfig, FrictionParams, Prepared]:
    """Fit the estimator's sigmas and friction prior and the single-shot temperature to ``train`` (Adam,
    ``steps`` steps at ``learning_rate`` in log space) and judge them on ``held_out``.

    With ``validation`` logs (ground truth, apart from both sets), the values returned are those of the
    step, among 0 (hand-set) and every ``check_every``-th, with the lowest validation error, scored as
    the held-out logs are (the Viterbi path decoded at that step's temperature, which the training
    loss holds fixed): a few training logs cannot then pull the values where unseen logs do worse.
    Without, the last step's.

    Returns:
        ``(report, config, prior, prep)``: the report, the tuned ``EstimatorConfig``, friction prior and
        ``Prepared`` (its single shot at the tuned temperature), ready for ``estimate_continuous``.
    """
    if not train or not held_out:
        raise InputError(f"tune: expected training and held-out logs, got {len(train)} and {len(held_out)}")
    if steps < 0 or not learning_rate > 0 or check_every < 1:
        raise InputError(
            f"tune: expected steps >= 0, learning_rate > 0 and check_every >= 1, got {steps}, {learning_rate} "
            f"and {check_every}"
        )
    prior = PRIOR if prior is None else prior
    config = EstimatorConfig(lm=OFFLINE_LM) if config is None else config
    truth_train, truth_held = _truth(train, "(training)"), _truth(held_out, "(held out)")
    truth_val = _truth(validation, "(validation)") if validation else []
    masks_val = [log_masks(log) for log in validation] if validation else []
    masks_train, masks_held = [log_masks(log) for log in train], [log_masks(log) for log in held_out]
    base = EstimatorController.create(prep.obj.hull, prep.floor, prior, config, symmetries=prep.obj.symmetries)
    batch = _batch(prep, train, masks_train, truth_train)
    theta = {name: jnp.log(jnp.asarray(getattr(config, name), jnp.float32)) for name in SIGMAS}
    theta["v_prior"] = base.v_prior
    theta["log_temperature"] = jnp.log(prep.single_shot.temperature)
    hand_set = theta
    fe = prep.frontend()

    def loss(theta, prep, base, fe, batch):
        continuous = continuous_loss({k: v for k, v in theta.items() if k != "log_temperature"}, base, fe, batch)
        return continuous + _discrete_loss(theta["log_temperature"], prep, batch)

    # The models travel as arguments, not constants: XLA would otherwise fold their tables at compile time.
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    optimizer = optax.adam(learning_rate)
    state, history, checks, best = optimizer.init(theta), [], [], (np.inf, 0, theta)

    def check(step: int, theta: dict):
        nonlocal best
        error = _mean_error(*_tuned(prep, config, theta), validation, masks_val, truth_val)
        checks.append([step, error])
        best = min(best, (error, step, theta), key=lambda b: b[:2])

    if validation:
        check(0, theta)
    for step in tqdm(range(1, steps + 1), desc="tune", unit="step"):
        value, grad = value_and_grad(theta, prep, base, fe, batch)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        updates, state = optimizer.update(grad, state)
        theta = optax.apply_updates(theta, updates)
        history.append(float(value))
        if validation and (step % check_every == 0 or step == steps):
            check(step, theta)
    chosen, theta = (best[1], best[2]) if validation else (steps, theta)

    def readable(t):
        out = {name: np.exp(np.asarray(t[name])).tolist() for name in SIGMAS}
        out["v_prior"] = np.asarray(t["v_prior"]).tolist()
        out["temperature"] = float(np.exp(t["log_temperature"]))
        return out

    tuned_prep, tuned_prior, tuned_config = _tuned(prep, config, theta)
    before = _mean_error(prep, prior, config, held_out, masks_held, truth_held)
    after = _mean_error(tuned_prep, tuned_prior, tuned_config, held_out, masks_held, truth_held)
    report = TuneReport(readable(hand_set), readable(theta), before, after, history, checks, chosen)
    return report, tuned_config, tuned_prior, tuned_prep


def tune_files(
    train: list[str],
    held_out: list[str],
    out,
    steps: int = 20,
    learning_rate: float = 0.05,
    validation: list[str] | None = None,
) -> TuneReport:
    """:func:`tune` on log files of one object, sensor and floor (prepared from the first training log),
    with optional ``validation`` log files choosing the step; writes the report to the JSON file ``out``
    and returns it."""
    from pathlib import Path

    from texterity_jax.logs import load
    from texterity_jax.outputs import write_json
    from texterity_jax.perception.prepare import prepare

    train_logs, held_logs = [load(p) for p in train], [load(p) for p in held_out]
    val_logs = [load(p) for p in validation] if validation else None
    first = train_logs[0]
    prep = prepare(first.object_model(Path(train[0]).parent), first.sensor_model(), first.floor_model())
    report = tune(prep, train_logs, held_logs, steps, learning_rate, validation=val_logs)[0]
    files = {
        "train": list(map(str, train)),
        "validation": list(map(str, validation or [])),
        "held_out": list(map(str, held_out)),
    }
    write_json(Path(out), {**report._asdict(), **files})
    return report
