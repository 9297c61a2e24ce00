"""Contact keeping (``control.contact``): the contact-loss detector on friction-model episodes with and without
a lift against the rollout's true floor clearance, the press-back command against a hand computation on a
tilted floor, and a closed loop that starts off the floor and regains it (slow: one closed-loop
compilation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import pytest
from estimation_helpers import GRIPPER_NOISE, HULL, TRUTH, tactile_measurement

from texterity_jax.control.contact import ContactKeeping, floor_clearance
from texterity_jax.control.goals import PLANT_NOMINAL, goals_for
from texterity_jax.control.loop import run_episodes
from texterity_jax.control.plants import FrictionPlant, FrictionState, noisy_observation
from texterity_jax.estimation.estimator import EstimatorController
from texterity_jax.friction.model import Mode, rollout
from texterity_jax.geometry import Floor, compose, lowest_point, relative
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel

FLOOR = Floor()


def _episode(lift: bool, steps: int = 24, seed: int = 0):
    """The hexagon held 2 cm above its lowest point, pressed onto the floor with small sideways steps for
    half the episode, then (``lift``) raised 0.4 mm per step: the true clearance ``(T,)`` and modes of the
    rollout, and the noisy measured gripper poses and tactile measurements, the latter 2 mm off along the
    object's long axis throughout (a steady error of the tactile pose along an elongated imprint)."""
    rng = np.random.default_rng(seed)
    hull = jnp.asarray(HULL, jnp.float32)
    g0, X0 = jnp.array([0.0, 0.0, 0.1]), jnp.array([0.0, -0.02, np.pi / 2 + 0.2])
    o0 = compose(g0, X0)
    d, c0 = lowest_point(o0, hull, FLOOR)
    down = jnp.array([0.0, d, 0.0])
    g0, o0, c0 = np.asarray(g0 - down), o0 - down, c0 - down[:2]
    half = steps // 2
    dy = np.where(np.arange(steps) < half, -2e-4, 4e-4 if lift else -2e-4)
    dx = rng.uniform(-3e-4, 3e-4, steps)
    g = g0 + np.cumsum(np.stack([dx, dy, np.zeros(steps)], axis=1), axis=0)
    g[0] = g0
    roll = rollout(jnp.asarray(g, jnp.float32), o0, c0, TRUTH, HULL)
    clearance = np.asarray(jax.vmap(lambda o: lowest_point(o, hull, FLOOR)[0])(roll.object))
    X = np.asarray(jax.vmap(relative)(jnp.asarray(g, jnp.float32), roll.object), np.float64)
    g_meas = (g + rng.standard_normal(g.shape) * GRIPPER_NOISE).astype(np.float32)
    X_seen = X + rng.standard_normal(X.shape) * np.array([2e-4, 2e-4, np.deg2rad(0.5)])
    X_seen[:, :2] += 2e-3 * np.stack([np.cos(X[:, 2]), np.sin(X[:, 2])], axis=1)
    return clearance, np.asarray(roll.mode), g_meas, tactile_measurement(X_seen)


@pytest.mark.parametrize("lift", [False, True])
def test_the_detector_flags_the_steps_off_the_floor_and_only_those(lift):
    clearance, modes, g_meas, meas = _episode(lift)
    keeping = ContactKeeping()
    measured = np.asarray(
        jax.vmap(lambda gp, m: floor_clearance(jnp.asarray(HULL, jnp.float32), FLOOR, gp, m))(g_meas, meas)
    )
    assert np.all(np.abs(measured - clearance) > 1e-3)  # the tactile pose's steady error: no absolute test
    state, lost, rise = keeping.empty_state(), [], []
    for c in measured:
        state, lost_t, rise_t = keeping.lost(state, jnp.float32(c))
        lost.append(bool(lost_t))
        rise.append(float(rise_t))
    lost, true_rise = np.asarray(lost), clearance - np.minimum.accumulate(clearance)
    assert np.all(~lost[true_rise < 1e-3])
    assert np.all(lost[true_rise > 2e-3])
    np.testing.assert_allclose(rise, true_rise, atol=1e-3)  # noise, and the running minimum of it
    if lift:
        assert np.any(modes == Mode.SEPARATE) and lost[-1] and lost.sum() >= 5
    else:
        assert not np.any(modes == Mode.SEPARATE) and not lost.any()


