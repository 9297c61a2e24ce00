import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from sensing_helpers import BOX_A, BOX_B, CYL_L, CYL_R, MAP_SHAPE, box_object, cylinder_depth, cylinder_object

from texterity_jax.objects import BUILTIN_OBJECTS, FAR_DEPTH, ObjectModel
from texterity_jax.sensing import (
    SensorModel,
    pixel_points,
    reference_image,
    render_depth,
    render_mask,
    render_masks,
    render_rgb,
    render_soft_mask,
)
from texterity_jax.sensing import sensor as sensor_module

# --- synthetic objects (``sensing_helpers``): analytic contact faces sampled on a heightmap ---------------


def soft_sum_and_grad(sensor, obj, X):
    """Sum of the soft mask and its gradient w.r.t. X (the jitted renderer inside is compiled once)."""
    return jax.value_and_grad(lambda X: jnp.sum(render_soft_mask(sensor, obj, X)))(X)


@pytest.fixture(scope="module")
def sensor():
    return SensorModel.create()


@pytest.fixture(scope="module")
def box():
    return box_object()


@pytest.fixture(scope="module")
def cylinder():
    return cylinder_object()


def object_points(sensor, X):
    """NumPy float64 reference of q = X^-1 p for every mask pixel: (rows, cols, 2)."""
    rows, cols = sensor.shape
    w, h = float(sensor.pad_width), float(sensor.pad_height)
    x = -w / 2 + (np.arange(cols) + 0.5) * w / cols
    y = h / 2 - (np.arange(rows) + 0.5) * h / rows
    px, py = np.meshgrid(x, y)
    c, s = np.cos(X[2]), np.sin(X[2])
    dx, dy = px - X[0], py - X[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


# --- geometry ------------------------------------------------------------------------------------------


def test_pixel_points_follow_the_convention(sensor):
    pts = np.asarray(pixel_points(sensor))
    rows, cols = sensor.shape
    assert pts.shape == (rows, cols, 2)
    np.testing.assert_allclose(pts, object_points(sensor, np.zeros(3)), atol=1e-9)
    # Row 0 is the top of the pad (gripper +y), column 0 its left (-x); 0.5 mm pixels by default.
    np.testing.assert_allclose(pts[0, 0], [-0.012 + 2.5e-4, 0.009 - 2.5e-4], atol=1e-9)
    np.testing.assert_allclose(pts[-1, -1], [0.012 - 2.5e-4, -0.009 + 2.5e-4], atol=1e-9)
    fine = np.asarray(pixel_points(sensor, fine=True))
    assert fine.shape == (*sensor.rgb_shape, 2)
    np.testing.assert_allclose(fine.mean(axis=(0, 1)), [0.0, 0.0], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    x=st.floats(-8e-3, 8e-3),
    y=st.floats(-6e-3, 6e-3),
    theta=st.floats(-np.pi, np.pi),
)
@example(x=0.0, y=0.00024906110112445524, theta=0.0)  # both edges on pixel centres (a CI failure)
def test_flat_face_mask_is_its_footprint(sensor, box, x, y, theta):
    X = np.array([x, y, theta])
    q = np.abs(object_points(sensor, X))
    # The face heightmap is sampled bilinearly at face_res, so a pixel centre within a couple of cells of
    # the box edge may fall either way; every other pixel must be exactly right.
    band = 2.0 * float(box.face_res)
    inner = (q[..., 0] <= BOX_A - band) & (q[..., 1] <= BOX_B - band)
    outer = (q[..., 0] <= BOX_A + band) & (q[..., 1] <= BOX_B + band)
    # A face mostly clipped by the pad edge leaves a sliver; the footprint claim is for faces the pad
    # sees properly.
    assume(inner.sum() >= 150)
    mask = np.asarray(render_mask(sensor, box, jnp.asarray(X)))
    assert mask.dtype == bool and mask.shape == sensor.shape
    assert mask[inner].all(), f"{int((~mask[inner]).sum())} pixels inside the face are missing"
    assert not mask[~outer].any(), f"{int(mask[~outer].sum())} pixels outside the face are set"
    # Depth: the full penetration depth on the face, zero off it.
    depth = np.asarray(render_depth(sensor, box, jnp.asarray(X)))
    np.testing.assert_array_equal(depth > 0, mask)
    np.testing.assert_allclose(depth[inner], float(sensor.penetration_depth), rtol=1e-5)


def test_cylinder_depth_matches_analytic(sensor, cylinder):
    rng = np.random.default_rng(3)
    for _ in range(5):
        X = np.array([rng.uniform(-3e-3, 3e-3), rng.uniform(-4e-3, 4e-3), rng.uniform(-np.pi, np.pi)])
        q = object_points(sensor, X)
        pd = float(sensor.penetration_depth)
        truth = np.where(np.abs(q[..., 0]) <= CYL_L / 2, np.maximum(pd - cylinder_depth(q[..., 1]), 0.0), 0.0)
        depth = np.asarray(render_depth(sensor, cylinder, jnp.asarray(X)))
        # Bilinear interpolation error bound res^2 / 8 * max |d''| over the band (|d''| grows toward its
        # edge, y_max = half width + one cell), plus float32 rounding of the ~1e-2 m coordinates.
        res = float(cylinder.face_res)
        y_max = np.sqrt(2 * CYL_R * pd - pd**2) + res
        bound = res**2 / 8 * CYL_R**2 / (CYL_R**2 - y_max**2) ** 1.5
        np.testing.assert_allclose(depth, truth, atol=bound + 1e-8)
        # The contact band of the 3.5 mm cylinder is a few pixels wide: 2 sqrt(2 r d) = 2 mm = 4 px.
        assert 2 * np.sqrt(2 * CYL_R * pd) / float(sensor.pad_width / sensor.shape[1]) == pytest.approx(4.1, abs=0.1)


def test_far_pose_sees_nothing(sensor, cylinder):
    X = jnp.asarray([1.0, -2.0, 0.3])
    assert not np.any(np.asarray(render_mask(sensor, cylinder, X)))
    assert np.all(np.asarray(render_depth(sensor, cylinder, X)) == 0)
    soft_sum, grad = soft_sum_and_grad(sensor, cylinder, X)
    assert float(soft_sum) < 1e-30
    np.testing.assert_array_equal(np.asarray(grad), 0.0)


# --- soft mask gradients ---------------------------------------------------------------------------------


def test_soft_mask_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        sensor = SensorModel.create()
        cylinder = cylinder_object()
        assert sensor.soft_width.dtype == jnp.float64 and cylinder.face_depth.dtype == jnp.float64
        weights = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, sensor.shape))

        def f(X):
            return jnp.sum(weights * render_soft_mask(sensor, cylinder, X))

        jac = jax.jit(jax.jacfwd(lambda X: render_soft_mask(sensor, cylinder, X)))
        rng = np.random.default_rng(1)
        for _ in range(4):
            X = jnp.asarray([rng.uniform(-3e-3, 3e-3), rng.uniform(-3e-3, 3e-3), rng.uniform(-np.pi, np.pi)])
            steps = np.array([1e-8, 1e-8, 1e-7])  # m, m, rad
            fd = np.stack(
                [
                    (render_soft_mask(sensor, cylinder, X + h * e) - render_soft_mask(sensor, cylinder, X - h * e))
                    / (2 * h)
                    for h, e in zip(steps, np.eye(3), strict=True)
                ],
                axis=-1,
            )
            J = np.asarray(jac(X))  # (rows, cols, 3)
            assert np.all(np.isfinite(J))
            scale = np.max(np.abs(J), axis=(0, 1))
            assert np.hypot(*scale[:2]) > 1e3 and scale[2] > 1.0  # the band edges move with the pose
            np.testing.assert_allclose(J, fd, rtol=0, atol=1e-4 * scale.max())
            g = np.asarray(jax.grad(f)(X))
            np.testing.assert_allclose(g, np.einsum("rc,rck->k", weights, J), rtol=1e-10)


