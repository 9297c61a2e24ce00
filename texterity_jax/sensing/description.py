"""A tactile sensor described in physical units, for reconstructing contact masks from its camera frames.

Every image-space size the reconstruction uses (smoothing, marker removal, edge shrink, smallest region)
comes from these millimetres and the frame's size, so one description serves any camera resolution and
any output mask resolution. NumPy only (no JAX): reading a recorded experiment needs no accelerator stack.

A description is stored as JSON (``SENSOR.json``; :meth:`SensorDescription.load` / :meth:`save`):

=====================  ===========================================================================
``shape``               ``[rows, cols]`` of the contact masks the estimator consumes
``pad_width_mm``        width of the gel area the camera frame covers (its mm per pixel is this over
``pad_height_mm``       the frame's width), and its height
``marker_diameter_mm``  diameter of a printed marker dot (``0``: no markers)
``marker_pitch_mm``     spacing of the marker grid
``min_change``          the noise floor: smallest colour change (intensity in ``[0, 1]``) read as contact
``roi``                 optional PNG (path relative to the JSON file) of the camera pixels that see gel;
                        black pixels (a GelSlim frame's dark corners) are ignored
``model``               optional further ``SensorModel`` fields (SI units) for the estimator's models
=====================  ===========================================================================
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from texterity_jax.errors import InputError

__all__ = ["DEFAULT_MASK_PIXEL_MM", "DEFAULT_RGB_UPSAMPLE", "SensorDescription"]

DEFAULT_RGB_UPSAMPLE = 4
"""Default camera pixels per mask pixel along each axis (``SensorModel.rgb_upsample``)."""

DEFAULT_MASK_PIXEL_MM = 0.5
"""The default sensor's mask pixel (24 mm / 48 columns): the pixel assumed where no description is given."""

_DERIVED = ("shape", "pad_width", "pad_height", "marker_pitch", "marker_radius")
"""SensorModel fields that the description's own fields determine."""


