"""MuJoCo / MJX scene and rollouts: frame mapping, physics sanity, batching, user meshes, logs.

MJX compiles for 10-30 s per scene structure on a 2-core CPU, so the default run compiles three rollouts
(a batched and an unbatched one of the pin scene, one of a user mesh) and reuses them across tests.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

mujoco = pytest.importorskip("mujoco")  # the optional [sim] extra: mujoco and mujoco-mjx
pytest.importorskip("mujoco.mjx")

from texterity_jax import logs  # noqa: E402
from texterity_jax.geometry import Floor, compose, relative, transform_points  # noqa: E402
from texterity_jax.objects import ASSETS_DIR, BUILTIN_OBJECTS, ObjectModel  # noqa: E402
from texterity_jax.sensing.sensor import SensorModel  # noqa: E402
from texterity_jax.sim.rollout import rollout, rollout_log, rollout_mujoco, validation_trajectories  # noqa: E402
from texterity_jax.sim.scene import SceneParams, build_scene, qpos_from_poses, relative_from_qpos  # noqa: E402

STEPS = 40
DEG = np.pi / 180


@pytest.fixture(scope="module")
def pin():
    return ObjectModel.builtin("pin")


@pytest.fixture(scope="module")
def pin_scene(pin):
    return build_scene(pin)


@pytest.fixture(scope="module")
def pin_case(pin, pin_scene):
    """Two pressed pivots of the pin: a pure sideways push (no gripper turn) and a push with a gripper turn,
    as ``(X0 (2, 3), gripper (2, T, 3), batched Rollout)``."""
    X0 = jnp.array([[0.003, -0.008, -60 * DEG], [-0.002, -0.006, 50 * DEG]])
    key = jax.random.PRNGKey(3)
    push = validation_trajectories(
        pin, X0[:1], STEPS, key, pin_scene.params.floor, press=(8e-4, 8e-4), pivot=(20 * DEG, 20 * DEG), slip=(1.0, 1.0)
    )
    turn = validation_trajectories(
        pin, X0[1:], STEPS, key, pin_scene.params.floor, press=(6e-4, 6e-4), pivot=(15 * DEG, 15 * DEG), slip=(0.5, 0.5)
    )
    gripper = jnp.concatenate([push, turn])
    return X0, gripper, rollout(pin_scene, gripper, X0)


def test_scene_params_are_validated():
    with pytest.raises(ValueError, match="F_max"):
        SceneParams(F_max=0.0)
    with pytest.raises(ValueError, match="substeps"):
        SceneParams(substeps=0)
    with pytest.raises(ValueError, match="contact_timeconst"):
        SceneParams(timestep=0.01, contact_timeconst=0.01)
    assert SceneParams().control_dt == pytest.approx(0.02)


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_scene_of_every_builtin_object(name):
    obj = ObjectModel.builtin(name)
    params = SceneParams(mass=0.03, F_max=4.0, M_max=0.01, mu=0.6)
    scene = build_scene(obj, params)
    m = scene.mj_model
    assert (m.nq, m.nv) == (6, 6)
    assert m.body("object").mass[0] == pytest.approx(0.03, rel=1e-6)
    on_object = m.geom_bodyid == m.body("object").id
    colliding = on_object & (m.geom_contype == 1)
    assert colliding.sum() == len(obj.hull)  # one contact sphere per silhouette-hull vertex
    assert np.all(m.geom_type[colliding] == mujoco.mjtGeom.mjGEOM_SPHERE)
    np.testing.assert_allclose(m.geom_pos[colliding][:, :2], obj.hull, atol=1e-7)
    assert (on_object & ~colliding).sum() == len(list((ASSETS_DIR / f"{name}_parts").glob("part_*.stl")))
    assert np.allclose(m.geom_friction[colliding, 0], 0.6)
    assert m.dof_frictionloss.tolist() == pytest.approx([0, 0, 0, 0.01, 4.0, 4.0])
    assert scene.object_ref == {"name": name}


def test_frame_mapping_matches_mujoco_kinematics(pin_scene):
    """qpos from (g, X) puts MuJoCo's object body at o = g X in the x-z plane, its grasp normal along -Y."""
    m = pin_scene.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(5):
        g = rng.uniform([-0.05, 0.0, -np.pi], [0.05, 0.1, np.pi])
        X = rng.uniform([-0.01, -0.01, -np.pi], [0.01, 0.01, np.pi])
        d.qpos[:] = np.asarray(qpos_from_poses(jnp.asarray(g), jnp.asarray(X)), np.float64)
        mujoco.mj_kinematics(m, d)
        pos, mat = d.body("object").xpos, d.body("object").xmat.reshape(3, 3)
        o = np.asarray(compose(jnp.asarray(g, jnp.float32), jnp.asarray(X, jnp.float32)))
        np.testing.assert_allclose(pos[[0, 2]], o[:2], atol=1e-6)
        assert pos[1] == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(np.arctan2(mat[2, 0], mat[0, 0]), o[2], atol=1e-5)
        np.testing.assert_allclose(mat[:, 2], [0.0, -1.0, 0.0], atol=1e-12)  # object z (to the sensor) = -Y
        np.testing.assert_allclose(relative_from_qpos(jnp.asarray(d.qpos)), X, atol=1e-6)