def test_soft_mask_is_finite_and_bounded_everywhere(sensor, cylinder, box):
    # Poses on heightmap grid points, on the pad border, rotated by pi, far away.
    poses = [[0.0, 0.0, 0.0], [0.0, 0.0, np.pi], [0.012, 0.009, 0.0], [2.5e-5, -5e-5, np.pi / 2], [0.5, 0.5, 1.0]]
    for obj in (cylinder, box):
        for X in poses:
            X = jnp.asarray(X)
            soft = np.asarray(render_soft_mask(sensor, obj, X))
            assert np.all((soft >= 0) & (soft <= 1))
            assert np.all(np.isfinite(np.asarray(soft_sum_and_grad(sensor, obj, X)[1])))
    # The soft mask is the hard mask up to the sigmoid's width.
    X = jnp.asarray([1e-3, 1e-3, 0.7])
    soft = np.asarray(render_soft_mask(sensor, cylinder, X))
    hard = np.asarray(render_mask(sensor, cylinder, X))
    np.testing.assert_array_equal(soft > 0.5, hard)


# --- batching, jit, recompilation ------------------------------------------------------------------------


def test_vmap_equals_loop_and_batched_masks(sensor, cylinder):
    poses = jnp.asarray(np.random.default_rng(2).uniform([-5e-3, -5e-3, -np.pi], [5e-3, 5e-3, np.pi], (37, 3)))
    batched = np.asarray(jax.vmap(lambda X: render_soft_mask(sensor, cylinder, X))(poses))
    looped = np.stack([np.asarray(render_soft_mask(sensor, cylinder, X)) for X in poses])
    np.testing.assert_allclose(batched, looped, atol=1e-6)
    chunked = np.asarray(render_masks(sensor, cylinder, poses, batch_size=16))  # 37 = 2 chunks + 5
    assert chunked.shape == (37, *sensor.shape)
    np.testing.assert_array_equal(chunked, np.stack([np.asarray(render_mask(sensor, cylinder, X)) for X in poses]))


