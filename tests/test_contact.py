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


def _detect(keeping, clearances, gripper_poses, max_trn=1e-3):
    """Run the detector open loop (the presses move nothing): ``(T,)`` rise and press (m)."""
    state, rise, press = keeping.empty_state(), [], []
    for c, g in zip(clearances, gripper_poses, strict=True):
        state, rise_t, press_t = keeping.update(state, jnp.float32(c), jnp.asarray(g, jnp.float32), FLOOR, max_trn)
        rise.append(float(rise_t))
        press.append(float(press_t))
    return np.asarray(rise), np.asarray(press)


@pytest.mark.parametrize("lift", [False, True])
def test_the_detector_presses_back_by_the_lift_and_only_after_one(lift):
    clearance, modes, g_meas, meas = _episode(lift)
    measured = np.asarray(
        jax.vmap(lambda gp, m: floor_clearance(jnp.asarray(HULL, jnp.float32), FLOOR, gp, m))(g_meas, meas)
    )
    assert np.all(np.abs(measured - clearance) > 1e-3)  # the tactile pose's steady error: no absolute test
    rise, press = _detect(ContactKeeping(), measured, g_meas)
    true_rise = clearance - np.minimum.accumulate(clearance)
    assert np.all(press <= 1e-3 + 1e-7)
    if lift:
        assert np.any(modes == Mode.SEPARATE)
        first = int(np.argmax(press > 0))
        assert press.any() and true_rise[first] > 1.5e-3 and true_rise[max(first - 3, 0)] < 1.5e-3, (first, true_rise)
        # open loop the object stays up: each detection presses back by its rise, then re-baselines
        assert true_rise[-1] - 2e-3 < press.sum() < true_rise[-1] + 5e-4, (press.sum(), true_rise[-1])
    else:
        assert not np.any(modes == Mode.SEPARATE) and not press.any(), rise


def test_noise_and_a_twin_switch_raise_no_false_alarm():
    """60 steps on the floor, the clearance read with 0.5 mm of frame-to-frame noise, 7 mm into the floor for
    the first 9 frames (the tactile pose on a look-alike twin, then it finds the true one). The running
    minimum the detector once used read the switch and the noise's downward drift as lifts and pressed for
    most of the episode; now: no press."""
    rng = np.random.default_rng(3)
    measured = rng.normal(0.0, 5e-4, 60)
    measured[:9] -= 7e-3
    g = np.zeros((60, 3)) + rng.normal(0.0, 1e-4, (60, 3))
    rise, press = _detect(ContactKeeping(), measured, g)
    assert not press.any(), rise.max()
    old_minimum = measured - np.minimum.accumulate(measured)
    assert (old_minimum > 1.5e-3).sum() > 40  # what a running minimum would have flagged


def test_a_lift_of_the_gripper_is_a_lift_however_fast():
    """The gripper and the object with it 3 mm up in one step: the clearance's step is the gripper's, so it
    is a lift (pressed back by 3 mm over three steps), not a change of measurement."""
    measured = np.r_[np.zeros(5), np.full(10, 3e-3)]
    g = np.zeros((15, 3))
    g[5:, :2] = 3e-3 * np.asarray(FLOOR.normal())
    _, press = _detect(ContactKeeping(), measured, g)
    np.testing.assert_allclose(press.sum(), 3e-3, atol=1e-4)  # less the baseline's leak
    assert np.all(press[:6] == 0) and press[6] > 0  # the filter's first reading, 1.5 mm, is not over the threshold


def test_the_press_back_command_closes_the_rise_along_a_tilted_floor_normal():
    floor = Floor(height=0.01, normal_angle=np.pi / 2 + 0.3)
    g, g_plan = jnp.array([0.01, 0.02, 0.4]), jnp.array([0.011, 0.019, 0.41])
    n = np.array([np.cos(np.pi / 2 + 0.3), np.sin(np.pi / 2 + 0.3)])
    for press, down in ((0.0, None), (1e-3, 1e-3), (1.7e-3, 1.7e-3)):
        cmd = ContactKeeping.command(g, g_plan, jnp.float32(press), floor)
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
    # 3 mm up: seen through the filter a step later, pressed back at most 1 mm per step
    assert pressing[4:7].all(), pressing
    assert in_contact[8:].all() and not pressing[9:].any(), (in_contact, pressing)
