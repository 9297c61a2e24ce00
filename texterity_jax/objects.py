"""Object models: a mesh -> the 2-D silhouette, the contact-face heightmap and ``l_obj``.

Mesh convention (also in ``docs/architecture.md``): the grasp plane is the mesh's x-y plane and +z points
toward the tactile finger. The object's silhouette is the projection on x-y; its contact face is the part
of the surface with the largest z, which the sensor sees within a small penetration depth. Everything is
stored in metres in the object frame; a mesh in other units is loaded with ``scale`` (``1e-3`` for mm).
"""

from __future__ import annotations

import warnings
from importlib import resources
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from texterity_jax.errors import InputError, open_input
from texterity_jax.geometry import Floor, lowest_point

__all__ = ["ObjectModel", "MeshError", "BUILTIN_OBJECTS", "FAR_DEPTH", "builtin_asset"]


def _assets_dir() -> Path:
    """The folder of the built-in meshes: the package ``texterity_jax.assets`` (``assets/`` of the source tree,
    shipped in the wheel as package data), else ``assets/`` next to the package (a checkout or an editable
    install made before that package existed)."""
    try:
        return Path(str(resources.files("texterity_jax.assets")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parent.parent / "assets"


ASSETS_DIR = _assets_dir()
"""Folder of the built-in meshes: ``<name>.stl`` and ``<name>_parts/part_<k>.stl`` (mm)."""
BUILTIN_OBJECTS = ("aux", "pin", "stud", "usb", "allen_key")
FAR_DEPTH = 0.01
"""Depth (m) stored in the heightmap where there is no surface: far beyond any penetration depth."""

MIN_SIZE, MAX_SIZE = 1e-3, 0.5
"""Plausible object length range (m) for a hand-held part; outside it the scale is probably wrong."""


class MeshError(InputError):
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
        symmetries: ``(M, 3)`` object-frame SE(2) transforms ``S`` (``[x, y, theta]``, the identity first)
            under which the object looks the same to the estimator: same silhouette and same contact
            face, so the relative poses ``X`` and ``X S`` are indistinguishable by touch and by the
            floor. ``(1, 3)`` zeros for an object without in-plane rotational symmetry. Errors are
            measured against the nearest twin (``metrics``), as pose benchmarks do for symmetric parts.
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
    symmetries: jax.Array

    def lowest_point(self, o: jax.Array, floor: Floor) -> tuple[jax.Array, jax.Array]:
        """``(3,)`` object pose in W -> (signed distance above the floor (m), ``(2,)`` point in W)."""
        return lowest_point(o, self.hull, floor)

    def floor_distance(self, o: jax.Array, floor: Floor) -> jax.Array:
        """Signed distance (m) between the floor and the object's lowest point, for ``(..., 3)`` poses."""
        flat = jnp.reshape(o, (-1, 3))
        d = jax.vmap(lambda p: lowest_point(p, self.hull, floor)[0])(flat)
        return d.reshape(o.shape[:-1])

    @classmethod
    def builtin(cls, name: str, face_res: float = 1e-4) -> ObjectModel:
        """One of the built-in objects (``BUILTIN_OBJECTS``), loaded from ``assets/<name>.stl`` (mm)."""
        key = name.lower()
        if key not in BUILTIN_OBJECTS:
            raise KeyError(
                f"unknown object name {name!r}: expected one of {', '.join(BUILTIN_OBJECTS)} or a mesh file path"
            )
        path = builtin_asset(f"{key}.stl")
        model = cls.from_mesh(path, scale=1e-3, face_res=face_res, name=key)
        return jdc.replace(model, source=key)

    @classmethod
    def from_mesh(
        cls,
        mesh: str | Path | trimesh.Trimesh,
        scale: float = 1.0,
        *,
        face_res: float = 1e-4,
        name: str | None = None,
        allow_open: bool = False,
    ) -> ObjectModel:
        """Build the model of any mesh a user brings.

        Args:
            mesh: a path trimesh can read (STL, OBJ, PLY, GLB, ...) or a ``trimesh.Trimesh``, in the mesh
                convention of this module (grasp plane = x-y, +z toward the tactile finger, contact face
                = largest z).
            scale: multiplies the vertices to give metres (``1e-3`` for a mesh in millimetres).
            face_res: contact-face heightmap pixel size (m); coarsened for very large objects so the
                map stays within 1024 pixels a side.
            name: model name (default: the file stem).
            allow_open: accept an open (non-watertight) mesh (its contact face is still
                rendered, but its volume and inertia are not defined for simulation).

        Raises:
            MeshError: unreadable, empty, non-finite, open or flat mesh, or an implausible size for
                ``scale``; the message says what to do.
        """
        tm, label, where = _load_mesh(mesh, name)
        if not (np.isfinite(scale) and scale > 0):
            raise MeshError(f"{where}: scale must be a positive number, got {scale!r}")
        tm = tm.copy()
        tm.apply_scale(scale)
        _check_mesh(tm, where, scale, allow_open)
        verts = np.asarray(tm.vertices, dtype=np.float64)
        hull = _convex_hull_2d(verts[:, :2])
        l_obj = float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=-1)))
        res = max(face_res, float(np.max(np.ptp(verts[:, :2], axis=0))) / 1023.0)
        z_top, origin = _rasterize_top(verts, np.asarray(tm.faces), res)
        covered = np.isfinite(z_top)
        depth = np.where(covered, verts[:, 2].max() - np.where(covered, z_top, 0.0), FAR_DEPTH)
        silhouette = _outline(covered, origin, res)
        symmetries = _symmetries(covered, np.minimum(depth, FAR_DEPTH), origin, res)
        f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
        return cls(
            name=label,
            silhouette=f32(silhouette),
            hull=f32(hull),
            face_depth=f32(np.minimum(depth, FAR_DEPTH)),
            face_origin=f32(origin),
            face_res=f32(res),
            l_obj=f32(l_obj),
            z_extent=f32([verts[:, 2].min(), verts[:, 2].max()]),
            source=str(mesh) if isinstance(mesh, str | Path) else label,
            scale=float(scale),
            symmetries=f32(symmetries),
        )


