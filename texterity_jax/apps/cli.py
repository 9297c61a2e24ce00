"""The ``texterity`` command line.

texterity demo [--out DIR]
texterity tactile --object NAME|MESH --pose X Y THETA --out DIR
texterity simulate [--kinematic] --object NAME|MESH --episodes N --steps T --out DIR
texterity validate --object NAME|MESH --episodes N --out DIR [--steps T] [--closed-loop-steps T] [--devices N]
    [--hypotheses K] [--keep-contact]
texterity estimate LOG... [--stage discrete|continuous] [--backend native|pgmax] --out FILE.json [--devices N]
texterity fit-friction LOG... --out FILE.json [--prior-ratio R --prior-mu MU] [--noise SIGMA]
texterity control --object NAME|MESH --goal CATEGORY|INDEX --out DIR [--steps T] [--spread F] [--seed S]
texterity import FRAMES_DIR --poses POSES.csv --reference REF.png --sensor SENSOR.json --object NAME|MESH --out LOG.npz
texterity calibrate-sensor FRAME... --reference REF.png --shape ROWS COLS --pad-mm W H [--roi ROI.png] --out SENSOR.json

Every command also takes ``--cache-dir DIR`` / ``--no-cache`` (``texterity_jax.cache``: JAX's compilation cache
and the prepared per-object models, on by default in the user's cache folder) and, where it takes
``--object``, ``--scale S`` and ``--allow-open``. Bad input (a mesh, log or sensor the library refuses, a
flag out of range, an output path that cannot be written) ends the command with one line on stderr,
``texterity COMMAND: error: ...``, and exit status 1 (bad data) or 2 (usage, as argparse's own errors);
the output paths are checked before any computation. Warnings are one line each on stderr too; stdout holds
results only. A new subcommand gets all of this by registering its parser in :func:`build_parser` (with
:func:`add_object` and :func:`add_out` for those flags).
texterity tune LOG... --held-out LOG... --out FILE.json [--validation LOG...] [--steps N] [--learning-rate LR]
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from texterity_jax.errors import ArgumentError, InputError

__all__ = ["main", "build_parser", "add_object", "add_out", "resolve_object"]


def resolve_object(spec: str, scale: float | None = None, allow_open: bool = False):
    """A built-in name (case-insensitive) or a mesh path -> ``ObjectModel``; ``ArgumentError`` for a spec that
    is neither or a bad ``--scale``, ``MeshError`` for a mesh file the library refuses."""
    from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel

    if spec.lower() in BUILTIN_OBJECTS:
        return ObjectModel.builtin(spec)
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise ArgumentError(f"--scale: expected a positive number (1e-3 for a mesh in millimetres), got {scale}")
    if not (Path(spec).suffix or Path(spec).exists()):
        raise ArgumentError(f"--object {spec!r}: not a built-in object ({', '.join(BUILTIN_OBJECTS)}) nor a mesh file")
    return ObjectModel.from_mesh(spec, scale=1.0 if scale is None else scale, allow_open=allow_open)


def _object(args):
    """The ``ObjectModel`` of ``--object``, ``--scale`` and ``--allow-open``."""
    return resolve_object(args.object, args.scale, args.allow_open)


def _sensor(args):
    """The default ``SensorModel`` with the RGB pixel noise of ``--noise``."""
    from texterity_jax.sensing.sensor import SensorModel

    if not (np.isfinite(args.noise) and args.noise >= 0):
        raise ArgumentError(f"--noise: expected a pixel noise std >= 0, got {args.noise}")
    return SensorModel.create(noise_std=args.noise)


def _cmd_tactile(args) -> int:
    import jax

    from texterity_jax.outputs import write_json, write_png
    from texterity_jax.sensing.reconstruct import reconstruct_mask
    from texterity_jax.sensing.sensor import reference_image, render_depth, render_mask, render_rgb

    X = np.asarray(args.pose, dtype=np.float32)
    if not np.all(np.isfinite(X)):
        raise ArgumentError(f"--pose: expected three finite numbers X Y THETA (m, m, rad), got {args.pose}")
    obj, sensor = _object(args), _sensor(args)
    depth = np.asarray(render_depth(sensor, obj, X))
    mask = np.asarray(render_mask(sensor, obj, X))
    fine = render_depth(sensor, obj, X, fine=True)
    rgb = np.asarray(render_rgb(sensor, fine, jax.random.PRNGKey(args.seed)))
    ref = np.asarray(reference_image(sensor))
    recon = reconstruct_mask(rgb, ref, rgb_upsample=sensor.rgb_upsample)
    if not mask.any():
        warnings.warn(
            f"--pose {' '.join(f'{v:g}' for v in args.pose)}: the object's imprint misses the sensor pad (no contact); "
            "the frames show the bare pad",
            stacklevel=1,
        )
    union = np.logical_or(mask, recon).sum()
    iou = float(np.logical_and(mask, recon).sum() / union) if union else None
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
        "contact": bool(mask.any()),
        "mask_area_px": int(mask.sum()),
        "mask_area_mm2": float(mask.sum() * px_area * 1e6),
        "reconstructed_area_px": int(recon.sum()),
        "iou": iou,
    }
    write_json(out / "tactile.json", summary)
    print(
        f"{obj.name}: contact {summary['mask_area_px']} px ({summary['mask_area_mm2']:.1f} mm^2), "
        f"reconstruction IoU {'n/a (no contact)' if iou is None else f'{iou:.3f}'} -> {out}/"
    )
    return 0


def _object_ref(args) -> dict:
    """The logs' ``object`` entry of ``--object``, ``--scale`` and ``--allow-open``."""
    from texterity_jax.objects import BUILTIN_OBJECTS

    if args.object.lower() in BUILTIN_OBJECTS:
        return {"name": args.object.lower()}
    ref = {"mesh": str(Path(args.object).resolve()), "scale": 1.0 if args.scale is None else args.scale}
    return ref | ({"allow_open": True} if args.allow_open else {})


