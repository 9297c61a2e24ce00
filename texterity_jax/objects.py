"""Object models: a mesh -> the 2-D silhouette, the contact-face heightmap and ``l_obj``.

Mesh convention (DESIGN.md): the grasp plane is the mesh's x-y plane and +z points toward the tactile
finger. The contact face is the part of the surface with the largest z; the sensor sees it within a
small penetration depth. Everything is stored in metres in the object frame.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.geometry import Floor, lowest_point

__all__ = ["ObjectModel", "MeshError", "BUILTIN_OBJECTS", "FAR_DEPTH"]

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
BUILTIN_OBJECTS = ("aux", "pin", "stud", "usb", "allen_key")
FAR_DEPTH = 0.01
"""Depth (m) stored in the heightmap where there is no surface: far beyond any penetration depth."""

MIN_SIZE, MAX_SIZE = 1e-3, 0.5
"""Plausible object length range (m) for a hand-held part; outside it the scale is probably wrong."""


class MeshError(ValueError):
    """A mesh cannot be turned into an object model; the message says why and what to do."""


@jdc.pytree_dataclass
class ObjectModel:
    """Geometry of a grasped object, in the object frame (metres).

    Attributes:
        name: built-in name or the mesh's file stem.
        silhouette: ``(N, 2)`` outline of the projection on the grasp plane (counter-clockwise).
        hull: ``(K, 2)`` convex-hull vertices of the silhouette (counter-clockwise); the lowest point
            over the floor is always one of them.
        face_depth: ``(H, W)`` depth of the surface below the contact plane ``z = z_top`` (m), at
            object-frame point ``face_origin + (col, row) * face_res``; ``FAR_DEPTH`` off the object.
        face_origin: ``(2,)`` object-frame x, y of pixel ``[0, 0]``.
        face_res: heightmap pixel size (m).
        l_obj: object length, the largest extent of the silhouette (m).
        z_extent: ``(2,)`` min and max z of the mesh (m); ``z_extent[1]`` is the contact plane.
        source: built-in name or the mesh path it came from (for re-loading, e.g. by the simulator).
        scale: the scale the mesh file was loaded with.
    """

    name: jdc.Static[str]
    silhouette: jax.Array
    hull: jax.Array
    face_depth: jax.Array
    face_origin: jax.Array
    face_res: jax.Array
    l_obj: jax.Array
    z_extent: jax.Array
    source: jdc.Static[str]
    scale: jdc.Static[float]

    def lowest_point(self, o: jax.Array, floor: Floor) -> tuple[jax.Array, jax.Array]:
        """``(3,)`` object pose in W -> (signed distance above the floor (m), ``(2,)`` point in W)."""
        return lowest_point(o, self.hull, floor)

    def floor_distance(self, o: jax.Array, floor: Floor) -> jax.Array:
        """Signed distance (m) between the floor and the object's lowest point, for ``(..., 3)`` poses."""
        flat = jnp.reshape(o, (-1, 3))
        d = jax.vmap(lambda p: lowest_point(p, self.hull, floor)[0])(flat)
        return d.reshape(o.shape[:-1])
