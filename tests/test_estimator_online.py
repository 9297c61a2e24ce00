"""The online update with the front-end and the controller compiled in (``control.loop.online_update``) and
``EstimatorController.online_step``, each against its jitted counterpart; ``plan`` must be static."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import HULL, PRIOR, TRUTH, assert_identical, map_model, noisy_measurements

from texterity_jax import friction as fr
from texterity_jax.control.loop import online_update, update
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal
from texterity_jax.estimation.solver import linearize
from texterity_jax.geometry import Floor, relative
from texterity_jax.perception.frontend import TactileFrontend

STEPS = 10
"""Past the sixth step the window (6 past slots) is full and slides (marginalisation)."""


def _main_parameters(lowered) -> int:
    """Number of parameters of a lowered function's StableHLO ``main``."""
    signature = re.search(r"func\.func public @main\((.*?)\) ->", lowered.as_text(), re.S).group(1)
    return len(re.findall(r"%arg\d+:", signature))


@pytest.fixture(scope="module")
def problem():
    """A friction-model log of ``STEPS`` steps, a front-end whose filter hands out its noisy MAPs
    (``map_model``), the controller (6 past + 3 future slots) and a relative-angle goal."""
    data, truth = fr.synthetic_data(0, TRUTH, HULL, 1, STEPS)
    g_measured, X_map = noisy_measurements(np.random.default_rng(0), data.gripper[0], truth.object[0])
    model, evidence = map_model(X_map, HULL, Floor())
    frontend = TactileFrontend.create(model)
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(past=6, future=3))
    X0 = np.asarray(relative(data.gripper[0, 0], truth.object[0, 0]))
    goal = Goal.create(relative=X0 + np.array([0.0, 0.0, 0.2]), relative_mask=(0.0, 0.0, 1.0))
    return frontend, ctrl, g_measured.astype(np.float32), X_map, evidence, goal


def test_map_model_hands_the_frontend_the_given_maps_and_confidences():
    """``estimation_helpers.map_model``'s contract: the filter's MAP at step ``t`` is ``X_map[t]`` and its
    confidence the one asked for, whatever the gripper does."""
    data, truth = fr.synthetic_data(1, TRUTH, HULL, 1, STEPS)
    g_measured, X_map = noisy_measurements(np.random.default_rng(1), data.gripper[0], truth.object[0])
    confidence = np.where(np.arange(STEPS) % 3 == 2, 0.25, 1.0)
    model, evidence = map_model(X_map, HULL, Floor(), confidence)
    frontend = TactileFrontend.create(model)
    step = jax.jit(TactileFrontend.step)
    fs = frontend.empty_state()
    for t in range(STEPS):
        fs, m = step(frontend, fs, jnp.asarray(g_measured[t], jnp.float32), evidence[t])
        np.testing.assert_allclose(np.asarray(m.X_map), X_map[t], atol=1e-6, err_msg=f"step {t}")
        np.testing.assert_allclose(float(m.confidence), confidence[t], rtol=1e-5, err_msg=f"step {t}")
        assert not bool(m.registered)


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_online_update_is_the_jitted_update_bit_for_bit_and_takes_no_frontend_or_controller_arrays(problem):
    frontend, ctrl, g_measured, _, evidence, goal = problem
    online, reference = online_update(frontend, ctrl), jax.jit(update)
    ref = got = (frontend.empty_state(), ctrl.empty_state())
    for t in range(STEPS):
        fs, s, m_ref, est_ref = reference(frontend, ctrl, *ref, g_measured[t], evidence[t], goal)
        ref = (fs, s)
        fs, s, m_got, est_got = online(*got, g_measured[t], evidence[t], goal)
        got = (fs, s)
        assert_identical((ref, m_ref, est_ref), (got, m_got, est_got), f"step {t}")
    assert int(est_got.plan_status.iterations) > 0  # the plan was solved
    assert int(got[1].first_slot) == -1  # the window slid past the episode's first step

    # jit drops unused arguments, so the counts are bounds: the jitted update takes the models' arrays.
    args = (*got, g_measured[0], evidence[0], goal)
    n_call = len(jax.tree.leaves(args))
    assert _main_parameters(online.lower(*args)) <= n_call
    n_models = len(jax.tree.leaves((frontend, ctrl)))
    assert _main_parameters(reference.lower(frontend, ctrl, *args)) > n_call + n_models // 2


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_online_step_is_the_jitted_step_bit_for_bit_and_takes_no_controller_arrays(problem):
    frontend, ctrl, g_measured, _, evidence, goal = problem
    # the front-end's measurements of the log, each with the twin prediction of the reference run
    fe_step = jax.jit(TactileFrontend.step)
    online = ctrl.online_step()
    reference = jax.jit(EstimatorController.step, static_argnames="plan")
    fs, s_reference, s_online = frontend.empty_state(), ctrl.empty_state(), ctrl.empty_state()
    for t in range(STEPS):
        fs, m = fe_step(frontend, fs, g_measured[t], evidence[t], None, ctrl.predict(s_reference, g_measured[t]))
        s_reference, est_reference = reference(ctrl, s_reference, g_measured[t], m, goal, plan=True)
        s_online, est_online = online(s_online, g_measured[t], m, goal)
        assert_identical((s_reference, est_reference), (s_online, est_online), f"step {t}")
    assert int(est_online.plan_status.iterations) > 0  # the plan was solved
    assert int(s_online.first_slot) == -1  # the window slid past the episode's first step

    args = (s_online, g_measured[0], m, goal)
    n_call = len(jax.tree.leaves(args))
    assert _main_parameters(online.lower(*args)) <= n_call
    assert _main_parameters(reference.lower(ctrl, *args)) > n_call + len(jax.tree.leaves(ctrl)) // 2


