"""The caches on disk that make a second run fast, in one user folder: JAX's persistent compilation cache
(``<folder>/jax``) and the results of :func:`memoize` (``<folder>/memo``: the prepared per-object models of
``perception.prepare.prepare``).

Off on library import; the ``texterity`` command turns both on for its run (:func:`enabled`) in
:func:`default_dir` (``$TEXTERITY_CACHE_DIR``, else ``$XDG_CACHE_HOME/texterity_jax``, else
``~/.cache/texterity_jax``) unless given ``--cache-dir DIR`` or ``--no-cache``; library code opts in the same
way (``with cache.enabled(folder): ...``). A memoized entry is keyed by a hash of everything its result
depends on: its inputs, the library (its version and the bytes of its source) and the versions of JAX,
jaxlib and NumPy and the JAX backend, so none is ever served stale. Entries are written atomically; the
folder can be deleted at any time. Like JAX's own cache it is trusted: entries are pickles, so keep it
private to the user.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import os
import pickle
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import jax
import numpy as np

from texterity_jax.outputs import atomic_write

__all__ = ["ENV", "default_dir", "enabled", "memo_dir", "memoize", "fingerprint", "library_fingerprint"]

ENV = "TEXTERITY_CACHE_DIR"
"""The environment variable that overrides :func:`default_dir`."""

T = TypeVar("T")
_memo_dir: Path | None = None
_JAX_OPTIONS = {"jax_compilation_cache_dir": None, "jax_persistent_cache_min_compile_time_secs": 0.0}
"""JAX's persistent-cache options set while :func:`enabled`: every compilation is cached, not only those
over JAX's default second, since a command's many small compilations add up on a CPU."""


def default_dir() -> Path:
    """The user's cache folder: ``$TEXTERITY_CACHE_DIR``, else ``$XDG_CACHE_HOME/texterity_jax``, else
    ``~/.cache/texterity_jax``."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "texterity_jax"


def memo_dir() -> Path | None:
    """The folder :func:`memoize` reads and writes, ``None`` while no cache is :func:`enabled`."""
    return _memo_dir


@contextlib.contextmanager
def enabled(folder: str | Path | None) -> Iterator[None]:
    """Within the block, JAX's persistent compilation cache lives in ``folder/jax`` and :func:`memoize` keeps
    its results in ``folder/memo``; ``None``: both off. The previous settings come back after the block."""
    global _memo_dir
    from jax.experimental.compilation_cache import compilation_cache

    previous = {name: getattr(jax.config, name) for name in _JAX_OPTIONS}, _memo_dir
    if folder is not None:
        folder = Path(folder).expanduser()
        settings = {**_JAX_OPTIONS, "jax_compilation_cache_dir": str(folder / "jax")}
        for name, value in settings.items():
            jax.config.update(name, value)
        _memo_dir = folder / "memo"
    compilation_cache.reset_cache()  # JAX opens its cache once per process: make it see the new folder
    try:
        yield
    finally:
        for name, value in previous[0].items():
            jax.config.update(name, value)
        _memo_dir = previous[1]
        compilation_cache.reset_cache()


def fingerprint(version: str, package_dir: Path) -> str:
    """A hash of the library ``version`` and of every ``.py`` file under ``package_dir`` (names and bytes), so
    that a changed release or an edited checkout keys new entries."""
    h = hashlib.sha256(version.encode())
    for path in sorted(package_dir.rglob("*.py")):
        h.update(path.relative_to(package_dir).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@functools.cache
def library_fingerprint() -> str:
    """:func:`fingerprint` of this installation of ``texterity_jax``, computed once per process."""
    try:
        version = importlib.metadata.version("texterity_jax")
    except importlib.metadata.PackageNotFoundError:
        version = "source checkout"
    return fingerprint(version, Path(__file__).resolve().parent)


def _digest(kind: str, inputs: Any) -> str:
    """The key of ``inputs`` (a pytree: arrays, numbers, strings, dataclasses with static fields): their
    structure, static fields, dtypes, shapes and bytes, with the library and the numeric stack."""
    import jaxlib

    h = hashlib.sha256()
    for part in (kind, library_fingerprint(), jax.__version__, jaxlib.__version__, np.__version__):
        h.update(f"{part}\0".encode())
    h.update(jax.default_backend().encode())
    leaves, treedef = jax.tree_util.tree_flatten(inputs)
    h.update(str(treedef).encode())
    for leaf in leaves:
        if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def memoize(kind: str, inputs: Any, build: Callable[[], T]) -> T:
    """``build()``, or its earlier result for the same ``inputs`` read from :func:`memo_dir` while a cache is
    :func:`enabled` (always ``build()`` otherwise).

    ``kind`` names the entry (``"prepared"``); ``inputs`` must hold everything ``build``'s result depends on
    besides the library and the numeric stack, which the key covers too. An unreadable entry is rebuilt and
    replaced; an entry that cannot be written gives a warning, not an error.
    """
    folder = _memo_dir
    if folder is None:
        return build()
    digest = _digest(kind, inputs)
    path = folder / f"{kind}-{digest[:40]}.pkl"
    if path.is_file():
        try:
            with path.open("rb") as f:
                stored_digest, value = pickle.load(f)
            if stored_digest == digest:
                return value
        except Exception:  # noqa: BLE001, S110 - a damaged or foreign entry is a miss: rebuilt below
            pass
    value = build()

    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            pickle.dump((digest, value), f, protocol=pickle.HIGHEST_PROTOCOL)

    try:
        atomic_write(path, write)
    except OSError as exc:
        warnings.warn(f"cache folder {str(folder)!r} is not writable ({exc.strerror or exc}): not cached", stacklevel=2)
    return value
