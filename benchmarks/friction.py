"""Benchmark of the limit-surface friction model and its fit (:mod:`texterity_jax.friction`).

Measures, on the default JAX device: rollout throughput (one trajectory, and vmapped over many), the
time to fit ``V = (F_max/M_max, mu)`` to a batch of logs, parameter recovery from a prior off by 2x
(noise-free logs, and 1 mm / 1 deg noise on the logged object poses plus 1 mm on the contacts, with the
default exclusion of steps on a face and without it), whether
``mu`` is reported unidentified on stick-only logs, and the share of each contact mode over random
gripper motions (along rollouts, and single steps from fresh grasps). All logs come from
``friction.synthetic_data`` on the built-in objects' hulls; ``V_true = (150 1/m, 0.5)``.

Run from the repository root: ``python -m benchmarks.friction [--quick]`` (``--quick``: CI size, one
object, 1k trajectories, 20 logs x 50 steps). Prints a table and writes ``benchmarks/results/friction.json``.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks.common import machine_info, median_time, write_result
from texterity_jax import friction as fr
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel

TRUTH = fr.FrictionParams(150.0, 0.5)
PRIOR = fr.FrictionParams(2 * TRUTH.ratio, TRUTH.mu / 2)
NOISE = {"noise_trn": 1e-3, "noise_rot": float(np.deg2rad(1.0))}


def mode_shares(modes: np.ndarray, switched: np.ndarray) -> dict:
    """Share of each ``Mode`` (and of contact switches) among the given steps."""
    counts = np.bincount(modes.ravel(), minlength=len(fr.Mode) - 1)
    shares = {fr.Mode(i).name.lower(): float(c) / modes.size for i, c in enumerate(counts)}
    return {**shares, "switched": float(switched.mean()), "steps": int(modes.size)}


def throughput(hull, n_traj: int, n_steps: int) -> dict:
    """Rollout steps per second, single trajectory and vmapped over ``n_traj``; mode statistics."""
    data, roll = fr.synthetic_data(0, TRUTH, hull, n_traj, n_steps)
    grip, o0, c0 = data.gripper, roll.object[:, 0], roll.contact[:, 0]
    batch = jax.jit(jax.vmap(fr.rollout, in_axes=(0, 0, 0, None, None, None)))
    t0 = time.perf_counter()
    jax.block_until_ready(fr.rollout(grip[0], o0[0], c0[0], TRUTH, data.hull, data.floor))
    compile_single = time.perf_counter() - t0
    single = median_time(lambda: fr.rollout(grip[0], o0[0], c0[0], TRUTH, data.hull, data.floor))
    batched = median_time(lambda: batch(grip, o0, c0, TRUTH, data.hull, data.floor), repeats=5, warmup=1)
    _, fresh = fr.synthetic_data(1, TRUTH, hull, n_traj, 2)  # one step from each of n_traj fresh grasps
    steps = n_steps - 1
    return {
        "trajectories": n_traj,
        "steps_per_trajectory": steps,
        "single_s": single,
        "single_steps_per_s": steps / single,
        "single_compile_s": compile_single,
        "batch_s": batched,
        "batch_steps_per_s": n_traj * steps / batched,
        "modes_along_rollouts": mode_shares(np.asarray(roll.mode[:, 1:]), np.asarray(roll.switched[:, 1:])),
        "modes_single_steps": mode_shares(np.asarray(fresh.mode[:, 1:]), np.asarray(fresh.switched[:, 1:])),
    }


def summary(fit: fr.FitResult) -> dict:
    return {
        "steps": int(fit.steps),
        "ratio": float(fit.params.ratio),
        "mu": float(fit.params.mu),
        "ratio_rel_err": float(fit.params.ratio) / TRUTH.ratio - 1,
        "mu_rel_err": float(fit.params.mu) / TRUTH.mu - 1,
        "ratio_rel_std": float(fit.std.ratio / fit.params.ratio),
        "mu_rel_std": float(fit.std.mu / fit.params.mu),
        "identified": [bool(fit.identified.ratio), bool(fit.identified.mu)],
        "status": fr.FitStatus(int(fit.status)).name,
        "iterations": int(fit.iterations),
    }


def fitting(name: str, hull, n_logs: int, n_steps: int) -> dict:
    """Fit time and recovery on one object's logs."""
    data, roll = fr.synthetic_data(2, TRUTH, hull, n_logs, n_steps)
    t0 = time.perf_counter()
    clean = jax.block_until_ready(fr.fit_friction(data, PRIOR))
    first = time.perf_counter() - t0
    warm = median_time(lambda: fr.fit_friction(data, PRIOR), repeats=3, warmup=0)
    noisy_data, _ = fr.synthetic_data(3, TRUTH, hull, n_logs, n_steps, **NOISE)
    noisy = fr.fit_friction(noisy_data, PRIOR, noise=0.06)
    noisy_faces = fr.fit_friction(noisy_data, PRIOR, noise=0.06, face_tol=None)  # face steps counted too
    stick = np.asarray(roll.mode[:, 1:]) == fr.Mode.STICK  # keep entries whose steps on both sides stick
    valid = np.ones(stick.shape[0:1] + (n_steps,), bool)
    valid[:, :-1] &= stick
    valid[:, 1:] &= stick
    stick_only = fr.fit_friction(
        fr.FrictionData.from_arrays(data.gripper, data.object, data.contact, data.hull, data.floor, valid), PRIOR
    )
    return {
        "object": name,
        "logs": n_logs,
        "steps_per_log": n_steps - 1,
        "fit_first_call_s": first,
        "fit_s": warm,
        "clean": summary(clean),
        "noisy": summary(noisy),
        "noisy_with_face_steps": summary(noisy_faces),
        "stick_only": summary(stick_only),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI size: one object, small batches")
    args = parser.parse_args()
    n_traj, n_logs, n_steps = (1000, 20, 50) if args.quick else (10_000, 100, 100)
    objects = ("usb",) if args.quick else BUILTIN_OBJECTS
    hulls = {name: ObjectModel.builtin(name).hull for name in objects}

    info = machine_info()
    print(f"friction benchmark on {info['backend']} ({info['device']}), jax {info['jax']}")
    speed = throughput(hulls["usb"], n_traj, 100)
    print(f"rollout, T = {speed['steps_per_trajectory']} steps (usb)")
    print(
        f"  single trajectory  {speed['single_s'] * 1e3:9.2f} ms  {speed['single_steps_per_s']:12,.0f} steps/s"
        f"   (first call {speed['single_compile_s']:.1f} s)"
    )
    print(f"  vmap x {n_traj:<6}      {speed['batch_s'] * 1e3:9.1f} ms  {speed['batch_steps_per_s']:12,.0f} steps/s")
    print("mode shares           stick  slide+  slide-  separate  inconsistent  switched")
    for label in ("modes_along_rollouts", "modes_single_steps"):
        m = speed[label]
        print(
            f"  {label[6:]:18}  {m['stick']:5.1%}  {m['slide_pos']:6.1%}  {m['slide_neg']:6.1%}  "
            f"{m['separate']:8.1%}  {m['inconsistent']:12.1%}  {m['switched']:8.1%}"
        )

    fits = [fitting(name, hull, n_logs, n_steps) for name, hull in hulls.items()]
    print(f"fit from a prior off by 2x, {n_logs} logs x {n_steps - 1} steps; errors and std relative to the truth")
    print(
        "  object     first s warm s | clean: ratio     mu | noisy: ratio     mu  (std)         | noisy, face"
        " steps in | stick-only mu identified"
    )
    for f in fits:
        c, n, a, s = f["clean"], f["noisy"], f["noisy_with_face_steps"], f["stick_only"]
        print(
            f"  {f['object']:10} {f['fit_first_call_s']:6.1f} {f['fit_s']:6.2f} |   {c['ratio_rel_err']:+7.2%} "
            f"{c['mu_rel_err']:+7.2%} |   {n['ratio_rel_err']:+7.2%} {n['mu_rel_err']:+7.2%}  "
            f"({n['ratio_rel_std']:.1%}, {n['mu_rel_std']:.1%}) | {a['ratio_rel_err']:+7.2%} {a['mu_rel_err']:+7.2%} "
            f"| {s['identified'][1]!s:5} (std {s['mu_rel_std']:.0%}, {s['steps']} steps)"
        )

    path = write_result(
        "friction",
        {
            "quick": args.quick,
            "truth": {"ratio": TRUTH.ratio, "mu": TRUTH.mu},
            "prior": {"ratio": PRIOR.ratio, "mu": PRIOR.mu},
            "noise": NOISE,
            "rollout": speed,
            "fit": fits,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
