"""Factor residuals against hand computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax.estimation import factors
from texterity_jax.estimation.solver import FactorGroup, Problem, linearize
from texterity_jax.geometry import Floor, relative

FLOOR = jnp.array([0.0, Floor().normal_angle])
EPS = jnp.array([3e-5])


def _cm(g_prev, c_prev, g):
    return float(
        factors.contact_maintenance(
            jnp.asarray(g_prev, jnp.float32), jnp.asarray(c_prev, jnp.float32), jnp.asarray(g, jnp.float32), EPS, FLOOR
        )[0]
    )


@pytest.mark.parametrize(
    ("contact_height", "gripper_down", "expected"),
    [
        (0.0, 1e-4, 0.0),  # on the floor, pushed 0.1 mm into it: satisfied
        (0.0, 0.0, 3e-5),  # on the floor, not pushed: short by eps
        (0.0, -2e-4, 2e-4 + 3e-5),  # on the floor, lifted 0.2 mm
        (1e-3, 4e-4, 6e-4 + 3e-5),  # 1 mm above the floor, pushed 0.4 mm: still 0.6 mm above it
        (1e-3, 1.1e-3, 0.0),  # 1 mm above, pushed 1.1 mm: on and into the floor
        (-5e-4, 1e-4, 0.0),  # below the prior floor (the real floor is higher), pushed deeper: satisfied
        (-5e-4, 0.0, 3e-5),  # below the prior floor, not pushed: the paper's relative push still asked
    ],
)
def test_contact_maintenance_pushes_to_the_floor_and_deeper(contact_height, gripper_down, expected):
    """A pure downward gripper translation carries the contact straight down, so the hinge is
    ``max(0, max(-down, height - down) + eps)`` by hand."""
    c = [0.004, contact_height]
    g_prev = [0.0, 0.03, 0.2]
    g = [0.0, 0.03 - gripper_down, 0.2]
    assert _cm(g_prev, c, g) == pytest.approx(expected, abs=2e-7)


def test_contact_maintenance_carries_the_contact_with_a_gripper_rotation():
    """A gripper rotation about its own origin moves the contact on a circle: the hinge sees the carried
    point's height, computed here by hand."""
    g_prev = np.array([0.0, 0.03, 0.0])
    c = np.array([0.01, 0.0])
    arm = c - g_prev[:2]
    for dtheta, lifts in ((0.05, True), (-0.05, False)):  # this turn lifts the contact, the other presses it
        rot = np.array([[np.cos(dtheta), -np.sin(dtheta)], [np.sin(dtheta), np.cos(dtheta)]])
        carried = g_prev[:2] + rot @ arm
        expected = max(0.0, carried[1] + 3e-5)
        got = _cm(g_prev, c, g_prev + [0.0, 0.0, dtheta])
        assert got == pytest.approx(expected, abs=2e-7)
        assert (got > 1e-5) == lifts, (dtheta, got)


@pytest.mark.parametrize(
    ("height", "angle", "contact", "expected"),
    [
        (0.0, None, [0.004, 2e-4], 2e-4),  # 0.2 mm above the level floor
        (0.0, None, [0.004, -3e-4], 0.0),  # below it (the real floor is lower): not penalised
        (1e-3, None, [0.0, 1.5e-3], 5e-4),  # a floor raised by 1 mm
        (0.0, np.pi / 2 - 0.1, [0.01, 0.0], 0.01 * np.sin(0.1)),  # tilted by 0.1 rad: normal (sin 0.1, cos 0.1)
        (0.0, np.pi / 2 + 0.1, [0.01, 0.0], -0.01 * np.sin(0.1)),  # tilted the other way: below it
    ],
)
def test_contact_on_floor_is_the_height_above_the_floor_or_zero(height, angle, contact, expected):
    """F_floor by hand: the contact's signed distance along the floor normal ``(cos a, sin a)`` above the
    floor line at ``height``, clipped at zero."""
    angle = Floor().normal_angle if angle is None else angle
    assert np.isclose(Floor().normal_angle, np.pi / 2)  # the level floor's normal points up (+y)
    r = factors.contact_on_floor(jnp.asarray(contact, jnp.float32), jnp.array([height, angle], jnp.float32))
    assert r.shape == (1,)
    assert float(r[0]) == pytest.approx(max(0.0, expected), abs=2e-8)


