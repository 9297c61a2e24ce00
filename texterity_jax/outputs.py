"""Atomic output writers: a file appears complete or not at all (temp file in the same folder + rename)."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["atomic_write", "write_json", "write_png"]


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` then rename ``tmp_path`` onto ``path``; the temp file never survives."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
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
