"""Tests of the limit-surface friction model: physics on random inputs against a NumPy 3x3 reference,
finite-difference gradients, rollouts, contact switching, parameter fitting and input validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import HULL
from hypothesis import example, given, settings
from hypothesis import strategies as st

from texterity_jax import friction as fr
from texterity_jax.estimation import factors
from texterity_jax.geometry import Floor, lowest_point, relative, to_se2, transform_points

LOADED = (fr.Mode.STICK, fr.Mode.SLIDE_POS, fr.Mode.SLIDE_NEG)


def _rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _apply(pose, point):
    """Map a point from a frame into W by the pose ``[x, y, theta]`` (NumPy float64)."""
    return _rot(pose[2]) @ point + pose[:2]


def _apply_inverse(pose, point):
    return _rot(pose[2]).T @ (point - pose[:2])


def _relative(g, o):
    """``g^-1 o`` as ``[x, y, theta]``."""
    return np.array([*_apply_inverse(g, o[:2]), o[2] - g[2]])


def _frame(floor_angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Floor normal and tangent, as geometry.Floor defines them."""
    return np.array([np.cos(floor_angle), np.sin(floor_angle)]), np.array([np.sin(floor_angle), -np.cos(floor_angle)])


def assert_pose_close(actual, desired, atol):
    """Poses ``[x, y, theta]`` equal up to ``atol``, angles compared modulo 2 pi."""
    diff = np.asarray(actual) - np.asarray(desired)
    diff[..., 2] = np.angle(np.exp(1j * diff[..., 2]))
    np.testing.assert_allclose(diff, 0.0, atol=atol)


def make_config(theta_x, weights, tilt, step_dir, step_len, step_rot, floor_angle, floor_height, x0):
    """A grasp whose lowest hull vertex touches the floor and one gripper step, all float64 NumPy.

    The gripper is tilted by ``tilt`` from the floor, the object turned by ``theta_x`` in the grasp, the
    pad centre at the convex combination ``weights`` of the hull; the step moves the gripper by
    ``step_len`` in direction ``step_dir`` of the floor frame (0 = along t, pi/2 = along n) and turns it
    by ``step_rot``.
    """
    n, t = _frame(floor_angle)
    theta_g = floor_angle - np.pi / 2 + tilt
    theta_o = theta_g + theta_x
    pts = HULL @ _rot(theta_o).T
    low = pts[np.argmin(pts @ n)]
    origin = x0 * t + floor_height * n - low
    o_prev = np.array([*origin, theta_o])
    c_prev = low + origin
    w = np.asarray(weights) / np.sum(weights)
    pad = _rot(theta_o) @ (w @ HULL) + origin
    g_prev = np.array([*pad, theta_g])
    move = step_len * (np.cos(step_dir) * t + np.sin(step_dir) * n)
    g_next = np.array([*(pad + move), theta_g + step_rot])
    return g_prev, o_prev, c_prev, g_next


def reference(g_prev, o_prev, c_prev, g_next, ratio, mu, floor_angle, floor_height):
    """Every mode's solution from the 3x3 linear systems of the module doc, built column by column (float64).

    Returns ``{mode: (consistent, o_next, force_dir)}`` for STICK, SLIDE_POS, SLIDE_NEG, SEPARATE.
    """
    n, t = _frame(floor_angle)
    r0, r1 = _rot(g_prev[2]), _rot(g_next[2])
    v_rigid = r1 @ r0.T @ (c_prev - g_prev[:2]) + g_next[:2] - c_prev
    omega_grip = np.angle(np.exp(1j * (g_next[2] - g_prev[2])))
    gap = n @ c_prev - floor_height
    q = r0.T @ (c_prev - g_prev[:2])  # l_gc in the gripper frame

    def slip(force):
        """Limit surface: slip [omega, vx, vy] (gripper frame) ~ [r^2 M, Fx, Fy], M = (l_gc x F)_z."""
        f = r0.T @ force
        return np.array([ratio**2 * (q[0] * f[1] - q[1] * f[0]), f[0], f[1]])

    def contact_velocity(xi):
        """W velocity of the object's point at c_prev under the gripper-frame slip twist xi."""
        return r0 @ (xi[1:] + xi[0] * np.array([-q[1], q[0]]))

    def solve(equations):
        """equations(x) is affine in x (3,); returns its root."""
        b = equations(np.zeros(3))
        a = np.stack([equations(e) - b for e in np.eye(3)], axis=1)
        return np.linalg.solve(a, -b)

    def moved(omega, disp):
        pos = c_prev + _rot(omega) @ (o_prev[:2] - c_prev) + disp
        return np.array([*pos, o_prev[2] + omega])

    tol = 1e-9 * (np.abs(v_rigid).sum() + abs(gap) + 1e-12)
    out = {}

    # stick: x = (omega, kappa, kappa beta), contact displacement -gap n
    def stick_eq(x):
        xi = slip(x[1] * n + x[2] * t)
        return np.array([x[0] - xi[0] - omega_grip, *(v_rigid + contact_velocity(xi) + gap * n)])

    x = solve(stick_eq)
    force = x[1] * n + x[2] * t
    ok = x[1] >= -tol and abs(x[2]) <= mu * x[1] + tol
    out[fr.Mode.STICK] = (ok, moved(x[0], -gap * n), force / max(np.linalg.norm(force), 1e-300))
    for mode, sigma in ((fr.Mode.SLIDE_NEG, 1.0), (fr.Mode.SLIDE_POS, -1.0)):
        edge = n + sigma * mu * t

        def slide_eq(x, edge=edge):  # x = (omega, s, kappa)
            xi = slip(x[2] * edge)
            return np.array([x[0] - xi[0] - omega_grip, *(v_rigid + contact_velocity(xi) - x[1] * t + gap * n)])

        x = solve(slide_eq)
        ok = x[2] >= -tol and sigma * x[1] <= tol
        out[mode] = (ok, moved(x[0], x[1] * t - gap * n), edge / np.linalg.norm(edge))
    out[fr.Mode.SEPARATE] = (n @ v_rigid + gap > -tol, moved(omega_grip, v_rigid), np.zeros(2))
    return out


