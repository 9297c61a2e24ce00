"""Synthetic data: kinematic sliding trajectories (no physics), MuJoCo MJX rollouts and the MJX plant.

Modules: :mod:`~texterity_jax.sim.kinematic` (kinematic episodes, NumPy/JAX only),
:mod:`~texterity_jax.sim.scene` (the MuJoCo / MJX scene of any ``ObjectModel``),
:mod:`~texterity_jax.sim.rollout` (batched rollouts of prescribed gripper paths, validation trajectories,
logs), :mod:`~texterity_jax.sim.plant` (MJX as the closed loop's plant) and :mod:`~texterity_jax.sim.tasks`
(domain randomisation, the regrasp goals, simulated insertion).

The public names below are re-exported lazily (``from texterity_jax.sim import build_scene, MjxPlant``):
MuJoCo is the optional ``[sim]`` extra, so ``texterity_jax.sim.kinematic`` must import without it. The
function ``rollout`` is not among them: its name is the submodule's (``from texterity_jax.sim.rollout
import rollout``).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "KinematicEpisode": "kinematic",
    "kinematic_episode": "kinematic",
    "observe": "kinematic",
    "episode_log": "kinematic",
    "SceneParams": "scene",
    "Scene": "scene",
    "CONTACT_RADIUS": "scene",
    "build_scene": "scene",
    "object_mesh": "scene",
    "object_reference": "scene",
    "qpos_from_poses": "scene",
    "relative_from_qpos": "scene",
    "GRIPPER_DOFS": "scene",
    "OBJECT_DOFS": "scene",
    "CONTACT_TOLERANCE": "rollout",
    "Rollout": "rollout",
    "control_step": "rollout",
    "rollout_mujoco": "rollout",
    "rollout_log": "rollout",
    "validation_trajectories": "rollout",
    "validation_starts": "rollout",
    "validation_logs": "rollout",
    "GRASP_CENTRE": "rollout",
    "GRASP_TILT": "rollout",
    "GRASP_REACH": "rollout",
    "EpisodeParams": "tasks",
    "Randomization": "tasks",
    "randomized_model": "tasks",
    "MjxPlant": "plant",
    "regrasp_tasks": "tasks",
    "InsertionTask": "tasks",
    "insertion_errors": "tasks",
    "insertion_success": "tasks",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
