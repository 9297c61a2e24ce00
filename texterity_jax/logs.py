"""The versioned log format: one episode of gripper poses and tactile frames, with optional ground truth.

Format: a NumPy ``.npz`` archive (version 1). NPZ rather than HDF5 because it needs nothing beyond
NumPy (no h5py / libhdf5 wheel), loads array by array, compresses, and every array tool reads it; logs
are per-episode files of at most a few hundred MB, so HDF5's partial I/O buys nothing here.

Entries (T = number of steps; rows x cols = the sensor's resolution; poses ``[x, y, theta]`` in W, metres
and radians):

=================  ======================  ======================================================
``format``          str                     ``"texterity-log"``
``version``         int                     ``1``
``meta``            str (JSON)              ``object`` (``{"name": ...}`` or ``{"mesh": path, "scale": s}``,
                                            with ``"allow_open": true`` for an open mesh; a relative
                                            path is relative to the log file), ``sensor``
                                            (SensorModel scalar fields), ``floor`` (``height``,
                                            ``normal_angle``), free-form ``info``
``timestamps``      (T,) float64            seconds, strictly increasing
``gripper_poses``   (T, 3) float            measured gripper pose g (proprioception)
``rgb``             (T, rows, cols, 3) u8   tactile RGB frames (optional if ``masks`` is given)
``rgb_reference``   (rows, cols, 3) u8      the no-contact frame (required with ``rgb``)
``masks``           (T, rows, cols) bool    contact masks at the sensor's ``shape`` (optional with ``rgb``,
                                            whose camera frames may be finer: ``rgb_upsample``)
``object_poses``    (T, 3) float            ground-truth object pose o (optional)
``contacts``        (T, 2) float            ground-truth extrinsic contact point in W (optional)
=================  ======================  ======================================================
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from texterity_jax.errors import InputError, open_input
from texterity_jax.outputs import atomic_write

__all__ = ["Log", "LogError", "FORMAT", "VERSION", "load", "save", "sensor_to_dict"]

FORMAT = "texterity-log"
VERSION = 1


class LogError(InputError):
    """A log file or Log object is malformed; the message names the file and field."""


@dataclasses.dataclass(frozen=True)
class Log:
    """One episode. Arrays are NumPy; see the module docstring for shapes, frames and units."""

    timestamps: np.ndarray
    gripper_poses: np.ndarray
    object: dict[str, Any]
    sensor: dict[str, Any]
    floor: dict[str, float]
    rgb: np.ndarray | None = None
    rgb_reference: np.ndarray | None = None
    masks: np.ndarray | None = None
    object_poses: np.ndarray | None = None
    contacts: np.ndarray | None = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        """``T``, the number of time steps (the length of ``timestamps``)."""
        return int(self.timestamps.shape[0])

    @property
    def has_ground_truth(self) -> bool:
        """Whether the log carries true object poses (``object_poses``, ``(T, 3)`` in W)."""
        return self.object_poses is not None

    def validate(self, where: str = "log") -> Log:
        """Check every field's type, shape, dtype and values; raise ``LogError`` naming the field."""
        T = _check_array(where, "timestamps", self.timestamps, (None,), float_like=True)[0]
        if T == 0:
            raise LogError(f"{where}: field 'timestamps' is empty; a log needs at least one step")
        if T > 1 and not np.all(np.diff(self.timestamps) > 0):
            raise LogError(f"{where}: field 'timestamps' must be strictly increasing (seconds)")
        _check_array(where, "gripper_poses", self.gripper_poses, (T, 3), float_like=True)
        if self.rgb is None and self.masks is None:
            raise LogError(f"{where}: the log holds neither 'rgb' frames nor 'masks'; it needs one of them")
        if self.rgb is not None:
            _, rows, cols, _ = _check_array(where, "rgb", self.rgb, (T, None, None, 3), dtype=np.uint8)
            if self.rgb_reference is None:
                raise LogError(f"{where}: field 'rgb_reference' (the no-contact frame) is required with 'rgb'")
            _check_array(where, "rgb_reference", self.rgb_reference, (rows, cols, 3), dtype=np.uint8)
        if self.masks is not None:
            rows_cols = self.sensor.get("shape") if isinstance(self.sensor, dict) else None
            shape = (T, None, None) if rows_cols is None else (T, *(int(n) for n in rows_cols))
            _check_array(where, "masks", self.masks, shape, dtype=np.bool_)
        if self.object_poses is not None:
            _check_array(where, "object_poses", self.object_poses, (T, 3), float_like=True)
        if self.contacts is not None:
            _check_array(where, "contacts", self.contacts, (T, 2), float_like=True)
        if not isinstance(self.object, dict) or not ({"name"} <= self.object.keys() or {"mesh"} <= self.object.keys()):
            raise LogError(
                f"{where}: field 'object' must be {{'name': builtin}} or {{'mesh': path, 'scale': s}}, "
                f"got {self.object!r}"
            )
        for key in ("height", "normal_angle"):
            value = self.floor.get(key) if isinstance(self.floor, dict) else None
            if not isinstance(value, int | float) or not np.isfinite(value):
                raise LogError(f"{where}: field 'floor.{key}' must be a finite number, got {value!r}")
        if not isinstance(self.sensor, dict):
            raise LogError(f"{where}: field 'sensor' must be a dict of SensorModel parameters")
        return self

    def object_ref(self, log_dir: str | Path | None = None) -> dict[str, Any]:
        """The ``object`` entry with a relative mesh path resolved against ``log_dir`` (absolute then):
        ``{"name": builtin}`` (lower case) or ``{"mesh": path, "scale": s}`` (and ``"allow_open": True`` for an
        open mesh). Equal refs are the same object, also for logs in different folders."""
        if "name" in self.object:
            return {"name": str(self.object["name"]).lower()}
        path = Path(self.object["mesh"])
        if not path.is_absolute() and log_dir is not None:
            path = (Path(log_dir) / path).resolve()
        ref = {"mesh": str(path), "scale": float(self.object.get("scale", 1.0))}
        return ref | ({"allow_open": True} if self.object.get("allow_open") else {})

    def object_model(self, log_dir: str | Path | None = None):
        """The ``ObjectModel`` this log refers to (mesh paths resolved relative to ``log_dir``); ``LogError`` for a
        name that is not a built-in object."""
        from texterity_jax.objects import ObjectModel

        ref = self.object_ref(log_dir)
        if "name" in ref:
            from texterity_jax.objects import BUILTIN_OBJECTS

            if ref["name"] not in BUILTIN_OBJECTS:
                raise LogError(
                    f"log field 'object.name' {ref['name']!r} is not a built-in object ({', '.join(BUILTIN_OBJECTS)}); "
                    "a log of another object names its mesh: {'mesh': path, 'scale': s}"
                )
            return ObjectModel.builtin(ref["name"])
        return ObjectModel.from_mesh(ref["mesh"], scale=ref["scale"], allow_open=ref.get("allow_open", False))

    def sensor_model(self):
        """The ``SensorModel`` this log was recorded with."""
        from texterity_jax.sensing.sensor import SensorModel

        params = dict(self.sensor)
        if "shape" in params:
            params["shape"] = tuple(int(n) for n in params["shape"])
        try:
            return SensorModel.create(**params)
        except (TypeError, InputError) as exc:
            raise LogError(f"log field 'sensor': {exc}") from exc

    def floor_model(self):
        """The ``geometry.Floor`` of this log."""
        from texterity_jax.geometry import Floor

        return Floor(height=float(self.floor["height"]), normal_angle=float(self.floor["normal_angle"]))