SYMMETRY_ORDERS = (6, 4, 3, 2)
"""In-plane rotational symmetry orders tried, largest first (the first that holds is kept)."""


def _symmetries(covered: np.ndarray, depth: np.ndarray, origin: np.ndarray, res: float) -> np.ndarray:
    """``(M, 3)`` rotations about the face's centroid that map the silhouette and the contact-face depth
    onto themselves (IoU >= 0.98, mean depth change <= 0.05 mm where both are covered)."""
    rows, cols = np.nonzero(covered)
    centre = np.array([cols.mean(), rows.mean()])  # pixel (col, row)
    shape = covered.shape[::-1]
    for order in SYMMETRY_ORDERS:
        if all(_maps_onto_itself(covered, depth, centre, shape, 360.0 * k / order) for k in range(1, order)):
            c = origin + centre * res
            angles = 2 * np.pi * np.arange(order) / order
            rot = np.stack([[np.cos(angles), -np.sin(angles)], [np.sin(angles), np.cos(angles)]])  # (2, 2, M)
            t = c[:, None] - np.einsum("ijm,j->im", rot, c)
            return np.concatenate([t.T, angles[:, None]], axis=1)
    return np.zeros((1, 3))


def _maps_onto_itself(covered, depth, centre, shape, degrees) -> bool:
    warp = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), degrees, 1.0)
    moved = cv2.warpAffine(covered.astype(np.float32), warp, shape, flags=cv2.INTER_NEAREST) > 0.5
    union = (moved | covered).sum()
    if (moved & covered).sum() < 0.98 * union:
        return False
    moved_depth = cv2.warpAffine(depth.astype(np.float32), warp, shape, flags=cv2.INTER_NEAREST)
    both = moved & covered
    return float(np.abs(moved_depth[both] - depth[both]).mean()) <= 5e-5


def builtin_asset(relative: str) -> Path:
    """The path of a shipped asset (``"pin.stl"``, ``"pin_parts"``) under ``ASSETS_DIR``.

    Raises:
        MeshError: the file or folder is missing (a broken install), in one line naming it.
    """
    path = ASSETS_DIR / relative
    if not path.exists():
        raise MeshError(
            f"built-in mesh {str(path)!r} is missing from the installed texterity_jax package "
            "(reinstall it; assets/make_assets.py regenerates the meshes in a source checkout)"
        )
    return path


def _load_mesh(mesh, name: str | None) -> tuple[trimesh.Trimesh, str, str]:
    """``(mesh, label, where)``: the loaded mesh, the model's name and how messages name it (the file)."""
    if isinstance(mesh, trimesh.Trimesh):
        return mesh, name or "mesh", f"mesh {name or 'mesh'}"
    if not isinstance(mesh, str | Path):
        raise MeshError(f"mesh: expected a file path or a trimesh.Trimesh, got {type(mesh).__name__}")
    path = Path(mesh)
    where = f"mesh file {str(path)!r}"
    open_input(path, "mesh file", "a mesh file (STL, OBJ, PLY, ...)", MeshError).close()
    kind = path.suffix.lower().lstrip(".")
    if kind not in trimesh.available_formats():
        raise MeshError(
            f"{where}: {path.suffix or 'no extension'!r} is not a mesh format; export it as STL, OBJ or PLY"
        )
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
        raise MeshError(
            f"{where} is not a readable {kind.upper()} file ({type(exc).__name__}: {exc}); export it as STL, OBJ or PLY"
        ) from exc
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{where} holds no triangle mesh (got {type(loaded).__name__})")
    return loaded, name or path.stem, where


