"""The documentation matches the code.

* API reference: every public module, class and function has a docstring, and the pdoc build
  (``python docs/build_api.py``, ``docs/README.md``) writes a page for every module.
* README: under 10,000 characters; exactly two fresh-machine commands, the demo's and the tests' (the
  latter verbatim what ``.ci/run`` runs); a CLI table that names every ``texterity`` subcommand with options
  the parser has; a library example whose imports resolve.
* ``README.md``, ``docs/`` and ``benchmarks/README.md`` name only module paths that exist, and the
  architecture names every subpackage; no file of the repository refers to the builders' design notes,
  which users never see.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import inspect
import pkgutil
import re
import shutil
import subprocess
import types
from pathlib import Path

import pytest

import texterity_jax

PACKAGE = texterity_jax.__name__
ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
ARCHITECTURE = ROOT / "docs" / "architecture.md"
CI = ROOT / ".ci" / "run"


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
    page = (tmp_path / PACKAGE / "estimation" / "estimator.html").read_text(encoding="utf-8")
    assert "EstimatorController" in page and "TactileMeasurement" in page


# --------------------------------------------------------------------------------------------------
# README and architecture against the code


def _readme() -> str:
    return README.read_text(encoding="utf-8")


def fresh_machine_commands(text: str) -> list[str]:
    """The indented command lines of a Markdown text that set up a fresh virtual environment."""
    return [line.strip() for line in text.splitlines() if line.startswith("    python3 -m venv ")]


def ci_test_command() -> str:
    """The line of ``.ci/run`` that sets up the environment and runs the tests."""
    lines = [line.strip() for line in CI.read_text(encoding="utf-8").splitlines() if line.startswith("python3 -m venv")]
    assert len(lines) == 1, f"{CI}: expected one 'python3 -m venv ...' line, found {len(lines)}"
    return lines[0]


def test_readme_is_short():
    assert len(_readme()) < 10_000, f"README.md has {len(_readme())} characters: move detail to docs/ or benchmarks/"


def test_readme_has_the_two_fresh_machine_commands():
    commands = fresh_machine_commands(_readme())
    assert len(commands) == 2, f"README.md: expected 2 fresh-machine commands, found {commands}"
    demo, tests = commands
    assert tests == ci_test_command(), "README.md's test command is not the one .ci/run runs"
    assert demo.endswith("&& texterity demo") and "pip install" in demo and "[test" not in demo
    setup = tests.split(" && pip install")[0]
    assert demo.startswith(setup + " && pip install"), "the demo command sets up the environment differently"


def _cli_parser() -> argparse.ArgumentParser:
    from texterity_jax.apps.cli import build_parser

    return build_parser()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("the texterity parser has no subcommands")


def test_readme_cli_table_matches_the_parser():
    subs = _subparsers(_cli_parser())
    rows = re.findall(r"^\| `texterity ([a-z-]+)([^`]*)`", _readme(), flags=re.M)
    named = [name for name, _ in rows]
    assert sorted(named) == sorted(subs), f"README CLI table {named} vs parser {sorted(subs)}"
    for name, rest in rows:
        options = {opt for action in subs[name]._actions for opt in action.option_strings}
        unknown = sorted(set(re.findall(r"--[a-z][a-z-]*", rest)) - options)
        assert not unknown, f"README: `texterity {name}` has no option {unknown}"


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_example_imports_resolve():
    blocks = _python_blocks(_readme())
    assert blocks, "README.md has no ```python example"
    for block in blocks:
        for node in ast.walk(ast.parse(block)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(PACKAGE):
                module = importlib.import_module(node.module)
                for alias in node.names:
                    assert hasattr(module, alias.name), f"README example: {node.module} has no {alias.name}"


def _resolves(dotted: str) -> bool:
    """``dotted`` (relative to the package, or absolute) names a module or an attribute of one."""
    parts = dotted.removeprefix(f"{PACKAGE}.").split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join([PACKAGE, *parts[:i]])
        try:
            obj = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and not e.name.startswith(PACKAGE):  # an optional extra: not this test's business
                return True
            continue
        for attr in parts[i:]:
            fields = getattr(obj, "__dataclass_fields__", {}) or dict.fromkeys(getattr(obj, "_fields", ()))
            if attr in fields:
                return True  # a field of a record: its value is not a class attribute
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def _subpackages() -> list[str]:
    return sorted(info.name for info in pkgutil.iter_modules(texterity_jax.__path__) if info.ispkg)


def _top_level() -> set[str]:
    return {info.name for info in pkgutil.iter_modules(texterity_jax.__path__)}


def _submodules() -> dict[str, str]:
    """Module name -> its subpackage, for the modules of the subpackages (``viterbi`` -> ``discrete``)."""
    out = {}
    for package in _subpackages():
        path = Path(texterity_jax.__path__[0]) / package
        out.update({info.name: package for info in pkgutil.iter_modules([str(path)])})
    return out


FORMER_MODULES = ("tactile", "closed_loop", "episode")
"""Modules of the flat layout that no longer exist under any name (a doc naming them is out of date)."""

FILE_SUFFIXES = {"json", "py", "md", "png", "gif", "npz", "stl", "html"}


def stale_names(text: str) -> list[str]:
    """The backticked dotted names of ``text`` that look like the package's and resolve to nothing.

    A name counts when it starts with a top-level module (``logs.Log``, ``texterity_jax.sim.plant``), a
    subpackage's module (``viterbi.DecodeResult``, read within its subpackage) or a former module; the
    first must resolve from the package, the second from its subpackage, the third never does.
    """
    top, subs = _top_level(), _submodules()
    stale = []
    for name in sorted(set(re.findall(r"`((?:texterity_jax\.)?[a-z_]+(?:\.[A-Za-z_]\w*)+)", text))):
        parts = name.removeprefix(f"{PACKAGE}.").split(".")
        if parts[-1] in FILE_SUFFIXES:
            continue
        if parts[0] in FORMER_MODULES:
            stale.append(name)
        elif parts[0] in top:
            stale += [] if _resolves(name) else [name]
        elif parts[0] in subs:
            stale += [] if _resolves(f"{subs[parts[0]]}.{'.'.join(parts)}") else [name]
    return stale


DOCS = [README, ARCHITECTURE, ROOT / "docs" / "README.md", ROOT / "benchmarks" / "README.md"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_name_only_existing_modules(path):
    text = path.read_text(encoding="utf-8")
    stale = stale_names(text)
    assert not stale, f"{path.name} names what does not exist: {stale}"
    paths = set(
        re.findall(
            r"`((?:texterity_jax|estimation|perception|sensing|discrete|control|friction|sim|apps)/[\w/]+\.py)", text
        )
    )
    for f in paths:
        candidates = [ROOT / f, ROOT / PACKAGE / f]
        assert any(c.is_file() for c in candidates), f"{path.name} names a file that does not exist: {f}"


def test_stale_names_catches_old_and_misspelt_paths():
    text = "`tactile.registration` `logs.Lg` `viterbi.decodex` `viterbi.DecodeResult` `jax.jit` `discrete.json`"
    assert stale_names(text) == ["logs.Lg", "tactile.registration", "viterbi.decodex"]


def test_architecture_names_every_subpackage():
    text = ARCHITECTURE.read_text(encoding="utf-8")
    missing = [p for p in _subpackages() if f"`{p}/`" not in text]
    assert not missing, f"docs/architecture.md has no row for {missing}"


_NOT_SOURCE = {".git", ".venv", "build", "__pycache__", ".pytest_cache", ".ruff_cache", ".hypothesis"}


def _repository_files() -> list[Path]:
    """The repository's files: git's list where this is a checkout, else every file outside build folders."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        return [p for p in ROOT.rglob("*") if p.is_file() and not _NOT_SOURCE & set(p.relative_to(ROOT).parts)]
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    return [ROOT / f for f in listed if (ROOT / f).is_file()]


def test_no_file_refers_to_the_design_notes():
    needle = "DESIGN" + ".md"  # the builders' notes, outside the repository: users never see them
    hits = []
    for path in _repository_files():
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        hits += [f"{path.relative_to(ROOT)}:{i}" for i, line in enumerate(text.splitlines(), 1) if needle in line]
    assert not hits, f"refer to {needle} (write the convention in place or point to docs/architecture.md): {hits}"
