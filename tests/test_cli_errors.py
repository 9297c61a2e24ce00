"""The command line as users meet it with bad input: every subcommand on every bad mesh, log and output path
ends with exactly one line on stderr naming the problem, nothing on stdout, a non-zero exit status (1 for
bad data, 2 for a bad flag) and no output file; all before any compilation, so the cases run in-process in
well under a second each. Two subprocesses check what only a process shows (no traceback, a clean stdout
with MuJoCo MJX imported)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from texterity_jax import logs
from texterity_jax.apps.cli import main
from texterity_jax.outputs import write_json
from texterity_jax.sensing.sensor import SensorModel

ROOT = Path(__file__).resolve().parents[1]
OBJECT_COMMANDS = {
    "tactile": ["tactile", "--pose", "0", "0", "0"],
    "simulate": ["simulate", "--episodes", "1", "--steps", "4"],
    "simulate --kinematic": ["simulate", "--kinematic", "--episodes", "1", "--steps", "4"],
    "validate": ["validate", "--episodes", "1"],
    "control": ["control", "--goal", "0"],
}
"""The subcommands that take ``--object``, with valid other arguments (their output is a folder)."""
LOG_COMMANDS = ("estimate", "fit-friction")
"""The subcommands that take log files (their output is a JSON file)."""


def _unreadable(path: Path) -> Path:
    """A file that exists but cannot be read: mode 000, or, for root (who reads anything), a link to
    ``/proc/self/mem``, whose first read fails with an I/O error."""
    if os.geteuid() == 0:
        path.symlink_to("/proc/self/mem")
    else:
        path.write_bytes(b"x")
        path.chmod(0)
    return path


@pytest.fixture(scope="module")
def bad_meshes(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """Bad mesh files -> (path, what the one-line error must say)."""
    d = tmp_path_factory.mktemp("meshes")
    (d / "empty.stl").write_bytes(b"")
    (d / "no_triangles.stl").write_text("solid part\nendsolid part\n")
    (d / "notes.txt").write_text("not a mesh\n")
    trimesh.creation.box((3.0, 0.01, 0.005)).export(d / "three_metres.stl")
    box = trimesh.creation.box((0.02, 0.01, 0.005))
    trimesh.Trimesh(box.vertices, box.faces[:-1]).export(d / "open.stl")
    (d / "folder.stl").mkdir()
    return {
        "empty": (d / "empty.stl", "is empty (0 bytes)"),
        "no triangles": (d / "no_triangles.stl", "holds no triangles"),
        "unreadable": (_unreadable(d / "locked.stl"), "cannot be read"),
        "wrong format": (d / "notes.txt", "'.txt' is not a mesh format"),
        "open": (d / "open.stl", "pass --allow-open"),
        "3 m": (d / "three_metres.stl", "pass --scale 1e-3"),
        "directory": (d / "folder.stl", "is a directory"),
        "missing": (d / "missing.stl", "does not exist"),
    }


def _log_fields(**over):
    t = 4
    fields = dict(
        timestamps=np.arange(t, dtype=np.float64) * 0.1,
        gripper_poses=np.zeros((t, 3)),
        object={"name": "aux"},
        sensor=logs.sensor_to_dict(SensorModel.create(shape=(6, 8))),
        floor={"height": 0.0, "normal_angle": float(np.pi / 2)},
        masks=np.zeros((t, 6, 8), bool),
        object_poses=np.zeros((t, 3)),
        contacts=np.zeros((t, 2)),
    )
    return fields | over


def _raw_log(path: Path, **over) -> Path:
    """A log file written without ``logs.save``'s validation (``None`` leaves an entry out)."""
    fields = _log_fields(**over)
    meta = {k: fields.pop(k) for k in ("object", "sensor", "floor")}
    arrays = {k: v for k, v in fields.items() if v is not None}
    header = {"format": np.array(logs.FORMAT), "version": np.array(logs.VERSION), "meta": np.array(json.dumps(meta))}
    np.savez(path, **header, **arrays)
    return path