def test_numeric_knobs_do_not_recompile(cylinder):
    X = jnp.asarray([0.0, 1e-3, 0.2])
    a, b = SensorModel.create(), SensorModel.create(penetration_depth=2e-4, soft_width=1e-5, noise_std=0.03)
    render_soft_mask(a, cylinder, X)
    render_rgb(a, jnp.zeros(a.rgb_shape), jax.random.PRNGKey(0))
    n_soft, n_rgb = sensor_module._render_soft_mask._cache_size(), sensor_module._render_rgb._cache_size()
    narrow = render_soft_mask(b, cylinder, X)
    render_rgb(b, jnp.zeros(b.rgb_shape), jax.random.PRNGKey(0))
    assert sensor_module._render_soft_mask._cache_size() == n_soft
    assert sensor_module._render_rgb._cache_size() == n_rgb
    assert np.sum(np.asarray(render_mask(b, cylinder, X))) < np.sum(np.asarray(render_mask(a, cylinder, X)))
    assert np.all(np.isfinite(np.asarray(narrow)))


# --- RGB -------------------------------------------------------------------------------------------------


def test_rgb_basic_properties(sensor, cylinder):
    X = jnp.asarray([0.0, 0.0, 0.0])
    depth = render_depth(sensor, cylinder, X, fine=True)
    assert depth.shape == sensor.rgb_shape
    rgb = np.asarray(render_rgb(sensor, depth, jax.random.PRNGKey(0)))
    clean = np.asarray(render_rgb(sensor, depth))
    assert rgb.shape == (*sensor.rgb_shape, 3) and rgb.dtype == np.float32
    assert np.all((rgb >= 0) & (rgb <= 1))
    np.testing.assert_allclose(np.std(rgb - clean), float(sensor.noise_std), rtol=0.05)
    # Zero depth is the reference image.
    np.testing.assert_array_equal(np.asarray(render_rgb(sensor, jnp.zeros(sensor.rgb_shape))), reference_image(sensor))


