"""Tactile sensing: render the contact depth, mask and RGB image of a relative pose; RGB -> contact mask."""

from texterity_jax.sensing.reconstruct import estimate_noise, reconstruct_mask
from texterity_jax.sensing.sensor import (
    DEFAULT_RGB_UPSAMPLE,
    SensorModel,
    pixel_points,
    reference_image,
    render_depth,
    render_mask,
    render_masks,
    render_rgb,
    render_soft_mask,
)

__all__ = [
    "DEFAULT_RGB_UPSAMPLE",
    "SensorModel",
    "pixel_points",
    "render_depth",
    "render_mask",
    "render_soft_mask",
    "render_masks",
    "render_rgb",
    "reference_image",
    "reconstruct_mask",
    "estimate_noise",
]
