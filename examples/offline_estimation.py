"""Batched offline estimation over a folder of logs.

Writes a few synthetic episodes of the built-in stud (kinematic sliding, RGB frames with sensor noise) to
a folder, then estimates all of them in one batched call: masks -> single shot -> discrete Viterbi, the
same path ``texterity estimate`` takes. Swap the folder for your own logs (``texterity_jax.logs``).

    python examples/offline_estimation.py [--fast] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import numpy as np

from texterity_jax.apps.pipeline import estimate_discrete
from texterity_jax.geometry import Floor, relative
from texterity_jax.logs import load, save
from texterity_jax.metrics import error_summary
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sim.kinematic import episode_log, kinematic_episode


def write_logs(folder: Path, episodes: int, steps: int) -> list[Path]:
    """Simulate ``episodes`` kinematic episodes of the stud and save them as log files in ``folder``."""
    obj, sensor, floor = ObjectModel.builtin("stud"), SensorModel.create(), Floor()
    starts = np.asarray(PoseGrid.build(obj, sensor).poses)  # episodes start on valid grid cells
    paths = []
    for i in range(episodes):
        k_ep, k_obs = jax.random.split(jax.random.PRNGKey(100 + i))
        episode = kinematic_episode(obj, sensor, floor, k_ep, steps, starts)
        paths.append(save(episode_log(episode, obj, sensor, floor, k_obs), folder / f"episode_{i:03d}.npz"))
    return paths


def main(fast: bool = False, out: Path | None = None) -> dict:
    """Estimate every log of a folder; return the mean normalized error per stage."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(out or tmp)
        paths = write_logs(folder, episodes=3 if fast else 8, steps=40 if fast else 80)
        logs = [load(p) for p in sorted(paths)]
        obj = logs[0].object_model(folder)
        prep = prepare(obj, logs[0].sensor_model(), logs[0].floor_model())
        estimates = estimate_discrete(prep, logs)  # one batched decode of all logs
        errors = {"single_shot": [], "discrete": []}
        for log, est in zip(logs, estimates, strict=True):
            truth = np.asarray(relative(log.gripper_poses, log.object_poses))
            for stage in errors:
                summary = error_summary(getattr(est, stage), truth, float(obj.l_obj), symmetries=obj.symmetries)
                errors[stage].append(summary["normalized_error"])
    result = {stage: float(np.mean(v)) for stage, v in errors.items()}
    print(f"{len(logs)} logs: single shot {result['single_shot']:.3f}, discrete {result['discrete']:.3f}")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="keep the logs in this folder")
    args = parser.parse_args()
    main(args.fast, args.out)
