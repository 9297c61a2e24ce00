"""The disk caches (``texterity_jax.cache``): a memoized result comes back identical, and is never served for
changed inputs, a changed library or a damaged entry; ``prepare`` through it gives bit-identical models and
misses for a changed mesh or sensor; JAX's settings come back after the block; the command line's flags."""

from __future__ import annotations

import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

from texterity_jax import cache
from texterity_jax.apps import cli
from texterity_jax.geometry import Floor
from texterity_jax.objects import ObjectModel
from texterity_jax.perception import prepare as prepare_module
from texterity_jax.sensing.sensor import SensorModel


class Builds:
    """A ``build`` for ``cache.memoize`` that counts its calls and returns a pytree of arrays."""

    def __init__(self):
        self.calls = 0

    def __call__(self):
        self.calls += 1
        return {"a": jax.numpy.arange(4.0) * self.calls, "report": {"calls": self.calls}}


def test_memoize_hits_for_equal_inputs_and_misses_for_any_change(tmp_path, monkeypatch):
    build = Builds()
    inputs = (np.arange(3.0), {"res": 5e-3, "kind": "mixture"})
    assert cache.memoize("t", inputs, build)["report"]["calls"] == 1  # off outside cache.enabled
    with cache.enabled(tmp_path):
        first = cache.memoize("t", inputs, build)
        again = cache.memoize("t", (np.arange(3.0), {"res": 5e-3, "kind": "mixture"}), build)
        assert build.calls == 2 and again["report"] == first["report"]
        np.testing.assert_array_equal(again["a"], first["a"])
        assert isinstance(again["a"], jax.Array) and again["a"].dtype == first["a"].dtype
        for changed in (
            (np.arange(3.0) + 1e-9, inputs[1]),  # a value
            (np.arange(3.0, dtype=np.float32), inputs[1]),  # a dtype
            (np.arange(3.0), {"res": 5e-3, "kind": "occupancy"}),  # a setting
        ):
            calls = build.calls
            cache.memoize("t", changed, build)
            assert build.calls == calls + 1, changed
        calls = build.calls
        monkeypatch.setattr(cache, "library_fingerprint", lambda: "another release")
        assert cache.memoize("t", inputs, build)["report"]["calls"] == calls + 1
        monkeypatch.undo()
    with cache.enabled(tmp_path / "other"):
        calls = cache.memoize("t", inputs, build)["report"]["calls"]
        (entry,) = (tmp_path / "other" / "memo").iterdir()
        entry.write_bytes(entry.read_bytes()[:100])  # damaged: a miss, rebuilt and replaced
        assert cache.memoize("t", inputs, build)["report"]["calls"] == calls + 1
        assert cache.memoize("t", inputs, build)["report"]["calls"] == calls + 1
    assert cache.memo_dir() is None


def test_fingerprint_changes_with_the_version_and_the_source(tmp_path):
    package = Path(cache.__file__).parent
    copy = tmp_path / "texterity_jax"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert cache.fingerprint("0.1.0", copy) == cache.fingerprint("0.1.0", package)
    assert cache.fingerprint("0.1.1", copy) != cache.fingerprint("0.1.0", copy)
    before = cache.fingerprint("0.1.0", copy)
    with (copy / "perception" / "grid.py").open("a") as f:
        f.write("\n")
    assert cache.fingerprint("0.1.0", copy) != before


def test_enabled_sets_and_restores_jax_compilation_cache(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    with cache.enabled(tmp_path):
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "jax")
        assert cache.memo_dir() == tmp_path / "memo"
        jax.jit(lambda x: x * 3.0 + 1.0)(np.ones(5, np.float32)).block_until_ready()
    assert jax.config.jax_compilation_cache_dir == before and cache.memo_dir() is None
    assert any((tmp_path / "jax").iterdir())  # the compilation above was written


def test_default_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.ENV, str(tmp_path / "mine"))
    assert cache.default_dir() == tmp_path / "mine"
    monkeypatch.delenv(cache.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.default_dir() == tmp_path / "xdg" / "texterity_jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache.default_dir() == Path.home() / ".cache" / "texterity_jax"


def _box(path: Path, size) -> Path:
    trimesh.creation.box(size).export(path)
    return path


def test_prepare_through_the_cache_is_bit_identical_and_misses_for_a_changed_mesh_or_sensor(tmp_path, monkeypatch):
    builds = []
    real_build = prepare_module.SingleShotModel.build
    monkeypatch.setattr(
        prepare_module.SingleShotModel, "build", lambda *a, **k: builds.append(1) or real_build(*a, **k)
    )
    sensor, floor = SensorModel.create(shape=(6, 8)), Floor()
    mesh = _box(tmp_path / "bar.stl", (0.03, 0.008, 0.004))
    options = {"calibration_frames": 8, "trans_res": 0.01, "rot_res": float(np.deg2rad(30.0))}
    fresh = prepare_module.prepare(ObjectModel.from_mesh(mesh), sensor, floor, **options)
    with cache.enabled(tmp_path / "cache"):
        stored = prepare_module.prepare(ObjectModel.from_mesh(mesh), sensor, floor, **options)
        assert len(builds) == 2
        cached = prepare_module.prepare(ObjectModel.from_mesh(mesh), sensor, floor, **options)
        assert len(builds) == 2  # read back
        for a, b in ((fresh, stored), (fresh, cached)):
            la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
            assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb)
            for x, y in zip(la, lb, strict=True):
                assert np.asarray(x).dtype == np.asarray(y).dtype
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        _box(mesh, (0.03, 0.009, 0.004))  # the same file, another mesh
        prepare_module.prepare(ObjectModel.from_mesh(mesh), sensor, floor, **options)
        assert len(builds) == 3
        prepare_module.prepare(
            ObjectModel.from_mesh(mesh), SensorModel.create(shape=(6, 8), noise_std=0.02), floor, **options
        )
        assert len(builds) == 4


@pytest.mark.parametrize(
    "flags, folder",
    [
        ([], "env"),
        (["--cache-dir", "given"], "given"),
        (["--no-cache"], None),
        (["--cache-dir", "given", "--no-cache"], None),
    ],
)
def test_the_command_line_caches_in_the_folder_it_is_given(tmp_path, monkeypatch, flags, folder):
    """Default: ``$TEXTERITY_CACHE_DIR``; ``--cache-dir``; ``--no-cache``: neither cache. Settings restored after."""
    seen = {}

    def command(args):
        seen.update(memo=cache.memo_dir(), jax=jax.config.jax_compilation_cache_dir)
        return 0

    monkeypatch.setenv(cache.ENV, str(tmp_path / "env"))
    monkeypatch.setattr(cli, "_cmd_demo", command)
    flags = [str(tmp_path / f) if f == "given" else f for f in flags]
    assert cli.main(["demo", "--out", str(tmp_path / "demo"), *flags]) == 0
    if folder is None:
        assert seen == {"memo": None, "jax": None}
    else:
        assert seen == {"memo": tmp_path / folder / "memo", "jax": str(tmp_path / folder / "jax")}
    assert cache.memo_dir() is None and jax.config.jax_compilation_cache_dir is None
