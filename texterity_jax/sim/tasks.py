"""The MJX validation's tasks: per-episode domain randomisation, the paper's regrasp goals, insertion.

Domain randomisation (:class:`Randomization`, drawn per episode as :class:`EpisodeParams`): floor
friction ``mu``, the grasp's force and moment limits (``F_max``, ``M_max``: the joint friction losses,
hence also the limit-surface ratio), the floor's true height against the estimator's floor prior (the
estimator always assumes the nominal floor; MJX's floor plane is moved), and the sensor noise (gripper
pose std and mask pixel flips).

Insertion after a regrasp (:func:`insertion_errors`, the paper's Table II): once the goal step is over the
robot inserts the object's tip (the hull vertex touching the floor at the end) into a hole of total
clearance ``c`` and depth ``depth``, placing the tip and aligning the object's axis (centroid -> tip)
using the *estimated* object pose. It succeeds when the true tip's offset across the axis is at most
``c / 2`` and the axis' angle error at most ``atan(c / depth)`` (a peg tilted by more than that wedges
over the insertion depth).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.control.plants import PlantNoise
from texterity_jax.errors import InputError
from texterity_jax.estimation.estimator import Goal
from texterity_jax.geometry import Floor, compose, lowest_point, relative, transform_points, wrap_angle
from texterity_jax.metrics import nearest_twin
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sim.rollout import GRASP_CENTRE, validation_starts
from texterity_jax.sim.scene import OBJECT_DOFS, SceneParams, mjx

__all__ = [
    "EpisodeParams",
    "Randomization",
    "randomized_model",
    "true_floor",
    "regrasp_tasks",
    "InsertionTask",
    "insertion_errors",
    "insertion_success",
]


class EpisodeParams(NamedTuple):
    """The physical and sensing conditions of one episode (scalar leaves; ``(B,)`` / ``(B, 3)`` for a batch).

    floor_mu: floor friction coefficient. F_max: grasp force limit (N). M_max: grasp moment limit (N m).
    floor_offset: true floor height minus the estimator's floor prior (m). gripper_noise: ``(3,)`` std of
    the measured gripper pose (m, m, rad). flip: probability of a mask pixel flip.
    """

    floor_mu: jax.Array
    F_max: jax.Array
    M_max: jax.Array
    floor_offset: jax.Array
    gripper_noise: jax.Array
    flip: jax.Array

    @staticmethod
    def nominal(params: SceneParams, noise: PlantNoise = PlantNoise()) -> EpisodeParams:  # noqa: B008 - immutable
        """The scene's own parameters, no floor error, ``noise`` as given."""
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return EpisodeParams(f(params.mu), f(params.F_max), f(params.M_max), f(0.0), f(noise.gripper), f(noise.flip))


@dataclasses.dataclass(frozen=True)
class Randomization:
    """Ranges ``(lo, hi)`` of the per-episode domain randomisation (uniform draws).

    Attributes:
        floor_mu: floor friction coefficient.
        grasp_scale: factor on each of ``SceneParams.F_max`` and ``M_max`` (drawn independently, so the
            limit-surface ratio ``F_max / M_max`` varies too).
        floor_offset: true floor height minus the estimator's floor prior (m).
        noise_scale: factor on ``PlantNoise().gripper`` (1e-4 m, 1e-4 m, 1e-3 rad).
        flip: mask pixel flip probability.
    """

    floor_mu: tuple[float, float] = (0.5, 1.0)
    grasp_scale: tuple[float, float] = (0.7, 1.3)
    floor_offset: tuple[float, float] = (-5e-4, 5e-4)
    noise_scale: tuple[float, float] = (0.5, 2.0)
    flip: tuple[float, float] = (0.0, 0.02)

    def sample(self, key: jax.Array, n: int, params: SceneParams) -> EpisodeParams:
        """``n`` episodes' conditions around the scene's ``params`` (leaves ``(n,)``, ``gripper_noise (n, 3)``)."""
        keys = jax.random.split(key, 6)
        u = lambda k, rng: jax.random.uniform(k, (n,), minval=rng[0], maxval=rng[1])  # noqa: E731
        base = jnp.asarray(PlantNoise().gripper, jnp.float32)
        return EpisodeParams(
            floor_mu=u(keys[0], self.floor_mu),
            F_max=params.F_max * u(keys[1], self.grasp_scale),
            M_max=params.M_max * u(keys[2], self.grasp_scale),
            floor_offset=u(keys[3], self.floor_offset),
            gripper_noise=u(keys[4], self.noise_scale)[:, None] * base,
            flip=u(keys[5], self.flip),
        )


def randomized_model(model: mjx.Model, floor_geom: int, floor_height: jax.Array, p: EpisodeParams) -> mjx.Model:
    """The scene's MJX model with episode conditions ``p``: friction of every geom (the floor and the
    contact spheres) ``floor_mu``, grasp joint friction losses ``[M_max, F_max, F_max]`` and the floor plane
    at ``floor_height + floor_offset`` (traceable: vmap it with ``p``)."""
    return model.replace(
        geom_friction=model.geom_friction.at[:, 0].set(p.floor_mu),
        dof_frictionloss=model.dof_frictionloss.at[OBJECT_DOFS].set(jnp.stack([p.M_max, p.F_max, p.F_max])),
        geom_pos=model.geom_pos.at[floor_geom, 2].set(floor_height + p.floor_offset),
    )


def true_floor(floor_height: jax.Array, p: EpisodeParams) -> Floor:
    """The episode's true floor: the scene's level floor moved by ``p.floor_offset``."""
    return Floor(height=floor_height + p.floor_offset)


