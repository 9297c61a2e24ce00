"""MJX simulation throughput: batched rollouts of the grasp scene against classic MuJoCo.

For each batch size: the first call of ``sim.rollout`` (compile + run; ``compile_s`` = first call minus
the median run) and the median run of validation trajectories, as physics steps/s (batch x control steps
x substeps per second of wall time). Classic MuJoCo: ``mujoco.mj_step`` on the same model and a pressed,
pivoting state (one thread, ``nstep`` inside C), and the classic per-step rollout with prescribed gripper
(``sim.rollout_mujoco``, Python loop). Batches 1 / 64 on a CPU backend, 1 / 1,024 / 8,192 on a GPU.

Closed-loop episodes (``validate.closed_loop_report``: regrasp goals, the estimator-controller in the loop,
MJX as the domain-randomised plant, tactile frames rendered at every step): the first call (compile + run)
and a second run of the same batch, as episodes/s and control steps/s. Batches 1 / 8 on a CPU, 1 / 256 on
a GPU, 10 control steps each.

    python benchmarks/mjx.py            # pin, 25 control steps (500 physics steps) per rollout
    python benchmarks/mjx.py --quick    # 10 control steps, fewer repeats; closed loop: 5 steps, batch 1
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, median_time, write_result  # noqa: E402

from texterity_jax.apps.validate import closed_loop_report  # noqa: E402
from texterity_jax.objects import ObjectModel  # noqa: E402
from texterity_jax.perception.prepare import prepare  # noqa: E402
from texterity_jax.sensing import SensorModel  # noqa: E402
from texterity_jax.sim.rollout import rollout, rollout_mujoco, validation_trajectories  # noqa: E402
from texterity_jax.sim.scene import build_scene, qpos_from_poses  # noqa: E402


def start_poses(batch: int, key: jax.Array) -> jax.Array:
    """``(B, 3)`` relative poses: the object crosses the pad at 20-80 deg, alternating sides."""
    k1, k2 = jax.random.split(key)
    angle = jax.random.uniform(k1, (batch,), minval=np.deg2rad(20), maxval=np.deg2rad(80))
    angle = angle * jnp.where(jnp.arange(batch) % 2 == 0, 1.0, -1.0)
    xy = jax.random.uniform(k2, (batch, 2), minval=jnp.array([-0.004, -0.008]), maxval=jnp.array([0.004, -0.002]))
    return jnp.concatenate([xy, angle[:, None]], axis=1)


def bench_mjx(scene, obj, batch: int, steps: int, repeats: int, key: jax.Array) -> dict:
    """Compile time and steady-state physics steps/s of one batched rollout call."""
    k_start, k_traj = jax.random.split(key)
    X0 = start_poses(batch, k_start)
    gripper = validation_trajectories(obj, X0, steps, k_traj, scene.params.floor)
    if batch == 1:  # the unbatched entry point, as a single user call would use it
        X0, gripper = X0[0], gripper[0]
    t0 = time.perf_counter()
    result = jax.block_until_ready(rollout(scene, gripper, X0))
    first = time.perf_counter() - t0
    if not all(np.all(np.isfinite(np.asarray(a, np.float64))) for a in result):
        raise RuntimeError(f"batch {batch}: the rollout produced non-finite values")
    run = median_time(lambda: rollout(scene, gripper, X0), repeats=repeats, warmup=0)
    physics_steps = batch * steps * scene.params.substeps
    return {
        "batch": batch,
        "control_steps": steps,
        "first_call_s": first,
        "compile_s": max(first - run, 0.0),
        "run_s": run,
        "steps_per_s": physics_steps / run,
        "in_contact": float(np.asarray(result.in_contact).mean()),
    }


def bench_closed_loop(scene, prep, batch: int, steps: int, key: jax.Array) -> dict:
    """Closed-loop episodes, ``batch`` at once: the first call (compile + run) and a second run."""
    first, _, _ = closed_loop_report(scene, prep, batch, steps, key, batch_size=batch)
    second, sim, _ = closed_loop_report(scene, prep, batch, steps, key, batch_size=batch)
    if not np.all(np.isfinite(np.asarray(sim.estimate))):
        raise RuntimeError(f"closed loop, batch {batch}: non-finite estimates")
    run = second["seconds"]
    return {
        "batch": batch,
        "control_steps": steps,
        "first_call_s": first["seconds"],
        "compile_s": max(first["seconds"] - run, 0.0),
        "run_s": run,
        "episodes_per_s": batch / run,
        "control_steps_per_s": batch * steps / run,
    }


def bench_classic(scene, obj, steps: int, nstep: int, key: jax.Array) -> dict:
    """Classic MuJoCo on the same model: raw ``mj_step`` from the pressed state halfway through a pivot
    (gripper held still), and the whole prescribed rollout."""
    X0 = start_poses(1, key)
    gripper = np.asarray(validation_trajectories(obj, X0, steps, key, scene.params.floor)[0], np.float64)
    rollout_mujoco(scene, gripper, np.asarray(X0[0]))  # compiles the jitted pose bookkeeping
    t0 = time.perf_counter()
    ref = rollout_mujoco(scene, gripper, np.asarray(X0[0]))
    rollout_time = time.perf_counter() - t0
    m = scene.mj_model
    d = mujoco.MjData(m)
    mid = steps // 2
    d.qpos[:] = np.asarray(qpos_from_poses(jnp.asarray(ref.gripper[mid]), jnp.asarray(ref.relative[mid])))
    mujoco.mj_step(m, d, nstep=100)  # the gripper at rest, the object settles on the pressed contact
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, nstep=nstep)
        times.append(time.perf_counter() - t0)
    return {
        "steps_per_s": nstep / float(np.median(times)),
        "rollout_steps_per_s": steps * scene.params.substeps / rollout_time,
        "ncon": int(d.ncon),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 control steps per rollout, fewer repeats")
    parser.add_argument("--object", default="pin", help="built-in object to simulate")
    parser.add_argument(
        "--batches", type=int, nargs="*", default=None, help="batch sizes (default 1 64 on a CPU, 1 1024 8192 on a GPU)"
    )
    parser.add_argument(
        "--closed-loop-batches",
        type=int,
        nargs="*",
        default=None,
        help="closed-loop batch sizes (default 1 8 on a CPU, 1 256 on a GPU; --quick: 1)",
    )
    args = parser.parse_args()
    gpu = jax.default_backend() == "gpu"
    batches = args.batches or ([1, 1024, 8192] if gpu else [1, 64])
    loop_batches = args.closed_loop_batches or ([1] if args.quick else [1, 256] if gpu else [1, 8])
    loop_steps = 5 if args.quick else 10
    steps = 10 if args.quick else 25
    repeats = 2 if args.quick else 5
    print(f"machine: {machine_info()}")
    obj = ObjectModel.builtin(args.object)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = build_scene(obj)
    key = jax.random.PRNGKey(0)
    classic = bench_classic(scene, obj, steps, 2000 if args.quick else 20000, key)
    print(
        f"classic mj_step: {classic['steps_per_s']:,.0f} steps/s; "
        f"classic rollout (Python loop): {classic['rollout_steps_per_s']:,.0f} steps/s"
    )
    rows = []
    print(f"\n{'batch':>6} {'compile s':>10} {'run s':>8} {'steps/s':>12} {'x classic':>10}")
    for batch in batches:
        row = bench_mjx(scene, obj, batch, steps, repeats, jax.random.fold_in(key, batch))
        row["ratio_to_classic"] = row["steps_per_s"] / classic["steps_per_s"]
        rows.append(row)
        print(
            f"{batch:>6} {row['compile_s']:10.1f} {row['run_s']:8.3f} {row['steps_per_s']:12,.0f} "
            f"{row['ratio_to_classic']:10.3f}",
            flush=True,
        )
    sensor = SensorModel.create()
    prep = prepare(obj, sensor, scene.params.floor, key=key)
    loops = []
    print(f"\nclosed loop, {loop_steps} control steps\n{'batch':>6} {'compile s':>10} {'run s':>8} {'episodes/s':>11}")
    for batch in loop_batches:
        row = bench_closed_loop(scene, prep, batch, loop_steps, jax.random.fold_in(key, 10_000 + batch))
        loops.append(row)
        print(f"{batch:>6} {row['compile_s']:10.1f} {row['run_s']:8.2f} {row['episodes_per_s']:11.3f}", flush=True)
    p = scene.params
    path = write_result(
        "mjx",
        {
            "quick": args.quick,
            "object": args.object,
            "scene": {
                "timestep": p.timestep,
                "substeps": p.substeps,
                "iterations": p.iterations,
                "ls_iterations": p.ls_iterations,
                "contacts": len(obj.hull),
            },
            "classic": classic,
            "mjx": rows,
            "closed_loop": loops,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
