"""Offline estimation on logs: masks -> evidence -> discrete MAP -> continuous smoothing, batched over logs.

``perception.prepare`` builds, once per (object, sensor, floor), what the stages share; its tactile
front-end (``perception.prepare.Prepared.frontend``) turns masks into evidence and tactile measurements. The stages run
batched over logs (padded to a common length, split over devices).
"""

from __future__ import annotations

import time
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.discrete import DiscreteModel, decode_batch
from texterity_jax.estimation.estimator import OFFLINE_LM, EstimatorConfig, EstimatorController, Goal
from texterity_jax.estimation.solver import Status
from texterity_jax.friction.model import PRIOR, FrictionParams
from texterity_jax.geometry import wrap_angle
from texterity_jax.logs import Log
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.frontend import FrontendConfig, TactileFrontend
from texterity_jax.perception.prepare import Prepared
from texterity_jax.perception.registration import register
from texterity_jax.perception.single_shot import log_likelihood
from texterity_jax.sensing.reconstruct import reconstruct_mask
from texterity_jax.sharding import Devices, replicate, shard_batch, unpad

__all__ = [
    "log_masks",
    "DiscreteEstimate",
    "checked_evidence",
    "estimate_discrete",
    "ContinuousEstimate",
    "estimate_continuous",
    "pad_logs",
]

_EXCLUDED = -1e6
"""Log-likelihood of an excluded cell: finite (the decode's normalisations stay finite), far below any frame's."""


def log_masks(log: Log) -> np.ndarray:
    """``(T, rows, cols)`` contact masks of a log: reconstructed from its RGB frames when it has them
    (the path a real sensor's log takes), else its stored masks."""
    if log.rgb is not None:
        sensor = log.sensor_model()
        return reconstruct_mask(log.rgb, log.rgb_reference, rgb_upsample=sensor.rgb_upsample)
    return np.asarray(log.masks)