def regrasp_tasks(
    obj: ObjectModel,
    sensor: SensorModel,
    key: jax.Array,
    n: int,
    grid_poses: np.ndarray,
    *,
    turn: tuple[float, float] = (float(np.deg2rad(8.0)), float(np.deg2rad(15.0))),
    tilt: tuple[float, float] = (0.15, 0.6),
    centre: tuple[tuple[float, float], tuple[float, float]] = GRASP_CENTRE,
) -> tuple[Goal, jax.Array, jax.Array]:
    """``n`` regrasp goals of the paper's first category (relative orientation, stationary contact) for any
    object: the insertion experiments' set-up (TEXterity Sec. IV-B).

    Starts: :func:`texterity_jax.sim.rollout.validation_starts` (the object touches the pad and hangs down
    from it, its silhouette's centroid inside the gripper-frame box ``centre``: held near its middle, a
    little below the pad centre) whose lowest hull point, seen from the pad centre, is tilted off the
    gripper's -y axis by ``tilt`` (rad, either side); the gripper starts at ``x = 0``, angle 0. Goal: the
    relative angle turned by ``|turn|`` toward the vertical (``-sign(tilt)``), the rest of the relative
    pose free (``relative_mask = (0, 0, 1)``).

    Returns:
        ``(goals, g0s, X0s)``: a :class:`Goal` with ``(n, ...)`` leaves, ``(n, 3)`` gripper poses and
        ``(n, 3)`` start relative poses.

    Raises:
        InputError: no start of ``obj`` has a tilt in range.
    """
    k_start, k_turn = jax.random.split(key)
    cands = np.asarray(validation_starts(obj, sensor, k_start, None, grid_poses, centre=centre, tilt=None))
    low = np.asarray(jax.vmap(lambda X: lowest_point(X, obj.hull, Floor())[1])(jnp.asarray(cands)))
    angle = np.arctan2(low[:, 0], -low[:, 1])  # tilt of the lowest point off the gripper's -y axis
    ok = (np.abs(angle) >= tilt[0]) & (np.abs(angle) <= tilt[1])
    if not ok.any():
        raise InputError(f"regrasp_tasks: no start of {obj.name!r} has its lowest point tilted by {tilt} rad")
    k_pick, k_mag = jax.random.split(k_turn)
    pick = np.asarray(jax.random.choice(k_pick, int(ok.sum()), (n,), replace=int(ok.sum()) < n))
    X0s = cands[ok][pick]
    dtheta = -np.sign(angle[ok][pick]) * np.asarray(jax.random.uniform(k_mag, (n,), minval=turn[0], maxval=turn[1]))
    goal_X = X0s.copy()
    goal_X[:, 2] = np.asarray(wrap_angle(jnp.asarray(X0s[:, 2] + dtheta)))
    goals = [Goal.create(relative=X, relative_mask=(0.0, 0.0, 1.0)) for X in goal_X]
    goals = jax.tree.map(lambda *a: jnp.stack(a), *goals)
    return goals, jnp.zeros((n, 3), jnp.float32), jnp.asarray(X0s, jnp.float32)


class InsertionTask(NamedTuple):
    """An insertion after the regrasp: hole ``depth`` (m) and total diametral ``clearances`` (m)."""

    depth: float = 0.01
    clearances: tuple[float, ...] = (1e-3, 5e-4)


def insertion_errors(
    estimate: jax.Array, truth: jax.Array, gripper: jax.Array, obj: ObjectModel, floor: Floor
) -> tuple[jax.Array, jax.Array]:
    """Errors of an insertion planned from the estimated relative pose (module docstring).

    Args:
        estimate: ``(..., 3)`` estimated relative poses ``X_hat`` (gripper frame).
        truth: ``(..., 3)`` true relative poses ``X``; the symmetric twin nearest the estimate is used
            (``ObjectModel.symmetries``: the twins look alike, either inserts).
        gripper: ``(..., 3)`` gripper poses in W (to find the tip: the true object's lowest hull vertex).
        obj: the object.
        floor: the floor the tip is found against.

    Returns:
        ``(lateral, angle)``, ``(...,)`` each: the true tip's offset across the object's axis (centroid ->
        tip) in the estimated object frame (m), and the absolute angle error (rad).
    """
    X = nearest_twin(estimate, truth, obj.l_obj, obj.symmetries)
    centroid = jnp.mean(obj.silhouette, axis=0)

    def one(X_hat, X_true, g):
        o = compose(g, X_true)
        tip = transform_points(relative(o, jnp.zeros(3)), lowest_point(o, obj.hull, floor)[1][None])[0]
        axis = (tip - centroid) / jnp.maximum(jnp.linalg.norm(tip - centroid), 1e-9)
        seen = transform_points(relative(X_hat, X_true), tip[None])[0]  # true tip in the estimated frame
        lateral = jnp.abs((seen - tip) @ jnp.stack([-axis[1], axis[0]]))
        return lateral, jnp.abs(wrap_angle(X_hat[2] - X_true[2]))

    shape = X.shape[:-1]
    flat = lambda a: jnp.reshape(jnp.asarray(a, jnp.float32), (-1, 3))  # noqa: E731
    lateral, angle = jax.vmap(one)(flat(estimate), flat(X), flat(gripper))
    return lateral.reshape(shape), angle.reshape(shape)


def insertion_success(lateral: jax.Array, angle: jax.Array, task: InsertionTask = InsertionTask()) -> dict:  # noqa: B008
    """``{clearance (m): (...,) bool}``: ``lateral <= c / 2`` and ``angle <= atan(c / depth)`` per clearance."""
    return {c: (lateral <= c / 2) & (angle <= np.arctan(c / task.depth)) for c in task.clearances}
