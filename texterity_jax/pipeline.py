"""Offline estimation on logs: masks -> single shot -> discrete MAP (-> continuous, see ``estimator``).

``prepare`` builds, once per (object, sensor, floor), everything the stages share: the PoseGrid, the
single-shot model with its temperature calibrated on simulated frames, and the discrete model. The
stages then run batched over logs (padded to a common length).
"""

from __future__ import annotations

import time
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.discrete import DiscreteConfig, DiscreteModel, decode_batch
from texterity_jax.geometry import Floor
from texterity_jax.grid import PoseGrid
from texterity_jax.logs import Log
from texterity_jax.objects import ObjectModel
from texterity_jax.single_shot import SingleShotModel, calibrate_temperature, log_likelihood, simulate_observations
from texterity_jax.tactile.reconstruct import reconstruct_mask
from texterity_jax.tactile.sensor import SensorModel

__all__ = ["Prepared", "prepare", "log_masks", "DiscreteEstimate", "estimate_discrete", "pad_logs"]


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
    prep: Prepared, logs: list[Log], backend: Literal["native", "pgmax"] = "native", masks=None
) -> list[DiscreteEstimate]:
    """Single-shot and discrete MAP estimates of several logs at once.

    Args:
        prep: the shared models (same object, sensor and floor as the logs).
        logs: the logs; padded to a common length for the batched native decode.
        backend: ``"native"`` (batched lax.scan Viterbi) or ``"pgmax"`` (PGMax max-product, one log at a
            time; slow, for comparison).
        masks: optional precomputed ``log_masks`` per log.
    """
    if backend not in ("native", "pgmax"):
        raise ValueError(f"backend: expected 'native' or 'pgmax', got {backend!r}")
    if not logs:
        raise ValueError("estimate_discrete: no logs given")
    masks = [log_masks(log) for log in logs] if masks is None else masks
    evidence = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
    poses = np.asarray(prep.grid.poses)
    t0 = time.perf_counter()
    if backend == "native":
        ev, valid = pad_logs(evidence)
        gp, _ = pad_logs([np.asarray(log.gripper_poses, np.float32) for log in logs])
        res = jax.block_until_ready(decode_batch(prep.discrete, jnp.asarray(ev), jnp.asarray(gp), jnp.asarray(valid)))
        per = (time.perf_counter() - t0) / len(logs)
        results = [
            (np.asarray(res.path[b, : len(e)]), np.asarray(res.confidence[b, : len(e)]), float(res.score[b]), per)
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
        for e, (path, conf, score, sec) in zip(evidence, results, strict=True)
    ]