def _cmd_simulate(args) -> int:
    import jax
    from tqdm import tqdm

    from texterity_jax.geometry import Floor
    from texterity_jax.logs import save
    from texterity_jax.perception.grid import PoseGrid
    from texterity_jax.sim.kinematic import episode_log, kinematic_episode

    if not args.kinematic:
        return _simulate_mjx(args)
    if args.episodes < 1 or args.steps < 2:
        raise ArgumentError(f"--episodes must be >= 1 and --steps >= 2, got {args.episodes}, {args.steps}")
    obj = _object(args)
    sensor, floor = _sensor(args), Floor()
    starts = np.asarray(PoseGrid.build(obj, sensor).poses)
    out = Path(args.out)
    key = jax.random.PRNGKey(args.seed)
    for i in tqdm(range(args.episodes), desc=f"simulate {obj.name}", unit="episode"):
        k_ep, k_obs = jax.random.split(jax.random.fold_in(key, i))
        episode = kinematic_episode(obj, sensor, floor, k_ep, args.steps, starts)
        log = episode_log(episode, obj, sensor, floor, k_obs, object_ref=_object_ref(args))
        save(log, out / f"episode_{i:04d}.npz")
    print(f"wrote {args.episodes} logs of {args.steps} steps to {out}/")
    return 0


def _simulate_mjx(args) -> int:
    """``texterity simulate`` without ``--kinematic``: MJX validation episodes in one batched rollout."""
    import jax

    from texterity_jax.apps.validate import simulate_mjx

    if args.episodes < 1 or args.steps < 3:
        raise ArgumentError(f"--episodes must be >= 1 and --steps >= 3, got {args.episodes}, {args.steps}")
    obj, sensor = _object(args), _sensor(args)
    key = jax.random.PRNGKey(args.seed)
    ref = _object_ref(args)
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
        raise ArgumentError(f"--{exc}") from exc
    return args.devices


