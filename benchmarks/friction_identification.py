"""Does the friction fit identify a physics plant it did not write? Per-log fits of MuJoCo logs.

For each built-in object, ``--logs`` episodes of the MuJoCo grasp scene (``sim.scene``: box limit surface
of joint friction, compliant floor), each with its own plant drawn as ``sim.tasks.Randomization`` draws it
(grasp limits x0.7-1.3 each, floor mu 0.5-1.0), run with classic MuJoCo (``sim.rollout.rollout_mujoco``,
float64; MJX runs the same model). Two motions per episode: the validation press-and-pivot
(``sim.rollout.validation_trajectories``), and its press followed by the excitation
``friction.excite`` designs from the state after the press. Each log is fitted on its own
(``fit_friction(per_log=True)``) with the ellipsoid and with the p-norm surface, from the library's prior.

Reported per object and motion: the share of logs whose fitted ratio ``F_max/M_max`` and ``mu`` are within
10 % of the log's plant, the share flagged identified, the median relative errors, and the held-out
one-step normalized error (the second half of each log's steps) of the prior and of the fitted
parameters. Also the speed of a batched per-log fit of ``--speed-logs`` synthetic logs x 100 steps,
compilation reported separately.

Run from the repository root: ``python -m benchmarks.friction_identification [--logs N] [--quick]``;
writes ``benchmarks/results/friction_identification.json`` (``--out`` to change; ``--speed-only`` times the
batched fit alone, for a GPU column: ``--speed-only --out friction_identification_gpu``).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from benchmarks.common import machine_info, median_time, write_result
from texterity_jax import friction as fr
from texterity_jax.apps.validate import MJX_ONE_STEP_NOISE as NOISE
from texterity_jax.friction.fit import lift_onto_floor
from texterity_jax.geometry import between
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sim.rollout import rollout_mujoco, validation_starts, validation_trajectories
from texterity_jax.sim.scene import SceneParams, build_scene
from texterity_jax.sim.tasks import Randomization


def episodes(obj: ObjectModel, n: int, steps: int, press: int, seed: int) -> list[dict]:
    """``n`` MuJoCo episodes of ``obj`` per motion, each with its own plant."""
    sensor = SensorModel.create()
    grid = np.asarray(PoseGrid.build(obj, sensor).poses)
    key = jax.random.PRNGKey(seed)
    starts = np.asarray(validation_starts(obj, sensor, key, n, grid))
    grips = np.asarray(validation_trajectories(obj, jnp.asarray(starts), steps, jax.random.fold_in(key, 1)))
    base = SceneParams()
    plants = Randomization().sample(jax.random.fold_in(key, 2), n, base)
    out = []
    for i in tqdm(range(n), desc=f"{obj.name} episodes", unit="ep"):
        params = SceneParams(F_max=float(plants.F_max[i]), M_max=float(plants.M_max[i]), mu=float(plants.floor_mu[i]))
        scene = build_scene(obj, params)
        validation = rollout_mujoco(scene, grips[i], starts[i])
        pre = rollout_mujoco(scene, grips[i][:press], starts[i])
        c0 = lift_onto_floor(jnp.asarray(pre.contact[-1]), scene.params.floor)
        ex = fr.excite(pre.gripper[-1], pre.object[-1], c0, fr.PRIOR, obj.hull, steps=steps - press, seed=i)
        excited = rollout_mujoco(scene, np.concatenate([grips[i][:press], np.asarray(ex.gripper[1:])]), starts[i])
        truth = {"ratio": params.F_max / params.M_max, "mu": params.mu}
        out.append({"truth": truth, "validation": validation, "excitation": excited})
    return out


def one_step_error(data: fr.FrictionData, params: fr.FrictionParams, counted: np.ndarray, half: float) -> np.ndarray:
    """``(B,)`` mean normalized one-step error ``|e_rot| + |e_trn| / half`` per log over ``counted`` steps."""
    floor = data.floor

    def err(g0, o0, c0, g1, o1, p):
        r = between(fr.step(g0, o0, lift_onto_floor(c0, floor), g1, p, data.hull, floor).o_next, o1)
        return jnp.abs(r[2]) + jnp.linalg.norm(r[:2]) / half

    per_step = jax.vmap(jax.vmap(err, (0, 0, 0, 0, 0, None)), (0, 0, 0, 0, 0, 0))
    e = np.asarray(
        per_step(
            data.gripper[:, :-1],
            data.object[:, :-1],
            data.contact[:, :-1],
            data.gripper[:, 1:],
            data.object[:, 1:],
            params,
        )
    )
    return np.array([e[b][counted[b]].mean() if counted[b].any() else np.nan for b in range(len(e))])


def evaluate(obj: ObjectModel, eps: list[dict], motion: str, press: int) -> dict:
    """Per-log fits (train: first half of the steps; held-out: second half) of one motion's logs."""
    logs = [e[motion] for e in eps]
    valid = np.stack([np.asarray(r.in_contact, bool) for r in logs])
    valid[:, : press - 1] = False
    T = valid.shape[1]
    train, test = valid.copy(), valid.copy()
    train[:, T // 2 :] = False
    test[:, : T // 2] = False
    stack = lambda name: np.stack([np.asarray(getattr(r, name), np.float64) for r in logs])  # noqa: E731
    grip, objp, cont = stack("gripper"), stack("object"), stack("contact")
    ratio = np.array([e["truth"]["ratio"] for e in eps])
    mu = np.array([e["truth"]["mu"] for e in eps])
    half = 0.5 * float(obj.l_obj)
    full = fr.FrictionData.from_arrays(grip, objp, cont, obj.hull, valid=valid)
    counted_test = test[:, :-1] & test[:, 1:]
    prior_err = one_step_error(full, jax.tree.map(lambda x: jnp.full(len(eps), x), fr.PRIOR), counted_test, half)
    result = {"logs": len(eps), "contact_share": float(valid[:, press:].mean())}
    for surface, prior in (("ellipsoid", fr.PRIOR), ("pnorm", fr.FrictionParams(fr.PRIOR.ratio, fr.PRIOR.mu, 4.0))):
        entry = {}
        for split, mask in (("all", valid), ("train", train)):
            data = fr.FrictionData.from_arrays(grip, objp, cont, obj.hull, valid=mask)
            fit = fr.fit_friction(data, prior, per_log=True, noise=NOISE)
            err_r = np.abs(np.asarray(fit.params.ratio) / ratio - 1)
            err_m = np.abs(np.asarray(fit.params.mu) / mu - 1)
            if split == "all":
                entry.update(
                    ratio_within_10pct=float((err_r < 0.1).mean()),
                    mu_within_10pct=float((err_m < 0.1).mean()),
                    ratio_identified=float(np.asarray(fit.identified.ratio).mean()),
                    mu_identified=float(np.asarray(fit.identified.mu).mean()),
                    ratio_median_rel_error=float(np.median(err_r)),
                    mu_median_rel_error=float(np.median(err_m)),
                )
                if prior.exponent is not None:
                    entry["exponent_median"] = float(np.median(np.asarray(fit.params.exponent)))
            else:
                fitted_err = one_step_error(full, fit.params, counted_test, half)
                entry.update(
                    heldout_one_step_prior=float(np.nanmean(prior_err)),
                    heldout_one_step_fitted=float(np.nanmean(fitted_err)),
                    heldout_reduction=float(1 - np.nanmean(fitted_err) / np.nanmean(prior_err)),
                )
        result[surface] = entry
    return result


def fit_speed(n_logs: int, steps: int) -> dict:
    """Batched per-log fit of ``n_logs`` synthetic logs of ``steps`` steps: compile and run times."""
    hull = ObjectModel.builtin("pin").hull
    data, _ = fr.synthetic_data(0, fr.FrictionParams(150.0, 0.5), hull, n_logs, steps)
    t0 = time.perf_counter()
    jax.block_until_ready(fr.fit_friction(data, fr.PRIOR, per_log=True, noise=1e-3))
    first = time.perf_counter() - t0
    run = median_time(lambda: fr.fit_friction(data, fr.PRIOR, per_log=True, noise=1e-3), repeats=3, warmup=0)
    return {"logs": n_logs, "steps": steps, "first_call_s": first, "compile_s": max(first - run, 0.0), "run_s": run}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=16, help="MuJoCo episodes per object")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--press", type=int, default=8, help="steps of the press before the excitation")
    ap.add_argument("--speed-logs", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="one object, 4 logs, 100 speed logs")
    ap.add_argument("--speed-only", action="store_true", help="only the batched fit's speed (e.g. on a GPU)")
    ap.add_argument("--out", default="friction_identification")
    args = ap.parse_args()
    objects = [] if args.speed_only else ["pin"] if args.quick else list(BUILTIN_OBJECTS)
    n = 4 if args.quick else args.logs
    rows = {}
    for name in objects:
        obj = ObjectModel.builtin(name)
        eps = episodes(obj, n, args.steps, args.press, seed=0)
        rows[name] = {motion: evaluate(obj, eps, motion, args.press) for motion in ("validation", "excitation")}
    speed = fit_speed(100 if args.quick else args.speed_logs, 100)
    payload = {"machine": machine_info(), "noise": NOISE, "steps": args.steps, "objects": rows, "fit_speed": speed}
    path = write_result(args.out, payload)
    print(f"{'object':10s} {'motion':11s} {'surface':9s} {'ratio<10%':>9s} {'mu<10%':>7s} {'held-out prior->fit':>20s}")
    for name, motions in rows.items():
        for motion, r in motions.items():
            for surface in ("ellipsoid", "pnorm"):
                e = r[surface]
                print(
                    f"{name:10s} {motion:11s} {surface:9s} {e['ratio_within_10pct']:9.2f} {e['mu_within_10pct']:7.2f} "
                    f"{e['heldout_one_step_prior']:9.2e}->{e['heldout_one_step_fitted']:9.2e}"
                )
    fit_line = f"per-log fit of {speed['logs']} x {speed['steps']}: {speed['run_s']:.2f} s"
    print(f"{fit_line} (+{speed['compile_s']:.1f} s compile)")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
