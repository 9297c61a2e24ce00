"""Synthetic objects and comparisons shared by the sensing, registration and pipeline tests (a helper
module, not a test module: test modules import it, never each other).

Heightmap objects (:func:`heightmap_object`, :func:`box_object`, :func:`cylinder_object`): analytic contact
faces sampled on one common heightmap shape, so that the renderers compile once for all of them.
:func:`flat_box`: a flat rectangular face on a coarser map, for registration. :data:`HULL`: a convex
hexagon as a discrete model's hull.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from texterity_jax.objects import FAR_DEPTH, ObjectModel

BOX_A, BOX_B = 6e-3, 4e-3  # half extents of the flat face (m)
CYL_R, CYL_L = 1.75e-3, 0.03  # cylinder lying along x: radius, length (m)
MAP_SHAPE = (281, 729)  # every heightmap object is padded to this, so the renderers compile once
MAP_RES = 5e-5

HULL = np.array([[-0.025, -0.005], [0.0, -0.008], [0.025, -0.004], [0.027, 0.005], [0.0, 0.008], [-0.024, 0.006]])
"""A convex hexagon, 5.2 x 1.6 cm, counter-clockwise, in the object frame (m)."""


def heightmap_object(depth_fn, name="synthetic") -> ObjectModel:
    """ObjectModel whose face_depth samples ``depth_fn(x, y)`` (object frame, m) on a centred grid."""
    rows, cols = MAP_SHAPE
    xs = (np.arange(cols) - (cols - 1) / 2) * MAP_RES
    ys = (np.arange(rows) - (rows - 1) / 2) * MAP_RES
    depth = depth_fn(*np.meshgrid(xs, ys))
    covered = np.argwhere(depth < FAR_DEPTH)
    lo, hi = covered.min(axis=0), covered.max(axis=0)
    corners = np.array([[xs[lo[1]], ys[lo[0]]], [xs[hi[1]], ys[lo[0]]], [xs[hi[1]], ys[hi[0]]], [xs[lo[1]], ys[hi[0]]]])
    f = lambda a: jnp.asarray(a, dtype=jnp.result_type(float))  # noqa: E731
    return ObjectModel(
        name=name,
        silhouette=f(corners),
        hull=f(corners),
        face_depth=f(depth),
        face_origin=f([xs[0], ys[0]]),
        face_res=f(MAP_RES),
        l_obj=f(np.hypot(*(corners[2] - corners[0]))),
        z_extent=f([-2 * CYL_R, 0.0]),
        source=name,
        scale=1.0,
        symmetries=f(np.zeros((1, 3))),
    )


def box_object() -> ObjectModel:
    """Flat rectangular face |x| <= BOX_A, |y| <= BOX_B at depth 0 (its edges on heightmap samples)."""
    return heightmap_object(
        lambda x, y: np.where((np.abs(x) <= BOX_A + 1e-9) & (np.abs(y) <= BOX_B + 1e-9), 0.0, FAR_DEPTH), "box"
    )


def cylinder_depth(y):
    return np.where(np.abs(y) <= CYL_R, CYL_R - np.sqrt(np.maximum(CYL_R**2 - y**2, 0.0)), FAR_DEPTH)


def cylinder_object() -> ObjectModel:
    """Cylinder of radius CYL_R and length CYL_L lying along x: depth = r - sqrt(r^2 - y^2)."""
    return heightmap_object(lambda x, y: np.where(np.abs(x) <= CYL_L / 2, cylinder_depth(y), FAR_DEPTH), "cylinder")


def flat_box(a=6e-3, b=4e-3, res=1e-4) -> ObjectModel:
    """A flat a x b (half extents, m) rectangular face at depth 0, nothing around it."""
    xs = np.arange(-a - 2e-3, a + 2e-3 + res / 2, res)
    ys = np.arange(-b - 2e-3, b + 2e-3 + res / 2, res)
    xx, yy = np.meshgrid(xs, ys)
    depth = np.where((np.abs(xx) <= a + 1e-9) & (np.abs(yy) <= b + 1e-9), 0.0, FAR_DEPTH)
    corners = np.array([[-a, -b], [a, -b], [a, b], [-a, b]])
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return ObjectModel(
        name="box",
        silhouette=f(corners),
        hull=f(corners),
        face_depth=f(depth),
        face_origin=f([xs[0], ys[0]]),
        face_res=f(res),
        l_obj=f(2 * np.hypot(a, b)),
        z_extent=f([-3e-3, 0.0]),
        source="box",
        scale=1.0,
        symmetries=f(np.zeros((1, 3))),
    )


def iou(a, b):
    """Intersection over union of two boolean masks (1 when both are empty)."""
    union = np.sum(a | b)
    return 1.0 if union == 0 else np.sum(a & b) / union