def _closed_loop_options(args):
    """``(hypotheses, keeping)`` of ``run_episodes`` from ``--hypotheses K`` and ``--keep-contact``."""
    from texterity_jax.control.contact import ContactKeeping
    from texterity_jax.control.hypotheses import MultiHypothesis

    if args.hypotheses < 1:
        raise ArgumentError(f"--hypotheses must be >= 1, got {args.hypotheses}")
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
        raise ArgumentError(
            f"--episodes must be >= 1, --steps >= 3, --closed-loop-steps >= 1, got {args.episodes}, "
            f"{args.steps}, {args.closed_loop_steps}"
        )
    obj = _object(args)
    hypotheses, keeping = _closed_loop_options(args)
    summary = validate(
        obj,
        Path(args.out),
        prior=_friction_prior(args, obj.name),
        episodes=args.episodes,
        steps=args.steps,
        closed_loop_steps=args.closed_loop_steps,
        key=jax.random.PRNGKey(args.seed),
        object_ref=_object_ref(args),
        devices=_devices(args),
        hypotheses=hypotheses,
        keeping=keeping,
    )
    print_summary(summary)
    print(f"wrote {args.out}/summary.json")
    return 0


def _cmd_estimate(args) -> int:
    from texterity_jax.apps.estimate_logs import estimate_files

    if args.friction is not None and args.stage != "continuous":
        raise ArgumentError("--friction: the friction prior is used by --stage continuous only")
    estimate_files(
        args.logs,
        stage=args.stage,
        backend=args.backend,
        out=Path(args.out),
        devices=_devices(args),
        friction=args.friction,
    )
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
            raise ArgumentError(f"{flag} must be a positive number, got {value}")
    options = {} if args.noise is None else {"noise": args.noise}
    fit_files(args.logs, prior, out=Path(args.out), **options)
    return 0


def _cmd_control(args) -> int:
    from texterity_jax.apps.control_run import run_control

    hypotheses, keeping = _closed_loop_options(args)
    obj = _object(args)
    prior = _friction_prior(args, obj.name)
    run_control(
        obj,
        args.goal,
        Path(args.out),
        args.steps,
        args.seed,
        args.spread,
        prior=prior,
        hypotheses=hypotheses,
        keeping=keeping,
    )
    return 0


def _cmd_demo(args) -> int:
    from texterity_jax.apps.demo import run_demo

    t0 = time.perf_counter()
    run_demo(Path(args.out), seed=args.seed)
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; outputs in {args.out}/")
    return 0


def _cmd_tune(args) -> int:
    from texterity_jax.apps.tune import tune_files

    report = tune_files(args.logs, args.held_out, args.out, args.steps, args.learning_rate, args.validation)
    print(
        f"held-out normalized error: {report.held_out_before:.4f} hand-set, {report.held_out_after:.4f} tuned "
        f"(step {report.chosen_step})"
    )
    return 0


def _cmd_import(args) -> int:
    from texterity_jax.apps.import_log import import_log

    _object(args)
    log = import_log(args.frames, args.poses, args.reference, args.sensor, _object_ref(args), args.out, args.floor)
    print(f"wrote {args.out}: {log.num_steps} steps, contact in {int(log.masks.any(axis=(1, 2)).sum())} frames")
    return 0


def _cmd_calibrate_sensor(args) -> int:
    from texterity_jax.apps.import_log import read_frames
    from texterity_jax.sensing.calibrate import calibrate_sensor

    roi = None
    if args.roi is not None:
        roi = read_frames(args.roi)[0]
        roi = (roi if roi.ndim == 2 else roi.mean(axis=-1)) > 127
    if min(args.shape) < 1 or min(args.pad_mm) <= 0:
        raise ArgumentError(f"--shape must be >= 1 and --pad-mm > 0, got {args.shape}, {args.pad_mm}")
    frames = np.concatenate([read_frames(f) for f in args.frames])
    reference = read_frames(args.reference)[0]
    description = calibrate_sensor(reference, frames, tuple(args.shape), tuple(args.pad_mm), roi)
    description.save(args.out)
    print(
        f"markers {description.marker_diameter:.3f} mm at {description.marker_pitch:.3f} mm pitch, noise floor"
        f" {description.min_change:.4f} -> {args.out}"
    )
    return 0


DEVICES_HELP = "split the batch over the first N local devices (default: all of them)"
FRICTION_HELP = "the estimator's friction prior from a texterity fit-friction JSON (default: the library's prior)"


