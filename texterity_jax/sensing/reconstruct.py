"""RGB tactile image -> binary contact mask, on the host (NumPy + OpenCV), batched over frames.

Each camera frame is compared with the sensor's no-contact reference image (so the uneven lighting and
the markers, present in both, cancel), at the camera resolution, and the result is brought down to the
mask grid:

1. **Markers out.** Both images are smoothed (Gaussian, ``smooth`` mask pixels) and then closed with a
   grey-level morphological closing whose disc (``marker_size`` mask pixels) is wider than a blurred
   marker dot: dark features narrower than the disc disappear, wherever they are. Done to the frame and
   the reference separately, this removes the dots from both *including dots that moved with shear*,
   which a plain difference would show as dark/bright pairs. The price: dark contact features narrower
   than the disc are lost too, but a contact also brightens its slopes that face a light, or is wider.
2. **Difference.** ``s = ||frame - E[reference]||`` over the colour channels. The closing does not treat
   noise linearly (it lifts it, less so next to a dot, and correlates it), so a noisy frame is compared
   with the closing's expected output for the reference carrying the frame's noise, from a few seeded
   noise draws; the noise std of each image comes from a robust estimate (:func:`estimate_noise`).
3. **Threshold** ``max(Otsu(s), threshold_sigma * spread, min_change)``, where ``spread`` is the std of
   ``s``'s channels under noise alone, measured on the same draws: a fixed false-alarm rate whatever the
   noise. Otsu splits contact from background when there is contact and adapts to the sensor's
   contrast; ``min_change`` (an intensity change in ``[0, 1]`` units) keeps clean images from reporting
   tiny, meaningless differences. Noisy frames are smoothed more (up to 2 mask pixels)
   until the noise floor is about ``min_change``, trading edge sharpness for detection.
4. **Clean up.** Opening (3x3) removes speckle, closing (3x3) fills pinholes. The gel deformation and
   the optics spread the visible change slightly beyond the contact, so the detection is eroded by
   ``edge_shrink`` mask pixels.
5. **Down to the mask grid.** A mask pixel is contact when at least ``vote`` of its
   ``rgb_upsample x rgb_upsample`` camera pixels are; components smaller than ``min_area`` mask pixels
   are dropped.

The defaults suit :class:`~texterity_jax.sensing.sensor.SensorModel`'s default photometry;
``tests/test_reconstruct.py`` measures them (IoU against the rendered mask, false contacts).
"""

from __future__ import annotations

import cv2
import numpy as np

from texterity_jax.sensing.sensor import DEFAULT_RGB_UPSAMPLE

__all__ = ["reconstruct_mask", "estimate_noise"]

_NOISE_DRAWS = 4
"""Noise draws used to estimate how the marker removal treats the frame's noise."""

_MAX_SMOOTH = 2.0
"""Largest smoothing std (mask pixels) the noise adaptation may reach."""

_NOISE_STEP = 1.05
"""Frames whose noise std agree within this ratio share one calibration (see ``reconstruct_mask``)."""

_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
"""Noise estimation kernel (Immerkaer 1996): cancels locally linear and bilinear image structure."""


def _as_image(name: str, a: object, batch_ok: bool) -> np.ndarray:
    """Validate an RGB image argument -> float32 in ``[0, 1]``, shape ``(H, W, 3)`` or ``(N, H, W, 3)``."""
    arr = np.asarray(a)
    ndims = (3, 4) if batch_ok else (3,)
    if arr.ndim not in ndims or arr.shape[-1] != 3:
        want = "(H, W, 3) or (N, H, W, 3)" if batch_ok else "(H, W, 3)"
        raise ValueError(f"argument '{name}' must have shape {want}, got {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"argument '{name}' must be uint8 or floating point in [0, 1], got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"argument '{name}' contains NaN or infinite values")
    lo, hi = float(arr.min(initial=0.0)), float(arr.max(initial=0.0))
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"argument '{name}' must lie in [0, 1] (floating point images), got values in [{lo}, {hi}]")
    return arr.astype(np.float32)