def test_rgb_shading_faces_the_lights(cylinder):
    # No markers, no gradient, no darkening: only the slopes of the indentation shade the image.
    s = SensorModel.create(light_gradient=0.0, contact_darkening=0.0)
    ref = np.asarray(reference_image(s, markers=False))
    rgb = np.asarray(render_rgb(s, render_depth(s, cylinder, jnp.zeros(3), fine=True), markers=False))
    col = s.rgb_shape[1] // 2
    rows = np.asarray(pixel_points(s, fine=True))[:, col, 1]
    band = 0.5e-3 < np.abs(rows)
    band &= np.abs(rows) < 0.8e-3  # on the slopes of the 2 mm contact band
    change = rgb[:, col] - ref[:, col]
    # Light 1 (green) shines from +y: the upper slope, whose normal tilts to +y, is greener.
    assert np.all(change[band & (rows > 0), 1] > 0.05)
    assert np.all(change[band & (rows < 0), 1] < -0.05)
    # Far from the contact nothing changes.
    np.testing.assert_allclose(rgb[np.abs(rows) > 2e-3], ref[np.abs(rows) > 2e-3], atol=1e-6)


def test_flat_contact_darkens_and_lighting_is_uneven(sensor, box):
    ref = np.asarray(reference_image(sensor))
    depth = render_depth(sensor, box, jnp.zeros(3), fine=True)
    rgb = np.asarray(render_rgb(sensor, depth))
    inner = np.asarray(pixel_points(sensor, fine=True))
    inner = (np.abs(inner[..., 0]) < BOX_A - 1e-3) & (np.abs(inner[..., 1]) < BOX_B - 1e-3)
    np.testing.assert_allclose(rgb[inner] / ref[inner], 1 - float(sensor.contact_darkening), atol=2e-3)

    def side_contrast(light_gradient):
        """(red right - left, green top - bottom) of the no-contact image without markers."""
        flat = np.asarray(reference_image(SensorModel.create(light_gradient=light_gradient), markers=False))
        return flat[:, -8:, 0].mean() - flat[:, :8, 0].mean(), flat[:8, :, 1].mean() - flat[-8:, :, 1].mean()

    # Each light is brighter on its own side: red (light 0, from +x) on the right, green (light 1, from
    # +y) on top; without the gradient the pad is uniform.
    np.testing.assert_allclose(side_contrast(0.0), 0.0, atol=1e-5)
    assert min(side_contrast(0.25)) > 0.03


def test_markers_are_dark_dots_that_move_with_shift():
    s = SensorModel.create(light_gradient=0.0)
    ref = np.asarray(reference_image(s))
    flat = np.asarray(reference_image(s, markers=False))
    # A dot at the pad centre: the centre pixels are darkened by about marker_darkness.
    r, c = s.rgb_shape[0] // 2, s.rgb_shape[1] // 2
    ratio = ref[r - 1 : r + 1, c - 1 : c + 1] / flat[r - 1 : r + 1, c - 1 : c + 1]
    assert np.all(ratio < 1 - 0.6 * float(s.marker_darkness))
    # Between dots (half a pitch away along both axes) nothing is darkened.
    half = round(float(s.marker_pitch) / 2 / (float(s.pad_width) / s.rgb_shape[1]))
    np.testing.assert_allclose(ref[r + half, c + half], flat[r + half, c + half], rtol=1e-3)
    # Shifting the markers by one camera pixel along +x moves the pattern one column right.
    dx = float(s.pad_width) / s.rgb_shape[1]
    shifted = np.asarray(render_rgb(s, jnp.zeros(s.rgb_shape), marker_shift=jnp.asarray([dx, 0.0])))
    np.testing.assert_allclose(shifted[8:-8, 9:-8], ref[8:-8, 8:-9], atol=2e-3)
    # A per-pixel shear field is accepted too.
    field = jnp.zeros((*s.rgb_shape, 2)).at[..., 1].set(1e-4)
    assert render_rgb(s, jnp.zeros(s.rgb_shape), marker_shift=field).shape == (*s.rgb_shape, 3)


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_builtin_objects_render_without_nan(sensor, name):
    obj = ObjectModel.builtin(name)
    depth = np.asarray(obj.face_depth)
    assert depth.shape[0] <= MAP_SHAPE[0] and depth.shape[1] <= MAP_SHAPE[1]
    # Pad the heightmap (off the object: FAR_DEPTH) so that all objects share one compiled renderer.
    pad = [(0, MAP_SHAPE[0] - depth.shape[0]), (0, MAP_SHAPE[1] - depth.shape[1])]
    obj = jdc.replace(obj, face_depth=jnp.asarray(np.pad(depth, pad, constant_values=FAR_DEPTH)))
    # Put the middle of the contact face at the pad centre, turned by 0.3 rad.
    rows, cols = np.nonzero(depth < float(sensor.penetration_depth))
    centre = np.asarray(obj.face_origin) + float(obj.face_res) * np.array([cols.mean(), rows.mean()])
    theta = 0.3
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    X = jnp.asarray([*(-rot @ centre), theta])
    soft_sum, grad = soft_sum_and_grad(sensor, obj, X)
    assert np.asarray(render_mask(sensor, obj, X)).any()
    assert np.isfinite(float(soft_sum)) and np.all(np.isfinite(np.asarray(grad)))