def test_a_traced_plan_is_refused_with_a_clear_type_error(problem):
    frontend, ctrl, g_measured, _, evidence, goal = problem
    _, m = frontend.step(frontend.empty_state(), g_measured[0], evidence[0])
    with pytest.raises(TypeError, match="plan must be a Python bool.*static_argnames='plan'"):
        jax.jit(EstimatorController.step)(ctrl, ctrl.empty_state(), g_measured[0], m, goal, plan=False)


def test_friction_log_std_is_the_windows_posterior_in_float64_and_the_prior_before_any_step(problem):
    """``friction_log_std``: ``sigma_vp`` while no measured step has touched ``v`` (one slot); after the window
    slid, the ``v`` block of the float64 inverse of the window's normal equations, and no larger than the prior."""
    frontend, ctrl, g_measured, _, evidence, goal = problem
    step = jax.jit(update)
    state = (frontend.empty_state(), ctrl.empty_state())
    fs, s, _, _ = step(frontend, ctrl, *state, g_measured[0], evidence[0], goal)
    sigma_vp = np.asarray(ctrl.config.sigma_vp)
    np.testing.assert_allclose(np.asarray(ctrl.friction_log_std(s)), sigma_vp, rtol=1e-4)
    for t in range(1, STEPS):
        fs, s, _, _ = step(frontend, ctrl, fs, s, g_measured[t], evidence[t], goal)
    got = np.asarray(jax.jit(EstimatorController.friction_log_std)(ctrl, s), np.float64)
    values = ctrl.estimation_values(s.values)
    _, _, h = linearize(ctrl.window_problem(s), values)
    idx = values.slot_indices([("v", 0)])
    ref = np.sqrt(np.diag(np.linalg.inv(np.asarray(h, np.float64))[np.ix_(idx, idx)]))
    np.testing.assert_allclose(got, ref, rtol=2e-3)
    assert np.all(got <= sigma_vp * (1 + 1e-4))
    assert got.min() < (1 - 1e-3) * sigma_vp.min()  # the sliding steps informed v (if only a little)
