"""Closed loop on the friction-model plant: the success test, one noise-free episode, the CLI.

The episode tests share one compiled batch (aux, one episode, 30 steps, default estimator config) and
are marked slow (about 1.5 min on an idle 2-core CPU, 3-4 min on a loaded one: compilation dominates).
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax.apps.cli import main
from texterity_jax.control.goals import GOALS, PLANT_NOMINAL, Category, GoalConfig, run_goals, select
from texterity_jax.control.loop import Episode, estimate_at_goal, goal_reached, next_command
from texterity_jax.control.plants import PlantNoise
from texterity_jax.estimation.estimator import Estimate, Goal, goal_twin
from texterity_jax.estimation.solver import SolveStatus, Status
from texterity_jax.friction.model import PRIOR, FrictionParams
from texterity_jax.geometry import Floor, compose, relative
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel, render_mask

STEPS = 30
SIMPLE = GoalConfig("aux", Category.RELATIVE_ORIENTATION, (0.0, -0.006, np.pi / 2 + 0.3), turn=np.deg2rad(-8))


def _episode(g_last, o_last, c_last) -> Episode:
    """A two-step episode whose last true state is given (the estimates do not matter here)."""
    z3, z2, z1 = jnp.zeros((2, 3)), jnp.zeros((2, 2)), jnp.ones(2, bool)
    zs = SolveStatus(*(jnp.zeros(2, t) for t in (jnp.int32, jnp.int32, jnp.int32, float, float, float, float)))
    g = z3.at[1].set(jnp.asarray(g_last, jnp.float32))
    o = z3.at[1].set(jnp.asarray(o_last, jnp.float32))
    c = z2.at[1].set(jnp.asarray(c_last, jnp.float32))
    return Episode(g, o, c, z1, z3, z3, z3, z3, z2, zs, zs)


def test_goal_reached_matches_a_hand_computation():
    floor = Floor()
    X_goal = np.array([0.002, -0.005, 1.6])
    goal = Goal.create(relative=X_goal, relative_mask=(1.0, 1.0, 1.0), orientation=1.75, contact=[0.003, 0.0])
    g = np.array([0.01, 0.02, 0.1])
    # the final object 1.2 / 1.1 mm (in the goal pose's frame) and 2 deg off the goal grasp
    off = np.array([0.0012, 0.0011, np.deg2rad(2.0)])
    c, s = np.cos(X_goal[2]), np.sin(X_goal[2])
    X = np.array([X_goal[0] + c * off[0] - s * off[1], X_goal[1] + s * off[0] + c * off[1], X_goal[2] + off[2]])
    o = np.asarray(compose(jnp.asarray(g, jnp.float32), jnp.asarray(X, jnp.float32)))
    contact = np.array([0.0045, 0.0])
    res = goal_reached(_episode(g, o, contact), goal, floor)
    np.testing.assert_allclose(float(res["relative_trn"]), np.hypot(0.0012, 0.0011), rtol=1e-3)
    np.testing.assert_allclose(float(res["relative_rot"]), np.deg2rad(2.0), rtol=1e-3)
    np.testing.assert_allclose(float(res["orientation"]), abs(g[2] + X[2] - 1.75), atol=1e-5)
    np.testing.assert_allclose(float(res["contact"]), 0.0015, atol=1e-6)
    assert bool(res["success"])  # 1.63 mm, 2 deg, 2.9 deg in W, 1.5 mm along the floor
    # 2.5 mm off along the floor: the contact test alone fails it
    assert not bool(goal_reached(_episode(g, o, [0.0055, 0.0]), goal, floor)["success"])
    # a relative goal on the angle only ignores the 1.6 mm offset, and 4 deg fails it
    angle_only = Goal.create(relative=X_goal, relative_mask=(0.0, 0.0, 1.0))
    res = goal_reached(_episode(g, o, contact), angle_only, floor)
    assert float(res["relative_trn"]) == 0.0 and bool(res["success"])
    o4 = np.asarray(compose(jnp.asarray(g, jnp.float32), jnp.asarray(X + [0, 0, np.deg2rad(2.0)], jnp.float32)))
    assert not bool(goal_reached(_episode(g, o4, contact), angle_only, floor)["success"])


def test_a_symmetric_objects_goal_is_reached_on_its_twin():
    """A C2-symmetric object (the pin's symmetries) at the goal grasp turned half a turn, with the world
    angle turned likewise, is the same configuration: reached with the symmetries, not without; the twin
    :func:`goal_twin` picks is the goal pose composed with the half turn."""
    floor = Floor()
    half = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi]], np.float32)
    X_goal = np.array([0.001, -0.006, 1.3])
    goal = Goal.create(relative=X_goal, relative_mask=(1.0, 1.0, 1.0), orientation=1.4)
    g = np.array([0.01, 0.02, 0.1], np.float32)
    X_twin = np.asarray(compose(jnp.asarray(X_goal, jnp.float32), jnp.asarray(half[1])))
    o = np.asarray(compose(jnp.asarray(g), jnp.asarray(X_twin + [0.0, 0.0, np.deg2rad(1.0)], jnp.float32)))
    ep = _episode(g, o, [0.0, 0.0])
    assert not bool(goal_reached(ep, goal, floor)["success"])
    res = goal_reached(ep, goal, floor, symmetries=half)
    assert bool(res["success"])
    np.testing.assert_allclose(float(res["relative_rot"]), np.deg2rad(1.0), atol=1e-5)
    twin = goal_twin(goal, jnp.asarray(half), jnp.asarray(g), jnp.asarray(o))
    np.testing.assert_allclose(np.asarray(twin.relative), X_twin, atol=1e-6)
    np.testing.assert_allclose(float(twin.orientation), 1.4 - np.pi, atol=1e-6)
    # near the goal as given, the identity twin is kept
    o_near = np.asarray(compose(jnp.asarray(g), jnp.asarray(X_goal, jnp.float32)))
    np.testing.assert_allclose(np.asarray(goal_twin(goal, jnp.asarray(half), g, o_near).relative), X_goal, atol=1e-6)


def test_the_controller_holds_once_the_estimate_is_at_the_goal():
    """Within half the tolerances by the estimate the command is the gripper's own pose (pushing on would
    slide the object past the goal); 1.2 mm off (over half of 2 mm) it moves again, by the clipped plan."""
    floor = Floor()
    X_goal = np.array([0.002, -0.02, 1.6], np.float32)
    goal = Goal.create(relative=X_goal, relative_mask=(1.0, 1.0, 1.0))
    g = jnp.array([0.01, 0.05, 0.1])
    plan = jnp.tile(g + jnp.array([0.0, -0.003, 0.02]), (10, 1))

    def estimate(X):
        o = compose(g, jnp.asarray(X, jnp.float32))
        zs = SolveStatus(*(jnp.zeros((), t) for t in (jnp.int32, jnp.int32, jnp.int32, float, float, float, float)))
        return Estimate(g, o, jnp.asarray(X), jnp.zeros(2), FrictionParams(1.0, 1.0), plan, zs, zs)

    near, far = estimate(X_goal + [0.0, 0.0009, 0.01]), estimate(X_goal + [0.0, 0.0012, 0.0])
    assert bool(estimate_at_goal(near, goal, floor, None)) and not bool(estimate_at_goal(far, goal, floor, None))
    g_cmd = jnp.array([0.011, 0.051, 0.1])  # the commanded pose the arm holds, a little off the estimate
    held = next_command(g_cmd, near, 1e-3, 0.035, estimate_at_goal(near, goal, floor, None))
    np.testing.assert_array_equal(np.asarray(held), np.asarray(g_cmd))
    moved = next_command(g_cmd, far, 1e-3, 0.035, estimate_at_goal(far, goal, floor, None))
    step = np.asarray(relative(g_cmd, moved))
    assert np.isclose(np.hypot(step[0], step[1]), 1e-3, rtol=1e-3)  # the 3 mm step clipped to 1 mm


def test_a_relative_pose_goal_turns_about_the_pad_centre_and_slides():
    """The object point at the pad centre at the start ends ``slide`` along the gripper's y axis, whatever
    the mesh origin: the Allen key's origin is 29 mm from its grasp point."""
    for gc in (gc for gc in GOALS if gc.category is Category.RELATIVE_POSE):
        obj = ObjectModel.builtin(gc.object)
        X0 = jnp.asarray(gc.start, jnp.float32)
        X = gc.goal(obj, Floor()).relative
        grasp_point = relative(X0, jnp.zeros(3))[:2]  # the pad centre in the object frame at the start
        np.testing.assert_allclose(
            np.asarray(compose(X, jnp.array([*grasp_point, 0.0]))[:2]), [0.0, gc.slide], atol=1e-6
        )
        np.testing.assert_allclose(float(X[2] - X0[2]), gc.turn, atol=1e-6)