# --- validation ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"penetration_depth": -1e-4}, "penetration_depth"),
        ({"penetration_depth": float("nan")}, "penetration_depth"),
        ({"penetration_depth": 0.02}, "penetration_depth"),  # beyond FAR_DEPTH / 2: all would be contact
        ({"pad_width": 0.0}, "pad_width"),
        ({"pad_height": float("inf")}, "pad_height"),
        ({"soft_width": 0.0}, "soft_width"),
        ({"shape": (36,)}, "shape"),
        ({"shape": (1, 48)}, "shape"),
        ({"shape": (36.0, 48)}, "shape"),
        ({"rgb_upsample": 0}, "rgb_upsample"),
        ({"noise_std": -0.1}, "noise_std"),
        ({"blur_sigma": "wide"}, "blur_sigma"),
        ({"light_gradient": 1.5}, "light_gradient"),
        ({"marker_darkness": 2.0}, "marker_darkness"),
        ({"marker_radius": 2e-3}, "marker_radius"),  # more than half the pitch
        ({"light_directions": [[1.0, 0.0, -0.2]] * 3}, "light_directions"),
        ({"light_directions": [[1.0, 0.0]]}, "light_directions"),
        ({"light_colors": [[0.5, 0.5, 0.5]]}, "light_colors"),  # 1 colour for 3 lights
        ({"background": [0.1, 0.1, 2.0]}, "background"),
    ],
)
def test_create_rejects_bad_fields(kwargs, field):
    with pytest.raises(ValueError, match=f"'{field}'"):
        SensorModel.create(**kwargs)


def test_create_rejects_unknown_fields_and_normalises():
    with pytest.raises(TypeError, match="pixel_size"):
        SensorModel.create(pixel_size=1e-3)
    s = SensorModel.create(light_directions=[[2.0, 0.0, 2.0], [0.0, 1.0, 1.0]], light_colors=[[1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.light_directions), axis=1), 1.0, rtol=1e-6)
    assert render_rgb(s, jnp.zeros(s.rgb_shape)).shape == (*s.rgb_shape, 3)
    assert jdc.replace(s, noise_std=0.02).shape == s.shape


def test_render_functions_reject_bad_arguments(sensor, cylinder):
    with pytest.raises(ValueError, match="'X'"):
        render_mask(sensor, cylinder, jnp.zeros(2))
    with pytest.raises(ValueError, match="'X'"):
        render_soft_mask(sensor, cylinder, jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="'poses'"):
        render_masks(sensor, cylinder, jnp.zeros(3))
    with pytest.raises(ValueError, match="'batch_size'"):
        render_masks(sensor, cylinder, jnp.zeros((4, 3)), batch_size=0)
    with pytest.raises(ValueError, match="'depth'"):
        render_rgb(sensor, jnp.zeros(sensor.shape))  # mask resolution instead of the camera's
    with pytest.raises(ValueError, match="'marker_shift'"):
        render_rgb(sensor, jnp.zeros(sensor.rgb_shape), marker_shift=jnp.zeros(3))