@pytest.fixture(scope="module")
def bad_logs(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """Bad log files -> (path, what the one-line error must say)."""
    d = tmp_path_factory.mktemp("logs")
    (d / "empty.npz").write_bytes(b"")
    (d / "notes.npz").write_text("not an archive\n")
    (d / "folder.npz").mkdir()
    nan = np.zeros((4, 3))
    nan[2, 1] = np.nan
    return {
        "missing field": (_raw_log(d / "no_poses.npz", gripper_poses=None), "lacks the required entry 'gripper_poses'"),
        "NaN poses": (_raw_log(d / "nan.npz", gripper_poses=nan), "field 'gripper_poses' contains NaN"),
        "unknown object": (_raw_log(d / "hammer.npz", object={"name": "hammer"}), "'hammer' is not a built-in"),
        "empty": (d / "empty.npz", "is empty (0 bytes)"),
        "unreadable": (_unreadable(d / "locked.npz"), "cannot be read"),
        "wrong format": (d / "notes.npz", "is not a .npz archive"),
        "directory": (d / "folder.npz", "is a directory"),
        "missing": (d / "missing.npz", "does not exist"),
    }


def _assert_one_line_error(capsys, status: int, want_status: int, command: str, *fragments: str) -> None:
    out, err = capsys.readouterr()
    assert status == want_status, err
    assert out == ""
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith(f"texterity {command}: error: "), err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


@pytest.mark.parametrize("command", OBJECT_COMMANDS)
@pytest.mark.parametrize(
    "case", ["empty", "no triangles", "unreadable", "wrong format", "open", "3 m", "directory", "missing"]
)
def test_bad_mesh(bad_meshes, tmp_path, capsys, command, case):
    mesh, fragment = bad_meshes[case]
    out = tmp_path / "out"
    status = main([*OBJECT_COMMANDS[command], "--object", str(mesh), "--out", str(out)])
    _assert_one_line_error(capsys, status, 1, command.split()[0], f"mesh file {str(mesh)!r}", fragment)
    assert not out.exists()


@pytest.mark.parametrize("command", LOG_COMMANDS)
@pytest.mark.parametrize(
    "case",
    ["missing field", "NaN poses", "unknown object", "empty", "unreadable", "wrong format", "directory", "missing"],
)
def test_bad_log(bad_logs, tmp_path, capsys, command, case):
    log, fragment = bad_logs[case]
    good = logs.save(logs.Log(**_log_fields()), tmp_path / "good.npz")
    out = tmp_path / "result.json"
    status = main([command, str(good), str(log), "--out", str(out)])
    _assert_one_line_error(capsys, status, 1, command, f"log file {str(log)!r}", fragment)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.npz"]


def _out_cases(tmp_path: Path, kind: str) -> dict[str, tuple[Path, str]]:
    """Output paths a ``kind`` ("file" or "folder") cannot be written to -> what the error must say."""
    a_file = tmp_path / "taken.txt"
    a_file.write_text("x")
    (tmp_path / "taken_dir").mkdir()
    if os.geteuid() == 0:
        locked = Path("/sys")  # not writable even for root
    else:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    name = "out.json" if kind == "file" else "out"
    cases = {
        "under a file": (a_file / name, "is a file, so no folder can be made there"),
        "unwritable folder": (locked / "sub" / name, "cannot write in folder"),
    }
    if kind == "file":
        cases["a directory"] = (tmp_path / "taken_dir", "is a directory; expected a file path")
    else:
        cases["a file"] = (a_file, "is a file; expected a folder")
    return cases


OUT_COMMANDS = {
    **{name: [*argv, "--object", "aux"] for name, argv in OBJECT_COMMANDS.items()},
    "demo": ["demo"],
    "estimate": ["estimate", "LOG"],
    "fit-friction": ["fit-friction", "LOG"],
}


@pytest.mark.parametrize("command", OUT_COMMANDS)
def test_unwritable_output_is_refused_before_any_work(tmp_path, capsys, command):
    log = str(logs.save(logs.Log(**_log_fields()), tmp_path / "in" / "good.npz"))
    kind = "file" if command in LOG_COMMANDS else "folder"
    for path, fragment in _out_cases(tmp_path, kind).values():
        argv = [log if a == "LOG" else a for a in OUT_COMMANDS[command]]
        status = main([*argv, "--out", str(path)])
        _assert_one_line_error(capsys, status, 2, command.split()[0], f"--out {str(path)!r}", fragment)
    made = ["in", "taken.txt", "taken_dir", *(["locked"] if os.geteuid() else [])]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(made)  # nothing written, no folder made
    assert not list((tmp_path / "taken_dir").iterdir())


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    """Only bad input becomes one line: any other exception propagates (Python shows its traceback)."""
    from texterity_jax.apps import cli

    def broken(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(cli, "_cmd_demo", broken)
    with pytest.raises(ZeroDivisionError, match="a bug"):
        cli.main(["demo", "--out", str(tmp_path / "demo"), "--no-cache"])


def test_outputs_keep_the_umask(tmp_path):
    previous = os.umask(0o027)
    try:
        json_path = write_json(tmp_path / "a.json", {"x": 1})
        log_path = logs.save(logs.Log(**_log_fields()), tmp_path / "a.npz")
    finally:
        os.umask(previous)
    for path in (json_path, log_path):
        assert stat.S_IMODE(path.stat().st_mode) == 0o640, path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.npz"]  # no temp file left


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    command = [sys.executable, "-m", "texterity_jax.apps.cli", *args]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)


def test_a_process_shows_one_line_no_traceback_and_a_clean_stdout(bad_meshes, bad_logs, tmp_path):
    """MJX imported (``simulate`` without ``--kinematic``): stdout stays empty; no traceback anywhere."""
    mesh, fragment = bad_meshes["open"]
    run = _run(["simulate", "--object", str(mesh), "--out", str(tmp_path / "sim")], tmp_path)
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr.count("\n") == 1 and fragment in run.stderr and "Traceback" not in run.stderr
    log, fragment = bad_logs["NaN poses"]
    run = _run(["estimate", str(log), "--out", str(tmp_path / "e.json")], tmp_path)
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr.count("\n") == 1 and fragment in run.stderr and "Traceback" not in run.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []
