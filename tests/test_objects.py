from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from texterity_jax.geometry import Floor
from texterity_jax.objects import BUILTIN_OBJECTS, FAR_DEPTH, MeshError, ObjectModel

ASSETS = Path(__file__).resolve().parents[1] / "assets"
"""The checkout's meshes (found from this file, not the working directory)."""


def _box(ext=(0.03, 0.01, 0.004)):
    return trimesh.creation.box(extents=ext)


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_builtin_geometry_matches_mesh(name):
    model = ObjectModel.builtin(name)
    mesh = trimesh.load(ASSETS / f"{name}.stl")
    xy = np.asarray(mesh.vertices)[:, :2] * 1e-3
    # l_obj: brute-force diameter over all mesh vertices.
    diam = np.max(np.linalg.norm(xy[:, None] - xy[None], axis=-1))
    assert float(model.l_obj) == pytest.approx(diam, rel=1e-5)
    assert 0.02 < float(model.l_obj) < 0.1  # real-world size of hand-held parts
    # Every vertex lies inside the convex hull; the contact face touches the top plane.
    hull = np.asarray(model.hull, dtype=np.float64)
    edges = np.roll(hull, -1, axis=0) - hull
    cross = edges[None, :, 0] * (xy[:, None, 1] - hull[None, :, 1]) - edges[None, :, 1] * (
        xy[:, None, 0] - hull[None, :, 0]
    )
    assert np.all(cross >= -1e-7)
    assert float(model.face_depth.min()) == pytest.approx(0.0, abs=1e-6)
    assert float(model.z_extent[1]) == pytest.approx(mesh.bounds[1, 2] * 1e-3, abs=1e-7)


def test_box_heightmap_is_its_footprint():
    model = ObjectModel.from_mesh(_box(), scale=1.0)
    res = float(model.face_res)
    depth = np.asarray(model.face_depth)
    rows, cols = np.indices(depth.shape)
    x = float(model.face_origin[0]) + cols * res
    y = float(model.face_origin[1]) + rows * res
    inside = (np.abs(x) < 0.015 - res) & (np.abs(y) < 0.005 - res)
    outside = (np.abs(x) > 0.015 + res) | (np.abs(y) > 0.005 + res)
    assert np.all(depth[inside] < 1e-7)
    assert np.all(depth[outside] == pytest.approx(FAR_DEPTH))
    area = np.sum(depth < 1e-7) * res**2
    assert area == pytest.approx(0.03 * 0.01, rel=0.03)


def test_cylinder_heightmap_matches_analytic_profile():
    r = 0.003
    cyl = trimesh.creation.cylinder(radius=r, height=0.03, sections=96)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # axis along x
    model = ObjectModel.from_mesh(cyl)
    res = float(model.face_res)
    depth = np.asarray(model.face_depth)
    col = int(round((0.0 - float(model.face_origin[0])) / res))
    ys = float(model.face_origin[1]) + np.arange(depth.shape[0]) * res
    sel = np.abs(ys) < 0.8 * r
    truth = r - np.sqrt(r**2 - ys[sel] ** 2)
    np.testing.assert_allclose(depth[sel, col], truth, atol=2e-5)


def _symmetry_angles(model) -> list[float]:
    return sorted(np.round(np.rad2deg(np.asarray(model.symmetries)[:, 2])).tolist())


def test_symmetries_of_known_shapes():
    # Rectangular bar: C2 about its centre; square bar: C4; the bar with a narrower plug at one end: none.
    bar = ObjectModel.from_mesh(_box((0.03, 0.01, 0.004)))
    assert _symmetry_angles(bar) == [0.0, 180.0]
    square = ObjectModel.from_mesh(_box((0.02, 0.02, 0.004)))
    assert _symmetry_angles(square) == [0.0, 90.0, 180.0, 270.0]
    shifted = _box((0.03, 0.01, 0.004))
    shifted.apply_translation([0.007, -0.002, 0.0])
    twin = np.asarray(ObjectModel.from_mesh(shifted).symmetries)[1]
    # A half turn about the bar's centre c = (7, -2) mm: S = (2c, pi).
    np.testing.assert_allclose(twin, [0.014, -0.004, np.pi], atol=3e-4)
    tip = _box((0.01, 0.006, 0.003)).apply_translation([0.02, 0, 0])
    plug = trimesh.util.concatenate([_box((0.03, 0.01, 0.004)), tip])
    assert _symmetry_angles(ObjectModel.from_mesh(plug)) == [0.0]
    # A face that is the same outline but a different depth profile under the half turn is not symmetric.
    wedge = trimesh.creation.box(extents=(0.03, 0.01, 0.004))
    wedge.vertices[:, 2] += np.where(wedge.vertices[:, 2] > 0, 0.002 * (wedge.vertices[:, 0] / 0.015), 0.0)
    assert _symmetry_angles(ObjectModel.from_mesh(wedge)) == [0.0]