def test_goal_set_covers_the_four_categories_and_every_object():
    assert len(GOALS) == 18
    assert {g.category for g in GOALS} == set(Category)
    assert {g.object for g in GOALS} == {"aux", "pin", "stud", "usb", "allen_key"}
    sensor, floor = SensorModel.create(), Floor()
    for gc in GOALS:  # every start grasp touches the pad and its goal is a different grasp
        obj = ObjectModel.builtin(gc.object)
        assert bool(render_mask(sensor, obj, jnp.asarray(gc.start, jnp.float32)).any()), gc.name
        goal = gc.goal(obj, floor)
        assert abs(float(goal.relative[2]) - gc.start[2]) > np.deg2rad(5), gc.name
    assert select("3") == (GOALS[3],)
    assert len(select("sliding_contact")) == 4
    with pytest.raises(ValueError, match="expected an index"):
        select("juggling")


@pytest.fixture(scope="module")
def exact_run():
    """Noise-free measurements and the plant's parameters equal to the estimator's prior (both the plants'
    centre, ``PLANT_NOMINAL``)."""
    obj, sensor, floor = ObjectModel.builtin("aux"), SensorModel.create(), Floor()
    prep = prepare(obj, sensor, floor, key=jax.random.PRNGKey(0))
    noise = PlantNoise(gripper=jnp.zeros(3), flip=0.0)
    run = run_goals(prep, PLANT_NOMINAL, [SIMPLE], 1, STEPS, jax.random.PRNGKey(1), noise=noise, spread=0.0)
    return obj, floor, run, jax.tree.map(lambda a: a[0], run.episodes)