def test_the_press_back_command_closes_the_rise_along_a_tilted_floor_normal():
    floor = Floor(height=0.01, normal_angle=np.pi / 2 + 0.3)
    keeping = ContactKeeping()
    g, g_plan = jnp.array([0.01, 0.02, 0.4]), jnp.array([0.011, 0.019, 0.41])
    n = np.array([np.cos(np.pi / 2 + 0.3), np.sin(np.pi / 2 + 0.3)])
    for lost, rise, max_trn, down in (
        (False, 5e-4, 1e-3, None),
        (True, 3e-3, 1e-3, 1e-3),
        (True, 1.7e-3, 2e-3, 1.7e-3),
    ):
        cmd = keeping.command(g, g_plan, jnp.asarray(lost), jnp.float32(rise), floor, max_trn)
        expected = g_plan if down is None else [*(np.asarray(g[:2]) - down * n), 0.4]
        np.testing.assert_allclose(np.asarray(cmd), np.asarray(expected, np.float32), atol=1e-7)


@jdc.pytree_dataclass
class _LiftedOnce(FrictionPlant):
    """The friction-model plant whose arm, at its third step, overshoots 3 mm up off the floor (the object
    with it); its state: the plant's and the step count."""

    def start(self, conditions, g0, X0):
        return super().start(conditions, g0, X0), jnp.int32(0)

    def truth(self, conditions, state):
        return super().truth(conditions, state[0])

    def observe(self, conditions, state, key):  # FrictionPlant.observe would call this class's truth
        truth = super().truth(conditions, state[0])
        return noisy_observation(self.sensor, self.obj, truth, key, self.noise.gripper, self.noise.flip)

    def advance(self, conditions, state, g_cmd):
        s, t = state
        s = super().advance(conditions, s, g_cmd)
        up = jnp.where(t == 2, 3e-3, 0.0) * jnp.concatenate([self.floor.normal(), jnp.zeros(1)])
        mode = jnp.where(t == 2, Mode.SEPARATE, s.mode).astype(jnp.int32)
        lifted = FrictionState(s.gripper + up, s.object + up, s.contact + up[:2], mode)
        return lifted, t + 1


@pytest.mark.slow
def test_a_closed_loop_lifted_off_the_floor_presses_back_onto_it():
    obj, sensor = ObjectModel.builtin("pin"), SensorModel.create()
    prep = prepare(obj, sensor, FLOOR, key=jax.random.PRNGKey(0))
    gc = goals_for("pin")[0]
    ctrl = EstimatorController.create(obj.hull, FLOOR, PLANT_NOMINAL, symmetries=obj.symmetries)
    plant = _LiftedOnce(obj, sensor, ctrl.floor)
    goals = jax.tree.map(lambda a: a[None], gc.goal(obj, FLOOR))
    params = jax.tree.map(lambda a: jnp.asarray(a)[None], PLANT_NOMINAL)
    ep = run_episodes(
        plant,
        prep.frontend(),
        ctrl,
        goals,
        params,
        gc.gripper_start()[None],
        jnp.asarray([gc.start], jnp.float32),
        12,
        jax.random.PRNGKey(1)[None],
        keeping=ContactKeeping(),
    )
    in_contact, pressing = np.asarray(ep.in_contact[0]), np.asarray(ep.pressing[0])
    assert not in_contact[3] and not pressing[:3].any(), (in_contact, pressing)
    assert pressing[3:5].all(), pressing  # 3 mm up: pressed back at most 1 mm per step
    assert in_contact[7:].all() and not pressing[9:].any(), (in_contact, pressing)