def test_validation_trajectories_pivot_about_the_initial_contact(pin):
    """With no in-grasp rotation the nominal motion is a rigid turn about the first contact point, pressed
    straight down: that material point keeps its x while it sinks to twice the press depth."""
    X0 = jnp.array([[0.003, -0.008, -60 * DEG], [0.0, -0.005, 40 * DEG], [0.001, -0.004, -30 * DEG]])
    press = 7e-4
    g = validation_trajectories(
        pin, X0, 30, jax.random.PRNGKey(0), press=(press, press), pivot=(10 * DEG, 25 * DEG), slip=(0.0, 0.0)
    )
    assert g.shape == (3, 30, 3)
    for b in range(3):
        o = compose(g[b], X0[b])
        d0, c0 = pin.lowest_point(o[0], Floor())
        assert abs(float(d0)) < 1e-6  # starts resting on the floor
        q = transform_points(relative(o[0], jnp.zeros(3)), c0[None])  # c0 in the object frame
        p = np.asarray(transform_points(o[:, None], q[None]))[:, 0]
        np.testing.assert_allclose(p[:, 0], float(c0[0]), atol=2e-6)
        sink = float(c0[1]) - p[:, 1]
        assert np.all(np.diff(sink) >= -1e-7) and sink[-1] == pytest.approx(2 * press, abs=2e-6)
        # the rest of the object stays above the floor (the pivot is clipped): c0 stays the lowest point
        np.testing.assert_allclose(np.asarray(pin.floor_distance(o, Floor())), -sink, atol=2e-6)
        turn = abs(float(g[b, -1, 2] - g[b, 0, 2]))
        assert 2 * DEG < turn <= 25 * DEG + 1e-6