def _friction_prior(args, object_name: str):
    """``--friction FILE.json`` -> that object's fitted parameters (``apps.fit_logs.load_fitted``), else the
    library's ``friction.PRIOR``."""
    from texterity_jax.apps.fit_logs import load_fitted
    from texterity_jax.friction.model import PRIOR

    return PRIOR if args.friction is None else load_fitted(args.friction, object_name)


def add_object(p: argparse.ArgumentParser) -> None:
    """``--object NAME|MESH``, ``--scale S`` and ``--allow-open`` (read by :func:`resolve_object`)."""
    p.add_argument("--object", required=True, help="built-in object name or mesh file")
    p.add_argument("--scale", type=float, default=None, help="mesh scale to metres (1e-3 for mm files)")
    p.add_argument(
        "--allow-open", action="store_true", help="accept an open (non-watertight) mesh: its contact face is used"
    )


def add_out(p: argparse.ArgumentParser, kind: str, help: str, default: str | None = None) -> None:
    """``--out``, a ``kind`` (``"file"`` or ``"folder"``) that :func:`main` checks before the command runs
    (``outputs.check_output``); required unless it has a ``default``."""
    p.add_argument("--out", required=default is None, default=default, help=help)
    p.set_defaults(out_kind=kind)


def _add_cache_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cache-dir",
        default=None,
        metavar="DIR",
        help="cache folder: compiled code and prepared object models (default: $TEXTERITY_CACHE_DIR, else "
        "$XDG_CACHE_HOME/texterity_jax, else ~/.cache/texterity_jax)",
    )
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")


