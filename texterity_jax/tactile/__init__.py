"""Tactile sensing: render contact depth / masks / RGB images for a relative pose, and RGB -> mask."""

from texterity_jax.tactile.reconstruct import estimate_noise, reconstruct_mask
from texterity_jax.tactile.sensor import (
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
