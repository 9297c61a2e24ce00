"""API reference: every public module, class and function has a docstring, and the pdoc build succeeds.

The reference is built with pdoc by ``python docs/build_api.py`` (``docs/README.md``).
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import pkgutil
import re
import types
from pathlib import Path

import pytest

import texterity_jax

PACKAGE = texterity_jax.__name__
ROOT = Path(__file__).resolve().parents[1]


def public_modules() -> tuple[list[types.ModuleType], list[str]]:
    """Every module of the package, imported; and those skipped for an optional dependency not installed."""
    modules, skipped = [texterity_jax], []
    for info in pkgutil.walk_packages(texterity_jax.__path__, f"{PACKAGE}."):
        if any(part.startswith("_") for part in info.name.split(".")):
            continue
        try:
            modules.append(importlib.import_module(info.name))
        except ModuleNotFoundError as e:  # an optional extra (mujoco, pgmax, ...) is not installed
            if e.name and e.name.split(".")[0] == PACKAGE:
                raise
            skipped.append(f"{info.name} (needs {e.name})")
    return modules, skipped


def public_names(module: types.ModuleType) -> list[str]:
    """``__all__``, or else the public classes and functions the module defines itself."""
    if hasattr(module, "__all__"):
        return list(module.__all__)
    return [
        n
        for n, o in vars(module).items()
        if not n.startswith("_")
        and (inspect.isclass(o) or inspect.isfunction(o))
        and getattr(o, "__module__", None) == module.__name__
    ]


def _documentable(obj) -> bool:
    if isinstance(obj, types.GenericAlias | types.UnionType) or inspect.ismodule(obj):
        return False
    return inspect.isclass(obj) or inspect.isroutine(obj) or (callable(obj) and hasattr(obj, "__wrapped__"))


def _has_doc(obj) -> bool:
    if inspect.isclass(obj):
        doc = obj.__dict__.get("__doc__")  # not a base class's
        # dataclasses and NamedTuples make up "Name(field, ...)" when the class has none
        if doc and (re.match(rf"{re.escape(obj.__name__)}\(", doc) or doc == "An enumeration."):
            doc = None
    else:
        doc = getattr(obj, "__doc__", None)
    return bool(doc and doc.strip())


def _methods(cls) -> list[tuple[str, object]]:
    """Public methods and properties written in the class body."""
    out = []
    for name, attr in vars(cls).items():
        if name.startswith("_"):
            continue
        fn = attr.fget if isinstance(attr, property) else getattr(attr, "__func__", attr)
        if inspect.isfunction(fn) and fn.__qualname__.startswith(f"{cls.__qualname__}."):
            out.append((name, fn))
    return out


def missing_docstrings() -> list[str]:
    """Dotted names of public modules, classes, functions and methods without a docstring."""
    modules, _ = public_modules()
    missing, seen = [], set()
    for module in modules:
        if not _has_doc(module):
            missing.append(f"{module.__name__} (module)")
        for name in public_names(module):
            obj = getattr(module, name)
            if not _documentable(obj) or id(obj) in seen:
                continue
            seen.add(id(obj))
            if not _has_doc(obj):
                missing.append(f"{module.__name__}.{name}")
            if inspect.isclass(obj) and obj.__module__.startswith(PACKAGE):
                missing += [f"{module.__name__}.{name}.{m}" for m, fn in _methods(obj) if not _has_doc(fn)]
    return sorted(set(missing))


def test_public_api_has_docstrings():
    missing = missing_docstrings()
    assert not missing, f"{len(missing)} public names without a docstring:\n  " + "\n  ".join(missing)


def test_every_module_imports():
    modules, skipped = public_modules()
    assert len(modules) > 20
    if skipped:
        pytest.skip("not importable without optional extras: " + ", ".join(skipped))


def test_api_reference_builds(tmp_path):
    pytest.importorskip("pdoc")
    spec = importlib.util.spec_from_file_location("build_api", ROOT / "docs" / "build_api.py")
    build_api = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build_api)
    top = build_api.build(tmp_path)
    assert top.is_file()
    modules, _ = public_modules()
    pages = [tmp_path / (m.__name__.replace(".", "/") + ".html") for m in modules]
    absent = [str(p.relative_to(tmp_path)) for p in pages if not p.is_file()]
    assert not absent, f"pdoc wrote no page for {absent}"
    page = (tmp_path / PACKAGE / "estimator.html").read_text(encoding="utf-8")
    assert "EstimatorController" in page
