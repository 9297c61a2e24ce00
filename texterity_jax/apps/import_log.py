"""Recorded experiments in and out of the log format: ``texterity import`` and its inverse for tests.

A recorded experiment is a folder of tactile frames (PNG / JPG files, sorted by name, or one video file),
the no-contact reference frame, a CSV of gripper poses and a sensor description (``SENSOR.json``, see
``sensing.description``). The poses CSV has a header naming each column with its unit:

    t_s, x_m, y_m, theta_rad        (also t_ms, x_mm, y_mm, theta_deg)

one row per frame, in the world frame W (x horizontal, y up). The import reconstructs the contact masks
from the frames with the description and writes a log of masks (no RGB: the masks already carry what
the description knows, its region of interest and noise floor), validated as every log is.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.logs import Log, save
from texterity_jax.sensing.description import SensorDescription
from texterity_jax.sensing.reconstruct import reconstruct_mask

__all__ = ["read_frames", "read_poses", "import_log", "export_log"]

_IMAGES = (".png", ".jpg", ".jpeg")
_UNITS = {"t": {"s": 1.0, "ms": 1e-3}, "x": {"m": 1.0, "mm": 1e-3}, "y": {"m": 1.0, "mm": 1e-3}}
_ANGLE = {"rad": 1.0, "deg": np.pi / 180}


def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"frame {str(path)!r}: not a readable image")
    return img[..., ::-1] if img.ndim == 3 else img  # OpenCV's BGR -> RGB


def read_frames(path: str | Path) -> np.ndarray:
    """``(T, H, W[, 3])`` frames from a folder of PNG / JPG files (in name order, numbers compared as
    numbers), one image file or a video file; uint8 or uint16 as stored."""
    import cv2

    path = Path(path)
    if path.is_dir():
        files = [p for p in path.iterdir() if p.suffix.lower() in _IMAGES]
        if not files:
            raise InputError(f"FRAMES_DIR {str(path)!r}: no .png / .jpg files")
        key = lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]  # noqa: E731
        frames = [_read_image(p) for p in sorted(files, key=key)]
    elif path.is_file() and path.suffix.lower() in _IMAGES:
        frames = [_read_image(path)]
    elif path.is_file():
        video = cv2.VideoCapture(str(path))
        frames = []
        while True:
            ok, img = video.read()
            if not ok:
                break
            frames.append(img[..., ::-1])
        video.release()
        if not frames:
            raise InputError(f"FRAMES_DIR {str(path)!r}: not a folder of frames nor a readable video")
    else:
        raise InputError(f"FRAMES_DIR {str(path)!r} does not exist")
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise InputError(f"FRAMES_DIR {str(path)!r}: frames of different shapes {sorted(shapes)}")
    return np.stack(frames)


def read_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(T,)`` timestamps (s) and ``(T, 3)`` gripper poses ``[x, y, theta]`` (m, rad) from a poses CSV
    (see the module docstring)."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise InputError(f"--poses {str(path)!r}: cannot read ({exc})") from exc
    if len(rows) < 2:
        raise InputError(f"--poses {str(path)!r}: needs a header and at least one row")
    header = [h.strip().lower() for h in rows[0]]
    columns = {}
    for name, units in (*_UNITS.items(), ("theta", _ANGLE)):
        found = [
            (i, units[h.split("_", 1)[1]])
            for i, h in enumerate(header)
            if h.split("_", 1)[0] == name and "_" in h and h.split("_", 1)[1] in units
        ]
        if len(found) != 1:
            want = " or ".join(f"{name}_{u}" for u in units)
            raise InputError(f"--poses {str(path)!r}: the header needs one column {want}, got {rows[0]}")
        columns[name] = found[0]
    try:
        data = np.array([[float(r[i]) * s for i, s in columns.values()] for r in rows[1:] if r], np.float64)
    except (ValueError, IndexError) as exc:
        raise InputError(f"--poses {str(path)!r}: every row needs a number in each column ({exc})") from exc
    if not np.all(np.isfinite(data)):
        raise InputError(f"--poses {str(path)!r}: contains NaN or inf")
    return data[:, 0], data[:, 1:]


def import_log(
    frames_dir: str | Path,
    poses: str | Path,
    reference: str | Path,
    sensor: str | Path,
    object_ref: dict[str, Any],
    out: str | Path,
    floor: tuple[float, float] = (0.0, float(np.pi / 2)),
) -> Log:
    """Write the log of a recorded experiment to ``out`` (``.npz``) and return it.

    Args:
        frames_dir: folder of frames or a video file.
        poses: poses CSV (one row per frame).
        reference: the no-contact reference frame (an image file).
        sensor: the sensor description (``SENSOR.json``).
        object_ref: the log's ``object`` entry: ``{"name": builtin}`` or ``{"mesh": path, "scale": s}``.
        out: the log file to write.
        floor: the floor's ``(height, normal_angle)`` (m, rad) in W; default the horizontal floor at 0.
    """
    description = SensorDescription.load(sensor)
    frames = read_frames(frames_dir)
    ref = read_frames(reference)[0]
    timestamps, gripper_poses = read_poses(poses)
    if len(timestamps) != len(frames):
        raise InputError(f"--poses {str(poses)!r} has {len(timestamps)} rows, FRAMES_DIR has {len(frames)} frames")
    masks = reconstruct_mask(frames, ref, description)
    log = Log(
        timestamps=timestamps,
        gripper_poses=gripper_poses,
        object=object_ref,
        sensor=description.model_fields(),
        floor={"height": float(floor[0]), "normal_angle": float(floor[1])},
        masks=masks,
        info={"generator": "import", "frames": str(frames_dir), "sensor": str(sensor)},
    )
    save(log, out)
    return log


def export_log(log: Log, out_dir: str | Path) -> dict[str, Path]:
    """The recorded-experiment files of a log with RGB frames (``frames/`` PNGs, ``reference.png``,
    ``poses.csv``, ``sensor.json``), as :func:`import_log` reads them; returns their paths by role."""
    from texterity_jax.outputs import atomic_write, write_png

    if log.rgb is None:
        raise InputError("export_log: the log has no RGB frames")
    out = Path(out_dir)
    for i, frame in enumerate(log.rgb):
        write_png(out / "frames" / f"{i:05d}.png", frame)
    write_png(out / "reference.png", log.rgb_reference)
    rows = ["t_s,x_m,y_m,theta_rad"] + [
        ",".join(repr(float(v)) for v in (t, *g)) for t, g in zip(log.timestamps, log.gripper_poses, strict=True)
    ]
    atomic_write(out / "poses.csv", lambda p: p.write_text("\n".join(rows) + "\n"))
    SensorDescription.from_model(log.sensor_model()).save(out / "sensor.json")
    return {
        "frames": out / "frames",
        "reference": out / "reference.png",
        "poses": out / "poses.csv",
        "sensor": out / "sensor.json",
    }
