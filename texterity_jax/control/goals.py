"""The closed-loop goal set: the paper's four goal categories (TEXterity Sec. IV-A) over the built-in
objects, 18 configurations, each a start grasp plus an objective.

Every configuration starts with the object resting on the floor (``plants.resting_start``) below a
gripper at angle ``gripper_angle`` in W, at relative pose ``start`` (object in the gripper frame,
``[x, y, theta]``, m and rad), its long axis pointing down and tilted off the vertical so that pushing
into the floor turns it in the grasp. The objectives are relative to that start (``turn``: change of the
relative angle; ``slide``: change of the relative position along the gripper's y axis; ``pivot``: change
of the object's angle in W; ``shift``: move of the floor contact along the floor tangent), so the same
list serves the friction-model plant and the MJX scene.

References: TEXterity, Sec. IV-A (18 goal configurations in four categories) and Fig. 5.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from texterity_jax.control.contact import ContactKeeping
from texterity_jax.control.hypotheses import MultiHypothesis
from texterity_jax.control.loop import Episode, run_episodes
from texterity_jax.control.plants import FrictionPlant, PlantNoise, perturbed_params, resting_start
from texterity_jax.errors import InputError
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal
from texterity_jax.friction.model import FrictionParams
from texterity_jax.geometry import Floor, compose, wrap_angle
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.frontend import FrontendConfig
from texterity_jax.perception.prepare import Prepared

__all__ = ["Category", "GoalConfig", "GOALS", "PLANT_NOMINAL", "GoalRun", "goals_for", "select", "run_goals"]

PLANT_NOMINAL = FrictionParams(ratio=150.0, mu=0.5)
"""The friction parameters the goal set's plants scatter around (``run_goals``' ``spread``)."""


class Category(enum.StrEnum):
    """The paper's four goal categories."""

    RELATIVE_ORIENTATION = "relative_orientation"
    """Relative orientation + stationary extrinsic contact: turn the object in the grasp by pushing it
    against the floor; only the relative angle counts (the object may slide along the grasp)."""
    RELATIVE_POSE = "relative_pose"
    """Relative orientation / translation + stationary extrinsic contact: the full relative pose, angle
    and position in the gripper frame (regrasping to a given grasp point)."""
    WORLD_ORIENTATION = "world_orientation"
    """Relative orientation + global orientation + stationary extrinsic contact: the relative angle and
    the object's angle in W, hence also the gripper's final angle (pivoting on the floor)."""
    SLIDING_CONTACT = "sliding_contact"
    """Relative orientation + sliding extrinsic contact: the relative angle and the floor contact moved
    along the floor to a given point (the object slides on the floor)."""


class GoalConfig(NamedTuple):
    """One goal configuration: a start grasp and an objective relative to it (m, rad)."""

    object: str
    """built-in object name."""
    category: Category
    start: tuple[float, float, float]
    """relative pose ``[x, y, theta]`` of the object in the gripper frame at the start."""
    turn: float
    """goal change of the relative angle (rad)."""
    slide: float = 0.0
    """goal change of the relative position along the gripper's y axis (``RELATIVE_POSE`` only; m). The
    relative pose goal is the start turned by ``turn`` about the pad centre (the gripper origin, where the
    grasp turns the object), then moved by ``slide``."""
    pivot: float = 0.0
    """goal change of the object's angle in W (``WORLD_ORIENTATION`` only; rad)."""
    shift: float = 0.0
    """goal move of the floor contact along the floor tangent (``SLIDING_CONTACT`` only; m)."""
    gripper_angle: float = 0.0
    """gripper angle in W at the start (rad)."""

    @property
    def name(self) -> str:
        """A short label, e.g. ``aux/relative_orientation/+15deg``."""
        parts = [f"{np.rad2deg(self.turn):+.0f}deg"]
        if self.category is Category.RELATIVE_POSE:
            parts.append(f"{1e3 * self.slide:+.0f}mm")
        if self.category is Category.WORLD_ORIENTATION:
            parts.append(f"W{np.rad2deg(self.pivot):+.0f}deg")
        if self.category is Category.SLIDING_CONTACT:
            parts.append(f"c{1e3 * self.shift:+.0f}mm")
        return f"{self.object}/{self.category.value}/{'/'.join(parts)}"

    def gripper_start(self) -> jnp.ndarray:
        """``(3,)`` gripper pose in W before ``resting_start`` solves its height."""
        return jnp.array([0.0, 0.0, self.gripper_angle], jnp.float32)

    def goal(self, obj: ObjectModel, floor: Floor) -> Goal:
        """The estimator's :class:`Goal` for this configuration with ``obj`` resting on ``floor``."""
        X0 = jnp.asarray(self.start, jnp.float32)
        _, o0, c0 = resting_start(obj, floor, self.gripper_start(), X0)
        X = X0 + jnp.array([0.0, self.slide, self.turn], jnp.float32)
        X = X.at[2].set(wrap_angle(X[2]))
        if self.category is Category.RELATIVE_POSE:
            # turned about the pad centre (the gripper origin), where the grasp turns the object, then slid:
            # independent of where the object's mesh happens to put its origin
            moved = compose(jnp.array([0.0, self.slide, self.turn], jnp.float32), X0)
            return Goal.create(relative=moved, relative_mask=(1.0, 1.0, 1.0))
        if self.category is Category.WORLD_ORIENTATION:
            return Goal.create(relative=X, relative_mask=(0.0, 0.0, 1.0), orientation=wrap_angle(o0[2] + self.pivot))
        if self.category is Category.SLIDING_CONTACT:
            return Goal.create(relative=X, relative_mask=(0.0, 0.0, 1.0), contact=c0 + self.shift * floor.tangent())
        return Goal.create(relative=X, relative_mask=(0.0, 0.0, 1.0))


