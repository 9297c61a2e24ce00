"""Contact-mask reconstruction on the artefact set and the simulated sensor: IoU, false contact, speed.

    python benchmarks/reconstruct.py [--quick] [--out benchmarks/results/reconstruct.json]

Per artefact class of ``texterity_jax.sensing.artefacts`` (default and ``fill_holes=False``): mean and min
IoU against the true mask, the largest mask area on contact-free frames (share of the pad), the largest
false blob (mask pixels outside the dilated truth); the simulated sensor's IoU (box and cylinder of the
tests) at noise 0.01 / 0.04 / 0.08; frames per second at 320 x 427, one frame per call and in batches of
16 (median of repeats after warm-up, on the host CPU: the reconstruction is NumPy + OpenCV).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS_DIR, machine_info, sample_times  # noqa: E402

from texterity_jax.outputs import write_json  # noqa: E402
from texterity_jax.sensing.artefacts import ARTEFACTS, artefact_set  # noqa: E402
from texterity_jax.sensing.reconstruct import reconstruct_mask  # noqa: E402


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.sum(a | b)
    return 1.0 if union == 0 else float(np.sum(a & b) / union)


def largest_false_blob(rec: np.ndarray, truth: np.ndarray) -> int:
    near = cv2.dilate(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    _, _, stats, _ = cv2.connectedComponentsWithStats((rec & ~near).astype(np.uint8), connectivity=8)
    return int(stats[1:, cv2.CC_STAT_AREA].max(initial=0))


def artefact_rows(num: int) -> dict:
    rows = {}
    for kind in tqdm(ARTEFACTS, desc="artefact classes"):
        s = artefact_set(kind, num, seed=100)
        for mode, kwargs in (("default", {}), ("no_fill", {"fill_holes": False})):
            rec = reconstruct_mask(s.frames, s.reference, s.description, **kwargs)
            scores = [iou(r, m) for r, m in zip(rec, s.masks, strict=True)]
            rows[f"{kind}/{mode}"] = {
                "frames": num,
                "frame_shape": list(s.frames.shape[1:3]),
                "mask_shape": list(s.masks.shape[1:]),
                "iou_mean": float(np.mean(scores)),
                "iou_min": float(np.min(scores)),
                "max_area_share": float(rec.mean(axis=(1, 2)).max()),
                "largest_false_blob_px": max(largest_false_blob(r, m) for r, m in zip(rec, s.masks, strict=True)),
            }
    return rows


def simulated_rows(num: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import jax
    import jax.numpy as jnp
    from sensing_helpers import box_object, cylinder_object

    from texterity_jax.sensing.sensor import SensorModel, reference_image, render_depth, render_mask, render_rgb

    ref = np.asarray(reference_image(SensorModel.create()))
    out = {}
    for noise in (0.01, 0.04, 0.08):
        sensor = SensorModel.create(noise_std=noise)
        rng = np.random.default_rng(0)
        for name, obj in (("cylinder", cylinder_object()), ("box", box_object())):
            scores = []
            while len(scores) < num:
                X = jnp.asarray([rng.uniform(-7e-3, 7e-3), rng.uniform(-6e-3, 6e-3), rng.uniform(-np.pi, np.pi)])
                mask = np.asarray(render_mask(sensor, obj, X))
                if mask.sum() < 5:
                    continue
                key = jax.random.PRNGKey(rng.integers(1 << 30))
                rgb = np.asarray(render_rgb(sensor, render_depth(sensor, obj, X, fine=True), key))
                scores.append(iou(reconstruct_mask(rgb, ref), mask))
            out[f"{name}/noise_{noise}"] = float(np.mean(scores))
    return out


def speed(repeats: int) -> dict:
    """Frames/s at 320 x 427: one frame per call (each call calibrates its noise model first) and a batch
    of 16 frames per call (one calibration for all)."""
    s = artefact_set("size_320x427", 16, seed=0)
    one = np.median(sample_times(lambda: reconstruct_mask(s.frames[0], s.reference, s.description), repeats=repeats))
    batch = np.median(
        sample_times(lambda: reconstruct_mask(s.frames, s.reference, s.description), repeats=max(repeats // 4, 2))
    )
    return {
        "frame_shape": [320, 427],
        "single_frame_s": float(one),
        "single_frame_fps": float(1.0 / one),
        "batch": 16,
        "batch_s": float(batch),
        "batch_fps": float(16 / batch),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames")
    parser.add_argument("--out", default=str(RESULTS_DIR / "reconstruct.json"))
    args = parser.parse_args()
    num = 6 if args.quick else 24
    result = {
        "machine": machine_info(),
        "artefacts": artefact_rows(num),
        "simulated_iou": simulated_rows(6 if args.quick else 20),
        "speed_320x427": speed(5 if args.quick else 20),
    }
    write_json(args.out, result)
    print(f"{'class/mode':28s} {'IoU mean':>9s} {'min':>6s} {'max area':>9s} {'false blob':>10s}")
    for k, r in result["artefacts"].items():
        print(
            f"{k:28s} {r['iou_mean']:9.3f} {r['iou_min']:6.3f} {100 * r['max_area_share']:8.2f}%"
            f" {r['largest_false_blob_px']:10d}"
        )
    for k, v in result["simulated_iou"].items():
        print(f"simulated {k:18s} {v:9.3f}")
    sp = result["speed_320x427"]
    print(
        f"320 x 427: {sp['single_frame_fps']:.1f} frames/s one per call, {sp['batch_fps']:.1f} in batches -> {args.out}"
    )


if __name__ == "__main__":
    main()
