"""What a closed loop drives: the :class:`Plant` protocol and the friction-model plant.

A plant owns the true world of one episode. The loop (``control.loop``) asks it for a start, for the
tactile frame and measured gripper pose it shows each step, for the truth it is scored against, and moves
it toward each commanded gripper pose. Everything a plant returns is a pytree of fixed shapes, and its
methods are traceable, so the loop can ``vmap`` them over episodes (``conditions`` and ``state`` batched,
the plant itself shared). A third plant (a replay of a recorded log, a real robot's driver behind
``jax.pure_callback``) is one more class with these four methods.

Poses ``[x, y, theta]`` in W (m, rad); relative poses ``X = g^-1 o`` in the gripper frame.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc

from texterity_jax.friction.model import FrictionParams, Mode
from texterity_jax.friction.model import step as friction_step
from texterity_jax.geometry import Floor, compose, lowest_point, relative
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import SensorModel, render_mask

__all__ = [
    "Truth",
    "Observation",
    "Plant",
    "PlantNoise",
    "noisy_observation",
    "resting_start",
    "FrictionPlant",
    "perturbed_params",
]


class Truth(NamedTuple):
    """The true state of one step: gripper, object ``(3,)`` and contact ``(2,)`` in W, the relative pose
    ``(3,)`` and whether the object touches the floor (bool)."""

    gripper: jax.Array
    object: jax.Array
    contact: jax.Array
    relative: jax.Array
    in_contact: jax.Array


class Observation(NamedTuple):
    """What the robot senses at one step: the measured gripper pose ``(3,)`` in W and the ``(rows, cols)``
    contact mask of the tactile frame."""

    gripper: jax.Array
    mask: jax.Array


class Plant(Protocol):
    """The interface the closed loop drives (``conditions``: one episode's pytree of physical and sensing
    conditions; ``state``: the plant's own state pytree)."""

    scan: bool
    """A whole episode may run as one ``lax.scan`` (cheap to compile); else the loop steps from the host."""

    def start(self, conditions: Any, g0: jax.Array, X0: jax.Array) -> Any:
        """The state with the object at relative pose ``X0`` resting on the floor below gripper pose ``g0``
        (only its x and angle matter: the height is solved)."""

    def truth(self, conditions: Any, state: Any) -> Truth:
        """The true state, for scoring and for the command (a position-controlled arm holds its pose)."""

    def observe(self, conditions: Any, state: Any, key: jax.Array) -> Observation:
        """The noisy measurement of this step."""

    def advance(self, conditions: Any, state: Any, g_cmd: jax.Array) -> Any:
        """The state after the gripper moved to ``g_cmd`` (``(3,)`` in W)."""


class PlantNoise(NamedTuple):
    """Measurement noise: gripper pose std ``(3,)`` (m, m, rad) and mask pixel flip probability."""

    gripper: jax.Array = jnp.array([1e-4, 1e-4, 1e-3])
    flip: float = 0.01


def noisy_observation(
    sensor: SensorModel, obj: ObjectModel, truth: Truth, key: jax.Array, gripper_noise: jax.Array, flip: jax.Array
) -> Observation:
    """The rendered contact mask of the true relative pose with pixels flipped with probability ``flip``, and
    the true gripper pose plus Gaussian noise of std ``gripper_noise`` ``(3,)``."""
    k_g, k_m = jax.random.split(key)
    mask = render_mask(sensor, obj, truth.relative)
    mask = mask ^ (jax.random.uniform(k_m, mask.shape) < flip)
    return Observation(truth.gripper + jax.random.normal(k_g, (3,)) * gripper_noise, mask)


def resting_start(obj: ObjectModel, floor: Floor, gripper_pose: jax.Array, X: jax.Array):
    """Shift the gripper along the floor normal so the object at relative pose ``X`` rests on the floor.

    Returns ``(g0, o0, c0)``: gripper pose, object pose (``(3,)`` in W) and contact point ``(2,)``.
    """
    o = compose(gripper_pose, X)
    d, _ = lowest_point(o, obj.hull, floor)
    shift = jnp.concatenate([-d * floor.normal(), jnp.zeros(1)])
    g0, o0 = gripper_pose + shift, o + shift
    return g0, o0, lowest_point(o0, obj.hull, floor)[1]


class FrictionState(NamedTuple):
    """The friction-model plant's state: gripper, object ``(3,)``, contact ``(2,)`` in W and the last step's
    ``friction.Mode``."""

    gripper: jax.Array
    object: jax.Array
    contact: jax.Array
    mode: jax.Array


@jdc.pytree_dataclass
class FrictionPlant:
    """The library's own friction model as the plant (``friction.step`` with the episode's true
    parameters, the conditions: a :class:`~texterity_jax.friction.model.FrictionParams`), with a rendered
    tactile frame and measurement noise shared by the batch: the estimator's model of the world, made true."""

    obj: ObjectModel
    sensor: SensorModel
    floor: Floor
    noise: PlantNoise = PlantNoise()  # noqa: RUF009 - immutable
    scan: jdc.Static[bool] = True

    def start(self, conditions: FrictionParams, g0: jax.Array, X0: jax.Array) -> FrictionState:
        """The object at ``X0`` resting on the floor below ``g0`` (``resting_start``), no step taken yet."""
        g, o, c = resting_start(self.obj, self.floor, g0, X0)
        return FrictionState(g, o, c, jnp.int32(Mode.NONE))

    def truth(self, conditions: FrictionParams, state: FrictionState) -> Truth:
        """The plant's state; in contact while the last step loaded the floor (stick or slide, or none yet)."""
        loaded = jnp.isin(state.mode, jnp.array([Mode.NONE, Mode.STICK, Mode.SLIDE_POS, Mode.SLIDE_NEG]))
        return Truth(state.gripper, state.object, state.contact, relative(state.gripper, state.object), loaded)

    def observe(self, conditions: FrictionParams, state: FrictionState, key: jax.Array) -> Observation:
        """The rendered mask and measured gripper pose with the plant's noise (``noisy_observation``)."""
        truth = self.truth(conditions, state)
        return noisy_observation(self.sensor, self.obj, truth, key, self.noise.gripper, self.noise.flip)

    def advance(self, conditions: FrictionParams, state: FrictionState, g_cmd: jax.Array) -> FrictionState:
        """One quasi-static step of ``friction.step`` with the episode's true parameters to ``g_cmd``."""
        res = friction_step(state.gripper, state.object, state.contact, g_cmd, conditions, self.obj.hull, self.floor)
        return FrictionState(g_cmd, res.o_next, res.c_next, res.mode)


def perturbed_params(prior: FrictionParams, key: jax.Array, spread: float = 0.3) -> FrictionParams:
    """Plant parameters off the prior: each of ``ratio`` and ``mu`` times an independent factor drawn
    uniformly in ``[1 - spread, 1 + spread]`` (scalar leaves; vmap the key for a batch)."""
    f = jax.random.uniform(key, (2,), minval=1.0 - spread, maxval=1.0 + spread)
    return FrictionParams(ratio=prior.ratio * f[0], mu=prior.mu * f[1])