def estimate_noise(image: np.ndarray) -> float:
    """Robust per-pixel noise std of an ``(H, W, C)`` float image (e.g. a tactile frame).

    Median absolute response of Immerkaer's kernel, pooled over channels: the kernel cancels smooth
    structure (lighting gradients, gentle shading), and what it leaves of marker dots and contact edges
    covers a minority of the pixels, which the median ignores.
    """
    resp = np.stack([cv2.filter2D(image[..., c], -1, _IMMERKAER)[1:-1, 1:-1] for c in range(image.shape[-1])])
    # 6 = ||kernel||_2; 1.4826 turns a median absolute deviation into a Gaussian std.
    return float(1.4826 * np.median(np.abs(resp)) / 6.0)


def _disc(diameter: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))


def _odd(x: float) -> int:
    return max(1, 2 * round((x - 1) / 2) + 1)


def reconstruct_mask(
    rgb: object,
    reference: object,
    *,
    rgb_upsample: int = DEFAULT_RGB_UPSAMPLE,
    threshold_sigma: float = 5.0,
    min_change: float = 0.03,
    smooth: float = 0.25,
    marker_size: float = 2.75,
    edge_shrink: float = 0.25,
    vote: float = 0.7,
    min_area: float = 2.0,
) -> np.ndarray:
    """Contact mask from RGB tactile image(s) and the no-contact reference (see the module docstring).

    Args:
        rgb: ``(H, W, 3)`` camera frame or ``(N, H, W, 3)`` frames, uint8 or float in ``[0, 1]``;
            ``H, W`` are multiples of ``rgb_upsample``.
        reference: ``(H, W, 3)`` no-contact image of the same sensor (e.g. an average of frames).
        rgb_upsample: camera pixels per mask pixel along each axis (``SensorModel.rgb_upsample``).
        threshold_sigma: contact needs a colour change above this many noise standard deviations.
        min_change: ... and above this absolute change (intensity units in ``[0, 1]``), > 0.
        smooth: Gaussian smoothing of both images (mask pixels, standard deviation); more for noisy
            frames.
        marker_size: diameter of the grey closing that removes marker dots (mask pixels); larger than
            a blurred dot.
        edge_shrink: erosion of the detection to undo the gel's and the optics' spread (mask pixels).
        vote: fraction of a mask pixel's camera pixels that must be contact.
        min_area: smallest connected contact region kept (mask pixels).

    Returns:
        bool mask ``(H // rgb_upsample, W // rgb_upsample)``, or with a leading ``N`` for batched input.
    """
    if not isinstance(rgb_upsample, int | np.integer) or isinstance(rgb_upsample, bool) or rgb_upsample < 1:
        raise ValueError(f"argument 'rgb_upsample' must be an int >= 1, got {rgb_upsample!r}")
    for name, v, lo, hi in (
        ("threshold_sigma", threshold_sigma, 0.0, np.inf),
        ("min_change", min_change, 1e-6, np.inf),
        ("smooth", smooth, 0.0, np.inf),
        ("marker_size", marker_size, 0.0, np.inf),
        ("edge_shrink", edge_shrink, 0.0, np.inf),
        ("vote", vote, 0.0, 1.0),
        ("min_area", min_area, 0.0, np.inf),
    ):
        if not (isinstance(v, int | float | np.number) and np.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"argument '{name}' must be a finite number in [{lo}, {hi}], got {v!r}")
    frames = _as_image("rgb", rgb, batch_ok=True)
    ref = _as_image("reference", reference, batch_ok=False)
    if frames.shape[-3:] != ref.shape:
        raise ValueError(
            f"argument 'reference' must match the frames' (H, W, 3) = {frames.shape[-3:]}, got {ref.shape}"
        )
    h, w = ref.shape[:2]
    u = int(rgb_upsample)
    if h % u or w % u:
        raise ValueError(f"argument 'rgb' has (H, W) = {(h, w)}, not multiples of rgb_upsample = {u}")

    sigma0 = smooth * u
    closing = _disc(_odd(marker_size * u)) if marker_size > 0 else None
    shrink = round(edge_shrink * u)

    def prepare(img: np.ndarray) -> np.ndarray:
        if sigma0 > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigma0, borderType=cv2.BORDER_REFLECT)
        if closing is not None:
            img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, closing, borderType=cv2.BORDER_REPLICATE)
        return img

    def blur(img: np.ndarray, extra: float) -> np.ndarray:
        return cv2.GaussianBlur(img, (0, 0), extra, borderType=cv2.BORDER_REFLECT) if extra > 0 else img

    # A noisy frame and a clean reference do not cancel after the grey closing: it lifts noise (it takes
    # local maxima first), by less next to a marker (fewer bright neighbours), and leaves the noise
    # spatially correlated. So the frame is compared with the closing's *expected* output for the
    # reference carrying the frame's noise, estimated from a few noise draws (per noise level, cached),
    # and the threshold's noise floor is the measured spread of those draws.
    ref_noise = estimate_noise(ref)
    draws = np.random.default_rng(0).standard_normal((_NOISE_DRAWS, h, w, 3)).astype(np.float32)
    by_level: dict[int, tuple[np.ndarray, float, float]] = {}

    def calibrate(frame_noise: float) -> tuple[np.ndarray, float, float]:
        """(expected prepared reference, extra smoothing, threshold floor) for a frame's noise std."""
        level = round(np.log(max(frame_noise, 1e-4)) / np.log(_NOISE_STEP))
        if level not in by_level:
            frame_noise = _NOISE_STEP**level
            # Smooth more when the noise is high, until the threshold's noise floor is about
            # min_change (a Gaussian of std sigma scales white noise by 1 / (2 sqrt(pi) sigma)).
            noise = np.hypot(frame_noise, ref_noise)
            sigma = threshold_sigma * noise / (2 * np.sqrt(np.pi) * min_change)
            sigma = min(max(sigma0, sigma), max(sigma0, _MAX_SMOOTH * u))
            extra = float(np.sqrt(sigma**2 - sigma0**2))
            add = np.sqrt(max(frame_noise**2 - ref_noise**2, 0.0))
            noisy = np.stack([prepare(np.clip(ref + add * d, 0.0, 1.0)) for d in draws])
            mean = noisy.mean(axis=0)
            # A frame's deviation from `mean` has (1 + 1/K) times the variance of one draw; a draw's
            # deviation from the mean of all K has (K - 1) / K times it.
            k = _NOISE_DRAWS
            spread = np.std([blur(r, extra) for r in noisy - mean]) * np.sqrt((k + 1) / (k - 1))
            by_level[level] = mean, extra, max(threshold_sigma * float(spread), min_change)
        return by_level[level]

    batch = frames.reshape(-1, h, w, 3)
    out = np.empty((batch.shape[0], h // u, w // u), bool)
    for i, frame in enumerate(batch):
        mean, extra, floor = calibrate(estimate_noise(frame))
        d = blur(prepare(frame) - mean, extra)
        s = np.sqrt(np.einsum("ijc,ijc->ij", d, d))
        top = float(s.max())
        if top <= floor:
            out[i] = False
            continue
        s8 = np.round(s * (255.0 / top)).astype(np.uint8)
        otsu, _ = cv2.threshold(s8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        m = (s > max(otsu * top / 255.0, floor)).astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        if shrink > 0:
            m = cv2.erode(m, _disc(2 * shrink + 1))
        coarse = (m.reshape(h // u, u, w // u, u).mean(axis=(1, 3)) >= vote).astype(np.uint8)
        _, labels, stats, _ = cv2.connectedComponentsWithStats(coarse, connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_area
        keep[0] = False
        out[i] = keep[labels]
    return out.reshape(frames.shape[:-3] + (h // u, w // u))
