import subprocess
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sensing_helpers import box_object, cylinder_object, iou

from texterity_jax.errors import InputError
from texterity_jax.sensing import (
    SensorModel,
    estimate_noise,
    reconstruct_mask,
    reference_image,
    render_depth,
    render_mask,
    render_rgb,
)
from texterity_jax.sensing.artefacts import ARTEFACTS, artefact_set
from texterity_jax.sensing.description import SensorDescription

PIXEL = 5e-4  # default mask pixel (m); markers shifted by "1 px" move this far


@pytest.fixture(scope="module")
def objects():
    return {"cylinder": cylinder_object(), "box": box_object()}


def contact_frames(objects, noise, n_per_object=8, seed=0):
    """Random poses with contact; markers shifted by up to 1 mask pixel. -> {name: (frames, masks)}."""
    sensor = SensorModel.create(noise_std=noise)
    rng = np.random.default_rng(seed)
    out = {}
    for name, obj in objects.items():
        frames, masks = [], []
        while len(frames) < n_per_object:
            X = jnp.asarray([rng.uniform(-7e-3, 7e-3), rng.uniform(-6e-3, 6e-3), rng.uniform(-np.pi, np.pi)])
            mask = np.asarray(render_mask(sensor, obj, X))
            if mask.sum() < 5:
                continue
            shift = jnp.asarray(rng.uniform(-PIXEL, PIXEL, 2))
            key = jax.random.PRNGKey(rng.integers(1 << 30))
            depth = render_depth(sensor, obj, X, fine=True)
            frames.append(np.asarray(render_rgb(sensor, depth, key, marker_shift=shift)))
            masks.append(mask)
        out[name] = np.stack(frames), np.stack(masks)
    return out


@pytest.fixture(scope="module")
def reference():
    return np.asarray(reference_image(SensorModel.create()))


def mean_and_min_iou(frames, masks, reference, **kwargs):
    rec = reconstruct_mask(frames, reference, **kwargs)
    assert rec.shape == masks.shape and rec.dtype == bool
    scores = [iou(r, m) for r, m in zip(rec, masks, strict=True)]
    return np.mean(scores), np.min(scores)


@pytest.fixture(scope="module")
def iou_by_noise(objects, reference):
    """Mean and min IoU of the reconstruction per object at three noise levels (same poses)."""
    result = {}
    for noise in (0.01, 0.04, 0.08):
        for name, (frames, masks) in contact_frames(objects, noise).items():
            result[noise, name] = mean_and_min_iou(frames, masks, reference)
    return result


def test_reconstruction_matches_rendered_mask_at_low_noise(iou_by_noise):
    # Measured on 20 poses each: cylinder mean 0.95 (min 0.91), box mean 0.935 (min 0.90).
    for name in ("cylinder", "box"):
        mean, worst = iou_by_noise[0.01, name]
        assert mean > 0.92, (name, mean)
        assert worst > 0.85, (name, worst)


def test_reconstruction_degrades_gracefully_with_noise(iou_by_noise):
    # Measured on 20 poses each: cylinder 0.92 / 0.87 and box 0.94 / 0.94 at noise 0.04 / 0.08; the thin
    # cylinder band suffers first because heavier smoothing and a higher threshold eat its edges.
    assert iou_by_noise[0.04, "cylinder"][0] > 0.88
    assert iou_by_noise[0.08, "cylinder"][0] > 0.8
    for noise in (0.04, 0.08):
        assert iou_by_noise[noise, "box"][0] > 0.9
    for name in ("cylinder", "box"):
        assert iou_by_noise[0.08, name][0] <= iou_by_noise[0.01, name][0] + 0.02


def no_contact_frames(sensor, key=None):
    """Zero-depth frames with the markers moved by ~1 mask pixel in several directions and by a shear field."""
    zero = jnp.zeros(sensor.rgb_shape)
    shifts = [(PIXEL, 0.0), (0.0, -PIXEL), (0.7 * PIXEL, 0.7 * PIXEL), (0.25 * PIXEL, 0.0)]
    x = np.asarray(jnp.linspace(-1.0, 1.0, sensor.rgb_shape[1]))
    shear = np.zeros((*sensor.rgb_shape, 2), np.float32)
    shear[..., 0] = PIXEL * x  # the gel stretched: markers move by up to 1 px at the pad's sides
    keys = [None] * 5 if key is None else list(jax.random.split(key, 5))
    pairs = zip(keys, [*shifts, shear], strict=True)
    frames = [render_rgb(sensor, zero, k, marker_shift=jnp.asarray(s)) for k, s in pairs]
    return np.stack([np.asarray(f) for f in frames])


