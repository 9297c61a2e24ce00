"""``EstimatorController.online_step``: the step with the controller compiled in, against the jitted step."""

import re

import jax
import numpy as np
from estimation_helpers import PRIOR, TRUTH, map_model, noisy_measurements

from texterity_jax import friction as friction
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal
from texterity_jax.geometry import Floor, relative

HULL = np.array([[-0.025, -0.005], [0.0, -0.008], [0.025, -0.004], [0.027, 0.005], [0.0, 0.008], [-0.024, 0.006]])
STEPS = 10


def _main_parameters(lowered) -> int:
    """Number of parameters of a lowered function's StableHLO ``main``."""
    signature = re.search(r"func\.func public @main\((.*?)\) ->", lowered.as_text(), re.S).group(1)
    return len(re.findall(r"%arg\d+:", signature))


def test_online_step_is_the_jitted_step_bit_for_bit_and_takes_no_controller_arrays():
    data, truth = friction.synthetic_data(0, TRUTH, HULL, 1, STEPS)
    g_measured, X_map = noisy_measurements(np.random.default_rng(0), data.gripper[0], truth.object[0])
    model, evidence = map_model(X_map, HULL, Floor())
    ctrl = EstimatorController.create(model, HULL, Floor(), PRIOR, EstimatorConfig(past=6, future=3))
    X0 = np.asarray(relative(data.gripper[0, 0], truth.object[0, 0]))
    goal = Goal.create(relative=X0 + np.array([0.0, 0.0, 0.2]), relative_mask=(0.0, 0.0, 1.0))
    g_measured = g_measured.astype(np.float32)

    online, reference = ctrl.online_step(), jax.jit(EstimatorController.step)
    s_online = s_reference = ctrl.empty_state()
    for t in range(STEPS):  # past the sixth step the window is full and slides (marginalisation)
        s_reference, est_reference = reference(ctrl, s_reference, g_measured[t], evidence[t], goal)
        s_online, est_online = online(s_online, g_measured[t], evidence[t], goal)
        pairs = zip(jax.tree.leaves((s_reference, est_reference)), jax.tree.leaves((s_online, est_online)), strict=True)
        for a, b in pairs:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"step {t}")
    assert int(est_online.plan_status.iterations) > 0  # the plan was solved

    # jit drops unused arguments, so the counts are bounds: the jitted step takes the controller's arrays.
    args = (s_online, g_measured[0], evidence[0], goal)
    n_call = len(jax.tree.leaves(args))
    assert _main_parameters(online.lower(*args)) <= n_call
    assert _main_parameters(reference.lower(ctrl, *args)) > n_call + len(jax.tree.leaves(ctrl)) // 2
