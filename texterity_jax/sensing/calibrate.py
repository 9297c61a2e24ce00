"""Calibrate a tactile sensor from its frames: marker size and pitch from the reference, noise floor from
frames without contact. NumPy and OpenCV only.
"""

from __future__ import annotations

import cv2
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.sensing.description import SensorDescription
from texterity_jax.sensing.reconstruct import as_frames, reconstruct_mask

__all__ = ["measure_markers", "calibrate_sensor"]

_FLOOR_STEP = 1.25
"""Ratio between the noise floors tried by :func:`calibrate_sensor` (and the margin kept above the last)."""


def measure_markers(reference: np.ndarray, pixel_mm: float) -> tuple[float, float]:
    """``(diameter, pitch)`` in mm of the dark marker dots of an ``(H, W, C)`` float reference image whose
    camera pixel is ``pixel_mm`` wide; ``(0, 1)`` where no dots are found.

    The dots are the dark spots a grey closing (a disc a tenth of the frame's smaller side) removes,
    split from the background by Otsu; diameter from the median dot area, pitch from the median distance
    of each dot to its nearest neighbour.
    """
    grey = reference.mean(axis=-1).astype(np.float32)
    size = max(3, min(grey.shape) // 10) | 1
    dark = cv2.morphologyEx(grey, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))) - grey
    top = float(dark.max())
    if top <= 0:
        return 0.0, 1.0
    d8 = np.round(dark * (255.0 / top)).astype(np.uint8)
    _, dots = cv2.threshold(d8, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, _, stats, centres = cv2.connectedComponentsWithStats(dots, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = areas >= 3
    if keep.sum() < 2:
        return 0.0, 1.0
    areas, centres = areas[keep], centres[1:][keep]
    diameter = 2 * np.sqrt(np.median(areas) / np.pi) * pixel_mm
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    return float(diameter), float(np.median(dist.min(axis=1)) * pixel_mm)


def calibrate_sensor(
    reference: object,
    frames: object,
    shape: tuple[int, int],
    pad_mm: tuple[float, float],
    roi: np.ndarray | None = None,
) -> SensorDescription:
    """A :class:`SensorDescription` from a reference frame and a few frames without contact.

    Args:
        reference: the no-contact reference image (as :func:`reconstruct.reconstruct_mask` takes it).
        frames: ``(N, ...)`` frames of the sensor without contact (lighting and shear may have changed).
        shape: ``(rows, cols)`` of the contact masks wanted.
        pad_mm: ``(width, height)`` of the gel area the frames cover (mm).
        roi: optional ``(H, W)`` bool region of interest.

    Returns:
        the description with the measured marker diameter and pitch, and as ``min_change`` the smallest
        noise floor (in steps of 1.25x from 0.01) at which the frames give empty masks, times 1.25.
    """
    ref = as_frames(reference, reference)[1]
    h, w = ref.shape[:2]
    base = SensorDescription(shape=tuple(shape), pad_width=pad_mm[0], pad_height=pad_mm[1], roi=roi)
    diameter, pitch = measure_markers(ref, base.camera_pixel((h, w)))
    floor = 0.01
    while True:
        description = SensorDescription(
            shape=base.shape,
            pad_width=base.pad_width,
            pad_height=base.pad_height,
            marker_diameter=diameter,
            marker_pitch=pitch,
            min_change=floor,
            roi=roi,
        )
        if not reconstruct_mask(frames, reference, description).any():
            break
        floor *= _FLOOR_STEP
        if floor > 0.5:
            raise InputError("calibrate-sensor: the frames show a change above 0.5 everywhere; are they contact-free?")
    return SensorDescription(**{**description.__dict__, "min_change": round(floor * _FLOOR_STEP, 6)})