@dataclasses.dataclass(frozen=True)
class SensorDescription:
    """Geometry of a tactile pad and its camera in millimetres (validated on construction).

    Attributes:
        shape: ``(rows, cols)`` of the contact mask.
        pad_width: width of the gel area one camera frame covers (mm).
        pad_height: its height (mm).
        marker_diameter: diameter of a marker dot (mm); ``0`` for a sensor without markers.
        marker_pitch: spacing of the marker grid (mm).
        min_change: smallest colour change read as contact (intensity in ``[0, 1]``), > 0.
        roi: ``(H, W)`` bool image of the camera pixels that see gel, or ``None`` (all of them).
        model: further ``SensorModel.create`` keyword arguments (SI units), e.g. the photometry of a
            simulated sensor; used where a log's sensor model is built from the description.
    """

    shape: tuple[int, int] = (36, 48)
    pad_width: float = 24.0
    pad_height: float = 18.0
    marker_diameter: float = 0.6
    marker_pitch: float = 2.5
    min_change: float = 0.03
    roi: np.ndarray | None = None
    model: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        shape = self.shape
        if (
            not isinstance(shape, tuple | list)
            or len(shape) != 2
            or not all(isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1 for n in shape)
        ):
            raise InputError(f"sensor description field 'shape' must be [rows, cols] of ints >= 1, got {shape!r}")
        object.__setattr__(self, "shape", (int(shape[0]), int(shape[1])))
        for name, lo_open in (
            ("pad_width", True),
            ("pad_height", True),
            ("marker_diameter", False),
            ("marker_pitch", True),
            ("min_change", True),
        ):
            v = getattr(self, name)
            ok = isinstance(v, int | float | np.number) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or v < 0 or (lo_open and v == 0):
                raise InputError(
                    f"sensor description field '{name}' must be a finite number {'>' if lo_open else '>='} 0, got {v!r}"
                )
            object.__setattr__(self, name, float(v))
        if self.marker_diameter >= self.marker_pitch:
            raise InputError(
                f"sensor description field 'marker_diameter' ({self.marker_diameter} mm) must be smaller than"
                f" 'marker_pitch' ({self.marker_pitch} mm)"
            )
        if self.roi is not None:
            roi = np.asarray(self.roi)
            if roi.ndim != 2 or roi.dtype != np.bool_ or not roi.any():
                raise InputError(
                    f"sensor description field 'roi' must be a 2-D bool image with some True pixels, got"
                    f" {roi.dtype} {roi.shape}"
                )
            object.__setattr__(self, "roi", roi)
        if not isinstance(self.model, dict) or set(self.model) & set(_DERIVED):
            raise InputError(
                f"sensor description field 'model' must be a dict of SensorModel fields other than {_DERIVED},"
                f" got {self.model!r}"
            )

    @classmethod
    def for_mask_shape(cls, shape: tuple[int, int]) -> SensorDescription:
        """The default sensor's pixel pitch and markers for masks of ``shape``: what a frame without a
        description is taken to be (its mask pixels are :data:`DEFAULT_MASK_PIXEL_MM` wide)."""
        rows, cols = shape
        return cls(shape=(rows, cols), pad_width=cols * DEFAULT_MASK_PIXEL_MM, pad_height=rows * DEFAULT_MASK_PIXEL_MM)

    @classmethod
    def from_model(cls, sensor: Any, **fields: Any) -> SensorDescription:
        """The description of a ``sensing.sensor.SensorModel`` (its other fields kept in ``model``);
        ``fields`` override (e.g. ``roi``, ``min_change``)."""
        # The shortest decimal of each stored (float32) value, so that 0.024 m comes back as 24 mm exactly.
        scalar = lambda name: float(str(np.asarray(getattr(sensor, name))[()]))  # noqa: E731
        model = {
            f.name: np.asarray(getattr(sensor, f.name)).tolist()
            for f in dataclasses.fields(sensor)
            if f.name not in _DERIVED
        }
        args = {
            "shape": tuple(sensor.shape),
            "pad_width": round(1e3 * scalar("pad_width"), 9),
            "pad_height": round(1e3 * scalar("pad_height"), 9),
            "marker_diameter": round(2e3 * scalar("marker_radius"), 9),
            "marker_pitch": round(1e3 * scalar("marker_pitch"), 9),
            "model": model,
        }
        return cls(**{**args, **fields})

    def model_fields(self) -> dict[str, Any]:
        """``SensorModel.create`` keyword arguments (SI units) of this sensor, as a log's ``sensor`` entry."""
        return {
            **self.model,
            "shape": list(self.shape),
            "pad_width": self.pad_width * 1e-3,
            "pad_height": self.pad_height * 1e-3,
            "marker_pitch": self.marker_pitch * 1e-3,
            "marker_radius": self.marker_diameter * 0.5e-3,
        }

    def camera_pixel(self, frame_shape: tuple[int, int]) -> float:
        """Side of one camera pixel (mm) in frames of ``(H, W)`` (the mean of its width and height)."""
        h, w = frame_shape
        return 0.5 * (self.pad_width / w + self.pad_height / h)

    def mask_pixel_area(self) -> float:
        """Area of one mask pixel (mm^2)."""
        return (self.pad_width / self.shape[1]) * (self.pad_height / self.shape[0])

    def check_frame_shape(self, frame_shape: tuple[int, int]) -> None:
        """Raise ``InputError`` unless the region of interest matches frames of ``(H, W)``."""
        if self.roi is not None and self.roi.shape != tuple(frame_shape):
            raise InputError(
                f"sensor description field 'roi' has shape {self.roi.shape}, the frames are {tuple(frame_shape)}"
            )

    @classmethod
    def load(cls, path: str | Path) -> SensorDescription:
        """Read a ``SENSOR.json`` (see the module docstring); ``InputError`` names the file and field."""
        import cv2

        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"sensor description {str(path)!r}: not a readable JSON file ({exc})") from exc
        keys = {"shape", "pad_width_mm", "pad_height_mm", "marker_diameter_mm", "marker_pitch_mm"}
        if not isinstance(raw, dict) or not keys <= raw.keys():
            missing = sorted(keys - (raw.keys() if isinstance(raw, dict) else set()))
            raise InputError(f"sensor description {str(path)!r}: lacks the field(s) {missing}")
        unknown = sorted(raw.keys() - keys - {"min_change", "roi", "model"})
        if unknown:
            raise InputError(f"sensor description {str(path)!r}: unknown field(s) {unknown}")
        roi = None
        if raw.get("roi") is not None:
            roi_path = path.parent / str(raw["roi"])
            img = cv2.imread(str(roi_path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"sensor description {str(path)!r}: field 'roi': cannot read image {str(roi_path)!r}")
            roi = img > 127
        shape = raw["shape"]
        try:
            return cls(
                shape=tuple(shape) if isinstance(shape, list) else shape,
                pad_width=raw["pad_width_mm"],
                pad_height=raw["pad_height_mm"],
                marker_diameter=raw["marker_diameter_mm"],
                marker_pitch=raw["marker_pitch_mm"],
                min_change=raw.get("min_change", cls.min_change),
                roi=roi,
                model=raw.get("model", {}),
            )
        except InputError as exc:
            raise InputError(f"{str(path)!r}: {exc}") from exc

    def save(self, path: str | Path) -> Path:
        """Write this description as ``path`` (JSON) and, with a region of interest, ``<stem>_roi.png``."""
        from texterity_jax.outputs import write_json, write_png

        path = Path(path)
        payload: dict[str, Any] = {
            "shape": list(self.shape),
            "pad_width_mm": self.pad_width,
            "pad_height_mm": self.pad_height,
            "marker_diameter_mm": self.marker_diameter,
            "marker_pitch_mm": self.marker_pitch,
            "min_change": self.min_change,
        }
        if self.roi is not None:
            roi_name = f"{path.stem}_roi.png"
            write_png(path.parent / roi_name, self.roi)
            payload["roi"] = roi_name
        if self.model:
            payload["model"] = self.model
        return write_json(path, payload)
