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
from texterity_jax.control.plants import FrictionPlant, FrictionState
from texterity_jax.estimation.estimator import EstimatorController
from texterity_jax.friction.model import Mode, rollout
from texterity_jax.geometry import Floor, compose, lowest_point, relative
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel

FLOOR = Floor()


def _episode(lift: bool, steps: int = 24, seed: int = 0):
    """The hexagon held 2 cm above its lowest point, pressed onto the floor with small sideways steps for
    half the episode, then (``lift``) raised 0.4 mm per step: the rollout's gripper poses ``(T, 3)``, true
    clearance ``(T,)`` and modes, and the noisy measured gripper poses and tactile measurements."""
    rng = np.random.default_rng(seed)
    X0 = np.array([0.0, -0.02, np.pi / 2 + 0.2])
    g0 = np.array([0.0, 0.0, 0.1])
    o0 = np.asarray(compose(jnp.asarray(g0, jnp.float32), jnp.asarray(X0, jnp.float32)))
    d, c0 = lowest_point(jnp.asarray(o0), jnp.asarray(HULL, jnp.float32), FLOOR)
    g0, o0 = g0 - [0.0, float(d), 0.0], o0 - [0.0, float(d), 0.0]
    c0 = np.asarray(c0) - [0.0, float(d)]
    half = steps // 2
    dy = np.where(np.arange(steps) < half, -2e-4, 4e-4 if lift else -2e-4)
    dx = rng.uniform(-3e-4, 3e-4, steps)
    g = g0 + np.cumsum(np.stack([dx, dy, np.zeros(steps)], axis=1), axis=0)
    g[0] = g0
    roll = rollout(jnp.asarray(g, jnp.float32), jnp.asarray(o0, jnp.float32), jnp.asarray(c0, jnp.float32), TRUTH, HULL)
    clearance = np.asarray(jax.vmap(lambda o: lowest_point(o, jnp.asarray(HULL, jnp.float32), FLOOR)[0])(roll.object))
    X = np.asarray(jax.vmap(relative)(jnp.asarray(g, jnp.float32), roll.object))
    g_meas = (g + rng.standard_normal(g.shape) * GRIPPER_NOISE).astype(np.float32)
    X_seen = X + rng.standard_normal(X.shape) * np.array([2e-4, 2e-4, np.deg2rad(0.5)])
    return g, clearance, np.asarray(roll.mode), g_meas, tactile_measurement(X_seen)


@pytest.mark.parametrize("lift", [False, True])
def test_the_detector_flags_the_steps_off_the_floor_and_only_those(lift):
    g, clearance, modes, g_meas, meas = _episode(lift)
    keeping = ContactKeeping()
    measured = jax.vmap(lambda gp, m: floor_clearance(jnp.asarray(HULL, jnp.float32), FLOOR, gp, m))(g_meas, meas)
    lost = np.asarray(keeping.lost(measured))
    assert np.all(~lost[clearance < 0.5e-3])
    assert np.all(lost[clearance > 1.5e-3])
    if lift:
        assert np.any(modes == Mode.SEPARATE) and lost[-1] and lost.sum() >= 5
    else:
        assert not np.any(modes == Mode.SEPARATE) and not lost.any()
    np.testing.assert_allclose(measured, clearance, atol=6e-4)  # the measurement's error, not a bias


def test_the_press_back_command_closes_the_clearance_along_a_tilted_floor_normal():
    floor = Floor(height=0.01, normal_angle=np.pi / 2 + 0.3)
    keeping = ContactKeeping(lift_threshold=1e-3)
    g, g_plan = jnp.array([0.01, 0.02, 0.4]), jnp.array([0.011, 0.019, 0.41])
    n = np.array([np.cos(np.pi / 2 + 0.3), np.sin(np.pi / 2 + 0.3)])
    for clearance, max_trn, down in ((5e-4, 1e-3, None), (3e-3, 1e-3, 1e-3), (1.2e-3, 2e-3, 1.2e-3)):
        cmd, lost = keeping.command(g, g_plan, jnp.float32(clearance), floor, max_trn)
        expected = g_plan if down is None else [*(np.asarray(g[:2]) - down * n), 0.4]
        assert bool(lost) == (down is not None)
        np.testing.assert_allclose(np.asarray(cmd), np.asarray(expected, np.float32), atol=1e-7)


@jdc.pytree_dataclass
class _LiftedStart(FrictionPlant):
    """The friction-model plant with the gripper and object raised 3 mm off the floor at the start."""

    def start(self, conditions, g0, X0) -> FrictionState:
        s = super().start(conditions, g0, X0)
        up = jnp.concatenate([3e-3 * self.floor.normal(), jnp.zeros(1)])
        return s._replace(gripper=s.gripper + up, object=s.object + up, contact=s.contact + up[:2])


@pytest.mark.slow
def test_a_closed_loop_that_starts_off_the_floor_presses_back_onto_it():
    obj, sensor = ObjectModel.builtin("pin"), SensorModel.create()
    prep = prepare(obj, sensor, FLOOR, key=jax.random.PRNGKey(0))
    gc = goals_for("pin")[0]
    ctrl = EstimatorController.create(obj.hull, FLOOR, PLANT_NOMINAL, symmetries=obj.symmetries)
    plant = _LiftedStart(obj, sensor, ctrl.floor)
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
    assert pressing[:2].all(), pressing  # 3 mm off: pressed back at most 1 mm per step
    assert in_contact[5:].all(), in_contact
    assert not pressing[6:].any(), pressing
