"""A non-editable install works: the wheel ships the built-in meshes and the package finds them there.

The wheel is built from a copy of the source tree (so no ``build/`` folder, whose stale files setuptools
would ship, is written into or read from the checkout), installed with ``pip install --target`` and used
from a subprocess in another directory, with the checkout off ``sys.path``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from importlib import metadata, util
from pathlib import Path

import pytest

from texterity_jax import objects
from texterity_jax.objects import BUILTIN_OBJECTS, MeshError, ObjectModel

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "assets"
PACKAGE = ROOT / "texterity_jax"
# Left out of the copied source tree: version control, environments, caches, build and run outputs.
_NOT_COPIED = shutil.ignore_patterns(
    ".git", ".venv", "venv", "build", "dist", "out", ".whl", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"
)

# Run in the subprocess: load every built-in object from the installed wheel and report what it found.
_CHECK = r"""
import importlib.util
import json
import sys
from pathlib import Path

site, repo = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != repo]  # the checkout must not serve imports

import trimesh

import texterity_jax
import texterity_jax.assets
from texterity_jax.objects import ASSETS_DIR, BUILTIN_OBJECTS, ObjectModel

for label, where in [("texterity_jax", texterity_jax.__file__), ("texterity_jax.assets", texterity_jax.assets.__file__),
                     ("ASSETS_DIR", ASSETS_DIR)]:
    if not Path(where).resolve().is_relative_to(site):
        sys.exit(f"{label} is {where}, not under the wheel's install folder {site}")

report = {}
for name in BUILTIN_OBJECTS:
    model = ObjectModel.builtin(name)
    mesh = trimesh.load(ASSETS_DIR / f"{name}.stl", force="mesh")
    report[name] = {
        "name": model.name,
        "source": model.source,
        "faces": len(mesh.faces),
        "hull": len(model.hull),
        "parts": len(list((ASSETS_DIR / f"{name}_parts").glob("part_*.stl"))),
    }
if importlib.util.find_spec("mujoco") is not None:  # the sim extra
    import texterity_jax.sim.scene
    from texterity_jax.sim.scene import object_mesh

    if not Path(texterity_jax.sim.scene.__file__).resolve().is_relative_to(site):
        sys.exit(f"texterity_jax.sim.scene is {texterity_jax.sim.scene.__file__}, not under {site}")
    for name in BUILTIN_OBJECTS:
        report[name]["scene_faces"] = len(object_mesh(ObjectModel.builtin(name)).faces)
print("REPORT " + json.dumps(report))
"""


def _builds_without_isolation() -> bool:
    """Whether this environment's setuptools can build the wheel itself: it meets pyproject's ``setuptools>=68``
    and makes wheels (``bdist_wheel`` is part of setuptools from 70.1, before that it comes from ``wheel``).

    A fresh Python 3.11 venv has setuptools 65.5 and no ``wheel`` (and Python 3.12's has no setuptools), so
    there the wheel is built the way ``pip install .`` builds it, in an isolated environment that pip fills
    from the package index, as it does for CI's ``pip install -e``.
    """
    try:
        version = tuple(int(p) for p in metadata.version("setuptools").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    return version >= (70, 1) or (version >= (68, 0) and util.find_spec("wheel") is not None)


def _run(cmd: list[str], what: str, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if proc.returncode != 0:
        pytest.fail(f"{what} failed ({' '.join(cmd)}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=_NOT_COPIED)
    isolation = ["--no-build-isolation"] if _builds_without_isolation() else []
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", *isolation, "-w", str(tmp / "dist"), str(src)]
    _run(cmd, "building the wheel", timeout=300)
    (whl,) = (tmp / "dist").glob("texterity_jax-*.whl")
    return whl


def test_wheel_lists_every_mesh_and_module(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    meshes = sorted(f"texterity_jax/assets/{p.relative_to(ASSETS).as_posix()}" for p in ASSETS.rglob("*.stl"))
    assert len(meshes) >= 2 * len(BUILTIN_OBJECTS)  # <name>.stl and at least one part each
    missing = [m for m in meshes if m not in names]
    assert not missing, f"the wheel lacks these meshes of assets/: {missing}"
    # Every module of the source tree: a new subpackage must be listed in pyproject's [tool.setuptools] packages.
    sources = [p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts]
    modules = sorted(f"texterity_jax/{p.relative_to(PACKAGE).as_posix()}" for p in sources)
    missing = [m for m in modules if m not in names]
    assert not missing, f"the wheel lacks these modules (add their package to pyproject's packages list): {missing}"
    assert "texterity_jax/assets/__init__.py" in names
    entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "texterity = texterity_jax.apps.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_installed_wheel_loads_every_builtin(wheel, tmp_path):
    site = tmp_path / "site"
    _run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        "installing the wheel",
        timeout=120,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("PYTHONHOME", None)
    env.setdefault("JAX_PLATFORMS", "cpu")
    proc = _run(
        [sys.executable, "-P", "-c", _CHECK, str(site), str(ROOT)],
        "loading the built-in objects",
        cwd=elsewhere,
        env=env,
        timeout=240,
    )
    report = json.loads(proc.stdout.split("REPORT ", 1)[1])
    assert sorted(report) == sorted(BUILTIN_OBJECTS)
    for name, got in report.items():
        assert got["name"] == name and got["source"] == name, got
        assert got["faces"] > 0 and got["hull"] >= 3, (name, got)
        assert got["parts"] == len(list((ASSETS / f"{name}_parts").glob("part_*.stl"))) > 0, (name, got)
        if util.find_spec("mujoco") is not None:  # the sim extra: the simulator finds the installed meshes too
            assert got["scene_faces"] == got["faces"], (name, got)


def test_missing_builtin_mesh_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(objects, "ASSETS_DIR", tmp_path)
    with pytest.raises(MeshError, match=r"built-in mesh '.*pin\.stl' is missing") as err:
        ObjectModel.builtin("pin")
    assert "\n" not in str(err.value)
