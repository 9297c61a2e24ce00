"""Atomic output writers: a file appears complete or not at all (temp file in the same folder + rename), with
the mode the user's umask gives a new file; and the check of an output path before any computation."""

from __future__ import annotations

import json
import os
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from texterity_jax.errors import ArgumentError

__all__ = ["atomic_write", "check_output", "write_json", "write_png"]


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` then rename ``tmp_path`` onto ``path``; the temp file never survives.

    The temp file is created with mode ``0o666`` less the umask, as ``open`` creates files (``tempfile``'s
    ``0o600`` would reach the output through the rename).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}{path.suffix}"
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def check_output(path: str | Path, kind: Literal["file", "folder"], flag: str = "--out") -> Path:
    """Check, before any computation, that ``path`` can be written as a ``kind``: not a directory where a file
    is expected nor a file where a folder is, and its nearest existing folder writable (a probe file is made
    and removed there); nothing is created.

    Raises:
        ArgumentError: naming ``flag`` and the path, in one line.
    """
    path = Path(path)
    if kind == "file" and path.is_dir():
        raise ArgumentError(f"{flag} {str(path)!r} is a directory; expected a file path")
    if kind == "folder" and path.exists() and not path.is_dir():
        raise ArgumentError(f"{flag} {str(path)!r} is a file; expected a folder")
    existing = path if kind == "folder" else path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ArgumentError(f"{flag} {str(path)!r}: {str(existing)!r} is a file, so no folder can be made there")
    try:
        tempfile.TemporaryFile(dir=existing).close()
    except OSError as exc:
        raise ArgumentError(f"{flag} {str(path)!r}: cannot write in folder {str(existing)!r} ({exc.strerror})") from exc
    return path


def write_json(path: str | Path, payload) -> Path:
    """Write ``payload`` as indented JSON (NumPy scalars and arrays converted)."""

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")

    return atomic_write(path, lambda p: p.write_text(json.dumps(payload, indent=2, default=default)))


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an image: ``(H, W)`` bool / float in [0, 1] / uint8, or ``(H, W, 3)`` RGB float in [0, 1] or uint8."""
    import cv2

    img = np.asarray(image)
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        img = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> OpenCV's BGR

    def write(p: Path) -> None:
        if not cv2.imwrite(str(p), img):
            raise OSError(f"could not write PNG {str(path)!r}")

    return atomic_write(path, write)