@pytest.mark.parametrize(
    "name,angles", [("pin", [0.0, 180.0]), ("stud", [0.0]), ("usb", [0.0]), ("aux", [0.0]), ("allen_key", [0.0])]
)
def test_builtin_symmetries(name, angles):
    assert _symmetry_angles(ObjectModel.builtin(name)) == angles


def test_lowest_point_of_rotated_box_is_analytic():
    model = ObjectModel.from_mesh(_box((0.04, 0.01, 0.004)))
    floor = Floor(height=0.0)
    theta = 0.3
    o = jnp.array([0.01, 0.05, theta])
    d, p = jax.jit(model.lowest_point)(o, floor)
    # Lowest corner of a 40 x 10 mm rectangle rotated by theta about its centre.
    expected = 0.05 - (0.02 * np.sin(theta) + 0.005 * np.cos(theta))
    assert float(d) == pytest.approx(expected, abs=2e-6)
    assert float(p[1]) == pytest.approx(expected, abs=2e-6)
    batch = model.floor_distance(jnp.stack([o, o.at[1].add(0.01)]), floor)
    np.testing.assert_allclose(np.asarray(batch), [expected, expected + 0.01], atol=2e-6)


def test_unknown_builtin_name_lists_choices():
    with pytest.raises(KeyError, match="unknown object name 'hammer'.*allen_key"):
        ObjectModel.builtin("hammer")


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(MeshError, match="does not exist"):
        ObjectModel.from_mesh(tmp_path / "nope.stl")
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid x\n facet normal oops\n")
    with pytest.raises(MeshError, match="broken"):
        ObjectModel.from_mesh(bad)


def test_empty_and_nonfinite_meshes():
    with pytest.raises(MeshError, match="holds no triangles"):
        ObjectModel.from_mesh(trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), int)))
    box = _box()
    verts = np.array(box.vertices)
    verts[0, 0] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        ObjectModel.from_mesh(trimesh.Trimesh(vertices=verts, faces=box.faces, process=False))


def test_implausible_size_suggests_millimetres():
    connector = _box((3.0, 0.01, 0.005))  # a 3 m "connector"
    with pytest.raises(MeshError, match=r"3 m at scale 1 .*pass --scale 1e-3, scale=1e-3 in Python"):
        ObjectModel.from_mesh(connector, scale=1.0)
    assert float(ObjectModel.from_mesh(_box((30.0, 10.0, 5.0)), scale=1e-3).l_obj) == pytest.approx(
        np.hypot(0.03, 0.01), rel=1e-5
    )
    with pytest.raises(MeshError, match="scale must be a positive"):
        ObjectModel.from_mesh(_box(), scale=-1.0)


def test_open_mesh_is_refused_unless_allowed():
    sphere = trimesh.creation.icosphere(radius=0.01)
    keep = sphere.triangles_center[:, 2] < 0.004  # cut the cap off: a large hole
    open_mesh = trimesh.Trimesh(vertices=sphere.vertices, faces=sphere.faces[keep])
    with pytest.raises(MeshError, match=r"not watertight.*pass --allow-open \(allow_open=True in Python\)"):
        ObjectModel.from_mesh(open_mesh)
    with pytest.warns(UserWarning, match="open"):
        model = ObjectModel.from_mesh(open_mesh, allow_open=True)
    assert float(model.l_obj) > 0.015


def test_flat_mesh_is_refused():
    flat = trimesh.Trimesh(
        vertices=[[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], faces=[[0, 1, 2], [1, 3, 2]]
    )
    with pytest.raises(MeshError, match="flat"):
        ObjectModel.from_mesh(flat)