def run_step(g_prev, o_prev, c_prev, g_next, ratio, mu, floor_angle, floor_height):
    floor = Floor(height=jnp.asarray(floor_height), normal_angle=jnp.asarray(floor_angle))
    res = fr.step(
        jnp.asarray(g_prev),
        jnp.asarray(o_prev),
        jnp.asarray(c_prev),
        jnp.asarray(g_next),
        fr.FrictionParams(jnp.asarray(ratio), jnp.asarray(mu)),
        jnp.asarray(HULL),
        floor,
    )
    return jax.tree.map(np.asarray, res)


config_args = st.tuples(
    st.floats(-np.pi, np.pi),  # theta_x
    st.lists(st.floats(0.05, 1.0), min_size=len(HULL), max_size=len(HULL)),  # pad weights
    st.floats(-0.3, 0.3),  # tilt
    st.floats(-np.pi, np.pi),  # step direction
    st.floats(5e-4, 1e-3),  # step length (m)
    st.floats(-np.deg2rad(1.0), np.deg2rad(1.0)),  # step rotation
    st.floats(np.pi / 2 - 0.3, np.pi / 2 + 0.3),  # floor normal angle
    st.floats(-0.05, 0.05),  # floor height
    st.floats(-0.05, 0.05),  # contact position along the floor
)
param_args = st.tuples(st.floats(50.0, 300.0), st.floats(0.2, 1.0))


