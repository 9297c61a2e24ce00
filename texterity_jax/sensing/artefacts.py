"""Synthetic tactile frames with the artefacts of real sensors, and their true contact masks.

Rendered by the sensor model (:func:`texterity_jax.sensing.sensor.render_rgb`) with what simulated frames
otherwise lack and recorded GelSight/GelSlim frames show:

=================  ======================================================================================
``ball``            a ball pressed into the gel (a spherical cap): its centre is flat, so only the rim shades
``flat_press``      a flat punch (disc or rounded rectangle, rounded edge): a flat top, a thin visible rim
``drift``           a press, the lights' colours and gradient and the gel's colour drifted since the reference
``shear``           a press, the markers displaced by a shear field (a shift of up to a marker diameter, a
                    rotation and a stretch)
``dark_corners``    a press on a frame whose corners are dark (vignetting); the description's region of
                    interest is the lit part
``size_280x387``    a press on a 280 x 387 camera frame (masks 35 x 48), and likewise ``size_320x427``
``size_320x427``    (masks 40 x 53): frame sizes that are no multiple of the mask's
``no_contact``      no contact at all, but lighting drift, sheared markers and noise
=================  ======================================================================================

Every press has no contact darkening (the flat part of a real press leaves the shading unchanged). The
frames are uint8 with Gaussian pixel noise; the reference has a sixteenth of its variance (an average
of 16 frames). Ground truth: a mask pixel is contact where the indentation at its centre is positive.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.sensing.description import SensorDescription
from texterity_jax.sensing.sensor import SensorModel, render_rgb

__all__ = ["ARTEFACTS", "ArtefactSet", "artefact_set"]

ARTEFACTS = (
    "ball",
    "flat_press",
    "drift",
    "shear",
    "dark_corners",
    "size_280x387",
    "size_320x427",
    "no_contact",
)
"""The artefact classes :func:`artefact_set` renders (see the module docstring)."""

_ODD_SIZES = {"size_280x387": ((280, 387), (35, 48)), "size_320x427": ((320, 427), (40, 53))}
"""Camera frame and mask shapes of the odd-size classes; their camera pixel is 1/16 mm."""


class ArtefactSet(NamedTuple):
    """Frames of one artefact class with their truth.

    Attributes:
        frames: ``(N, H, W, 3)`` uint8 camera frames.
        reference: ``(H, W, 3)`` uint8 no-contact frame (nominal lighting, markers at rest).
        masks: ``(N, rows, cols)`` bool true contact masks.
        description: the sensor in physical units (mask shape, pad, markers, region of interest).
    """

    frames: np.ndarray
    reference: np.ndarray
    masks: np.ndarray
    description: SensorDescription


def _grid(shape: tuple[int, int], pad: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Pad coordinates (mm, x right, y up, origin at the centre) of the centres of a ``shape`` pixel grid."""
    rows, cols = shape
    w, h = pad
    x = -w / 2 + (np.arange(cols) + 0.5) * w / cols
    y = h / 2 - (np.arange(rows) + 0.5) * h / rows
    return np.meshgrid(x, y)


def _press(rng: np.random.Generator, kind: str, reach: tuple[float, float]):
    """A random indentation ``(x, y) mm -> depth mm``: a ball (spherical cap) or a flat punch, centred
    within ``reach`` (mm) of the pad centre."""
    cx, cy = rng.uniform(-reach[0], reach[0]), rng.uniform(-reach[1], reach[1])
    if kind == "ball":
        radius, ball = rng.uniform(2.0, 4.0), rng.uniform(6.0, 12.0)
        top = radius**2 / (2 * ball)
        return lambda x, y: np.maximum(top - ((x - cx) ** 2 + (y - cy) ** 2) / (2 * ball), 0.0)
    a, b = rng.uniform(1.5, 4.0), rng.uniform(1.5, 4.0)
    disc = rng.random() < 0.5
    angle, edge, depth = rng.uniform(0, np.pi), rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.4)
    corner = min(a, b) if disc else rng.uniform(0.3, 1.0)
    c, s = np.cos(angle), np.sin(angle)

    def punch(x, y):
        u, v = c * (x - cx) + s * (y - cy), -s * (x - cx) + c * (y - cy)
        if disc:
            inside = a - np.hypot(u, v)
        else:  # rounded rectangle: signed distance inside, positive within
            qx, qy = np.abs(u) - (a - corner), np.abs(v) - (b - corner)
            outside = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)
            inside = corner - outside
        return depth * np.clip(inside / edge, 0.0, 1.0)

    return punch