def sensor_to_dict(sensor) -> dict[str, Any]:
    """A ``SensorModel`` as the JSON-ready dict stored in a log's ``meta.sensor``."""
    return {f.name: np.asarray(getattr(sensor, f.name)).tolist() for f in dataclasses.fields(sensor)}


def _check_array(where, name, value, shape, *, float_like=False, dtype=None) -> tuple[int, ...]:
    if not isinstance(value, np.ndarray):
        raise LogError(f"{where}: field '{name}' must be a NumPy array, got {type(value).__name__}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise LogError(f"{where}: field '{name}' has shape {value.shape}, expected {want}")
    if dtype is not None and value.dtype != dtype:
        raise LogError(f"{where}: field '{name}' has dtype {value.dtype}, expected {np.dtype(dtype).name}")
    if float_like:
        if not np.issubdtype(value.dtype, np.floating):
            raise LogError(f"{where}: field '{name}' has dtype {value.dtype}, expected a float array")
        if not np.all(np.isfinite(value)):
            raise LogError(f"{where}: field '{name}' contains NaN or inf")
    return value.shape


_ARRAYS = ("timestamps", "gripper_poses", "rgb", "rgb_reference", "masks", "object_poses", "contacts")


def save(log: Log, path: str | Path) -> Path:
    """Validate and write ``log`` to ``path`` (``.npz``) atomically (``outputs.atomic_write``)."""
    path = Path(path)
    log.validate(where=str(path))
    meta = {"object": log.object, "sensor": log.sensor, "floor": log.floor, "info": log.info}
    arrays = {k: getattr(log, k) for k in _ARRAYS if getattr(log, k) is not None}

    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            np.savez_compressed(
                f, format=np.array(FORMAT), version=np.array(VERSION), meta=np.array(json.dumps(meta)), **arrays
            )

    atomic_write(path, write)
    return path


def load(path: str | Path) -> Log:
    """Read and validate a log file; ``LogError`` names the file and what is wrong."""
    path = Path(path)
    with open_input(path, "log file", "a .npz file", LogError) as f:
        try:
            data = np.load(f, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("it holds one array, not an archive of entries")
            with data:
                entries = {k: data[k] for k in data.files}
        except OSError as exc:
            raise LogError(f"log file {str(path)!r} cannot be read ({exc.strerror or exc})") from exc
        except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as exc:
            raise LogError(f"log file {str(path)!r} is not a .npz archive (truncated or corrupt?): {exc}") from exc
    if "format" not in entries or str(entries["format"]) != FORMAT:
        raise LogError(f"log file {str(path)!r} is not a texterity log (missing or wrong 'format' entry)")
    version = int(entries.get("version", -1))
    if version != VERSION:
        newer = " (written by a newer texterity_jax: upgrade)" if version > VERSION else ""
        raise LogError(f"log file {str(path)!r} has format version {version}, this library reads {VERSION}{newer}")
    for key in ("meta", "timestamps", "gripper_poses"):
        if key not in entries:
            raise LogError(f"log file {str(path)!r} lacks the required entry '{key}'")
    try:
        meta = json.loads(str(entries["meta"]))
    except json.JSONDecodeError as exc:
        raise LogError(f"log file {str(path)!r}: entry 'meta' is not valid JSON ({exc})") from exc
    missing = [k for k in ("object", "sensor", "floor") if k not in meta]
    if missing:
        raise LogError(f"log file {str(path)!r}: entry 'meta' lacks {', '.join(missing)}")
    log = Log(
        object=meta["object"],
        sensor=meta["sensor"],
        floor=meta["floor"],
        info=meta.get("info", {}),
        **{k: entries.get(k) for k in _ARRAYS},
    )
    return log.validate(where=f"log file {str(path)!r}")