@pytest.mark.parametrize("noise", [0.0, 0.01, 0.08])
def test_no_false_contact_from_markers_lighting_or_noise(reference, noise):
    sensor = SensorModel.create(noise_std=noise)
    key = None if noise == 0.0 else jax.random.PRNGKey(7)
    frames = no_contact_frames(sensor, key)
    # The shifted markers really are in the images (a plain difference would see them).
    assert np.max(np.abs(frames - reference)) > 0.15
    rec = reconstruct_mask(frames, reference)
    assert rec.shape == (len(frames), *sensor.shape)
    assert not rec.any(), rec.sum(axis=(1, 2))


def test_no_false_contact_with_a_noisy_reference():
    sensor = SensorModel.create(noise_std=0.01)
    ref = np.asarray(reference_image(sensor, jax.random.PRNGKey(1)))
    frames = no_contact_frames(sensor, jax.random.PRNGKey(2))
    assert not reconstruct_mask(frames, ref).any()


def test_empty_contact_gives_empty_mask(reference):
    rec = reconstruct_mask(reference, reference)
    assert rec.shape == SensorModel().shape and rec.dtype == bool and not rec.any()


def test_noise_estimate_ignores_markers_lighting_and_contact(objects, reference):
    assert estimate_noise(reference) < 1e-3  # noise-free, with markers and lighting gradients
    for noise in (0.01, 0.08):
        frames, _ = contact_frames({"box": objects["box"]}, noise, n_per_object=2, seed=3)["box"]
        for frame in frames:
            assert estimate_noise(frame) == pytest.approx(noise, rel=0.05)


def test_batch_uint8_and_single_frames_agree(objects, reference):
    frames, masks = contact_frames({"cylinder": objects["cylinder"]}, 0.01, n_per_object=3, seed=5)["cylinder"]
    batched = reconstruct_mask(frames, reference)
    for frame, rec in zip(frames, batched, strict=True):
        np.testing.assert_array_equal(reconstruct_mask(frame, reference), rec)
    as_uint8 = lambda a: np.round(a * 255).astype(np.uint8)  # noqa: E731
    rec8 = reconstruct_mask(as_uint8(frames), as_uint8(reference))
    assert all(iou(a, b) > 0.9 for a, b in zip(rec8, batched, strict=True))
    # Masks come back at the mask resolution even for a non-default camera factor.
    small = SensorModel.create(rgb_upsample=2)
    ref2 = np.asarray(reference_image(small))
    X = jnp.asarray([0.0, 0.0, 0.4])
    rgb2 = np.asarray(render_rgb(small, render_depth(small, objects["box"], X, fine=True)))
    rec2 = reconstruct_mask(rgb2, ref2, rgb_upsample=2)
    assert rec2.shape == small.shape
    assert iou(rec2, np.asarray(render_mask(small, objects["box"], X))) > 0.85


@pytest.mark.parametrize(
    "rgb, ref, kwargs, name",
    [
        (np.zeros((144, 192)), None, {}, "'rgb'"),  # no channel axis
        (np.zeros((144, 192, 4)), None, {}, "'rgb'"),  # RGBA
        (np.zeros((2, 2, 144, 192, 3)), None, {}, "'rgb'"),  # two batch axes
        (np.zeros((144, 192, 3), np.int32), None, {}, "dtype"),
        (np.full((144, 192, 3), np.nan), None, {}, "NaN"),
        (np.full((144, 192, 3), 255.0), None, {}, "'rgb'"),  # float in 0..255
        (np.zeros((144, 192, 3)), np.zeros((144, 96, 3)), {}, "reference's shape"),
        (np.zeros((144, 192, 3)), np.full((144, 192, 3), np.inf), {}, "'reference'"),
        (np.zeros((144, 192, 3)), None, {"rgb_upsample": 0}, "'rgb_upsample'"),
        (np.zeros((144, 192, 3)), None, {"vote": 1.5}, "'vote'"),
        (np.zeros((144, 192, 3)), None, {"threshold_sigma": float("nan")}, "'threshold_sigma'"),
        (np.zeros((144, 192, 3)), None, {"min_change": -0.1}, "'min_change'"),
    ],
)
def test_bad_inputs_name_the_argument(rgb, ref, kwargs, name):
    ref = np.zeros((144, 192, 3)) if ref is None else ref
    with pytest.raises(ValueError, match=name):
        reconstruct_mask(rgb, ref, **kwargs)


def test_importing_the_reconstruction_loads_no_jax():
    code = "import sys, texterity_jax.sensing.reconstruct, texterity_jax.sensing.calibrate; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.fixture(scope="module")
def artefact_results():
    """Per artefact class: the set and its reconstruction."""
    out = {}
    for kind in ARTEFACTS:
        s = artefact_set(kind, 8, seed=11)
        out[kind] = s, reconstruct_mask(s.frames, s.reference, s.description)
    return out


def test_every_artefact_class_is_recovered(artefact_results):
    # Measured on these 8 frames per class: mean IoU 0.93-0.94 (ball, drift, shear 0.92-0.93).
    for kind in ARTEFACTS[:-1]:
        s, rec = artefact_results[kind]
        scores = [iou(r, m) for r, m in zip(rec, s.masks, strict=True)]
        assert np.mean(scores) > 0.9 and np.min(scores) > 0.8, (kind, np.mean(scores), np.min(scores))