@settings(max_examples=100, deadline=None)
@given(config_args, param_args)
# stick 5e-4 outside its cone (force ratio 0.2001, mu = 0.2), once accepted by the slack over the consistent slide
@example(
    (1.6213128065256504, [0.05, 0.05, 0.34765625, 0.05078125, 1.0, 0.0546875], 0.23484344440543375, -2.07421875)
    + (0.0009956740695101982, 0.0, 1.5, 0.0, 0.0),
    (200.0, 0.2),
)
def test_step_matches_reference_and_physics(cfg, prm):
    """On random grasps and steps (float64): the chosen mode is consistent, the solution is the reference
    3x3 solve, and the physics holds (contact kinematics, friction cone, limit surface, no moment)."""
    args = make_config(*cfg)
    ratio, mu = prm
    floor_angle, floor_height = cfg[6], cfg[7]
    n, t = _frame(floor_angle)
    with jax.enable_x64(True):
        res = run_step(*args, ratio, mu, floor_angle, floor_height)
    ref = reference(*args, ratio, mu, floor_angle, floor_height)
    mode = fr.Mode(int(res.mode))
    g_prev, o_prev, c_prev, g_next = args
    v_rigid = _apply(g_next, _apply_inverse(g_prev, c_prev)) - c_prev
    lift = n @ v_rigid + (n @ c_prev - floor_height)  # > 0: the rigid carry lifts the contact

    # Mode choice: separation exactly when the rigid carry lifts the contact; otherwise exactly one
    # loaded mode is consistent (the cones tile the half-plane), and it is the one chosen. On the
    # boundary (a tangential drag) a zero-force slide and, when it wedges, a stick are both consistent.
    on_boundary = abs(lift) < 1e-9 * np.abs(v_rigid).sum()
    if not on_boundary:
        assert (mode == fr.Mode.SEPARATE) == (lift > 0)
        if lift < 0:
            consistent = [m for m in LOADED if ref[m][0]]
            assert len(consistent) == 1, consistent
            if consistent != [mode]:
                # On the cone edge the model's tolerance may pick the neighbouring mode: both solutions
                # coincide there, so the result must equal the consistent mode's; check against that one.
                assert_pose_close(res.o_next, ref[consistent[0]][1], atol=1e-9)
                mode = consistent[0]
    ok, o_ref, dir_ref = ref[mode]
    assert ok
    material = _apply_inverse(o_prev, c_prev)
    if not res.switched:
        assert_pose_close(res.o_next, o_ref, atol=1e-10)
        np.testing.assert_allclose(res.c_next, _apply(res.o_next, material), atol=1e-12)

    slip = res.slip_twist
    if mode == fr.Mode.SEPARATE:
        np.testing.assert_array_equal(slip, 0.0)
        np.testing.assert_array_equal(res.force_dir, 0.0)
        assert_pose_close(_relative(g_next, o_ref), _relative(g_prev, o_prev), atol=1e-12)
        return
    f = res.force_dir
    np.testing.assert_allclose(f, dir_ref, atol=1e-8)
    assert abs(np.linalg.norm(f) - 1.0) < 1e-12 and f @ n > 0
    # zero normal velocity: the material contact point stays on the floor (exact kinematics)
    c_ref = _apply(o_ref, material)
    assert abs(n @ c_ref - floor_height) < 1e-12
    if mode == fr.Mode.STICK:
        np.testing.assert_allclose(c_ref, c_prev, atol=1e-12)  # zero tangential velocity
        assert abs(f @ t) <= mu * (f @ n) + 1e-9  # inside the cone
    else:
        s = (c_ref - c_prev) @ t
        assert (s > 0) == (mode == fr.Mode.SLIDE_POS) or abs(s) < 1e-12
        np.testing.assert_allclose(f @ t, -np.sign(s) * mu * (f @ n), atol=1e-9)  # edge, against slip
    # the grasp wrench of the floor force: moment about the contact point is zero, M = (l_gc x F)_z
    lever_g = _rot(g_prev[2]).T @ (c_prev - g_prev[:2])
    f_g = _rot(g_prev[2]).T @ f
    wrench = np.array([lever_g[0] * f_g[1] - lever_g[1] * f_g[0], *f_g])
    gradient = wrench * np.array([ratio**2, 1.0, 1.0])  # of the ellipsoid, up to 1/F_max^2
    # slip twist parallel to the limit-surface gradient, same sense
    scale = slip @ gradient / (gradient @ gradient)
    assert scale >= 0
    np.testing.assert_allclose(slip, scale * gradient, atol=1e-12 + 1e-9 * np.abs(slip).max())


@settings(max_examples=40, deadline=None)
@given(config_args, param_args)
def test_slip_twist_is_the_relative_motion(cfg, prm):
    """``slip_twist`` is the change of the relative pose ``g^-1 o`` to first order in the step."""
    g_prev, o_prev, c_prev, g_next = make_config(*cfg)
    g_small = g_prev + 1e-3 * (g_next - g_prev)  # a 1 um step: second-order terms vanish
    with jax.enable_x64(True):
        res = run_step(g_prev, o_prev, c_prev, g_small, *prm, cfg[6], cfg[7])
        x_prev, x_next = to_se2(relative(g_prev, o_prev)), to_se2(relative(g_small, res.o_next))
        actual = np.asarray((x_next @ x_prev.inverse()).log())  # [vx, vy, omega]
    if res.switched:
        return
    expected = res.slip_twist[[1, 2, 0]]
    np.testing.assert_allclose(actual, expected, atol=1e-3 * np.abs(expected).max() + 1e-12)


