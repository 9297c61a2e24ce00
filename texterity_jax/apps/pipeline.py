"""Offline estimation on logs: masks -> single shot -> discrete MAP -> continuous (``estimator``).

``prepare`` builds, once per (object, sensor, floor), everything the stages share: the PoseGrid, the
single-shot model with its temperature calibrated on simulated frames, and the discrete model. The
stages then run batched over logs (padded to a common length).
"""

from __future__ import annotations

import functools
import time
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.discrete import DiscreteConfig, DiscreteModel, decode_batch
from texterity_jax.estimation.estimator import OFFLINE_LM, EstimatorConfig, EstimatorController, Goal
from texterity_jax.estimation.solver import Status
from texterity_jax.friction.model import PRIOR, FrictionParams
from texterity_jax.geometry import Floor, wrap_angle
from texterity_jax.logs import Log
from texterity_jax.objects import ObjectModel
from texterity_jax.perception import mode_check
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.registration import Imprint, register
from texterity_jax.perception.single_shot import (
    SingleShotModel,
    calibrate_temperature,
    log_likelihood,
    simulate_observations,
)
from texterity_jax.sensing.reconstruct import reconstruct_mask
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sharding import Devices, replicate, shard_batch, unpad

__all__ = [
    "Prepared",
    "prepare",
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


class Prepared(NamedTuple):
    """What the estimation stages share for one object, sensor and floor."""

    obj: ObjectModel
    sensor: SensorModel
    floor: Floor
    grid: PoseGrid
    single_shot: SingleShotModel
    discrete: DiscreteModel
    calibration: dict


def prepare(
    obj: ObjectModel,
    sensor: SensorModel,
    floor: Floor,
    *,
    key: jax.Array | None = None,
    trans_res: float = 5e-3,
    rot_res: float = np.deg2rad(10.0),
    calibration_frames: int = 200,
    config: DiscreteConfig | None = None,
    subcells: Literal["mixture", "occupancy"] = "mixture",
) -> Prepared:
    """Build the grid, the calibrated single-shot model and the discrete model (host-side, seconds).

    ``subcells`` picks the single-shot model (``single_shot`` module docstring): the sub-cell mixture
    (default, more accurate) or the 9x cheaper occupancy template (for tight online budgets on a CPU).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    grid = PoseGrid.build(obj, sensor, trans_res=trans_res, rot_res=rot_res)
    single_shot = SingleShotModel.build(grid, obj, sensor, subcells=subcells)
    _, cells, masks = simulate_observations(grid, obj, sensor, key, calibration_frames)
    single_shot, report = calibrate_temperature(single_shot, masks, cells)
    discrete = DiscreteModel.from_grid(grid, obj, floor, config)
    return Prepared(obj, sensor, floor, grid, single_shot, discrete, report)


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
    prep: Prepared,
    logs: list[Log],
    masks: list[np.ndarray],
    evidence: list[np.ndarray],
    modes: int = mode_check.MODES,
    bonus: float = mode_check.BONUS,
    max_rms: float = mode_check.MAX_RMS,
) -> list[np.ndarray]:
    """Each log's ``(T, S)`` single-shot evidence with its strongest hypotheses checked by registration
    to the ``(T, rows, cols)`` masks (``tactile.mode_check``; ``modes=0``: unchanged), frame by frame."""
    if modes == 0:
        return evidence
    imprint = Imprint.create(prep.obj, prep.sensor)
    return [
        np.asarray(
            _check_frames(
                prep.discrete,
                imprint,
                jnp.asarray(e),
                jnp.asarray(m),
                jnp.asarray(log.gripper_poses, jnp.float32),
                modes,
                bonus,
                max_rms,
            )
        )
        for log, m, e in zip(logs, masks, evidence, strict=True)
    ]


@functools.partial(jax.jit, static_argnames=("modes",))
def _check_frames(discrete, imprint, evidence, masks, gripper_poses, modes, bonus, max_rms):
    """:func:`mode_check.check_modes` over a log's ``(T, ...)`` frames (one compilation per shape)."""
    one = lambda e, m, g: mode_check.check_modes(discrete, imprint, e, m, g, modes, bonus, max_rms).evidence  # noqa: E731
    return jax.vmap(one)(evidence, masks, gripper_poses)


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
    check_modes: int = mode_check.MODES,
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
        check_modes: the decode takes the evidence with this many hypotheses per frame checked by
            registration (:func:`checked_evidence`); 0: the single-shot evidence as it is. The single-shot
            estimate is always the raw evidence's best cell.
    """
    if backend not in ("native", "pgmax"):
        raise ValueError(f"backend: expected 'native' or 'pgmax', got {backend!r}")
    if not logs:
        raise ValueError("estimate_discrete: no logs given")
    masks = [log_masks(log) for log in logs] if masks is None else masks
    raw = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
    poses = np.asarray(prep.grid.poses)
    t0 = time.perf_counter()
    evidence = checked_evidence(prep, logs, masks, raw, check_modes)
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
    config=None,
    devices: Devices = None,
    smoothed: bool = True,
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
        config: optional ``EstimatorConfig`` (default: the defaults with the offline solver settings
            ``estimator.OFFLINE_LM``).
        devices: the batch of logs is split over these (``sharding.Devices``; default every local device),
            padded to a multiple of their number.
        smoothed: the tactile factors take the whole log's Viterbi path (``discrete.decode_batch``, on the
            evidence checked by registration as ``config.check_modes`` says: :func:`checked_evidence`), as
            an offline smoother may; ``False``: the discrete filter's MAP of each step, as online.
        half_turn_check: with ``smoothed``, for an object without a half-turn symmetry: also decode the best
            path whose every step lies over a quarter turn from the MAP path's (:func:`_other_half_turn`), run
            the estimator on it too, and keep, per log, the run that explains the log better
            (:func:`_half_turn_wins`). The sensed part of a grasp often looks the same turned by half a turn,
            and the twin's other end reaches the floor as well; the friction model's fit tells them apart.
            At a step where the mask registers within ``registration_max_rms`` from both paths' cells
            (:func:`_both_register`), the two cells' single-shot evidence is left out of the comparison:
            there its difference is the grid's offset from the pose, not what the mask shows
            (``tactile.mode_check``), and every frame of a steady grasp repeats it.
    """
    if not logs:
        raise ValueError("estimate_continuous: no logs given")
    masks = [log_masks(log) for log in logs] if masks is None else masks
    evidence = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
    ctrl = EstimatorController.create(
        prep.discrete,
        prep.obj.hull,
        prep.floor,
        PRIOR if prior is None else prior,
        EstimatorConfig(lm=OFFLINE_LM) if config is None else config,
        symmetries=prep.obj.symmetries,
        imprint=Imprint.create(prep.obj, prep.sensor),
    )
    t0 = time.perf_counter()
    if smoothed:  # the steps take the decode's path, so the decode's evidence is checked here, once
        cfg = ctrl.config
        evidence = checked_evidence(
            prep, logs, masks, evidence, cfg.check_modes, cfg.check_bonus, cfg.registration_max_rms
        )
    ev, valid = pad_logs(evidence)
    gp, _ = pad_logs([np.asarray(log.gripper_poses, np.float32) for log in logs])
    mk, _ = pad_logs([np.asarray(m, bool) for m in masks])
    (gp, ev, mk, valid), n_logs = shard_batch((gp, ev, mk, valid), devices)
    ctrl, goal = replicate((ctrl, Goal.create()), devices)
    path = decode_batch(ctrl.discrete, ev, gp, valid) if smoothed else None
    out = _run_estimator(ctrl, goal, gp, ev, mk, valid, path)
    flipped = np.zeros(len(logs), bool)
    if smoothed and half_turn_check and not _has_half_turn(prep.obj):
        ev_other = _other_half_turn(ctrl.discrete, ev, path.path)
        other = decode_batch(ctrl.discrete, ev_other, gp, valid)
        out_other = _run_estimator(ctrl, goal, gp, ev, mk, valid, other)
        tie = valid & _both_register(
            ctrl.discrete, ctrl.imprint, mk, path.path, other.path, ctrl.config.registration_max_rms
        )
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
def _both_register(discrete: DiscreteModel, imprint: Imprint, masks, cells, cells_other, max_rms) -> jax.Array:
    """``(B, T)`` bool: the ``(B, T, rows, cols)`` masks fit when registered from the poses of both ``(B, T)``
    cell paths (``Registration.fits`` within ``max_rms`` (m), as ``tactile.mode_check`` judges a fit)."""

    def fits(mask, cell):
        return register(imprint, mask, discrete.poses[cell]).fits(max_rms)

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
def _run_estimator(ctrl, goal, gripper_poses, evidence, masks, valid, path=None):
    """``(B, T, 3)``, ``(B, T, S)``, ``(B, T, rows, cols)``, ``(B, T)`` and optionally the Viterbi paths
    (``DecodeResult``, ``(B, T)`` cells and confidences) -> per-step estimates of every log."""
    cells = jnp.zeros(valid.shape, jnp.int32) if path is None else path.path
    confidence = jnp.ones(valid.shape) if path is None else path.confidence

    def one(g_log, e_log, m_log, ok_log, cell_log, conf_log):
        def body(state, xs):
            g, e, m, ok, cell, conf = xs
            smoothed = None if path is None else (ctrl.discrete.poses[cell], conf)
            new, est = ctrl.step(state, g, e, goal, plan=False, mask=m, discrete_estimate=smoothed)
            state = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, state)
            params = jnp.stack([est.params.ratio, est.params.mu])
            return state, (est.relative, est.object, est.contact, params, est.status)

        _, out = jax.lax.scan(body, ctrl.empty_state(), (g_log, e_log, m_log, ok_log, cell_log, conf_log))
        return out

    return jax.vmap(one)(gripper_poses, evidence, masks, valid, cells, confidence)
