"""``texterity demo``: a closed-loop regrasp of the built-in Allen key, estimated by touch alone.

The paper's Fig. 1 task in the friction-model plant: the gripper holds the key near its bend with the tip
on the floor and pushes against the floor so that the key turns in the grasp, until the relative pose
reaches the goal (``control.goals.GOALS``' Allen key relative-orientation goal: turn the key 12 deg in the hand).
Every step the pad's contact mask is rendered (with pixel noise), scored by the single-shot likelihood,
fused by the discrete filter, registered below the cell size and fed with the measured gripper pose to
the estimator-controller, which re-plans the gripper motion; the plant's friction parameters are up to 30 %
off the estimator's prior. It prints a table (goal reached, final goal error, the error of each estimation
stage, time) and writes ``silhouettes.png``, ``silhouettes.gif`` (gripper pad, truth, estimate, goal),
``errors.png`` and ``summary.json`` (``apps.control_run.run_control``).
"""

from __future__ import annotations

from pathlib import Path

from texterity_jax.apps.control_run import run_control
from texterity_jax.control.goals import GOALS, Category
from texterity_jax.objects import ObjectModel

__all__ = ["DEMO_GOAL", "run_demo"]

DEMO_GOAL = next(
    i for i, gc in enumerate(GOALS) if gc.object == "allen_key" and gc.category == Category.RELATIVE_ORIENTATION
)
"""Index into ``control.goals.GOALS`` of the demo's goal."""


def run_demo(out: Path, seed: int = 0, steps: int = 80) -> dict:
    """Run the demo episode, write its figures and ``summary.json`` under ``out``, return the summary."""
    print(f"Allen key: closed-loop regrasp toward {GOALS[DEMO_GOAL].name}, {steps} steps (first run compiles)")
    return run_control(ObjectModel.builtin("allen_key"), str(DEMO_GOAL), Path(out), steps, seed, gif=True)