@pytest.mark.slow
def test_exact_episode_reaches_its_goal_and_tracks_the_truth_below_the_cell_size(exact_run):
    obj, floor, run, ep = exact_run
    assert float(run.plants.ratio[0]) == pytest.approx(float(PLANT_NOMINAL.ratio))
    assert float(run.plants.mu[0]) == pytest.approx(float(PLANT_NOMINAL.mu))
    assert bool(goal_reached(ep, run.goals[0], floor)["success"])
    truth = np.asarray(relative(ep.gripper, ep.object))
    est = np.asarray(ep.estimate)
    trn = np.linalg.norm(est[:, :2] - truth[:, :2], axis=1)
    rot = np.abs(np.angle(np.exp(1j * (est[:, 2] - truth[:, 2]))))
    # after 10 steps well inside a 5 mm / 10 deg grid cell
    assert trn[10:].max() < 1.5e-3 and np.rad2deg(rot[10:]).max() < 2.0, (trn.max(), np.rad2deg(rot).max())


@pytest.mark.slow
def test_exact_episode_is_finite_and_reports_its_solves(exact_run):
    _, _, _, ep = exact_run
    for leaf in jax.tree.leaves(ep):
        assert np.all(np.isfinite(np.asarray(leaf)))
    log_std = np.asarray(ep.final_params_log_std)  # the prior's 0.5 at most: steps only add information
    assert log_std.shape == (2,) and np.all(log_std > 0.0) and np.all(log_std <= 0.5 * (1 + 1e-4))
    for status in (ep.status, ep.plan_status):
        codes = np.asarray(status.status)
        assert codes.shape == (STEPS,) and set(codes.tolist()) <= {int(s) for s in Status}
        assert not np.any(codes == Status.FAILED)
        iterations = np.asarray(status.iterations)
        assert iterations.max() >= 1 and np.all(np.asarray(status.accepted) <= iterations)
        assert np.all(codes[iterations == 0] == Status.CONVERGED)  # a solve started at its optimum stops there
        assert np.all(np.asarray(status.final_cost) <= np.asarray(status.initial_cost) * (1 + 1e-4))


@pytest.mark.slow
def test_control_command_writes_figures_and_summary(tmp_path, exact_run, capsys):
    out = tmp_path / "ctl"
    assert main(["control", "--object", "aux", "--goal", "0", "--steps", str(STEPS), "--out", str(out)]) == 0
    for name in ("silhouettes.png", "errors.png"):
        assert (out / name).stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["object"] == "aux" and summary["category"] == "relative_orientation"
    assert summary["steps"] == STEPS and summary["finite"]
    # the estimator starts from the library's prior; the plant is drawn within 30 % of the plants' centre
    assert summary["prior"] == {"ratio": pytest.approx(float(PRIOR.ratio)), "mu": pytest.approx(float(PRIOR.mu))}
    for key in ("ratio", "mu"):
        assert 0.7 - 1e-6 <= summary["plant"][key] / float(getattr(PLANT_NOMINAL, key)) <= 1.3 + 1e-6
    cont = summary["errors"]["continuous"]["normalized_error"]
    assert 0.0 < cont < summary["errors"]["single_shot"]["normalized_error"]
    assert summary["final_relative_rot_deg"] < 30.0
    capsys.readouterr()
    assert main(["control", "--object", "aux", "--goal", "juggling", "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith("texterity control: error: --goal: goal 'juggling'")