def test_hole_filling_recovers_flat_tops(artefact_results):
    # A press's flat centre leaves the shading unchanged: only its rim shows without the filling.
    for kind in ("ball", "flat_press"):
        s, rec = artefact_results[kind]
        unfilled = reconstruct_mask(s.frames[:4], s.reference, s.description, fill_holes=False)
        assert rec[:4].sum() > 1.1 * unfilled.sum(), kind
        assert np.mean([iou(r, m) for r, m in zip(unfilled, s.masks[:4], strict=True)]) < 0.85, kind


def test_no_contact_and_sheared_markers_give_no_false_contact(artefact_results):
    s, rec = artefact_results["no_contact"]
    assert s.masks.sum() == 0 and rec.mean(axis=(1, 2)).max() < 0.005
    # Drift and shear are really in the frames.
    assert np.abs(s.frames.astype(float) - s.reference).max() > 40
    marker_px = np.pi * (s.description.marker_diameter / 2) ** 2 / s.description.mask_pixel_area()
    s, rec = artefact_results["shear"]
    for r, m in zip(rec, s.masks, strict=True):
        near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        _, _, stats, _ = cv2.connectedComponentsWithStats((r & ~near).astype(np.uint8), connectivity=8)
        assert all(a <= marker_px for a in stats[1:, cv2.CC_STAT_AREA])


def test_marker_removal_matters_for_sheared_markers(artefact_results):
    # Markers displaced by shear, left in, read as contact all over the pad.
    s, _ = artefact_results["no_contact"]
    assert reconstruct_mask(s.frames[:2], s.reference, s.description, marker_size=0.0).mean() > 0.1
    s, rec = artefact_results["shear"]
    kept = reconstruct_mask(s.frames[:2], s.reference, s.description, marker_size=0.0)
    assert np.mean([iou(r, m) for r, m in zip(kept, s.masks[:2], strict=True)]) < 0.5


def test_odd_frame_sizes_and_region_of_interest(artefact_results):
    for kind, shape in (("size_280x387", (35, 48)), ("size_320x427", (40, 53)), ("dark_corners", (36, 48))):
        s, rec = artefact_results[kind]
        assert rec.shape[1:] == shape and s.masks.shape[1:] == shape
    s, _ = artefact_results["dark_corners"]
    with pytest.raises(InputError, match="'roi'"):
        reconstruct_mask(s.frames[:, :-1], s.reference[:-1], s.description)


def test_output_resolution_leaves_the_result_alone(objects):
    """The same camera frames reconstructed at 1, 2, 4 and 8 camera pixels per mask pixel, each against
    the mask rendered at that resolution."""
    sensor = SensorModel.create(noise_std=0.01)
    description = SensorDescription.from_model(sensor)
    frames, poses = [], []
    rng = np.random.default_rng(4)
    for obj in objects.values():
        for _ in range(4):
            X = jnp.asarray([rng.uniform(-5e-3, 5e-3), rng.uniform(-4e-3, 4e-3), rng.uniform(-np.pi, np.pi)])
            frames.append(
                np.asarray(render_rgb(sensor, render_depth(sensor, obj, X, fine=True), jax.random.PRNGKey(1)))
            )
            poses.append((obj, X))
    ref = np.asarray(reference_image(sensor))
    scores = {}
    for u in (1, 2, 4, 8):
        coarse = SensorModel.create(shape=(144 // u, 192 // u))
        rec = reconstruct_mask(np.stack(frames), ref, description, rgb_upsample=u)
        scores[u] = np.mean(
            [iou(r, np.asarray(render_mask(coarse, o, X))) for r, (o, X) in zip(rec, poses, strict=True)]
        )
    assert max(scores.values()) - min(scores.values()) < 0.02, scores
    assert min(scores.values()) > 0.9, scores


def test_frame_types_agree(objects, reference):
    frames, _ = contact_frames({"box": objects["box"]}, 0.01, n_per_object=2, seed=8)["box"]
    base = reconstruct_mask(frames, reference)
    u16 = lambda a: np.round(a * 65535).astype(np.uint16)  # noqa: E731
    np.testing.assert_array_equal(reconstruct_mask(u16(frames), u16(reference)), base)
    grey = reconstruct_mask(frames.mean(axis=-1), reference.mean(axis=-1))
    assert grey.shape == base.shape and all(iou(a, b) > 0.7 for a, b in zip(grey, base, strict=True))
    diff = reconstruct_mask(np.clip(frames - reference, -1, 1), None)
    assert all(iou(a, b) > 0.8 for a, b in zip(diff, base, strict=True))
    with pytest.raises(InputError, match="int16"):
        reconstruct_mask(np.zeros((144, 192, 3), np.int32), None)
