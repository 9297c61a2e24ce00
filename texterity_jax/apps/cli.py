"""The ``texterity`` command line.

texterity demo [--out DIR]
texterity tactile --object NAME|MESH --pose X Y THETA --out DIR
texterity simulate [--kinematic] --object NAME|MESH --episodes N --steps T --out DIR
texterity validate --object NAME|MESH --episodes N --out DIR [--steps T] [--closed-loop-steps T] [--devices N]
    [--hypotheses K] [--keep-contact]
texterity estimate LOG... [--stage discrete|continuous] [--backend native|pgmax] --out FILE.json [--devices N]
texterity fit-friction LOG... --out FILE.json [--prior-ratio R --prior-mu MU] [--noise SIGMA]
texterity control --object NAME|MESH --goal CATEGORY|INDEX --out DIR [--steps T] [--spread F] [--seed S]
    [--hypotheses K] [--keep-contact]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "resolve_object"]


def resolve_object(spec: str, scale: float | None = None):
    """A built-in name (case-insensitive) or a mesh path -> ``ObjectModel``; a clear error otherwise."""
    from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel

    if spec.lower() in BUILTIN_OBJECTS:
        return ObjectModel.builtin(spec)
    if Path(spec).suffix and Path(spec).exists():
        return ObjectModel.from_mesh(spec, scale=1.0 if scale is None else scale)
    raise SystemExit(
        f"--object {spec!r}: not a built-in object ({', '.join(BUILTIN_OBJECTS)}) and not an existing mesh file"
    )


def _cmd_tactile(args) -> int:
    import jax

    from texterity_jax.outputs import write_json, write_png
    from texterity_jax.sensing.reconstruct import reconstruct_mask
    from texterity_jax.sensing.sensor import SensorModel, reference_image, render_depth, render_mask, render_rgb

    obj = resolve_object(args.object, args.scale)
    sensor = SensorModel.create(noise_std=args.noise)
    X = np.asarray(args.pose, dtype=np.float32)
    if not np.all(np.isfinite(X)):
        raise SystemExit(f"--pose: expected three finite numbers X Y THETA (m, m, rad), got {args.pose}")
    depth = np.asarray(render_depth(sensor, obj, X))
    mask = np.asarray(render_mask(sensor, obj, X))
    fine = render_depth(sensor, obj, X, fine=True)
    rgb = np.asarray(render_rgb(sensor, fine, jax.random.PRNGKey(args.seed)))
    ref = np.asarray(reference_image(sensor))
    recon = reconstruct_mask(rgb, ref, rgb_upsample=sensor.rgb_upsample)
    union = np.logical_or(mask, recon).sum()
    iou = float(np.logical_and(mask, recon).sum() / union) if union else 1.0
    out = Path(args.out)
    write_png(out / "mask.png", mask)
    write_png(out / "depth.png", depth / max(float(depth.max()), 1e-12))
    write_png(out / "rgb.png", rgb)
    write_png(out / "reference.png", ref)
    write_png(out / "reconstructed_mask.png", recon)
    px_area = float(sensor.pad_width * sensor.pad_height) / mask.size
    summary = {
        "object": obj.name,
        "pose": X.tolist(),
        "mask_area_px": int(mask.sum()),
        "mask_area_mm2": float(mask.sum() * px_area * 1e6),
        "reconstructed_area_px": int(recon.sum()),
        "iou": iou,
    }
    write_json(out / "tactile.json", summary)
    print(
        f"{obj.name}: contact {summary['mask_area_px']} px ({summary['mask_area_mm2']:.1f} mm^2), "
        f"reconstruction IoU {iou:.3f} -> {out}/"
    )
    return 0


def _object_ref(spec: str, scale: float | None) -> dict:
    from texterity_jax.objects import BUILTIN_OBJECTS

    if spec.lower() in BUILTIN_OBJECTS:
        return {"name": spec.lower()}
    return {"mesh": str(Path(spec).resolve()), "scale": 1.0 if scale is None else scale}


def _cmd_simulate(args) -> int:
    import jax
    from tqdm import tqdm

    from texterity_jax.geometry import Floor
    from texterity_jax.logs import save
    from texterity_jax.perception.grid import PoseGrid
    from texterity_jax.sensing.sensor import SensorModel
    from texterity_jax.sim.kinematic import episode_log, kinematic_episode

    if not args.kinematic:
        return _simulate_mjx(args)
    if args.episodes < 1 or args.steps < 2:
        raise SystemExit(f"simulate: --episodes must be >= 1 and --steps >= 2, got {args.episodes}, {args.steps}")
    obj = resolve_object(args.object, args.scale)
    sensor, floor = SensorModel.create(noise_std=args.noise), Floor()
    starts = np.asarray(PoseGrid.build(obj, sensor).poses)
    out = Path(args.out)
    key = jax.random.PRNGKey(args.seed)
    for i in tqdm(range(args.episodes), desc=f"simulate {obj.name}", unit="episode"):
        k_ep, k_obs = jax.random.split(jax.random.fold_in(key, i))
        episode = kinematic_episode(obj, sensor, floor, k_ep, args.steps, starts)
        log = episode_log(episode, obj, sensor, floor, k_obs, object_ref=_object_ref(args.object, args.scale))
        save(log, out / f"episode_{i:04d}.npz")
    print(f"wrote {args.episodes} logs of {args.steps} steps to {out}/")
    return 0


def _simulate_mjx(args) -> int:
    """``texterity simulate`` without ``--kinematic``: MJX validation episodes in one batched rollout."""
    import jax

    from texterity_jax.apps.validate import simulate_mjx
    from texterity_jax.sensing.sensor import SensorModel

    if args.episodes < 1 or args.steps < 3:
        raise SystemExit(f"simulate: --episodes must be >= 1 and --steps >= 3, got {args.episodes}, {args.steps}")
    obj = resolve_object(args.object, args.scale)
    sensor = SensorModel.create(noise_std=args.noise)
    key = jax.random.PRNGKey(args.seed)
    ref = _object_ref(args.object, args.scale)
    simulate_mjx(obj, sensor, args.episodes, args.steps, key, object_ref=ref, out=Path(args.out))
    print(f"wrote {args.episodes} MJX logs of {args.steps} steps to {args.out}/")
    return 0


def _devices(args):
    """``--devices N`` checked against the local devices (``sharding.resolve_devices``); ``None``: all."""
    from texterity_jax.sharding import resolve_devices

    if args.devices is None:
        return None
    try:
        resolve_devices(args.devices)
    except ValueError as exc:
        raise SystemExit(f"{args.command}: --{exc}") from exc
    return args.devices


def _closed_loop_options(args):
    """``(hypotheses, keeping)`` of ``run_episodes`` from ``--hypotheses K`` and ``--keep-contact``."""
    from texterity_jax.control.contact import ContactKeeping
    from texterity_jax.control.hypotheses import MultiHypothesis

    if args.hypotheses < 1:
        raise SystemExit(f"{args.command}: --hypotheses must be >= 1, got {args.hypotheses}")
    hypotheses = MultiHypothesis(count=args.hypotheses) if args.hypotheses > 1 else None
    return hypotheses, ContactKeeping() if args.keep_contact else None


def _add_closed_loop_options(p) -> None:
    p.add_argument(
        "--hypotheses", type=int, default=1, help="closed-loop pose hypotheses tracked at once (default 1; 2: twins)"
    )
    p.add_argument("--keep-contact", action="store_true", help="press back onto the floor where the contact opened")


def _cmd_validate(args) -> int:
    import jax

    from texterity_jax.apps.validate import print_summary, validate

    if args.episodes < 1 or args.steps < 3 or args.closed_loop_steps < 1:
        raise SystemExit(
            f"validate: --episodes must be >= 1, --steps >= 3, --closed-loop-steps >= 1, got {args.episodes}, "
            f"{args.steps}, {args.closed_loop_steps}"
        )
    hypotheses, keeping = _closed_loop_options(args)
    summary = validate(
        resolve_object(args.object, args.scale),
        Path(args.out),
        episodes=args.episodes,
        steps=args.steps,
        closed_loop_steps=args.closed_loop_steps,
        key=jax.random.PRNGKey(args.seed),
        object_ref=_object_ref(args.object, args.scale),
        devices=_devices(args),
        hypotheses=hypotheses,
        keeping=keeping,
    )
    print_summary(summary)
    print(f"wrote {args.out}/summary.json")
    return 0


def _cmd_estimate(args) -> int:
    from texterity_jax.apps.estimate_logs import estimate_files

    estimate_files(args.logs, stage=args.stage, backend=args.backend, out=Path(args.out), devices=_devices(args))
    return 0


def _cmd_fit_friction(args) -> int:
    from texterity_jax.apps.fit_logs import fit_files
    from texterity_jax.friction.model import PRIOR, FrictionParams

    prior = FrictionParams(
        ratio=PRIOR.ratio if args.prior_ratio is None else args.prior_ratio,
        mu=PRIOR.mu if args.prior_mu is None else args.prior_mu,
    )
    for flag, value in (("--prior-ratio", prior.ratio), ("--prior-mu", prior.mu), ("--noise", args.noise)):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise SystemExit(f"fit-friction: {flag} must be a positive number, got {value}")
    options = {} if args.noise is None else {"noise": args.noise}
    try:
        fit_files(args.logs, prior, out=Path(args.out), **options)
    except ValueError as exc:  # LogError included: a bad log or nothing to fit, named in the message
        raise SystemExit(f"fit-friction: {exc}") from exc
    return 0


def _cmd_control(args) -> int:
    from texterity_jax.apps.control_run import run_control

    hypotheses, keeping = _closed_loop_options(args)
    obj = resolve_object(args.object, args.scale)
    run_control(
        obj, args.goal, Path(args.out), args.steps, args.seed, args.spread, hypotheses=hypotheses, keeping=keeping
    )
    return 0


def _cmd_demo(args) -> int:
    from texterity_jax.apps.demo import run_demo

    t0 = time.perf_counter()
    run_demo(Path(args.out), seed=args.seed)
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; outputs in {args.out}/")
    return 0


DEVICES_HELP = "split the batch over the first N local devices (default: all of them)"


def build_parser() -> argparse.ArgumentParser:
    """The ``texterity`` argument parser, one subparser per command."""
    parser = argparse.ArgumentParser(prog="texterity", description="Tactile extrinsic dexterity in JAX")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the built-in demo on the Allen key")
    p.add_argument("--out", default="texterity_demo", help="output folder (default: texterity_demo)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("tactile", help="render the tactile observation of one relative pose")
    p.add_argument("--object", required=True, help="built-in object name or mesh file")
    p.add_argument("--scale", type=float, default=None, help="mesh scale to metres (1e-3 for mm files)")
    p.add_argument(
        "--pose",
        nargs=3,
        type=float,
        required=True,
        metavar=("X", "Y", "THETA"),
        help="relative pose of the object in the gripper frame (m, m, rad)",
    )
    p.add_argument("--noise", type=float, default=0.01, help="RGB pixel noise std (default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_tactile)

    p = sub.add_parser("simulate", help="write synthetic episodes in the log format (MuJoCo MJX by default)")
    p.add_argument("--kinematic", action="store_true", help="kinematic sliding (no physics) instead of MJX")
    p.add_argument("--object", required=True, help="built-in object name or mesh file")
    p.add_argument("--scale", type=float, default=None, help="mesh scale to metres (1e-3 for mm files)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--noise", type=float, default=0.01, help="RGB pixel noise std (default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("validate", help="MJX episodes -> full pipeline errors, closed-loop goal and insertion success")
    p.add_argument("--object", required=True, help="built-in object name or mesh file")
    p.add_argument("--scale", type=float, default=None, help="mesh scale to metres (1e-3 for mm files)")
    p.add_argument("--episodes", type=int, default=4, help="open-loop and closed-loop episodes each (default 4)")
    p.add_argument("--steps", type=int, default=60, help="control steps per open-loop episode (default 60)")
    p.add_argument("--closed-loop-steps", type=int, default=80, help="steps per closed-loop episode (default 80)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--devices", type=int, default=None, help=DEVICES_HELP)
    _add_closed_loop_options(p)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("estimate", help="batched offline estimation on log files")
    p.add_argument("logs", nargs="+", help="log files (.npz)")
    p.add_argument(
        "--stage",
        choices=("discrete", "continuous"),
        default="discrete",
        help="discrete: masks -> single shot -> Viterbi; continuous: + the LM estimator (default discrete)",
    )
    p.add_argument("--backend", choices=("native", "pgmax"), default="native")
    p.add_argument("--devices", type=int, default=None, help=DEVICES_HELP)
    p.add_argument("--out", required=True, help="output JSON file")
    p.set_defaults(func=_cmd_estimate)

    p = sub.add_parser("fit-friction", help="fit the friction parameters (F_max/M_max, mu) to log files")
    p.add_argument("logs", nargs="+", help="log files (.npz) with object_poses and contacts; one fit per object+floor")
    p.add_argument("--prior-ratio", type=float, default=None, help="prior F_max/M_max in 1/m (default 100)")
    p.add_argument("--prior-mu", type=float, default=None, help="prior floor friction coefficient (default 0.5)")
    p.add_argument("--noise", type=float, default=None, help="std of one scaled pose residual (default 0.02)")
    p.add_argument("--out", required=True, help="output JSON file")
    p.set_defaults(func=_cmd_fit_friction)

    p = sub.add_parser("control", help="closed-loop estimation and control on the friction-model plant")
    p.add_argument("--object", required=True, help="built-in object name or mesh file")
    p.add_argument("--scale", type=float, default=None, help="mesh scale to metres (1e-3 for mm files)")
    p.add_argument("--goal", required=True, help="goal category (e.g. relative_orientation) or index into goals.GOALS")
    p.add_argument("--steps", type=int, default=80, help="closed-loop steps (default 80)")
    p.add_argument("--spread", type=float, default=0.3, help="plant parameters off the prior by up to this fraction")
    p.add_argument("--seed", type=int, default=0)
    _add_closed_loop_options(p)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_control)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``texterity`` command: parse ``argv`` (default ``sys.argv[1:]``), run the subcommand, return its
    exit code."""
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