def _paper_plan_groups(ctrl, goal):
    """The plan's factors one group each (F_fric, F_oc, F_cc, F_motion, F_cm, F_goal,go, F_goal,o, F_goal,c)
    with the estimator's sigmas: the reference for the stacked groups of ``EstimatorController.plan_window``."""
    cfg, F = ctrl.config, ctrl.config.future
    to, last, m = jnp.arange(1, F + 1), jnp.array([F]), F
    hull, floor = jnp.broadcast_to(ctrl.hull, (m, *ctrl.hull.shape)), jnp.broadcast_to(ctrl.floor_params, (m, 2))
    return Problem(
        (
            FactorGroup.create(
                factors.friction,
                [("g", to - 1), ("o", to - 1), ("c", to - 1), ("g", to), ("o", to), ("v", jnp.zeros(m, jnp.int32))],
                (hull, floor),
                cfg.sigma_fric_plan,
            ),
            FactorGroup.create(
                factors.contact_on_object, [("o", to), ("c", to)], (hull, floor), jnp.full(2, cfg.sigma_oc)
            ),
            FactorGroup.create(factors.contact_continuity, [("c", to - 1), ("c", to)], (floor,), [cfg.sigma_cc]),
            FactorGroup.create(factors.motion, [("g", to - 1), ("g", to)], (), cfg.sigma_motion),
            FactorGroup.create(
                factors.contact_maintenance,
                [("g", to - 1), ("c", to - 1), ("g", to)],
                (jnp.full((m, 1), cfg.cm_epsilon), floor),
                [cfg.sigma_cm],
            ),
            FactorGroup.create(
                factors.goal_relative,
                [("g", last), ("o", last)],
                (goal.relative[None],),
                jnp.where(goal.relative_mask > 0, cfg.sigma_goal_relative, 1e6),
                active=(goal.relative_mask.sum() > 0).astype(jnp.float32)[None],
            ),
            FactorGroup.create(
                factors.goal_orientation,
                [("o", last)],
                (goal.orientation[None, None],),
                [cfg.sigma_goal_orientation],
                active=goal.use_orientation[None],
            ),
            FactorGroup.create(
                factors.goal_contact,
                [("c", last)],
                (goal.contact[None], ctrl.floor_params[None]),
                [cfg.sigma_goal_contact],
                active=goal.use_contact[None],
            ),
        )
    )


@pytest.mark.parametrize("goal_kind", ["all", "relative_only"])
def test_the_stacked_plan_factors_have_the_normal_equations_of_the_papers_factors(goal_kind):
    """``plan_window``'s two stacked groups (one per planned step, one for the goals) against the eight
    factors one group each: the same cost, gradient and ``J^T W J`` on a plan off its optimum."""
    from estimation_helpers import HULL, PRIOR, TRUTH, measured_state

    from texterity_jax import friction as fr
    from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal

    rng = np.random.default_rng(3)
    cfg = EstimatorConfig(past=6, future=5)
    data, truth = fr.synthetic_data(0, TRUTH, HULL, 1, cfg.past + cfg.future)
    X = np.asarray(jax.vmap(relative)(data.gripper[0], truth.object[0]))
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR, cfg)
    s = measured_state(ctrl, data.gripper[0, : cfg.past], X[: cfg.past])
    plan = slice(cfg.past, None)  # the planned slots: the log's own future, jittered off the friction model
    values = s.values.set(
        g=s.values["g"].at[plan].set(data.gripper[0, plan] + rng.normal(0, [1e-3, 1e-3, 0.02], (cfg.future, 3))),
        o=s.values["o"].at[plan].set(truth.object[0, plan] + rng.normal(0, [1e-3, 1e-3, 0.02], (cfg.future, 3))),
        c=s.values["c"].at[plan].add(rng.normal(0, 5e-4, (cfg.future, 2))),
    )
    X_goal = X[0] + np.array([1e-3, -2e-3, 0.3])
    if goal_kind == "all":
        goal = Goal.create(relative=X_goal, orientation=0.4, contact=np.array([0.01, 0.0]))
    else:
        goal = Goal.create(relative=X_goal, relative_mask=(0.0, 0.0, 1.0))
    stacked, local, _ = ctrl.plan_window(values, goal)
    assert len(stacked.factors) == 2
    reference = linearize(_paper_plan_groups(ctrl, goal), local)
    for got, want, name in zip(linearize(stacked, local), reference, ("cost", "g", "H"), strict=True):
        want = np.asarray(want)
        assert np.max(np.abs(want)) > 0, name
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5 * np.max(np.abs(want)), err_msg=name)