def build_parser() -> argparse.ArgumentParser:
    """The ``texterity`` argument parser, one subparser per command."""
    parser = argparse.ArgumentParser(prog="texterity", description="Tactile extrinsic dexterity in JAX")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the built-in demo on the Allen key")
    add_out(p, "folder", "output folder (default: texterity_demo)", default="texterity_demo")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("tactile", help="render the tactile observation of one relative pose")
    add_object(p)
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
    add_out(p, "folder", "output folder")
    p.set_defaults(func=_cmd_tactile)

    p = sub.add_parser("simulate", help="write synthetic episodes in the log format (MuJoCo MJX by default)")
    p.add_argument("--kinematic", action="store_true", help="kinematic sliding (no physics) instead of MJX")
    add_object(p)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--noise", type=float, default=0.01, help="RGB pixel noise std (default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    add_out(p, "folder", "output folder")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("validate", help="MJX episodes -> full pipeline errors, closed-loop goal and insertion success")
    add_object(p)
    p.add_argument("--episodes", type=int, default=4, help="open-loop and closed-loop episodes each (default 4)")
    p.add_argument("--steps", type=int, default=60, help="control steps per open-loop episode (default 60)")
    p.add_argument("--closed-loop-steps", type=int, default=80, help="steps per closed-loop episode (default 80)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--devices", type=int, default=None, help=DEVICES_HELP)
    p.add_argument("--friction", default=None, metavar="FILE.json", help=FRICTION_HELP)
    _add_closed_loop_options(p)
    add_out(p, "folder", "output folder")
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
    p.add_argument("--friction", default=None, metavar="FILE.json", help=FRICTION_HELP + "; --stage continuous")
    add_out(p, "file", "output JSON file")
    p.set_defaults(func=_cmd_estimate)

    p = sub.add_parser("fit-friction", help="fit the friction parameters (F_max/M_max, mu) to log files")
    p.add_argument("logs", nargs="+", help="log files (.npz) with object_poses and contacts; one fit per object+floor")
    p.add_argument("--prior-ratio", type=float, default=None, help="prior F_max/M_max in 1/m (default 100)")
    p.add_argument("--prior-mu", type=float, default=None, help="prior floor friction coefficient (default 0.5)")
    p.add_argument("--noise", type=float, default=None, help="std of one scaled pose residual (default 0.02)")
    add_out(p, "file", "output JSON file")
    p.set_defaults(func=_cmd_fit_friction)

    p = sub.add_parser("control", help="closed-loop estimation and control on the friction-model plant")
    add_object(p)
    p.add_argument("--goal", required=True, help="goal category (e.g. relative_orientation) or index into goals.GOALS")
    p.add_argument("--steps", type=int, default=80, help="closed-loop steps (default 80)")
    p.add_argument("--spread", type=float, default=0.3, help="plant parameters off the prior by up to this fraction")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--friction", default=None, metavar="FILE.json", help=FRICTION_HELP)
    _add_closed_loop_options(p)
    add_out(p, "folder", "output folder")
    p.set_defaults(func=_cmd_control)

    p = sub.add_parser("tune", help="fit the estimator's noise levels, friction prior and single-shot temperature")
    p.add_argument("logs", nargs="+", help="training log files (.npz) with object poses, one object")
    p.add_argument("--held-out", nargs="+", required=True, help="held-out log files the tuned values are judged on")
    p.add_argument("--validation", nargs="+", help="log files that choose the step kept (hand-set included)")
    p.add_argument("--steps", type=int, default=20, help="Adam steps (default 20)")
    p.add_argument("--learning-rate", type=float, default=0.05, help="Adam step size in log space (default 0.05)")
    add_out(p, "file", "output JSON file")
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("import", help="a recorded experiment (frames, poses CSV, reference, sensor) -> a log")
    p.add_argument("frames", metavar="FRAMES_DIR", help="folder of PNG / JPG frames (name order) or a video file")
    p.add_argument("--poses", required=True, help="CSV with header t_s|t_ms, x_m|x_mm, y_m|y_mm, theta_rad|theta_deg")
    p.add_argument("--reference", required=True, help="the no-contact reference frame (image)")
    p.add_argument("--sensor", required=True, help="sensor description SENSOR.json (texterity calibrate-sensor)")
    add_object(p)
    p.add_argument(
        "--floor",
        nargs=2,
        type=float,
        default=(0.0, float(np.pi / 2)),
        metavar=("HEIGHT", "ANGLE"),
        help="floor height (m) and normal angle (rad) in W (default 0 and pi/2: horizontal, at y = 0)",
    )
    add_out(p, "file", "output log file (.npz)")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("calibrate-sensor", help="marker size and pitch, noise floor -> SENSOR.json")
    p.add_argument("frames", nargs="+", metavar="FRAME", help="contact-free frames: image files, folders or videos")
    p.add_argument("--reference", required=True, help="the no-contact reference frame (image)")
    p.add_argument("--shape", nargs=2, type=int, required=True, metavar=("ROWS", "COLS"), help="contact mask size")
    p.add_argument("--pad-mm", nargs=2, type=float, required=True, metavar=("W", "H"), help="area the frames cover")
    p.add_argument("--roi", default=None, help="optional image of the pixels that see gel (white)")
    add_out(p, "file", "output SENSOR.json")
    p.set_defaults(func=_cmd_calibrate_sensor)

    for p in {id(p): p for p in sub.choices.values()}.values():  # once per parser, aliases included
        _add_cache_flags(p)
    return parser


@contextlib.contextmanager
def _one_line_warnings(prog: str):
    """Python warnings as one line on stderr, ``<prog>: warning: <message>``, within the block."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {' '.join(str(message).splitlines())}", file=sys.stderr)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def main(argv: list[str] | None = None) -> int:
    """The ``texterity`` command: parse ``argv`` (default ``sys.argv[1:]``), check ``--out`` (:func:`add_out`),
    run the subcommand with the disk cache on (``cache.enabled``) and return its exit code: 0, or 1 for bad
    data and 2 for a bad argument (``errors.InputError`` / ``errors.ArgumentError``, shown as one line on
    stderr). Any other exception is a bug and propagates with its traceback."""
    args = build_parser().parse_args(argv)
    prog = f"texterity {args.command}"
    try:
        with _one_line_warnings(prog):
            if getattr(args, "out_kind", None):
                from texterity_jax.outputs import check_output

                check_output(args.out, args.out_kind)
            from texterity_jax import cache

            with cache.enabled(None if args.no_cache else args.cache_dir or cache.default_dir()):
                return args.func(args)
    except InputError as exc:
        print(f"{prog}: error: {' '.join(str(exc).splitlines())}", file=sys.stderr)
        return 2 if isinstance(exc, ArgumentError) else 1


if __name__ == "__main__":
    sys.exit(main())