def _drifted(sensor: SensorModel, rng: np.random.Generator) -> SensorModel:
    """The sensor with each light's brightness off by up to 6 %, the light gradient by up to 0.05 and the
    gel colour by up to 3 / 255: a few minutes of a real sensor's drift."""
    colors = np.asarray(sensor.light_colors) * rng.uniform(0.94, 1.06, (len(sensor.light_colors), 1))
    background = np.clip(np.asarray(sensor.background) + rng.uniform(-3 / 255, 3 / 255, 3), 0.0, 1.0)
    gradient = float(np.clip(float(sensor.light_gradient) + rng.uniform(-0.05, 0.05), 0.0, 0.9))
    return SensorModel(
        **{
            **{f: getattr(sensor, f) for f in sensor.__dataclass_fields__},
            "light_colors": jnp.asarray(colors, jnp.float32),
            "background": jnp.asarray(background, jnp.float32),
            "light_gradient": jnp.asarray(gradient, jnp.float32),
        }
    )


def _shear(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, diameter: float) -> np.ndarray:
    """Marker displacement field (m, gripper frame) on the camera grid ``x, y`` (mm): a shift of up to a
    marker diameter, a rotation of up to 2 degrees and a stretch of up to 2 %."""
    shift = rng.uniform(-diameter, diameter, 2)
    turn, stretch = np.deg2rad(rng.uniform(-2, 2)), rng.uniform(-0.02, 0.02)
    dx = shift[0] - turn * y + stretch * x
    dy = shift[1] + turn * x + stretch * y
    return 1e-3 * np.stack([dx, dy], axis=-1)


def artefact_set(kind: str, num: int, seed: int = 0, noise: float = 0.01) -> ArtefactSet:
    """``num`` frames of the artefact class ``kind`` (one of :data:`ARTEFACTS`) with pixel noise std
    ``noise`` (intensity), reproducible from ``seed``."""
    if kind not in ARTEFACTS:
        raise InputError(f"argument 'kind' must be one of {ARTEFACTS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    if kind in _ODD_SIZES:
        (h, w), mask_shape = _ODD_SIZES[kind]
        sensor = SensorModel.create(
            shape=(h, w), rgb_upsample=1, pad_width=w / 16e3, pad_height=h / 16e3, contact_darkening=0.0
        )
    else:
        sensor = SensorModel.create(contact_darkening=0.0)
        h, w = sensor.rgb_shape
        mask_shape = sensor.shape
    pad = (1e3 * float(sensor.pad_width), 1e3 * float(sensor.pad_height))
    x, y = _grid((h, w), pad)
    mx, my = _grid(mask_shape, pad)
    vignette, roi = np.ones((h, w)), None
    if kind == "dark_corners":
        r = np.hypot(x / (0.5 * pad[0]), y / (0.5 * pad[1]))
        vignette = np.clip((1.25 - r) / 0.25, 0.05, 1.0)  # fully lit within 1.0 of the half axes, dark beyond 1.25
        roi = vignette > 0.3
    description = SensorDescription.from_model(sensor, shape=mask_shape, roi=roi)
    reach = (0.5 * pad[0] - 5.0, 0.5 * pad[1] - 5.0)

    def u8(img: np.ndarray, std: float) -> np.ndarray:
        img = vignette[..., None] * img + std * rng.standard_normal(img.shape)
        return np.clip(np.round(255 * img), 0, 255).astype(np.uint8)

    reference = u8(np.asarray(render_rgb(sensor, jnp.zeros((h, w)))), noise / 4)
    frames, masks = [], []
    for _ in range(num):
        shown, shift = sensor, (0.0, 0.0)
        if kind == "no_contact":
            depth_fn = lambda x, y: np.zeros_like(x)  # noqa: E731
        else:
            shape = {"ball": "ball", "flat_press": "flat"}.get(kind) or rng.choice(["ball", "flat"])
            depth_fn = _press(rng, shape, reach)
        if kind in ("drift", "no_contact"):
            shown = _drifted(sensor, rng)
        if kind in ("shear", "no_contact"):
            shift = _shear(rng, x, y, description.marker_diameter)
        depth = 1e-3 * depth_fn(x, y)
        rgb = render_rgb(shown, jnp.asarray(depth, jnp.float32), marker_shift=jnp.asarray(shift, jnp.float32))
        frames.append(u8(np.asarray(rgb), noise))
        masks.append(depth_fn(mx, my) > 0)
    return ArtefactSet(np.stack(frames), reference, np.stack(masks), description)