def test_the_stacked_estimation_factors_have_the_normal_equations_of_the_papers_factors():
    """``window_problem``'s stacked groups (one per measured step, one per measured slot) against F_gp, F_fric,
    F_oc, F_cc and the tie one group each, on a window whose first two slots are unfilled (the ties on there,
    the paper's factors off) with values off their optimum: the same cost, gradient and ``J^T W J``."""
    from estimation_helpers import HULL, PRIOR, TRUTH, measured_state

    from texterity_jax import friction as fr
    from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController

    rng = np.random.default_rng(4)
    cfg = EstimatorConfig(past=7, future=0)
    P = cfg.past
    data, truth = fr.synthetic_data(1, TRUTH, HULL, 1, P)
    X = np.asarray(jax.vmap(relative)(data.gripper[0], truth.object[0]))
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR, cfg)
    filled = np.arange(P) >= 2
    s = measured_state(ctrl, data.gripper[0], X, filled=filled)
    s = s._replace(
        values=s.values.set(
            g=s.values["g"] + rng.normal(0, [1e-3, 1e-3, 0.02], (P, 3)),
            o=s.values["o"] + rng.normal(0, [1e-3, 1e-3, 0.02], (P, 3)),
            c=s.values["c"] + rng.normal(0, 5e-4, (P, 2)),
        )
    )
    problem = ctrl.window_problem(s)
    stacked = Problem(
        tuple(fg for fg in problem.factors if fg.residual in (factors.measured_step, factors.measured_slot))
    )
    assert len(stacked.factors) == 2
    to, slots, m = jnp.arange(1, P), jnp.arange(P), P - 1
    hull, floor = jnp.broadcast_to(ctrl.hull, (P, *ctrl.hull.shape)), jnp.broadcast_to(ctrl.floor_params, (P, 2))
    f = jnp.asarray(filled, jnp.float32)
    both = f[:-1] * f[1:]
    reference = Problem(
        (
            FactorGroup.create(factors.gripper_prior, [("g", slots)], (s.g_measured,), cfg.sigma_gp, active=f),
            FactorGroup.create(
                factors.friction,
                [("g", to - 1), ("o", to - 1), ("c", to - 1), ("g", to), ("o", to), ("v", jnp.zeros(m, jnp.int32))],
                (hull[1:], floor[1:]),
                cfg.sigma_fric,
                active=both,
            ),
            FactorGroup.create(
                factors.contact_on_object, [("o", slots), ("c", slots)], (hull, floor), [cfg.sigma_oc] * 2, active=f
            ),
            FactorGroup.create(
                factors.contact_continuity, [("c", to - 1), ("c", to)], (floor[1:],), [cfg.sigma_cc], active=both
            ),
            FactorGroup.create(
                factors.tie,
                [(name, to - 1) for name in ("g", "o", "c")] + [(name, to) for name in ("g", "o", "c")],
                (),
                [cfg.sigma_tie] * 8,
                active=1.0 - f[:-1],
            ),
        )
    )
    values = ctrl.estimation_values(s.values)
    for got, want, name in zip(
        linearize(stacked, values), linearize(reference, values), ("cost", "g", "H"), strict=True
    ):
        want = np.asarray(want)
        assert np.max(np.abs(want)) > 0, name
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5 * np.max(np.abs(want)), err_msg=name)
    tie_only = Problem(reference.factors[-1:])
    assert float(linearize(tie_only, values)[0]) > 1e-3 * float(linearize(reference, values)[0])  # the ties count
