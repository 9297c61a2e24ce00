"""Regenerate the built-in object meshes (STL, millimetres) from their parametric descriptions.

Each object is a union of convex parts. The script writes ``<name>.stl`` (the watertight union, what
``ObjectModel.builtin`` loads) and ``<name>_parts/part_<k>.stl`` (the convex pieces, for collision
geometry in simulation). Mesh convention (``texterity_jax.objects``, ``docs/architecture.md``): the
grasp plane is x-y, +z points toward the tactile finger; the long axis of every object lies along x,
its silhouette is centred at the origin.

    python assets/make_assets.py            # needs trimesh and manifold3d (pip install manifold3d)
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parent
SECTIONS = 48


def _ring(x: float, radius: float, sides: int = SECTIONS, phase: float = 0.0) -> np.ndarray:
    """Points of a circle (or regular polygon) of ``radius`` in the plane ``x = const``."""
    a = phase + 2 * np.pi * np.arange(sides) / sides
    return np.stack([np.full(sides, x), radius * np.cos(a), radius * np.sin(a)], axis=1)


def frustum(x0: float, r0: float, x1: float, r1: float, sides: int = SECTIONS, phase: float = 0.0):
    """Convex solid of revolution about x between ``x0`` (radius ``r0``) and ``x1`` (radius ``r1``)."""
    return trimesh.convex.convex_hull(np.vstack([_ring(x0, r0, sides, phase), _ring(x1, r1, sides, phase)]))


def box(center, extents):
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def hex_bar(p0, p1, across_flats: float):
    """Hexagonal prism between 2-D points ``p0`` and ``p1`` in the x-y plane, a flat face up (+z)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    r = across_flats / np.sqrt(3.0)
    bar = frustum(0.0, r, length, r, sides=6)  # vertices at 0, 60, .. deg: flats at +-z
    d = (p1 - p0) / length
    rot = trimesh.transformations.rotation_matrix(np.arctan2(d[1], d[0]), [0, 0, 1])
    bar.apply_transform(trimesh.transformations.translation_matrix([*p0, 0.0]) @ rot)
    return bar


def aux_plug():
    """3.5 mm audio (AUX) plug: tapered tip, 3.5 mm shaft, moulded body, strain relief (42 mm)."""
    return [
        frustum(0.0, 0.9, 1.8, 1.75),  # tip taper
        frustum(1.8, 1.75, 15.0, 1.75),  # plug shaft
        frustum(15.0, 3.6, 33.0, 3.6),  # body
        frustum(33.0, 3.0, 42.0, 2.2),  # strain relief
    ]


def pin():
    """Dowel pin: 5 mm diameter, 40 mm long, a long 45 deg chamfer at one end and a short one at the other.

    Seen in its middle, the pad cannot tell where along its axis it is: the paper's hardest case."""
    return [
        frustum(0.0, 1.0, 1.5, 2.5),
        frustum(1.5, 2.5, 39.6, 2.5),
        frustum(39.6, 2.5, 40.0, 2.1),
    ]


def stud():
    """Square stud: 6 x 6 mm shaft (32 mm) with a tapered tip and a 10 mm wide flange of the same thickness,
    so the whole top face touches the gel."""
    return [
        trimesh.convex.convex_hull(
            np.vstack([box([0.25, 0.0, 0.0], [0.5, 3.0, 3.0]).vertices, box([2.0, 0.0, 0.0], [0.1, 6.0, 6.0]).vertices])
        ),
        box([17.0, 0.0, 0.0], [30.0, 6.0, 6.0]),
        box([23.5, 0.0, 0.0], [3.0, 10.0, 6.0]),
    ]


def usb_plug():
    """USB-A plug: 12 x 4.5 mm metal shell (12 mm long) and a 16 x 8 mm body (22 mm long)."""
    return [
        box([6.0, 0.0, 0.0], [12.0, 12.0, 4.5]),
        box([23.0, 0.0, 0.0], [22.0, 16.0, 8.0]),
    ]


def allen_key():
    """4 mm hex Allen key: 70 mm long arm, 25 mm short arm, at a right angle (flat face up)."""
    af = 4.0
    return [
        hex_bar([0.0, 0.0], [70.0, 0.0], af),
        hex_bar([0.0, 0.0], [0.0, 25.0], af),
    ]


BUILDERS = {"aux": aux_plug, "pin": pin, "stud": stud, "usb": usb_plug, "allen_key": allen_key}


def build(name: str) -> tuple[trimesh.Trimesh, list[trimesh.Trimesh]]:
    """The watertight union and its convex parts, centred so the silhouette's bounding box is at 0."""
    parts = BUILDERS[name]()
    union = trimesh.boolean.union(parts, engine="manifold")
    lo, hi = union.bounds
    shift = -0.5 * (lo + hi)
    for m in [union, *parts]:
        m.apply_translation(shift)
    assert union.is_watertight, name
    return union, parts


def main() -> None:
    for name in BUILDERS:
        union, parts = build(name)
        union.export(OUT / f"{name}.stl")
        part_dir = OUT / f"{name}_parts"
        shutil.rmtree(part_dir, ignore_errors=True)
        part_dir.mkdir()
        for k, p in enumerate(parts):
            p.export(part_dir / f"part_{k}.stl")
        ext = union.extents
        print(f"{name:10s} {len(union.faces):6d} faces  extents {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm")


if __name__ == "__main__":
    main()
