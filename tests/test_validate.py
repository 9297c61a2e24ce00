"""MJX validation: ``texterity simulate`` (MJX default) and ``texterity validate``, closed-loop MJX episodes,
the simulated insertion and a never-seen user mesh through simulate + estimate.

Compilation dominates on a 2-core CPU (MJX step ~30 s, the estimator's step 1.5-3 min per object grid), so
the tests that run the estimator are ``slow``; the closed-loop ones share one object (aux) and one chunk
size, so that run in one session the second reuses the first's compilations.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

pytest.importorskip("mujoco.mjx")

from texterity_jax import logs  # noqa: E402
from texterity_jax.apps.cli import main  # noqa: E402
from texterity_jax.control.loop import goal_reached, run_episodes  # noqa: E402
from texterity_jax.control.plants import PlantNoise  # noqa: E402
from texterity_jax.estimation.estimator import EstimatorController  # noqa: E402
from texterity_jax.friction.model import PRIOR  # noqa: E402
from texterity_jax.geometry import Floor, compose, relative  # noqa: E402
from texterity_jax.objects import ObjectModel  # noqa: E402
from texterity_jax.perception.frontend import TactileFrontend  # noqa: E402
from texterity_jax.perception.prepare import prepare  # noqa: E402
from texterity_jax.sensing.sensor import SensorModel  # noqa: E402
from texterity_jax.sim.plant import MjxPlant  # noqa: E402
from texterity_jax.sim.scene import SceneParams, build_scene  # noqa: E402
from texterity_jax.sim.tasks import (  # noqa: E402
    EpisodeParams,
    InsertionTask,
    Randomization,
    insertion_errors,
    insertion_success,
    randomized_model,
    regrasp_tasks,
)

DEG = np.pi / 180
KEYS = ("normalized_error", "translation_error_mm", "rotation_error_deg")
STAGES = {"single_shot", "discrete", "continuous"}


def test_insertion_errors_and_success_criteria():
    """Exact estimate: no error. An estimate off along the object's axis (centroid -> tip) costs no lateral
    error, one off across it costs exactly the offset, and a turn shows up as the angle error."""
    obj = ObjectModel.builtin("stud")
    X = jnp.array([0.0, -0.006, 90 * DEG])
    g = jnp.array([0.01, 0.03, 0.0])
    lateral, angle = insertion_errors(X[None], X[None], g[None], obj, Floor())
    assert float(lateral[0]) < 1e-7 and float(angle[0]) < 1e-6
    o = compose(g, X)
    tip = obj.lowest_point(o, Floor())[1]
    tip_obj = np.asarray(compose(relative(o, jnp.zeros(3)), jnp.concatenate([tip, jnp.zeros(1)])))[:2]
    axis = tip_obj - np.asarray(jnp.mean(obj.silhouette, axis=0))
    axis /= np.linalg.norm(axis)
    across = np.array([-axis[1], axis[0]])
    for shift, want in ((axis * 2e-3, 0.0), (across * 3e-4, 3e-4)):
        X_hat = compose(X, jnp.array([*shift, 0.0], jnp.float32))  # estimate moved in its own object frame
        lateral, angle = insertion_errors(X_hat[None], X[None], g[None], obj, Floor())
        assert float(lateral[0]) == pytest.approx(want, abs=2e-6)
        assert float(angle[0]) < 1e-6
    X_hat = X.at[2].add(2 * DEG)
    _, angle = insertion_errors(X_hat[None], X[None], g[None], obj, Floor())
    assert float(angle[0]) == pytest.approx(2 * DEG, abs=1e-5)
    task = InsertionTask(depth=0.01, clearances=(1e-3, 5e-4))
    ok = insertion_success(jnp.array([4e-4, 4e-4, 1e-4]), jnp.array([1 * DEG, 4 * DEG, 6 * DEG]), task)
    # 1 mm: lateral <= 0.5 mm, angle <= atan(0.1) = 5.7 deg; 0.5 mm: 0.25 mm and 2.9 deg
    assert ok[1e-3].tolist() == [True, True, False]
    assert ok[5e-4].tolist() == [False, False, False]
    assert math.degrees(math.atan(0.05)) == pytest.approx(2.862, abs=1e-3)


def test_randomization_reaches_the_mjx_model():
    obj = ObjectModel.builtin("pin")
    scene = build_scene(obj, SceneParams(F_max=4.0, M_max=0.01, mu=0.6))
    p = Randomization().sample(jax.random.PRNGKey(0), 64, scene.params)
    assert np.all((p.floor_mu >= 0.5) & (p.floor_mu <= 1.0))
    assert np.all((p.F_max >= 0.7 * 4.0) & (p.F_max <= 1.3 * 4.0))
    assert np.all(np.abs(p.floor_offset) <= 5e-4) and p.gripper_noise.shape == (64, 3)
    assert float(np.std(np.asarray(p.F_max / p.M_max))) > 10.0  # the limit-surface ratio varies
    one = jax.tree.map(lambda a: a[3], p)
    floor = scene.mj_model.geom("floor").id
    m = randomized_model(scene.model, floor, jnp.float32(0.002), one)
    np.testing.assert_allclose(m.geom_friction[:, 0], float(one.floor_mu))
    np.testing.assert_allclose(m.dof_frictionloss, [0, 0, 0, float(one.M_max), float(one.F_max), float(one.F_max)])
    assert float(m.geom_pos[floor, 2]) == pytest.approx(0.002 + float(one.floor_offset))
    nominal = EpisodeParams.nominal(scene.params)
    assert float(nominal.F_max) == 4.0 and float(nominal.floor_offset) == 0.0


@pytest.mark.slow  # compiles MJX: the default run's slowest test
def test_simulate_defaults_to_mjx(tmp_path, capsys):
    out = tmp_path / "mjx"
    assert main(["simulate", "--object", "pin", "--episodes", "2", "--steps", "8", "--out", str(out)]) == 0
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == ["episode_0000.npz", "episode_0001.npz"]
    for f in files:
        log = logs.load(f)
        assert log.info["generator"] == "mjx" and log.object == {"name": "pin"}
        assert log.num_steps == 8 and log.rgb.shape[0] == 8
        assert np.isfinite(log.object_poses).all() and np.isfinite(log.contacts).all()
        assert np.mean(log.info["in_contact"]) > 0.8
        assert log.masks.any(axis=(1, 2)).mean() > 0.8  # the object is in the pad
        np.testing.assert_allclose(log.timestamps, np.arange(8) * SceneParams().control_dt)
    assert not list(out.glob(".*"))  # atomic writes leave no temp files
    capsys.readouterr()
    assert main(["simulate", "--object", "pin", "--episodes", "1", "--steps", "2", "--out", str(out)]) == 2
    assert capsys.readouterr().err == "texterity simulate: error: --episodes must be >= 1 and --steps >= 3, got 1, 2\n"


@pytest.fixture
def key_mesh(tmp_path):
    """A chamfered key-like bar the library has never seen: 34 x 7 mm, 4 mm thick, a 45 deg chamfered tip and
    a 10 mm wide head, as the convex hull of its outline (millimetres)."""
    outline = np.array([[-17, -5], [-9, -5], [-9, -3.5], [14, -3.5], [17, -0.5], [17, 0.5], [14, 3.5], [-9, 3.5],
                        [-9, 5], [-17, 5]], float)  # fmt: skip
    pts = np.concatenate([np.c_[outline, np.full(len(outline), -2.0)], np.c_[outline, np.full(len(outline), 2.0)]])
    path = tmp_path / "key.stl"
    trimesh.convex.convex_hull(pts).export(path)
    return path


@pytest.mark.slow
def test_user_mesh_simulate_then_estimate(key_mesh, tmp_path):
    logs_dir = tmp_path / "logs"
    args = ["simulate", "--object", str(key_mesh), "--scale", "1e-3", "--episodes", "2", "--steps", "12"]
    assert main([*args, "--out", str(logs_dir)]) == 0
    files = sorted(str(p) for p in logs_dir.glob("*.npz"))
    assert len(files) == 2
    assert logs.load(files[0]).object == {"mesh": str(key_mesh.resolve()), "scale": 1e-3}
    out = tmp_path / "est.json"
    assert main(["estimate", *files, "--stage", "discrete", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert [e["object"] for e in payload["logs"]] == ["key", "key"]
    half_length_mm = 0.5e3 * float(ObjectModel.from_mesh(key_mesh, scale=1e-3).l_obj)  # 17.3 mm
    for entry in payload["logs"]:
        assert len(entry["discrete"]) == 12 and np.isfinite(entry["discrete"]).all()
        for stage in ("single_shot", "discrete"):
            err = entry["errors"][stage]
            # sane: a position error within the pad's reach (the key is nearly C2-symmetric along its shaft,
            # so 12 steps may leave the filter on the flipped twin), and the three errors of one estimate
            # (normalized = rotation [rad] + translation / (l_obj / 2), each a mean over the steps)
            assert np.isfinite(err["rotation_error_deg"]) and err["translation_error_mm"] < 40
            want = np.deg2rad(err["rotation_error_deg"]) + err["translation_error_mm"] / half_length_mm
            assert err["normalized_error"] == pytest.approx(want, rel=1e-4)
    assert payload["summary"]["discrete"]["normalized_error"] == pytest.approx(
        np.mean([e["errors"]["discrete"]["normalized_error"] for e in payload["logs"]])
    )


@pytest.fixture(scope="module")
def validated(tmp_path_factory):
    out = tmp_path_factory.mktemp("validate")
    args = ["validate", "--object", "aux", "--episodes", "1", "--steps", "10", "--closed-loop-steps", "30"]
    assert main([*args, "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_validate_writes_summary_and_plots(validated):
    summary = json.loads((validated / "summary.json").read_text())
    for key in ("object", "episodes", *KEYS, "goal_success_rate", "insertion_success"):
        assert key in summary
    assert summary["object"] == "aux" and summary["episodes"] == 1
    for key in KEYS:
        assert set(summary[key]) == STAGES
        assert all(np.isfinite(v) and v > 0 for v in summary[key].values())
    l_obj_mm = 1e3 * float(ObjectModel.builtin("aux").l_obj)
    for stage in STAGES:  # sane: position within the object's length; the three errors of one estimate agree
        assert summary["translation_error_mm"][stage] < l_obj_mm
        want = np.deg2rad(summary["rotation_error_deg"][stage]) + summary["translation_error_mm"][stage] / (
            0.5 * l_obj_mm
        )
        assert summary["normalized_error"][stage] == pytest.approx(want, rel=1e-4)
    rows = summary["closed_loop_rows"]
    assert len(rows) == 1 and rows[0]["finite"] and rows[0]["in_contact_share"] > 0
    # the rates are those of the one episode's flags; the tighter hole is never the easier
    assert summary["goal_success_rate"] == float(rows[0]["goal_reached"])
    assert summary["insertion_success"] == {k: float(v) for k, v in rows[0]["inserted"].items()}
    assert set(summary["insertion_success"]) == {"1mm", "0.5mm"}
    assert rows[0]["inserted"]["0.5mm"] <= rows[0]["inserted"]["1mm"]
    assert 7 <= rows[0]["initial_relative_rot_deg"] <= 16  # the regrasp goal turns by 8-15 deg
    for name in ("silhouettes.png", "errors.png", "closed_loop_silhouettes.png", "closed_loop_errors.png"):
        assert (validated / name).stat().st_size > 5000
    assert len(list((validated / "logs").glob("episode_*.npz"))) == 1


@pytest.mark.slow
def test_closed_loop_mjx_episode_moves_toward_the_goal():
    """A regrasp goal (turn in the grasp by 8-15 deg) on the nominal MJX plant (``sim.plant.MjxPlant`` in
    ``control.loop.run_episodes``): after 30 steps the true relative angle has closed at least half the gap
    to the goal, the object stays pressed on the floor on most steps (all of the first five), and every
    estimate is finite. Measured: 11.8 -> 0.4 deg, on the
    floor on 29 of 30 steps; with F_cm's sigma at 0.2 mm and the whole window estimated, as before, 11.8 ->
    11.6 deg and 3 of 30."""
    obj, sensor = ObjectModel.builtin("aux"), SensorModel.create()
    scene = build_scene(obj)
    prep = prepare(obj, sensor, scene.params.floor, key=jax.random.PRNGKey(0))
    goals, g0s, X0s = regrasp_tasks(obj, sensor, jax.random.PRNGKey(5), 1, np.asarray(prep.grid.poses))
    params = jax.tree.map(lambda a: a[None], EpisodeParams.nominal(scene.params, PlantNoise()))
    ctrl = EstimatorController.create(obj.hull, prep.floor, PRIOR, symmetries=obj.symmetries)
    # the front-end without an imprint (no registration, no mode check), as measured; ``texterity validate``
    # (``test_validate_writes_summary_and_plots``) runs the full one
    frontend = TactileFrontend.create(prep.discrete, obj.symmetries, prep.single_shot)
    plant = MjxPlant.create(scene, obj, sensor)
    keys = jax.random.split(jax.random.PRNGKey(6), 1)
    sim = run_episodes(plant, frontend, ctrl, goals, params, g0s, X0s, 30, keys, batch_size=1)
    ep, goal = jax.tree.map(lambda a: a[0], (sim, goals))
    X = np.asarray(relative(ep.gripper, ep.object))
    start = abs(float(X[0, 2] - goal.relative[2]))
    end = float(goal_reached(ep, goal, prep.floor)["relative_rot"])
    assert start > 7 * DEG
    assert end < 0.5 * start
    assert np.asarray(ep.in_contact)[:5].all()
    assert np.mean(np.asarray(ep.in_contact)) >= 0.8
    assert np.isfinite(np.asarray(ep.estimate)).all()