def test_simple_cases_have_the_expected_physics():
    """Hand-checkable cases: a straight push over the pad centre slides the object up the grasp; a lift
    separates; zero motion sticks with zero slip; a near-tangential drag slides the contact along."""
    floor = Floor()
    hull = jnp.asarray(HULL)
    params = fr.FrictionParams(150.0, 0.5)
    c = jnp.array([0.0, 0.0])
    o = jnp.array([0.0, 0.008, 0.0])  # bottom vertex (0, -0.008) on the floor at x = 0
    g = jnp.array([0.0, 0.03, 0.0])  # pad centre straight above the contact
    down = fr.step(g, o, c, g + jnp.array([0.0, -1e-3, 0.0]), params, hull, floor)
    assert down.mode == fr.Mode.STICK
    np.testing.assert_allclose(down.force_dir, [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(down.slip_twist, [0.0, 0.0, 1e-3], atol=1e-7)  # slides up by the push
    np.testing.assert_allclose(down.o_next, o, atol=1e-7)
    up = fr.step(g, o, c, g + jnp.array([0.0, 1e-3, 0.0]), params, hull, floor)
    assert up.mode == fr.Mode.SEPARATE
    np.testing.assert_allclose(up.o_next, o + jnp.array([0.0, 1e-3, 0.0]), atol=1e-7)
    still = fr.step(g, o, c, g, params, hull, floor)
    assert still.mode == fr.Mode.STICK
    np.testing.assert_allclose(still.o_next, o, atol=1e-9)
    np.testing.assert_array_equal(still.slip_twist, 0.0)
    np.testing.assert_allclose(still.force_dir, [0.0, 1.0], atol=1e-7)
    drag = fr.step(g, o, c, g + jnp.array([1e-3, -2e-5, 0.0]), params, hull, floor)
    assert drag.mode == fr.Mode.SLIDE_POS
    assert float(drag.c_next[0]) > 0 and abs(float(drag.c_next[1])) < 1e-9
    np.testing.assert_allclose(drag.force_dir, np.array([-0.5, 1.0]) / np.sqrt(1.25), atol=1e-6)


def test_contact_switches_to_the_lowest_vertex():
    """Pressing down on a grasp whose lowest vertex sits under the pad's right: the object turns about
    that vertex until the next vertex of its bottom face reaches the floor; the contact moves there, the
    object is lifted out of the floor, and no vertex ever goes below it."""
    floor = Floor()
    hull = jnp.asarray(HULL)
    o = jnp.array([0.0, 0.008, 0.0])  # vertex 1 (0, -0.008) on the floor; vertex 0 is 3 mm higher
    c = jnp.zeros(2)
    g0 = jnp.array([-0.015, 0.02, 0.0])
    traj = g0 + jnp.arange(60)[:, None] * jnp.array([0.0, -5e-4, 0.0])  # the shape of the logs below
    roll = fr.rollout(traj, o, c, fr.FrictionParams(200.0, 1.0), hull, floor)
    switched = np.flatnonzero(np.asarray(roll.switched))
    assert switched.size > 0
    first = switched[0]
    assert np.all(np.asarray(roll.mode[1 : first + 1]) == fr.Mode.STICK)
    np.testing.assert_allclose(roll.contact[first - 1], c, atol=1e-7)  # stuck on vertex 1 until then
    np.testing.assert_allclose(roll.contact[first], transform_points(roll.object[first], hull)[0], atol=1e-7)
    dist = jax.vmap(lambda p: lowest_point(p, hull, floor)[0])(roll.object)
    assert float(jnp.min(dist)) > -1e-6
    np.testing.assert_allclose(floor.signed_distance(roll.contact[1:]), 0.0, atol=1e-6)


def _face_on_floor(height_of_2: float) -> jnp.ndarray:
    """The hexagon's pose with its face from vertex 1 to vertex 2 on the floor, vertex 1 at the origin and
    vertex 2 tilted to ``height_of_2`` (m; first order in the tilt)."""
    face = np.arctan2(*(HULL[2] - HULL[1])[::-1])
    theta = -face + height_of_2 / np.linalg.norm(HULL[2] - HULL[1])
    p1 = _rot(theta) @ HULL[1]
    return jnp.array([-p1[0], -p1[1], theta])


def test_a_face_on_the_floor_keeps_its_contact_vertex():
    """A face lying on the floor with the contact at one end: tilting it by a few micrometres either way
    moves neither the step's prediction nor F_oc's vertex (with the plain lowest vertex both jumped to the
    face's other end, 2.5 cm away, and the prediction by 0.013 rad); a tilt beyond ``CONTACT_BAND`` does
    move F_oc's vertex."""
    hull, floor, c = jnp.asarray(HULL), Floor(), jnp.zeros(2)
    g0, g1 = jnp.array([0.0, 0.02, 0.0]), jnp.array([3e-4, 0.0198, 0.01])
    floor_params = jnp.array([floor.height, floor.normal_angle])
    pred = {}
    for dh in (-2e-6, 2e-6):
        o = _face_on_floor(dh)
        pred[dh] = fr.step(g0, o, c, g1, fr.FrictionParams(150.0, 0.5), hull, floor).o_next
        assert np.linalg.norm(factors.contact_on_object(o, c, hull, floor_params)) < 1e-6
    np.testing.assert_allclose(pred[-2e-6], pred[2e-6], atol=1e-5)
    o = _face_on_floor(-2 * fr.CONTACT_BAND)
    np.testing.assert_allclose(
        factors.contact_on_object(o, c, hull, floor_params), c - transform_points(o, hull)[2], atol=1e-7
    )


# ---------------------------------------------------------------------------------------------------
# gradients


@jax.jit
def _flat_step(x, hull, floor):
    """Step as a function of one vector: [ratio, mu, g_prev, o_prev, c_prev, g_next] -> (outputs, mode,
    switched), the outputs being [o_next, c_next, slip_twist, force_dir]."""
    params = fr.FrictionParams(x[0], x[1])
    res = fr.step(x[2:5], x[5:8], x[8:10], x[10:13], params, hull, floor)
    return jnp.concatenate([res.o_next, res.c_next, res.slip_twist, res.force_dir]), res.mode, res.switched


def _outputs(x, hull, floor):
    return _flat_step(x, hull, floor)[0]


def test_gradients_match_finite_differences():
    """Forward-mode Jacobians of every output w.r.t. parameters and poses equal central differences
    (float64), away from mode switches; every loaded and free mode is exercised."""
    rng = np.random.default_rng(0)
    seen = set()
    with jax.enable_x64(True):
        hull = jnp.asarray(HULL)
        jacobian = jax.jit(jax.jacfwd(_outputs))
        batch = jax.jit(jax.vmap(_flat_step, in_axes=(0, None, None)))
        for _ in range(40):
            cfg = (
                rng.uniform(-np.pi, np.pi),
                rng.uniform(0.05, 1.0, len(HULL)),
                rng.uniform(-0.3, 0.3),
                rng.uniform(-np.pi, np.pi),
                rng.uniform(5e-4, 1e-3),
                rng.uniform(-0.017, 0.017),
                np.pi / 2 + rng.uniform(-0.2, 0.2),
                rng.uniform(-0.02, 0.02),
                rng.uniform(-0.02, 0.02),
            )
            floor = Floor(height=jnp.asarray(cfg[7]), normal_angle=jnp.asarray(cfg[6]))
            ratio, mu = rng.uniform(50, 300), rng.uniform(0.2, 1.0)
            x = jnp.asarray(np.concatenate([[ratio, mu], *make_config(*cfg)]))
            h = np.full(x.shape, 1e-7)
            h[0] = 1e-5 * ratio
            shifts = jnp.asarray(np.concatenate([np.zeros((1, x.size)), np.diag(h), -np.diag(h)]))
            out, modes, switches = batch(x + shifts, hull, floor)
            if not (np.all(modes == modes[0]) and np.all(switches == switches[0])):
                continue  # too close to a mode switch for differences
            fd = np.asarray(out[1 : x.size + 1] - out[x.size + 1 :]).T / (2 * h)
            np.testing.assert_allclose(jacobian(x, hull, floor), fd, rtol=1e-5, atol=1e-6)
            seen.add(int(modes[0]))
    assert {fr.Mode.STICK, fr.Mode.SLIDE_POS, fr.Mode.SLIDE_NEG, fr.Mode.SEPARATE} <= seen, seen


def _boundary_cases():
    """(name, g_prev, o_prev, c_prev, g_next, ratio, mu) at or next to the non-smooth points."""
    o = np.array([0.0, 0.008, 0.0])
    c = np.array([0.0, 0.0])
    g = np.array([0.012, 0.03, 0.1])
    cases = [("zero motion", g, o, c, g.copy(), 150.0, 0.5)]
    for eps in (0.0, 1e-9, -1e-9):  # tangential drag: the separation boundary n . u = 0
        cases.append((f"drag {eps}", g, o, c, g + np.array([1e-3, eps, 0.0]), 150.0, 0.5))
    # stick exactly on the cone edge: mu = |beta| of the stick solution
    push = g + np.array([3e-4, -1e-3, 0.0])
    force = reference(g, o, c, push, 150.0, 10.0, np.pi / 2, 0.0)[fr.Mode.STICK][2]
    beta = abs(force[0] / force[1])
    for scale in (1.0, 1.0 + 1e-7, 1.0 - 1e-7):
        cases.append((f"cone edge {scale}", g, o, c, push, 150.0, beta * scale))
    # a sliding edge whose n . A e vanishes: 1 + r^2 l_x (l_x - mu l_y) = 0 with l = c - g
    lever = np.array([-0.0075, -0.03])
    ratio = float(np.sqrt(-1.0 / (lever[0] * (lever[0] - 0.5 * lever[1]))))
    g_sing = np.array([*(c - lever), 0.0])
    for d in ([1e-3, -1e-4, 0.0], [-1e-3, -1e-4, 0.0], [0.0, -1e-3, 0.01]):
        cases.append((f"singular edge {d}", g_sing, o, c, g_sing + np.array(d), ratio, 0.5))
    # a face reaching the floor: the bottom edge of HULL from (0, -0.008) to (0.025, -0.004) turned flat
    turn = -np.arctan2(0.004, 0.025)
    flat = np.array([*(-_rot(turn) @ HULL[1]), turn])  # vertex 1 at the origin, vertex 2 on the floor too
    g_flat = np.array([-0.005, 0.03, 0.0])
    cases.append(("face", g_flat, flat, c, g_flat + np.array([0.0, -1e-3, 0.0]), 150.0, 0.5))
    return cases


@pytest.mark.parametrize("x64", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_gradients_finite_at_boundaries(x64):
    """No NaN or inf in values or gradients at zero motion, on the cone edge, at the separation boundary,
    where a sliding edge's system is singular and when a face reaches the floor (float32 and float64)."""
    cases = _boundary_cases()
    with jax.enable_x64(x64):
        x = jnp.asarray(np.stack([np.concatenate([[r, m], g0, o0, c0, g1]) for _, g0, o0, c0, g1, r, m in cases]))

        def value_and_jacobian(x):
            out, pullback = jax.vjp(lambda x: _outputs(x, jnp.asarray(HULL), Floor()), x)
            return out, jax.vmap(pullback)(jnp.eye(out.size, dtype=out.dtype))[0]

        out, jac = jax.jit(jax.vmap(value_and_jacobian))(x)
    for (name, *_), o, j in zip(cases, np.asarray(out), np.asarray(jac), strict=True):
        assert np.isfinite(o).all() and np.isfinite(j).all(), name


@pytest.mark.parametrize("a_n", [1e-4, 1e-2, 0.3])
def test_a_slide_along_the_floor_is_regularised_inside_the_edge_band_only(a_n):
    """A drag along the floor with a press of 7 nm, sliding on the edge whose ``n . A e`` is ``a_n`` (the ratio
    chosen for it; ``|A e|`` is about 5, so the band ends at 0.25). The exact model's Jacobian grows as
    ``1 / a_n`` (2e6 at 1e-4, as in the estimation window that went indefinite); inside ``EDGE_BAND`` the
    step's stays near 1e3 and is its own central differences; outside it the step is the float64 reference's,
    Jacobian included."""
    floor_angle, mu = np.pi / 2, 0.5
    g_prev, o_prev, c_prev, g_next = make_config(
        -np.pi / 2, [1.0] * len(HULL), 0.0, -1e-5, 7e-4, 0.0, floor_angle, 0.0, 0.0
    )
    lever = c_prev - g_prev[:2]
    mt, mn = -lever[1], lever[0]  # m = z x l_gc in floor coordinates (t = x, n = y)
    ratio = float(np.sqrt((1.0 - a_n) / (-mn * (-mt * mu + mn))))  # n . A e of the edge beta = -mu is a_n

    def exact(g):
        return reference(g_prev, o_prev, c_prev, g, ratio, mu, floor_angle, 0.0)[fr.Mode.SLIDE_POS][1]

    with jax.enable_x64(True):
        floor = Floor(height=jnp.asarray(0.0), normal_angle=jnp.asarray(floor_angle))
        params = fr.FrictionParams(jnp.asarray(ratio), jnp.asarray(mu))
        args = (jnp.asarray(g_prev), jnp.asarray(o_prev), jnp.asarray(c_prev))
        step = jax.jit(lambda g: fr.step(*args, g, params, jnp.asarray(HULL), floor))
        res = step(jnp.asarray(g_next))
        jac = np.asarray(jax.jacfwd(lambda g: step(g).o_next)(jnp.asarray(g_next)))
        h = 1e-9
        shifts = np.eye(3) * h
        fd = np.stack([np.asarray(step(g_next + e).o_next - step(g_next - e).o_next) / (2 * h) for e in shifts], 1)
    fd_exact = np.stack([(exact(g_next + e) - exact(g_next - e)) / (2 * h) for e in shifts], 1)
    assert (
        fr.Mode(int(res.mode)) == fr.Mode.SLIDE_POS
        and reference(g_prev, o_prev, c_prev, g_next, ratio, mu, floor_angle, 0.0)[fr.Mode.SLIDE_POS][0]
    )
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-3)
    if a_n < 0.25:
        np.testing.assert_allclose(np.abs(fd_exact).max(), 2.1e2 / a_n, rtol=0.05)  # the exact 1 / a_n growth
        assert np.abs(jac).max() < 2e3 < np.abs(fd_exact).max()
    else:
        assert_pose_close(res.o_next, exact(g_next), atol=1e-12)
        np.testing.assert_allclose(jac, fd_exact, rtol=1e-5, atol=1e-3)


# ---------------------------------------------------------------------------------------------------
# rollouts and fitting: every case shares one log shape, so each entry point compiles once

B, T = 192, 60
TRUTH = fr.FrictionParams(150.0, 0.5)


@pytest.fixture(scope="module")
def logs():
    """Synthetic logs with the true V = (150 1/m, 0.5): (data, truth rollout)."""
    return fr.synthetic_data(0, TRUTH, HULL, B, T)


def test_rollout_matches_steps_and_vmaps(logs):
    data, roll = logs
    grip, o0, c0 = data.gripper[0], roll.object[0, 0], roll.contact[0, 0]
    single = fr.rollout(grip, o0, c0, TRUTH, data.hull, data.floor)
    np.testing.assert_allclose(single.object, roll.object[0], atol=1e-6)
    assert single.object.shape == (T, 3) and single.contact.shape == (T, 2) and single.mode.shape == (T,)
    assert single.mode[0] == fr.Mode.NONE and not single.switched[0]
    o, c = o0, c0
    for i in range(1, 20):
        res = fr.step(grip[i - 1], o, c, grip[i], TRUTH, data.hull, data.floor)
        o, c = res.o_next, res.c_next
        np.testing.assert_allclose(single.object[i], o, atol=1e-6)
        assert single.mode[i] == res.mode
    # vmap over parameters (synthetic_data vmapped over trajectories: roll[0] is the same rollout)
    grid = fr.FrictionParams(jnp.array([100.0, 150.0, 250.0]), jnp.array([0.3, 0.5, 0.9]))
    over_params = jax.vmap(fr.rollout, in_axes=(None, None, None, 0, None, None))(
        grip, o0, c0, grid, data.hull, data.floor
    )
    np.testing.assert_allclose(over_params.object[1], single.object, atol=1e-6)
    assert not np.allclose(over_params.object[0], single.object, atol=1e-4)


def test_rollouts_stay_on_the_floor(logs):
    """Many random rollouts: finite, no vertex below the floor by more than a micrometre, loaded contacts on
    the floor, all of stick, both slides and separation occur, never an inconsistent step."""
    data, roll = logs
    assert np.isfinite(roll.object).all() and np.isfinite(roll.contact).all()
    dist = jax.vmap(jax.vmap(lambda p: lowest_point(p, data.hull, data.floor)[0]))(roll.object)
    assert float(jnp.min(dist)) > -1e-6
    modes = np.asarray(roll.mode[:, 1:])
    loaded = np.isin(modes, LOADED)
    np.testing.assert_allclose(np.asarray(data.floor.signed_distance(roll.contact[:, 1:]))[loaded], 0.0, atol=1e-6)
    counts = np.bincount(modes.ravel(), minlength=5)
    assert (counts[:4] > 0.05 * modes.size).all() and counts[fr.Mode.INCONSISTENT] == 0, counts


def _rel_err(fit):
    return abs(float(fit.params.ratio) / TRUTH.ratio - 1), abs(float(fit.params.mu) / TRUTH.mu - 1)


def test_fit_recovers_parameters_without_noise(logs):
    data, _ = logs
    fit = fr.fit_friction(data, fr.FrictionParams(2 * TRUTH.ratio, TRUTH.mu / 2))
    assert fit.status == fr.FitStatus.CONVERGED
    assert max(_rel_err(fit)) < 0.02, _rel_err(fit)
    assert bool(fit.identified.ratio) and bool(fit.identified.mu)
    assert float(fit.residual_rms) < 1e-4
    assert 1000 < int(fit.steps) < B * (T - 1)  # steps on a face are left out by default
    hist = np.asarray(fit.loss_history)
    assert hist.shape == (2,)  # at the prior, at the optimum
    assert hist[-1] < 0.5  # the prior term 0.5 * 2 * ln(2)^2 = 0.48 is all that is left
    assert hist[-1] < hist[0]


def test_fit_ignores_padding(logs):
    """Invalid entries do not count: a NaN-padded tail and a garbage tail give the same fit."""
    data, _ = logs
    prior = fr.FrictionParams(2 * TRUTH.ratio, TRUTH.mu / 2)
    valid = np.ones((B, T), bool)
    valid[:, 40:] = False
    fits = []
    for pad in (np.nan, 1.0):
        obj = np.asarray(data.object).copy()
        obj[:, 40:] = pad
        padded = fr.FrictionData.from_arrays(data.gripper, obj, data.contact, data.hull, data.floor, valid)
        fits.append(fr.fit_friction(padded, prior))
    a, b = fits
    assert np.isfinite(a.loss_history).all() and max(_rel_err(a)) < 0.02
    assert int(a.steps) == int(b.steps) <= B * 39
    np.testing.assert_allclose(a.params.ratio, b.params.ratio, rtol=1e-6)
    np.testing.assert_allclose(a.params.mu, b.params.mu, rtol=1e-6)


def test_fit_recovers_parameters_with_noise():
    """1 mm / 1 deg noise on the logged object poses and 1 mm on the contacts: within 10 %, with a reported
    std under 6 % (in float64 it is 4.0 % for the ratio, 5.1 % for mu; float32 rounding moves it by a few
    tenths of a percent, since it flips steps near a mode boundary)."""
    data, _ = fr.synthetic_data(1, TRUTH, HULL, B, T, noise_trn=1e-3, noise_rot=float(np.deg2rad(1.0)))
    fit = fr.fit_friction(data, fr.FrictionParams(TRUTH.ratio / 2, TRUTH.mu * 2), noise=0.06)
    assert fit.status == fr.FitStatus.CONVERGED
    assert max(_rel_err(fit)) < 0.10, _rel_err(fit)
    assert bool(fit.identified.ratio) and bool(fit.identified.mu)
    assert float(fit.std.ratio) / TRUTH.ratio < 0.06 and float(fit.std.mu) / TRUTH.mu < 0.06


@pytest.mark.parametrize("mu_prior", [2 * TRUTH.mu, TRUTH.mu / 2])
def test_mu_unidentified_when_the_contact_only_sticks(logs, mu_prior):
    """Logs of sticking steps only: the ratio is still recovered; mu is reported unidentified instead of
    a confident wrong value, from a prior above the truth (the data say nothing: mu stays at the prior)
    and from one below (the data only bound mu from below, at the largest |beta| of the sticks)."""
    data, roll = logs
    stick = np.asarray(roll.mode[:, 1:]) == fr.Mode.STICK  # step t -> t+1
    valid = np.ones((B, T), bool)  # entry t counts when its steps on both sides stick
    valid[:, :-1] &= stick
    valid[:, 1:] &= stick
    assert (valid[:, :-1] & valid[:, 1:]).sum() > 300
    only = fr.FrictionData.from_arrays(data.gripper, data.object, data.contact, data.hull, data.floor, valid)
    fit = fr.fit_friction(only, fr.FrictionParams(TRUTH.ratio / 2, mu_prior))
    assert _rel_err(fit)[0] < 0.02 and bool(fit.identified.ratio)
    assert not bool(fit.identified.mu)
    assert abs(float(fit.params.mu) - TRUTH.mu) < 2 * float(fit.std.mu)  # the truth is within 2 std


# ---------------------------------------------------------------------------------------------------
# input validation


def _arrays(b=2, t=5):
    return np.zeros((b, t, 3)), np.zeros((b, t, 3)), np.zeros((b, t, 2)), HULL


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (
            lambda a: {**a, "gripper": np.zeros((4, 10))},
            r"FrictionData.gripper: expected shape \(B, T, 3\), got \(4, 10\)",
        ),
        (lambda a: {**a, "object": np.zeros((2, 4, 3))}, r"FrictionData.object: expected shape"),
        (lambda a: {**a, "contact": np.zeros((2, 5, 3))}, r"FrictionData.contact: expected shape"),
        (lambda a: {**a, "hull": np.zeros((2, 2))}, r"FrictionData.hull: expected shape \(K, 2\)"),
        (lambda a: {**a, "valid": np.ones((2, 5))}, r"FrictionData.valid: expected a bool array"),
        (lambda a: {**a, "valid": np.ones((2, 4), bool)}, r"FrictionData.valid: expected shape"),
        (lambda a: {**a, "valid": np.eye(2, 5, dtype=bool)}, r"FrictionData.valid: no two consecutive"),
        (
            lambda a: {**a, "object": np.full((2, 5, 3), np.nan)},
            r"FrictionData.object: non-finite value at log 0, step 0",
        ),
        (lambda a: {**a, "gripper": [["a"]]}, r"FrictionData.gripper: expected a numeric array"),
        (lambda a: {**a, "floor": 0.0}, r"FrictionData.floor: expected a geometry.Floor"),
        (
            lambda a: {
                **a,
                "gripper": np.zeros((2, 1, 3)),
                "object": np.zeros((2, 1, 3)),
                "contact": np.zeros((2, 1, 2)),
            },
            r"FrictionData.gripper: need T >= 2",
        ),
    ],
)
def test_bad_input_names_the_field(change, match):
    g, o, c, h = _arrays()
    kwargs = change({"gripper": g, "object": o, "contact": c, "hull": h})
    with pytest.raises(ValueError, match=match):
        fr.FrictionData.from_arrays(**kwargs)


def test_fit_rejects_a_bad_prior(logs):
    data, _ = logs
    with pytest.raises(ValueError, match=r"prior.mu must be positive"):
        fr.fit_friction(data, fr.FrictionParams(100.0, -0.5))