def test_pressed_push_pivots_about_the_floor_contact(pin_case):
    """A sideways push of the pressed pin (the gripper does not turn): the object turns about a nearly fixed
    floor contact, so it turns in the grasp by as much as in W, while the gripper travels centimetres."""
    _, gripper, r = pin_case
    c, o, X = np.asarray(r.contact[0]), np.asarray(r.object[0]), np.asarray(r.relative[0])
    assert np.all(np.asarray(r.in_contact[0]))
    travel = np.linalg.norm(gripper[0, -1, :2] - gripper[0, 0, :2])
    assert travel > 5e-3
    assert np.linalg.norm(c - c[0], axis=1).max() < 0.1 * travel
    assert abs(o[-1, 2] - o[0, 2]) > 10 * DEG
    assert abs(X[-1, 2] - X[0, 2]) > 10 * DEG
    # the press: the floor pushes with about the grasp's force limit, and the object slid in the grasp
    force = np.asarray(r.normal_force[0, STEPS // 4 :])
    assert np.all(force > 0.5) and np.all(force < 3 * SceneParams().F_max)
    assert np.linalg.norm(X[STEPS // 4, :2] - X[0, :2]) > 2e-4


def test_rollouts_are_finite_above_the_floor_and_follow_the_command(pin, pin_case):
    _, gripper, r = pin_case
    for a in r:
        assert np.all(np.isfinite(np.asarray(a, np.float64)))
    assert r.object.shape == r.relative.shape == r.gripper.shape == (2, STEPS, 3)
    assert r.contact.shape == (2, STEPS, 2) and r.in_contact.shape == r.normal_force.shape == (2, STEPS)
    np.testing.assert_allclose(r.gripper, gripper, atol=1e-6)
    np.testing.assert_allclose(compose(r.gripper, r.relative), r.object, atol=1e-6)
    depth = -np.asarray(pin.floor_distance(r.object, Floor()))
    assert depth.max() < 3e-4  # soft contact: a fraction of a millimetre at most
    assert np.all(np.asarray(r.in_contact).mean(axis=1) > 0.9)


def test_batched_rollout_equals_unbatched(pin_scene, pin_case):
    """vmap changes XLA's float32 round-off, which stick-slip amplifies a little: equal to far below anything
    physical (0.05 mm, 0.1 deg), while swapping the two trajectories would be off by centimetres. The
    instantaneous floor force of a stiff soft contact moves with micrometres of penetration, by up to 1.1 N at
    the stick-slip switch near the end of one trajectory (from the written-out SE(2) commands' round-off): it
    is compared within 0.3 N on 85 % of the steps, and its impulse (the mean over the rollout) within 2 %."""
    X0, gripper, batch = pin_case
    for b in range(2):
        one = rollout(pin_scene, gripper[b], X0[b])
        for field in ("gripper", "object", "relative"):
            a, ref = np.asarray(getattr(one, field)), np.asarray(getattr(batch, field)[b])
            np.testing.assert_allclose(a[:, :2], ref[:, :2], atol=5e-5, err_msg=field)
            np.testing.assert_allclose(a[:, 2], ref[:, 2], atol=2e-3, err_msg=field)
        np.testing.assert_allclose(one.contact, batch.contact[b], atol=5e-5)
        np.testing.assert_array_equal(one.in_contact, batch.in_contact[b])
        force, force_ref = np.asarray(one.normal_force), np.asarray(batch.normal_force[b])
        assert np.mean(np.abs(force - force_ref) <= 0.3) >= 0.85
        np.testing.assert_allclose(np.mean(force), np.mean(force_ref), rtol=0.02)


def test_mjx_matches_classic_mujoco_and_stays_planar(pin_scene, pin_case):
    """Classic MuJoCo on the same model (float64, one contact per part) tells the same story, and its 3-D
    object pose never leaves the grasp plane."""
    X0, gripper, r = pin_case
    ref = rollout_mujoco(pin_scene, np.asarray(gripper[0]), np.asarray(X0[0]))
    np.testing.assert_allclose(ref.relative[:, :2], r.relative[0, :, :2], atol=3e-4)
    np.testing.assert_allclose(ref.relative[:, 2], r.relative[0, :, 2], atol=2 * DEG)
    np.testing.assert_allclose(ref.contact, r.contact[0], atol=5e-4)
    assert ref.in_contact.all()
    m = pin_scene.mj_model
    d = mujoco.MjData(m)
    g = np.asarray(gripper[0], np.float64)
    d.qpos[:] = np.asarray(qpos_from_poses(gripper[0, 0], X0[0]), np.float64)
    for t in range(1, STEPS):
        for _ in range(pin_scene.params.substeps):
            d.qvel[:3] = (g[t] - g[t - 1]) / pin_scene.params.control_dt
            mujoco.mj_step(m, d)
        mat = d.body("object").xmat.reshape(3, 3)
        assert abs(d.body("object").xpos[1]) < 1e-12
        np.testing.assert_allclose(mat[:, 2], [0.0, -1.0, 0.0], atol=1e-9)


@pytest.fixture
def box_mesh(tmp_path):
    path = tmp_path / "bar.stl"
    trimesh.creation.box(extents=(30.0, 8.0, 6.0)).export(path)  # millimetres
    return path


def test_user_mesh_simulates_and_logs(box_mesh, tmp_path):
    obj = ObjectModel.from_mesh(box_mesh, scale=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a watertight user mesh needs no approximation
        scene = build_scene(obj)
    assert scene.object_ref == {"mesh": str(box_mesh), "scale": 1e-3}
    # the box's inertia (kg m^2): m / 12 (b^2 + c^2) about each axis
    e = np.array([30.0, 8.0, 6.0]) * 1e-3
    box = 0.02 / 12 * np.array([e[1] ** 2 + e[2] ** 2, e[0] ** 2 + e[2] ** 2, e[0] ** 2 + e[1] ** 2])
    np.testing.assert_allclose(np.sort(scene.mj_model.body("object").inertia), np.sort(box), rtol=1e-5)
    X0 = jnp.array([0.002, -0.005, -50 * DEG])
    gripper = validation_trajectories(obj, X0[None], 25, jax.random.PRNGKey(1), scene.params.floor)[0]
    r = rollout(scene, gripper, X0)
    assert all(np.all(np.isfinite(np.asarray(a, np.float64))) for a in r)
    assert np.asarray(r.in_contact).all()
    assert -float(np.min(obj.floor_distance(r.object, Floor()))) < 3e-4
    assert abs(float(r.relative[-1, 2] - r.relative[0, 2])) > 2 * DEG  # it turned in the grasp
    sensor = SensorModel.create(shape=(18, 24))
    log = rollout_log(scene, r, obj, sensor, jax.random.PRNGKey(2))
    back = logs.load(logs.save(log, tmp_path / "episode.npz"))
    np.testing.assert_allclose(back.timestamps, np.arange(25) * scene.params.control_dt)
    np.testing.assert_allclose(back.object_poses, np.asarray(r.object), atol=1e-7)
    np.testing.assert_allclose(back.contacts, np.asarray(r.contact), atol=1e-7)
    assert back.object == {"mesh": str(box_mesh), "scale": 1e-3}
    assert back.info["generator"] == "mjx" and back.info["in_contact"] == [True] * 25
    assert back.sensor_model().shape == (18, 24)
    assert back.masks.shape == (25, 18, 24) and back.masks.any(axis=(1, 2)).mean() > 0.8
    assert back.object_model().l_obj == pytest.approx(float(obj.l_obj))


def test_in_memory_and_open_meshes(box_mesh):
    tm = trimesh.load(box_mesh)
    obj = ObjectModel.from_mesh(tm, scale=1e-3, name="bar")
    with pytest.raises(ValueError, match="mesh="):
        build_scene(obj)
    scene = build_scene(obj, mesh=tm.copy().apply_scale(1e-3))
    assert scene.mj_model.ngeom == 3 + len(obj.hull)  # floor, pad, one visual hull, the contact spheres
    assert scene.object_ref == {"mesh": "bar", "scale": 1e-3}
    opened = tm.copy()
    opened.update_faces(np.arange(len(opened.faces)) != 0)
    with pytest.warns(UserWarning, match="open"):
        open_obj = ObjectModel.from_mesh(opened, scale=1e-3, name="lid", allow_open=True)
    with pytest.warns(UserWarning, match="convex hull"):
        build_scene(open_obj, mesh=opened.copy().apply_scale(1e-3))


@pytest.mark.slow
@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_random_validation_rollouts_of_every_builtin_object(name):
    obj = ObjectModel.builtin(name)
    scene = build_scene(obj)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(7), 3)
    B = 4
    angle = jax.random.uniform(k1, (B,), minval=20 * DEG, maxval=80 * DEG) * jnp.array([1.0, -1.0, 1.0, -1.0])
    xy = jax.random.uniform(k2, (B, 2), minval=jnp.array([-0.004, -0.008]), maxval=jnp.array([0.004, -0.002]))
    X0 = jnp.concatenate([xy, angle[:, None]], axis=1)
    r = rollout(scene, validation_trajectories(obj, X0, 60, k3, scene.params.floor), X0)
    assert all(np.all(np.isfinite(np.asarray(a, np.float64))) for a in r)
    assert np.asarray(r.in_contact).mean() > 0.95
    assert -float(np.min(obj.floor_distance(r.object, Floor()))) < 3e-4
    speed = np.abs(np.diff(np.asarray(r.relative), axis=1)).max() / scene.params.control_dt
    assert speed < 1.0  # m/s or rad/s in the grasp: no blow-up