def pad_logs(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack ``(T_b, ...)`` arrays into ``(B, T_max, ...)`` (edge-padded) and a ``(B, T_max)`` valid mask."""
    t_max = max(len(a) for a in arrays)
    out = np.stack([np.concatenate([a, np.repeat(a[-1:], t_max - len(a), axis=0)]) for a in arrays])
    valid = np.arange(t_max)[None] < np.array([len(a) for a in arrays])[:, None]
    return out, valid


def checked_evidence(
    frontend: TactileFrontend, logs: list[Log], masks: list[np.ndarray], evidence: list[np.ndarray]
) -> list[np.ndarray]:
    """Each log's ``(T, S)`` evidence as the front-end's discrete stage takes it (``TactileFrontend.check``:
    the strongest hypotheses checked by registration to the ``(T, rows, cols)`` masks), frame by frame."""
    if frontend.config.check_modes == 0 or frontend.imprint is None:
        return evidence
    return [
        np.asarray(_check_frames(frontend, jnp.asarray(e), jnp.asarray(m), jnp.asarray(log.gripper_poses, jnp.float32)))
        for log, m, e in zip(logs, masks, evidence, strict=True)
    ]


@jax.jit
def _check_frames(frontend: TactileFrontend, evidence, masks, gripper_poses):
    """:meth:`TactileFrontend.check` over a log's ``(T, ...)`` frames (one compilation per shape)."""
    return jax.vmap(frontend.check)(evidence, masks, gripper_poses)


class DiscreteEstimate(NamedTuple):
    """Per-log result of the discrete stage (relative poses ``X = g^-1 o`` in the gripper frame).

    single_shot: ``(T, 3)`` single-shot MAP cell poses. discrete: ``(T, 3)`` Viterbi MAP cell poses.
    cells: ``(T,)`` MAP cell numbers. confidence: ``(T,)`` max-marginal of the MAP cell. score: path
    log-probability. seconds: wall time of this log's share of the batched decode.
    """

    single_shot: np.ndarray
    discrete: np.ndarray
    cells: np.ndarray
    confidence: np.ndarray
    score: float
    seconds: float


def estimate_discrete(
    prep: Prepared,
    logs: list[Log],
    backend: Literal["native", "pgmax"] = "native",
    masks=None,
    devices: Devices = None,
    frontend: FrontendConfig | None = None,
) -> list[DiscreteEstimate]:
    """Single-shot and discrete MAP estimates of several logs at once.

    Args:
        prep: the shared models (same object, sensor and floor as the logs).
        logs: the logs; padded to a common length for the batched native decode.
        backend: ``"native"`` (batched lax.scan Viterbi) or ``"pgmax"`` (PGMax max-product, one log at a
            time; slow, for comparison).
        masks: optional precomputed ``log_masks`` per log.
        devices: the native decode's batch of logs is split over these (``sharding.Devices``; default every
            local device), padded to a multiple of their number.
        frontend: the tactile front-end's settings (default ``FrontendConfig()``): the decode takes the
            evidence as the front-end checks it (:func:`checked_evidence`). The single-shot estimate is
            always the raw evidence's best cell.
    """
    if backend not in ("native", "pgmax"):
        raise ValueError(f"backend: expected 'native' or 'pgmax', got {backend!r}")
    if not logs:
        raise ValueError("estimate_discrete: no logs given")
    masks = [log_masks(log) for log in logs] if masks is None else masks
    raw = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
    poses = np.asarray(prep.grid.poses)
    t0 = time.perf_counter()
    evidence = checked_evidence(prep.frontend(frontend), logs, masks, raw)
    if backend == "native":
        ev, valid = pad_logs(evidence)
        gp, _ = pad_logs([np.asarray(log.gripper_poses, np.float32) for log in logs])
        (ev, gp, valid), n_logs = shard_batch((ev, gp, valid), devices)
        res = decode_batch(replicate(prep.discrete, devices), ev, gp, valid)
        res = jax.tree.map(np.asarray, unpad(res, n_logs))
        per = (time.perf_counter() - t0) / len(logs)
        results = [
            (res.path[b, : len(e)], res.confidence[b, : len(e)], float(res.score[b]), per)
            for b, e in enumerate(evidence)
        ]
    else:
        from texterity_jax.discrete.pgmax_backend import build_chain, decode_pgmax

        results, chains = [], {}
        for log, e in zip(logs, evidence, strict=True):
            t1 = time.perf_counter()
            if len(e) not in chains:
                chains[len(e)] = build_chain(prep.discrete, len(e))
            chain = chains[len(e)]
            r = decode_pgmax(prep.discrete, jnp.asarray(e), jnp.asarray(log.gripper_poses, jnp.float32), chain)
            results.append((np.asarray(r.path), np.asarray(r.confidence), float(r.score), time.perf_counter() - t1))
    return [
        DiscreteEstimate(poses[np.argmax(e, axis=1)], poses[path], path, conf, score, sec)
        for e, (path, conf, score, sec) in zip(raw, results, strict=True)
    ]


class ContinuousEstimate(NamedTuple):
    """Per-log result of the continuous stage (relative poses ``X = g^-1 o`` in the gripper frame).

    relative: ``(T, 3)`` the estimator's relative pose at the newest step of its window after each step.
    object: ``(T, 3)`` estimated object pose in W. contact: ``(T, 2)`` estimated contact point in W.
    params: ``(T, 2)`` estimated ``[F_max/M_max, mu]``. iterations / converged: ``(T,)`` per solve.
    final_cost: ``(T,)`` the solves' final costs. seconds: wall time of this log's share of the batch (both
    runs of the half-turn check included). half_turn: the estimate comes from the decode of the other half-turn
    (:func:`estimate_continuous`'s ``half_turn_check``).
    """

    relative: np.ndarray
    object: np.ndarray
    contact: np.ndarray
    params: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    final_cost: np.ndarray
    seconds: float
    half_turn: bool


def estimate_continuous(
    prep: Prepared,
    logs: list[Log],
    prior: FrictionParams | None = None,
    masks=None,
    config: EstimatorConfig | None = None,
    devices: Devices = None,
    smoothed: bool = True,
    frontend: FrontendConfig | None = None,
    half_turn_check: bool = True,
) -> list[ContinuousEstimate]:
    """The full pipeline's last stage on several logs at once: the estimator-controller run over each log
    with every goal off (estimation only), one ``lax.scan`` per log, ``vmap`` over logs (padded steps leave
    the state unchanged).

    Args:
        prep: the shared models (same object, sensor and floor as the logs).
        logs: the logs.
        prior: prior on the friction parameters (default ``friction.PRIOR``).
        masks: optional precomputed ``log_masks`` per log.
        config: optional ``estimation.estimator.EstimatorConfig`` (default: the defaults with the offline
            solver settings ``estimation.estimator.OFFLINE_LM``).
        devices: the batch of logs is split over these (``sharding.Devices``; default every local device),
            padded to a multiple of their number.
        smoothed: the tactile factors take the whole log's Viterbi path (``discrete.decode_batch`` on the
            front-end's evidence, :func:`checked_evidence`), as an offline smoother may; ``False``: the
            discrete filter's MAP of each step, as online.
        frontend: the tactile front-end's settings (default ``FrontendConfig()``).
        half_turn_check: with ``smoothed``, for an object without a half-turn symmetry: also decode the best
            path whose every step lies over a quarter turn from the MAP path's (:func:`_other_half_turn`), run
            the estimator on it too, and keep, per log, the run that explains the log better
            (:func:`_half_turn_wins`). The sensed part of a grasp often looks the same turned by half a turn,
            and the twin's other end reaches the floor as well; the friction model's fit tells them apart.
            At a step where the mask registers from both paths' cells (:func:`_both_register`), the two
            cells' single-shot evidence is left out of the comparison: there its difference is the grid's
            offset from the pose, not what the mask shows, and every frame of a steady grasp repeats it.
    """
    if not logs:
        raise ValueError("estimate_continuous: no logs given")
    masks = [log_masks(log) for log in logs] if masks is None else masks
    evidence = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
    fe = prep.frontend(frontend)
    ctrl = EstimatorController.create(
        prep.obj.hull,
        prep.floor,
        PRIOR if prior is None else prior,
        EstimatorConfig(lm=OFFLINE_LM) if config is None else config,
        symmetries=prep.obj.symmetries,
    )
    t0 = time.perf_counter()
    if smoothed:  # the steps take the decode's path, so the decode's evidence is checked here, once
        evidence = checked_evidence(fe, logs, masks, evidence)
    ev, valid = pad_logs(evidence)
    gp, _ = pad_logs([np.asarray(log.gripper_poses, np.float32) for log in logs])
    mk, _ = pad_logs([np.asarray(m, bool) for m in masks])
    (gp, ev, mk, valid), n_logs = shard_batch((gp, ev, mk, valid), devices)
    fe, ctrl, goal = replicate((fe, ctrl, Goal.create()), devices)
    path = decode_batch(fe.discrete, ev, gp, valid) if smoothed else None
    out = _run_estimator(fe, ctrl, goal, gp, ev, mk, valid, path)
    flipped = np.zeros(len(logs), bool)
    if smoothed and half_turn_check and not _has_half_turn(prep.obj):
        ev_other = _other_half_turn(fe.discrete, ev, path.path)
        other = decode_batch(fe.discrete, ev_other, gp, valid)
        out_other = _run_estimator(fe, ctrl, goal, gp, ev, mk, valid, other)
        tie = valid & _both_register(fe, mk, path.path, other.path)
        score = path.score - _evidence_along(ev, path.path, tie)
        score_other = other.score - _evidence_along(ev_other, other.path, tie)
        cost, cost_other = out[-1].final_cost, out_other[-1].final_cost
        wins = _half_turn_wins(score, cost, score_other, cost_other, valid, ctrl.config.past)
        out = jax.tree.map(lambda a, b: jnp.where(wins.reshape(-1, *[1] * (a.ndim - 1)), b, a), out, out_other)
        flipped = np.asarray(unpad(wins, n_logs))
    relative, obj, contact, params, status = jax.tree.map(np.asarray, unpad(out, n_logs))
    per = (time.perf_counter() - t0) / len(logs)
    results = []
    for b, e in enumerate(evidence):
        n = len(e)
        results.append(
            ContinuousEstimate(
                relative=relative[b, :n],
                object=obj[b, :n],
                contact=contact[b, :n],
                params=params[b, :n],
                iterations=status.iterations[b, :n],
                converged=status.status[b, :n] == Status.CONVERGED,
                final_cost=status.final_cost[b, :n],
                seconds=per,
                half_turn=bool(flipped[b]),
            )
        )
    return results


def _has_half_turn(obj: ObjectModel) -> bool:
    """Whether one of the object's symmetries turns it by half a turn (its twin then is the object itself)."""
    return bool(np.any(np.abs(np.abs(np.asarray(wrap_angle(obj.symmetries[:, 2]))) - np.pi) < 0.1))


@jax.jit
def _other_half_turn(discrete: DiscreteModel, evidence: jax.Array, cells: jax.Array) -> jax.Array:
    """``(B, T, S)`` evidence with every cell within a quarter turn of the step's MAP cell (``(B, T)``
    ``cells``) excluded (log-likelihood ``_EXCLUDED``): its decode is the best path of the other half-turn."""
    theta = discrete.poses[:, 2]
    near = jnp.abs(wrap_angle(theta - theta[cells][..., None])) <= jnp.pi / 2
    return jnp.where(near, _EXCLUDED, evidence)


@jax.jit
def _both_register(frontend: TactileFrontend, masks, cells, cells_other) -> jax.Array:
    """``(B, T)`` bool: the ``(B, T, rows, cols)`` masks fit when registered from the poses of both ``(B, T)``
    cell paths (``Registration.fits`` within the front-end's ``registration_max_rms``)."""
    poses, max_rms = frontend.discrete.poses, frontend.config.registration_max_rms

    def fits(mask, cell):
        return register(frontend.imprint, mask, poses[cell]).fits(max_rms)

    both = jax.vmap(jax.vmap(lambda m, a, b: fits(m, a) & fits(m, b)))
    return both(masks, cells, cells_other)


def _evidence_along(evidence: jax.Array, cells: jax.Array, where: jax.Array) -> jax.Array:
    """``(B,)`` sum of the ``(B, T, S)`` evidence at the ``(B, T)`` cells over the steps ``where`` holds."""
    picked = jnp.take_along_axis(evidence, cells[..., None], axis=-1)[..., 0]
    return jnp.sum(jnp.where(where, picked, 0.0), axis=1)


def _half_turn_wins(score, cost, score_other, cost_other, valid, past: int) -> jax.Array:
    """``(B,)`` bool: the other half-turn explains the log better. Each run is rated by its decode's log
    probability (``(B,)`` ``score``, less the evidence of the steps where both paths register) less the sum
    of its windows' final costs (``(B, T)``: negative log-likelihoods of the friction model, proprioception
    and tactile factors) over the valid steps, divided by ``past`` since each step's factors are counted in
    up to ``past`` windows."""
    total = lambda s, c: s - jnp.sum(jnp.where(valid, c, 0.0), axis=1) / past  # noqa: E731
    return total(score_other, cost_other) > total(score, cost)


@jax.jit
def _run_estimator(frontend, ctrl, goal, gripper_poses, evidence, masks, valid, path=None):
    """``(B, T, 3)``, ``(B, T, S)``, ``(B, T, rows, cols)``, ``(B, T)`` and optionally the Viterbi paths
    (``DecodeResult``, ``(B, T)`` cells and confidences) -> per-step estimates of every log."""
    cells = jnp.zeros(valid.shape, jnp.int32) if path is None else path.path
    confidence = jnp.ones(valid.shape) if path is None else path.confidence

    def one(g_log, e_log, m_log, ok_log, cell_log, conf_log):
        def body(carry, xs):
            fstate, state = carry
            g, e, m, ok, cell, conf = xs
            predicted = ctrl.predict(state, g)
            if path is None:
                new_f, meas = frontend.step(fstate, g, e, m, predicted)
            else:
                new_f, meas = frontend.smoothed(fstate, cell, conf, m, predicted)
            new, est = ctrl.step(state, g, meas, goal, plan=False)
            carry = jax.tree.map(lambda n, o: jnp.where(ok, n, o), (new_f, new), carry)
            params = jnp.stack([est.params.ratio, est.params.mu])
            return carry, (est.relative, est.object, est.contact, params, est.status)

        init = (frontend.empty_state(), ctrl.empty_state())
        _, out = jax.lax.scan(body, init, (g_log, e_log, m_log, ok_log, cell_log, conf_log))
        return out

    return jax.vmap(one)(gripper_poses, evidence, masks, valid, cells, confidence)
