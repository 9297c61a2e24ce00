"""Batch sharding over local devices (``texterity_jax.sharding``): helpers, argument checks, and the sharded
entry points against one device.

The multi-device checks run this file as a script in subprocesses: XLA_FLAGS must be set before JAX starts,
so a CPU process with ``--xla_force_host_platform_device_count=4`` computes each case over 4 (and 3) host
devices while another CPU process with one device computes the reference; the two are compared here.

The cases with the LM solver (continuous estimation, closed loop) force 8 host devices and use 4 or 3 of
them: XLA:CPU's intra-op thread pool has max(cores, host devices) threads, and jaxlib 0.10's batched
LAPACK kernels (the solver's vmapped Cholesky) fan the batch out onto that pool and wait for it, so with
every host device busy no thread is left to run the fan-out and the program deadlocks (jaxlib 0.11 runs
the batch inline). GPUs and the other cases are not affected.
Run by hand: ``XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/test_sharding.py CASE 4,3 OUT.npz``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax import sharding
from texterity_jax.sharding import batch_mesh, pad_batch, padded_size, replicate, resolve_devices, shard_batch, unpad

HERE = Path(__file__).resolve()

# ---------------------------------------------------------------------------------------------- helpers


def test_padded_size_and_pad_unpad_round_trip():
    assert [padded_size(n, 4) for n in (1, 3, 4, 5, 8, 9)] == [4, 4, 4, 8, 8, 12]
    assert padded_size(7, 1) == 7
    tree = {"a": np.arange(10.0).reshape(5, 2), "b": jnp.arange(5)}
    padded, n = pad_batch(tree, 4)
    assert n == 5 and padded["a"].shape == (8, 2) and padded["b"].shape == (8,)
    assert isinstance(padded["a"], np.ndarray)  # NumPy leaves stay NumPy
    np.testing.assert_array_equal(padded["a"][5:], np.repeat(tree["a"][-1:], 3, axis=0))  # copies of the last
    np.testing.assert_array_equal(padded["b"][5:], [4, 4, 4])
    back = unpad(padded, n)
    np.testing.assert_array_equal(back["a"], tree["a"])
    np.testing.assert_array_equal(back["b"], tree["b"])
    same, _ = pad_batch(tree, 5)
    assert same is tree  # nothing to pad


def test_shard_batch_places_the_batch_over_the_mesh():
    mesh = batch_mesh()
    assert mesh.axis_names == ("batch",) and mesh.size == len(jax.local_devices())
    x, n = shard_batch(np.ones((3, 2), np.float32))
    assert n == 3 and x.shape == (padded_size(3, mesh.size), 2)
    assert x.sharding.spec == jax.sharding.PartitionSpec("batch")
    assert set(x.sharding.device_set) == set(jax.local_devices())
    model = replicate({"w": np.ones(4), "k": 3}, 1)
    assert model["k"] == 3 and model["w"].sharding.spec == jax.sharding.PartitionSpec()
    assert sharding.process_share(list(range(5))) == list(range(5))  # a single process gets everything


@pytest.mark.parametrize("bad", [0, -2, 10**6, True, 1.5, "2", [], [object()], "all"], ids=lambda v: f"devices={v!r}")
def test_bad_devices_are_named(bad):
    with pytest.raises(ValueError, match=r"^devices: "):
        resolve_devices(bad)
    with pytest.raises(ValueError, match=r"^devices: "):
        shard_batch(np.ones((2, 3)), bad)


def test_repeated_devices_and_wrong_meshes_are_named():
    dev = jax.local_devices()[0]
    with pytest.raises(ValueError, match="devices: expected distinct devices"):
        resolve_devices([dev, dev])
    with pytest.raises(ValueError, match="devices: expected a 1-D mesh with axis 'batch'"):
        resolve_devices(jax.sharding.Mesh(np.array([dev]), ("data",)))
    assert resolve_devices(batch_mesh([dev])) == [dev]
    with pytest.raises(ValueError, match="one common leading batch axis"):
        shard_batch((np.ones((2, 3)), np.ones((3, 3))))


def test_cli_rejects_a_device_count_beyond_the_local_devices(tmp_path, capsys):
    from texterity_jax.apps.cli import main

    n = len(jax.local_devices()) + 1
    argv = ["estimate", str(tmp_path / "missing.npz"), "--devices", str(n), "--out", str(tmp_path / "o.json")]
    assert main(argv) == 2
    expected = f"texterity estimate: error: --devices: expected a count from 1 to {n - 1}"
    assert capsys.readouterr().err.startswith(expected)


# ------------------------------------------------------------------------------------- sharded cases
# Each case maps a list of device counts to named result arrays, one set per count (key "<count>/<name>").


def _prepared(obj, floor):
    """``perception.prepare.Prepared`` on a coarse grid (10 mm / 20 deg cells) with the occupancy single-shot model and
    no temperature calibration: the models of ``perception.prepare.prepare`` in a few seconds."""
    from texterity_jax.discrete import DiscreteModel
    from texterity_jax.perception.grid import PoseGrid
    from texterity_jax.perception.prepare import Prepared
    from texterity_jax.perception.single_shot import SingleShotModel
    from texterity_jax.sensing.sensor import SensorModel

    sensor = SensorModel.create()
    grid = PoseGrid.build(obj, sensor, trans_res=1e-2, rot_res=np.deg2rad(20.0))
    single_shot = SingleShotModel.build(grid, obj, sensor, subcells="occupancy")
    return Prepared(obj, sensor, floor, grid, single_shot, DiscreteModel.from_grid(grid, obj, floor), {})


def _discrete_problem():
    """The aux object's models and 5 logs of 6, 9, 5, 9 and 7 steps (padded in time and in batch): the object
    drifts in the grasp from a grid cell while the gripper drifts and holds its lowest point on the floor."""
    from texterity_jax.geometry import Floor, compose
    from texterity_jax.logs import Log, sensor_to_dict
    from texterity_jax.objects import ObjectModel
    from texterity_jax.sensing.sensor import render_masks

    prep = _prepared(ObjectModel.builtin("aux"), Floor())
    rng = np.random.default_rng(0)
    steps = (6, 9, 5, 9, 7)
    t = np.concatenate([np.arange(k) for k in steps])[:, None]
    starts = np.asarray(prep.grid.poses)[rng.choice(len(prep.grid.poses), len(steps), replace=False)]
    X = np.repeat(starts, steps, axis=0) + t * np.repeat(rng.normal(0.0, [3e-4, 3e-4, 0.01], (5, 3)), steps, axis=0)
    g = t * np.repeat(rng.normal(0.0, [1e-3, 0.0, 0.02], (5, 3)), steps, axis=0)
    X, g = jnp.asarray(X, jnp.float32), jnp.asarray(g, jnp.float32)
    g = g.at[:, 1].add(-prep.obj.floor_distance(compose(g, X), prep.floor))  # all frames at once: one compile
    masks = np.split(np.asarray(render_masks(prep.sensor, prep.obj, X)), np.cumsum(steps)[:-1])
    logs = [
        Log(
            timestamps=0.1 * np.arange(len(m), dtype=np.float64),
            gripper_poses=np.asarray(g_log, np.float64),
            object={"name": "aux"},
            sensor=sensor_to_dict(prep.sensor),
            floor={"height": 0.0, "normal_angle": 0.0},
            masks=m,
        ).validate()
        for m, g_log in zip(masks, np.split(np.asarray(g), np.cumsum(steps)[:-1]), strict=True)
    ]
    return prep, logs, masks


def case_discrete(counts: list[int]) -> dict:
    """``pipeline.estimate_discrete`` (native batched Viterbi) of 5 logs; count 0: the unsharded decode
    (``discrete.decode_batch`` on the padded arrays of the checked evidence, as the pipeline called it
    before sharding)."""
    from texterity_jax.apps.pipeline import checked_evidence, estimate_discrete, pad_logs
    from texterity_jax.discrete import decode_batch
    from texterity_jax.perception.single_shot import log_likelihood

    prep, logs, masks = _discrete_problem()
    out = {}
    for n in counts:
        if n == 0:
            raw = [np.asarray(log_likelihood(prep.single_shot, jnp.asarray(m))) for m in masks]
            ev, valid = pad_logs(checked_evidence(prep.frontend(), logs, masks, raw))
            gp, _ = pad_logs([np.asarray(log.gripper_poses, np.float32) for log in logs])
            res = decode_batch(prep.discrete, jnp.asarray(ev), jnp.asarray(gp), jnp.asarray(valid))
            steps = [len(m) for m in masks]
            cells = [np.asarray(res.path[b, :k]) for b, k in enumerate(steps)]
            confidence = [np.asarray(res.confidence[b, :k]) for b, k in enumerate(steps)]
            score = np.asarray(res.score)
        else:
            est = estimate_discrete(prep, logs, masks=masks, devices=n)
            cells, confidence = [e.cells for e in est], [e.confidence for e in est]
            score = np.array([e.score for e in est])
        out[f"{n}/cells"] = np.concatenate(cells)
        out[f"{n}/confidence"] = np.concatenate(confidence)
        out[f"{n}/score"] = score
    return out


def case_continuous(counts: list[int]) -> dict:
    """``pipeline.estimate_continuous`` (the estimator-controller over each log) of 5 logs."""
    from texterity_jax.apps.pipeline import estimate_continuous

    prep, logs, masks = _discrete_problem()
    out = {}
    for n in counts:
        est = estimate_continuous(prep, logs, masks=masks, devices=n)
        for field in ("relative", "params", "iterations", "final_cost"):
            out[f"{n}/{field}"] = np.concatenate([getattr(e, field) for e in est])
        out[f"{n}/half_turn"] = np.array([e.half_turn for e in est])
    return out


def _mjx_problem():
    import warnings

    from texterity_jax.objects import ObjectModel
    from texterity_jax.sim.scene import build_scene

    pin = ObjectModel.builtin("pin")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = build_scene(pin)
    deg = np.pi / 180
    X0 = jnp.array([[0.003, -0.008, -60 * deg], [-0.002, -0.006, 50 * deg], [0.001, -0.007, -40 * deg]])
    return scene, pin, X0


def case_rollout(counts: list[int]) -> dict:
    """``sim.rollout.rollout`` (the batched MJX rollout of ``texterity validate`` / ``simulate``), 3 episodes;
    count 0: one device, each episode alone as a batch of one (what each device runs when the 3 episodes are
    split over 3 or 4 devices)."""
    from texterity_jax.sim.rollout import rollout, validation_trajectories

    scene, pin, X0 = _mjx_problem()
    gripper = validation_trajectories(pin, X0, 5, jax.random.PRNGKey(3), scene.params.floor)
    out = {}
    for n in counts:
        if n == 0:
            parts = [rollout(scene, gripper[b : b + 1], X0[b : b + 1], devices=1) for b in range(len(X0))]
            r = jax.tree.map(lambda *a: np.concatenate(a), *parts)
        else:
            r = rollout(scene, gripper, X0, devices=n)
        out[f"{n}/object_xy"], out[f"{n}/object_theta"] = np.asarray(r.object[..., :2]), np.asarray(r.object[..., 2])
        for field in ("contact", "in_contact", "normal_force"):
            out[f"{n}/{field}"] = np.asarray(getattr(r, field))
    return out


def case_closed_loop(counts: list[int]) -> dict:
    """``control.loop.run_episodes`` on ``sim.plant.MjxPlant`` through ``validate.closed_loop_report``: 3
    closed-loop MJX episodes of 3 steps in one chunk; count 0: one device, one episode a chunk (what each
    device runs when the 3 episodes are split over 3 or 4 devices)."""
    from texterity_jax.apps.validate import closed_loop_report

    scene, pin, _ = _mjx_problem()
    prep = _prepared(pin, scene.params.floor)
    out = {}
    for n in counts:
        size, devices = (1, 1) if n == 0 else (None, n)
        _, sim, _ = closed_loop_report(scene, prep, 3, 3, jax.random.PRNGKey(1), batch_size=size, devices=devices)
        for field in ("gripper", "object", "estimate", "params"):
            out[f"{n}/{field}"] = np.asarray(getattr(sim, field))
    return out


CASES = {
    "discrete": case_discrete,
    "continuous": case_continuous,
    "rollout": case_rollout,
    "closed_loop": case_closed_loop,
}


def _start(case: str, host_devices: int, counts: list[int], out: Path) -> subprocess.Popen:
    flags = os.environ.get("XLA_FLAGS", "").replace("--xla_force_host_platform_device_count", "--ignored")
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count={host_devices}".strip(),
    }
    cmd = [sys.executable, str(HERE), case, ",".join(map(str, counts)), str(out)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _results(
    case: str, tmp_path: Path, counts: list[int], timeout: float, ref: tuple = (1,), host_devices: int = 4
) -> tuple[dict, dict]:
    """``(reference, sharded)``: the case at counts ``ref`` on a 1-device CPU process and at ``counts`` on a
    process with ``host_devices`` CPU host devices (the two processes in parallel)."""
    procs = {
        1: _start(case, 1, list(ref), tmp_path / "one.npz"),
        4: _start(case, host_devices, counts, tmp_path / "four.npz"),
    }
    for p in procs.values():
        log, _ = p.communicate(timeout=timeout)
        assert p.returncode == 0, log[-4000:]
    return dict(np.load(tmp_path / "one.npz")), dict(np.load(tmp_path / "four.npz"))


def _compare(ref: dict, sharded: dict, counts: list[int], exact: tuple[str, ...], atol: dict | float, base: int = 1):
    """Every ``<base>/<name>`` of ``ref`` against ``<n>/<name>`` of ``sharded`` for each ``n`` in ``counts``:
    equal for the names in ``exact``, else within ``atol`` (a number, or one per name)."""
    for key, want in ref.items():
        if not key.startswith(f"{base}/"):
            continue
        name = key.split("/", 1)[1]
        for n in counts:
            got = sharded[f"{n}/{name}"]
            assert got.shape == want.shape, (n, name)
            if name in exact:
                np.testing.assert_array_equal(got, want, err_msg=f"{n} devices: {name}")
            else:
                tol = atol[name] if isinstance(atol, dict) else atol
                np.testing.assert_allclose(got, want, rtol=0, atol=tol, err_msg=f"{n} devices: {name}")


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_discrete_estimates_over_4_and_3_devices_equal_one_device(tmp_path):
    """5 logs over 4 devices (padded to 8) and over 3 (padded to 6): the same MAP cells, and confidences and
    path scores equal to float32 round-off (measured: identical); on one device, bit for bit the unsharded
    decode."""
    ref, sharded = _results("discrete", tmp_path, [4, 3], timeout=300, ref=(0, 1))
    for name in ("cells", "confidence", "score"):
        np.testing.assert_array_equal(ref[f"1/{name}"], ref[f"0/{name}"], err_msg=f"one device vs unsharded: {name}")
    _compare(ref, sharded, [4, 3], exact=("cells",), atol=1e-6)


@pytest.mark.slow  # two MJX compilations in parallel: ~60 s on a loaded 2-core CPU
def test_mjx_rollouts_over_4_devices_equal_one_device(tmp_path):
    """3 MJX episodes over 4 devices (padded to 4, one a device): bit for bit the one-device rollouts of one
    episode each. (Against one device's batch of 3 they differ by float32 round-off, which vmap's batch size
    changes and stick-slip amplifies, as ``test_sim.test_batched_rollout_equals_unbatched`` measures: see
    the slow test below.)"""
    pytest.importorskip("mujoco.mjx")
    ref, sharded = _results("rollout", tmp_path, [4], timeout=600, ref=(0,))
    exact = ("object_xy", "object_theta", "contact", "in_contact", "normal_force")
    _compare(ref, sharded, [4], exact=exact, atol=0.0, base=0)


@pytest.mark.slow  # two MJX compilations in parallel: ~60 s on a loaded 2-core CPU
def test_mjx_rollouts_over_4_devices_match_one_device_batch(tmp_path):
    """Against one device's batch of 3: within ``test_sim``'s vmap round-off bounds (0.05 mm, 0.1 deg, 0.3 N
    at a stick-slip switch; measured 0.28 mrad, 6 um, 7 mN)."""
    pytest.importorskip("mujoco.mjx")
    ref, sharded = _results("rollout", tmp_path, [4], timeout=600)
    tol = {"object_xy": 5e-5, "object_theta": 2e-3, "contact": 5e-5, "normal_force": 0.3}
    _compare(ref, sharded, [4], exact=("in_contact",), atol=tol)


@pytest.mark.slow  # the vmapped LM estimator compiles for 1-2 min per device count on a 2-core CPU
def test_continuous_estimates_over_4_and_3_devices_equal_one_device(tmp_path):
    """5 logs over 4 and 3 devices: the same LM iterations and half-turn choices; relative poses within 1e-6
    (m, rad), ``F_max/M_max`` (~100) and the window costs within float32 round-off of the per-device batch
    size (measured: 2e-4 in ``F_max/M_max``, 2e-6 relative; identical before the estimator's friction-model
    warm start)."""
    ref, sharded = _results("continuous", tmp_path, [4, 3], timeout=900, host_devices=8)
    tol = {"relative": 1e-6, "params": 1e-3, "final_cost": 1e-3}
    _compare(ref, sharded, [4, 3], exact=("iterations", "half_turn"), atol=tol)


@pytest.mark.slow  # three closed-loop compilations (~2 min each on a loaded 2-core CPU), two processes
def test_closed_loop_episodes_over_4_devices_stay_within_one_devices_round_off(tmp_path):
    """3 closed-loop MJX episodes of 3 steps over 4 devices (one a device) against one device running them
    one at a time (``texterity validate``'s default chunk): the closed loop amplifies float32 round-off
    (MJX's stick-slip, the LM planner), so they are not bit for bit equal; they differ by no more than one
    device's own results do when it runs the 3 as one batch instead. Measured: 3 um in the gripper and
    object poses, 0.3 mrad in the estimate, 0.35 (0.3 %) in the friction ratio F_max/M_max; one device,
    batch of 3 vs one at a time: 6 / 15 um, 0.5 mrad, 0.49."""
    pytest.importorskip("mujoco.mjx")
    ref, sharded = _results("closed_loop", tmp_path, [4], timeout=1800, ref=(0, 1), host_devices=8)
    floor = {"gripper": 1e-5, "object": 1e-5, "estimate": 1e-5, "params": 1e-3}
    for name, least in floor.items():
        want, got = ref[f"0/{name}"], sharded[f"4/{name}"]
        spread = float(np.abs(ref[f"1/{name}"] - want).max())  # one device: batch of 3 vs one at a time
        np.testing.assert_allclose(got, want, rtol=0, atol=max(2 * spread, least), err_msg=name)
        assert np.all(np.isfinite(got)), name


@pytest.mark.slow  # three processes each prepare the aux object's full models (~30 s) and compile
def test_processes_with_jax_distributed_share_the_logs(tmp_path):
    """The README's multi-host recipe on one machine: 2 processes of 2 CPU host devices each, joined by
    ``jax.distributed.initialize``, each estimate their ``process_share`` of 5 log files over their local
    devices; together the same estimates as one process with one device."""
    import socket

    from texterity_jax.logs import save

    _, logs, _ = _discrete_problem()
    for i, log in enumerate(logs):
        save(log, tmp_path / "logs" / f"episode_{i:04d}.npz")
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    runs = [(1, 0, 1, tmp_path / "one.json"), *((2, r, 2, tmp_path / f"part_{r}.json") for r in range(2))]
    procs = []
    for size, rank, devices, out in runs:
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
        cmd = [sys.executable, str(HERE), "distributed", str(size), str(rank), str(port + (size == 1)), str(out)]
        procs.append(
            subprocess.Popen(
                [*cmd, str(tmp_path / "logs")], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
        )
    for p in procs:
        log, _ = p.communicate(timeout=600)
        assert p.returncode == 0, log[-4000:]
    import json

    ref = {e["path"]: e for e in json.loads((tmp_path / "one.json").read_text())["logs"]}
    parts = [json.loads((tmp_path / f"part_{r}.json").read_text())["logs"] for r in range(2)]
    assert [len(p) for p in parts] == [3, 2]  # files 0, 2, 4 and 1, 3
    for entry in parts[0] + parts[1]:
        want = ref[entry["path"]]
        assert entry["discrete"] == want["discrete"]
        np.testing.assert_allclose(entry["confidence"], want["confidence"], rtol=0, atol=1e-6)


def _distributed(num_processes: int, rank: int, port: int, out: Path, logs: Path) -> None:
    """One process of :func:`test_processes_with_jax_distributed_share_the_logs` (the README's recipe)."""
    jax.distributed.initialize(f"localhost:{port}", num_processes=num_processes, process_id=rank)
    from texterity_jax.apps.estimate_logs import estimate_files

    assert len(jax.devices()) == num_processes * len(jax.local_devices())
    estimate_files(sharding.process_share(sorted(logs.glob("*.npz"))), out=out)


def _main(argv: list[str]) -> None:
    if argv[0] == "distributed":
        size, rank, port = (int(a) for a in argv[1:4])
        return _distributed(size, rank, port, Path(argv[4]), Path(argv[5]))
    case, counts, out = argv[0], [int(c) for c in argv[1].split(",")], Path(argv[2])
    if max(counts) > len(jax.local_devices()):
        raise SystemExit(f"{case}: asked for {max(counts)} devices, have {len(jax.local_devices())}")
    np.savez(out, **CASES[case](counts))


if __name__ == "__main__":
    _main(sys.argv[1:])