_DOWN = np.pi / 2
"""Relative angle with the object's +x axis along the gripper's +y (the -x end points down)."""
_KEY_DOWN = -np.pi / 2
"""The Allen key hangs the other way: held at its bend, the long arm down to the floor."""
_KEY_X, _KEY_Y = 0.008, -0.028
"""Relative position that puts the Allen key's bend (object point (-28, -8) mm) at the pad centre, so the
pad sees an L-shaped imprint (a plain stretch of the arm would leave the position along it ambiguous)."""
_deg = np.deg2rad

GOALS: tuple[GoalConfig, ...] = (
    GoalConfig("aux", Category.RELATIVE_ORIENTATION, (0.0, -0.006, _DOWN + 0.3), turn=_deg(-15)),
    GoalConfig("pin", Category.RELATIVE_ORIENTATION, (0.0, -0.006, _DOWN - 0.3), turn=_deg(12)),
    GoalConfig("stud", Category.RELATIVE_ORIENTATION, (0.0, -0.006, _DOWN + 0.25), turn=_deg(-12)),
    GoalConfig("usb", Category.RELATIVE_ORIENTATION, (0.0, -0.005, _DOWN - 0.25), turn=_deg(10)),
    GoalConfig("allen_key", Category.RELATIVE_ORIENTATION, (_KEY_X, _KEY_Y, _KEY_DOWN + 0.3), turn=_deg(-12)),
    GoalConfig("aux", Category.RELATIVE_POSE, (0.0, -0.006, _DOWN - 0.3), turn=_deg(10), slide=0.003),
    GoalConfig("pin", Category.RELATIVE_POSE, (0.0, -0.006, _DOWN + 0.3), turn=_deg(-12), slide=0.003),
    GoalConfig("stud", Category.RELATIVE_POSE, (0.0, -0.006, _DOWN - 0.25), turn=_deg(10), slide=0.002),
    GoalConfig("usb", Category.RELATIVE_POSE, (0.0, -0.005, _DOWN + 0.25), turn=_deg(-10), slide=0.002),
    GoalConfig("allen_key", Category.RELATIVE_POSE, (_KEY_X, _KEY_Y, _KEY_DOWN - 0.3), turn=_deg(10), slide=0.003),
    GoalConfig("aux", Category.WORLD_ORIENTATION, (0.0, -0.006, _DOWN + 0.3), turn=_deg(-12), pivot=_deg(-5)),
    GoalConfig("pin", Category.WORLD_ORIENTATION, (0.0, -0.006, _DOWN - 0.3), turn=_deg(10), pivot=_deg(5)),
    GoalConfig("stud", Category.WORLD_ORIENTATION, (0.0, -0.006, _DOWN + 0.25), turn=_deg(-10), pivot=_deg(-8)),
    GoalConfig("usb", Category.WORLD_ORIENTATION, (0.0, -0.005, _DOWN - 0.25), turn=_deg(10), pivot=_deg(8)),
    GoalConfig("aux", Category.SLIDING_CONTACT, (0.0, -0.006, _DOWN - 0.3), turn=_deg(10), shift=0.005),
    GoalConfig("pin", Category.SLIDING_CONTACT, (0.0, -0.006, _DOWN + 0.3), turn=_deg(-10), shift=-0.005),
    GoalConfig("stud", Category.SLIDING_CONTACT, (0.0, -0.006, _DOWN - 0.25), turn=_deg(8), shift=0.004),
    GoalConfig("allen_key", Category.SLIDING_CONTACT, (_KEY_X, _KEY_Y, _KEY_DOWN + 0.3), turn=_deg(-10), shift=-0.005),
)
"""The 18 goal configurations: 5 + 5 + 4 + 4 over the categories, every built-in object in several."""


def goals_for(name: str) -> tuple[GoalConfig, ...]:
    """The configurations of one built-in object."""
    return tuple(g for g in GOALS if g.object == name)


def select(spec: str) -> tuple[GoalConfig, ...]:
    """Configurations by index into :data:`GOALS` (``"3"``) or by category value (``"sliding_contact"``)."""
    if spec.isdigit():
        i = int(spec)
        if not 0 <= i < len(GOALS):
            raise InputError(f"goal index {i} out of range 0..{len(GOALS) - 1}")
        return (GOALS[i],)
    try:
        category = Category(spec)
    except ValueError:
        names = ", ".join(c.value for c in Category)
        raise InputError(f"goal {spec!r}: expected an index 0..{len(GOALS) - 1} or a category ({names})") from None
    return tuple(g for g in GOALS if g.category is category)


class GoalRun(NamedTuple):
    """Episodes of :func:`run_goals`, one per (configuration, seed), in that order."""

    cases: list[tuple[GoalConfig, int]]
    """``(configuration, seed)`` of each episode."""
    episodes: Episode
    """``(B, T, ...)`` leaves."""
    goals: list[Goal]
    """the estimator goal of each episode."""
    plants: FrictionParams
    """``(B,)`` leaves: the plant's true parameters."""
    compile_s: float
    """seconds the first run took beyond the second (its compilation; ``nan`` unless ``timed``)."""
    run_s: float
    """seconds to run it (compilation included unless ``timed``)."""


def run_goals(
    prep: Prepared,
    prior: FrictionParams,
    configs: Sequence[GoalConfig],
    seeds: int,
    steps: int,
    key: jax.Array,
    config: EstimatorConfig | None = None,
    noise: PlantNoise = PlantNoise(),  # noqa: B008 - immutable
    spread: float = 0.3,
    timed: bool = False,
    nominal: FrictionParams = PLANT_NOMINAL,
    frontend: FrontendConfig | None = None,
    hypotheses: MultiHypothesis | None = None,
    keeping: ContactKeeping | None = None,
) -> GoalRun:
    """Closed-loop episodes of ``configs`` x ``seeds`` on ``prep.obj`` on the friction-model plant, as one
    vmapped batch (``loop.run_episodes``: one compilation per object, batch size and ``steps``).

    Episode ``(configs[i], seed)`` draws its plant parameters around ``nominal`` (``plants.perturbed_params``;
    ``spread=0``: ``nominal`` itself) and its measurement noise from ``fold_in(fold_in(key, i), seed)``; the
    estimator starts from ``prior``. ``timed``: run the batch twice, so that ``compile_s`` is the first
    run's extra time and ``run_s`` the second's. ``hypotheses``, ``keeping``: ``loop.run_episodes``'.
    """
    floor = prep.floor
    ctrl = EstimatorController.create(prep.obj.hull, floor, prior, config, prep.obj.symmetries)
    plant = FrictionPlant(prep.obj, prep.sensor, ctrl.floor, noise)  # the estimator's float32 floor
    cases = [(gc, seed) for gc in configs for seed in range(seeds)]
    keys = jnp.stack(
        [jax.random.fold_in(jax.random.fold_in(key, i), seed) for i, gc in enumerate(configs) for seed in range(seeds)]
    )
    k_plant, k_noise = jax.vmap(jax.random.split, out_axes=1)(keys)
    plants = jax.vmap(lambda k: perturbed_params(nominal, k, spread))(k_plant)
    goals = [gc.goal(prep.obj, floor) for gc, _ in cases]

    def run() -> Episode:
        return jax.block_until_ready(
            run_episodes(
                plant,
                prep.frontend(frontend),
                ctrl,
                jax.tree.map(lambda *a: jnp.stack(a), *goals),
                plants,
                jnp.stack([gc.gripper_start() for gc, _ in cases]),
                jnp.asarray([gc.start for gc, _ in cases], jnp.float32),
                steps,
                k_noise,
                hypotheses=hypotheses,
                keeping=keeping,
            )
        )

    t0 = time.perf_counter()
    episodes = run()
    first_s = time.perf_counter() - t0
    compile_s, run_s = float("nan"), first_s
    if timed:
        t0 = time.perf_counter()
        episodes = run()
        run_s = time.perf_counter() - t0
        compile_s = first_s - run_s
    return GoalRun(cases, episodes, goals, plants, compile_s, run_s)