def _check_mesh(tm: trimesh.Trimesh, where: str, scale: float, allow_open: bool) -> None:
    if len(tm.faces) == 0 or len(tm.vertices) < 3:
        raise MeshError(f"{where} holds no triangles (it reads, but is empty); check the export")
    if not np.all(np.isfinite(tm.vertices)):
        raise MeshError(f"{where}: vertices contain NaN or inf; repair or re-export the mesh")
    ext = tm.extents
    size = float(np.max(ext))
    if not (MIN_SIZE <= size <= MAX_SIZE):
        hint = (
            " (is the file in millimetres? pass --scale 1e-3, scale=1e-3 in Python)"
            if size > MAX_SIZE and scale == 1.0
            else ""
        )
        raise MeshError(
            f"{where}: largest extent {size:.4g} m at scale {scale:g} is implausible for a "
            f"hand-held object (expected {MIN_SIZE:g} m to {MAX_SIZE:g} m){hint}"
        )
    if min(ext[0], ext[1]) < 1e-4 or ext[2] < 1e-5:
        raise MeshError(
            f"{where}: it is flat (extents {ext[0]:.3g} x {ext[1]:.3g} x {ext[2]:.3g} m); "
            "the grasp plane must be x-y with thickness along z"
        )
    if not tm.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(tm.edges_sorted, require_count=1))
        if not allow_open:
            raise MeshError(
                f"{where}: it is not watertight ({open_edges} open edges); a closed surface is needed "
                "for its volume and inertia in simulation. Repair it (e.g. trimesh.repair.fill_holes, "
                "MeshLab) or pass --allow-open (allow_open=True in Python) to use its contact face only"
            )
        warnings.warn(f"{where} is open ({open_edges} open edges): simulation will use its convex hull", stacklevel=3)


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex-hull vertices of ``(N, 2)`` points."""
    hull = ConvexHull(points)
    return points[hull.vertices]  # scipy returns 2-D hull vertices counter-clockwise


def _rasterize_top(verts: np.ndarray, faces: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """z-buffer of the highest surface over an x-y pixel grid: ``(H, W)`` top z (NaN where no surface)
    and the ``(2,)`` x, y of pixel ``[0, 0]``'s centre."""
    lo = verts[:, :2].min(axis=0) - 2 * res
    hi = verts[:, :2].max(axis=0) + 2 * res
    shape = np.ceil((hi - lo) / res).astype(int) + 1  # (W, H)
    top = np.full((shape[1], shape[0]), -np.inf)
    tri = verts[faces]  # (F, 3, 3)
    uv = (tri[:, :, :2] - lo) / res  # pixel coordinates (col, row)
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    for k in np.nonzero(np.abs(area) > 1e-12)[0]:
        c0, r0 = np.floor(uv[k].min(axis=0)).astype(int)
        c1, r1 = np.ceil(uv[k].max(axis=0)).astype(int)
        cc, rr = np.meshgrid(np.arange(c0, c1 + 1), np.arange(r0, r1 + 1))
        p = np.stack([cc.ravel(), rr.ravel()], axis=1).astype(float)
        w1 = ((p[:, 0] - a[k, 0]) * (c[k, 1] - a[k, 1]) - (p[:, 1] - a[k, 1]) * (c[k, 0] - a[k, 0])) / area[k]
        w2 = ((b[k, 0] - a[k, 0]) * (p[:, 1] - a[k, 1]) - (b[k, 1] - a[k, 1]) * (p[:, 0] - a[k, 0])) / area[k]
        w0 = 1.0 - w1 - w2
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        if not inside.any():
            continue
        z = w0 * tri[k, 0, 2] + w1 * tri[k, 1, 2] + w2 * tri[k, 2, 2]
        ri, ci = rr.ravel()[inside], cc.ravel()[inside]
        np.maximum.at(top, (ri, ci), z[inside])
    top[~np.isfinite(top)] = np.nan
    return top, lo


def _outline(covered: np.ndarray, origin: np.ndarray, res: float) -> np.ndarray:
    """``(N, 2)`` counter-clockwise outer outline (object frame, m) of the covered pixels."""
    contours, _ = cv2.findContours(covered.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea)
    contour = cv2.approxPolyDP(contour, 0.5, True)[:, 0, :].astype(np.float64)
    pts = origin + contour * res
    signed = np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    return pts if signed > 0 else pts[::-1]
