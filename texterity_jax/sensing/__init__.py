"""Tactile sensing: render the contact depth, mask and RGB image of a relative pose; camera frame -> contact mask.

The names below load their module on first use, so that ``texterity_jax.sensing.reconstruct`` and
``texterity_jax.sensing.description`` (NumPy and OpenCV only) can be imported without JAX.
"""

import importlib

_WHERE = {
    "DEFAULT_RGB_UPSAMPLE": "description",
    "SensorDescription": "description",
    "SensorModel": "sensor",
    "pixel_points": "sensor",
    "render_depth": "sensor",
    "render_mask": "sensor",
    "render_soft_mask": "sensor",
    "render_masks": "sensor",
    "render_rgb": "sensor",
    "reference_image": "sensor",
    "reconstruct_mask": "reconstruct",
    "estimate_noise": "reconstruct",
}

__all__ = list(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'texterity_jax.sensing' has no attribute {name!r}")
    return getattr(importlib.import_module(f"texterity_jax.sensing.{_WHERE[name]}"), name)
