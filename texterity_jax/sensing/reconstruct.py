"""Camera frame(s) of a tactile sensor -> binary contact mask, on the host (NumPy + OpenCV), batched over frames.

Each frame is compared with the sensor's no-contact reference image (so the uneven lighting and the
markers, present in both, cancel), at the camera resolution, and the result is brought down to the mask
grid. Every size below is physical (mm, from a :class:`~texterity_jax.sensing.description.SensorDescription`
and the frame's size), so the camera and the mask resolution are free:

1. **Markers out.** Both images are smoothed (Gaussian, ``smooth`` mm) and then closed with a grey-level
   morphological closing whose disc (``marker_size``, by default 2.29 marker diameters) is wider than a
   blurred marker dot: dark features narrower than the disc disappear, wherever they are. Done to the
   frame and the reference separately, this removes the dots from both *including dots that moved with
   shear*, which a plain difference would show as dark/bright pairs. The price: dark contact features
   narrower than the disc are lost too, but a contact also brightens its slopes that face a light, or is
   wider. A signed difference image (no reference) is closed and then opened: a moved dot's dark and
   bright halves both go.
2. **Difference.** ``s = ||frame - E[reference]||`` over the colour channels. The closing does not treat
   noise linearly (it lifts it, less so next to a dot, and correlates it), so a noisy frame is compared
   with the closing's expected output for the reference carrying the frame's noise, from a few seeded
   noise draws; the noise std of each image comes from a robust estimate (:func:`estimate_noise`).
3. **Lighting drift out.** A slow change of the lights or the gel between the reference and the frame
   shows as a smooth difference over the whole pad. Per channel, the difference is fitted (trimmed least
   squares on the pixels well below the threshold) by ``a E[reference] + b + c x + d y``; where the fit's
   median over the pad exceeds a quarter of the noise floor it is subtracted (a drift below that cannot
   create a contact, and the test keeps noise and a contact's halo from being taken for drift).
4. **Threshold** ``max(Otsu(s), threshold_sigma * spread, min_change)``, where ``spread`` is the std of
   ``s``'s channels under noise alone, measured on the same draws: a fixed false-alarm rate whatever the
   noise. Otsu splits contact from background when there is contact and adapts to the sensor's
   contrast; ``min_change`` (the description's noise floor, an intensity change in ``[0, 1]``) keeps clean
   images from reporting tiny, meaningless differences, and a frame whose change stays below it is
   empty. Noisy frames are smoothed more (up to 1 mm) until the noise floor is about ``min_change``,
   trading edge sharpness for detection. Pixels outside the region of interest never count.
5. **Clean up.** Opening (3x3) removes speckle, closing (3x3) fills pinholes, and every hole enclosed by
   contact is filled: the flat top of a press hardly changes the shading, so only its rim shows, but a
   press has no holes. A rim whose shading fades in places still counts as enclosing: the enclosure is
   sought with the weaker pixels (above half the threshold) that join the detection and across gaps of
   up to 2 mm, but only the hole is added, so no outline grows. The gel deformation and the optics spread the
   visible change slightly beyond the contact, so the contact is shrunk by ``edge_shrink`` mm: a vote
   above one half (step 6) shrinks it by about ``(vote - 1/2)`` of a mask pixel less the camera pixel
   it resolves, and an erosion at the camera resolution makes up the rest, so that the outline does not
   depend on the output resolution.
6. **Down to the mask grid.** A mask pixel is contact when at least ``vote`` of its area is (camera
   pixels averaged over it; any ratio of frame to mask size); regions smaller than ``min_area`` mm^2 are
   dropped.

The defaults suit :class:`~texterity_jax.sensing.sensor.SensorModel`'s default photometry;
``tests/test_reconstruct.py`` measures them on simulated frames and on the artefact set of
:mod:`texterity_jax.sensing.artefacts` (IoU against the true mask, false contacts). NumPy and OpenCV only:
importing this module does not load JAX.
"""

from __future__ import annotations

import cv2
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.sensing.description import DEFAULT_RGB_UPSAMPLE, SensorDescription

__all__ = ["reconstruct_mask", "estimate_noise", "as_frames"]

_NOISE_DRAWS = 4
"""Noise draws used to estimate how the marker removal treats the frame's noise."""

_MAX_SMOOTH_MM = 1.0
"""Largest smoothing std (mm) the noise adaptation may reach."""

_NOISE_STEP = 1.05
"""Frames whose noise std agree within this ratio share one calibration (see ``reconstruct_mask``)."""

_MARKER_CLOSING = 2.29
"""Default diameter of the marker-removing closing, in marker diameters (a blurred dot and a margin)."""

_BRIDGE_MM = 2.0
"""Gaps in a contact's rim up to this wide (mm) still enclose its hole (which is then filled)."""

_WEAK = 0.5
"""Pixels above this fraction of the threshold that join the detection may close a contact's rim."""

_DRIFT_GATE = 0.25
"""Lighting drift is subtracted where its fit's median over the pad exceeds this fraction of the noise floor."""

_DRIFT_STRIDE = 4
"""The drift fit samples every this many camera pixels along each axis."""

_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
"""Noise estimation kernel (Immerkaer 1996): cancels locally linear and bilinear image structure."""

_SCALES = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}
"""Integer frame types and their full scale."""


def as_frames(rgb: object, reference: object | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Validate frames and their reference -> float32 ``(N, H, W, C)`` frames and ``(H, W, C)`` reference.

    With a reference: it is ``(H, W)`` (grey) or ``(H, W, C)`` with ``C`` 1 or 3, and the frames are one
    frame of that shape or ``(N, ...)`` of them; uint8 and uint16 are scaled to ``[0, 1]``, floats must lie
    in it. Without one (``None``), the frames are signed difference images ``frame - reference``:
    ``(H, W)``, ``(H, W, 3)`` or ``(N, H, W, 3)``, floats in ``[-1, 1]`` or int16 differences of uint8
    frames (units of 1/255). Anything else raises ``InputError`` naming the argument.
    """

    def scaled(name: str, a: np.ndarray, signed: bool) -> np.ndarray:
        if signed and a.dtype == np.int16:
            return a.astype(np.float32) / 255.0
        if not signed and a.dtype in _SCALES:
            return a.astype(np.float32) / _SCALES[a.dtype]
        if not np.issubdtype(a.dtype, np.floating):
            want = "int16 or floating point in [-1, 1]" if signed else "uint8, uint16 or floating point in [0, 1]"
            raise InputError(f"argument '{name}' must be {want}, got dtype {a.dtype}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"argument '{name}' contains NaN or infinite values")
        lo, hi = float(a.min(initial=0.0)), float(a.max(initial=0.0))
        if lo < (-1.0 if signed else 0.0) or hi > 1.0:
            span = "[-1, 1] (signed difference images)" if signed else "[0, 1] (floating point images)"
            raise InputError(f"argument '{name}' must lie in {span}, got values in [{lo}, {hi}]")
        return a.astype(np.float32)

    frames = np.asarray(rgb)
    if reference is None:
        if frames.ndim == 2:
            frames = frames[None, ..., None]
        elif frames.ndim in (3, 4) and frames.shape[-1] == 3:
            frames = frames.reshape(-1, *frames.shape[-3:])
        else:
            raise InputError(
                f"argument 'rgb' (difference images, no reference) must have shape (H, W), (H, W, 3) or"
                f" (N, H, W, 3), got {frames.shape}"
            )
        return scaled("rgb", frames, signed=True), None
    ref = np.asarray(reference)
    if ref.ndim == 2:
        ref_shape, ref = ref.shape, ref[..., None]
    elif ref.ndim == 3 and ref.shape[-1] in (1, 3):
        ref_shape = ref.shape
    else:
        raise InputError(f"argument 'reference' must have shape (H, W), (H, W, 1) or (H, W, 3), got {ref.shape}")
    if frames.shape == ref_shape:
        frames = frames[None]
    elif frames.ndim != len(ref_shape) + 1 or frames.shape[1:] != ref_shape:
        raise InputError(
            f"argument 'rgb' must be one frame of the reference's shape {ref_shape} or (N, *{ref_shape}),"
            f" got {frames.shape}"
        )
    frames = frames.reshape(*frames.shape[:3], ref.shape[-1])
    return scaled("rgb", frames, signed=False), scaled("reference", ref, signed=False)


def estimate_noise(image: np.ndarray, roi: np.ndarray | None = None) -> float:
    """Robust per-pixel noise std of an ``(H, W, C)`` float image (e.g. a tactile frame).

    Median absolute response of Immerkaer's kernel, pooled over channels (and over the ``(H, W)`` bool
    region of interest, if given): the kernel cancels smooth structure (lighting gradients, gentle
    shading), and what it leaves of marker dots and contact edges covers a minority of the pixels, which
    the median ignores.
    """
    resp = np.stack([cv2.filter2D(image[..., c], -1, _IMMERKAER)[1:-1, 1:-1] for c in range(image.shape[-1])])
    if roi is not None:
        resp = resp[:, roi[1:-1, 1:-1]]
    # 6 = ||kernel||_2; 1.4826 turns a median absolute deviation into a Gaussian std.
    return float(1.4826 * np.median(np.abs(resp)) / 6.0)


def _disc(diameter: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))


def _odd(x: float) -> int:
    return max(1, 2 * round((x - 1) / 2) + 1)


def _holes(m: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 0/1: the background regions of the 0/1 mask ``m`` that do not reach the border."""
    h, w = m.shape
    outside = np.zeros((h + 2, w + 2), np.uint8)
    outside[1:-1, 1:-1] = m
    cv2.floodFill(outside, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 1)
    return (outside[1:-1, 1:-1] == 0).astype(np.uint8)


def _fill_holes(m: np.ndarray, weak: np.ndarray, bridge: int) -> np.ndarray:
    """The ``(H, W)`` uint8 0/1 detection ``m`` with the holes of its contacts filled.

    A rim whose shading fades in places still encloses its hole: the enclosure is sought in the
    detection joined by the ``weak`` pixels (bool, above a lower threshold) connected to it, with gaps of
    up to ``bridge`` pixels closed (the outside, kept ``bridge / 2`` away from that rim, grown back by as
    much). Added are the enclosed regions that reach deeper than ``bridge / 4`` from the rim (a press's
    inside, not the corner of a bend), with the weak rim pixels next to them.
    """
    n, labels = cv2.connectedComponents((weak | (m > 0)).astype(np.uint8), connectivity=8)
    joined = np.zeros(n, bool)
    joined[labels[m > 0]] = True
    joined[0] = False
    rim = joined[labels].astype(np.uint8)
    h, w = m.shape
    disc = _disc(_odd(bridge))
    far = np.zeros((h + 2, w + 2), np.uint8)
    far[1:-1, 1:-1] = cv2.dilate(rim, disc)
    cv2.floodFill(far, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    outside = cv2.dilate((far == 2).astype(np.uint8), disc)[1:-1, 1:-1]
    inner = ((outside == 0) & (rim == 0)).astype(np.uint8)
    n, labels = cv2.connectedComponents(inner, connectivity=4)
    deep = np.zeros(n, bool)
    deep[labels[cv2.distanceTransform(inner, cv2.DIST_L2, 3) > bridge / 4]] = True
    deep[0] = False
    holes = _holes(m) | deep[labels].astype(np.uint8)
    return m | holes | (rim & cv2.dilate(holes, np.ones((3, 3), np.uint8)))


def _drift(d: np.ndarray, ref: np.ndarray, floor: float, roi: np.ndarray | None, signed: bool) -> np.ndarray:
    """Smooth lighting drift in the ``(H, W, C)`` difference ``d``: per channel ``a ref + b + c x + d y``,
    fitted by least squares on the sampled pixels that stay below half the ``floor`` once the drift is out
    (trimming rounds from the pixels below the floor, or the quarter of least change if more, which keep
    the contact and its halo out); ``ref`` is left out for difference images. Zero unless the fit's median
    reaches ``_DRIFT_GATE * floor`` and the fit explains at least half of the pixels."""
    h, w, nc = d.shape
    k = _DRIFT_STRIDE
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    x, y = 2 * x / max(w - 1, 1) - 1, 2 * y / max(h - 1, 1) - 1
    base = [np.ones_like(x), x, y]
    sample = np.zeros((h, w), bool)
    sample[k // 2 :: k, k // 2 :: k] = True
    if roi is not None:
        sample &= roi
    ds = d[sample]
    s = np.sqrt(np.einsum("ic,ic->i", ds, ds))
    keep = s < max(floor, np.quantile(s, 0.25))
    designs = [np.stack([*(b[sample] for b in base), *([] if signed else [ref[sample][:, c]])], 1) for c in range(nc)]
    for _ in range(3):
        if keep.sum() < 16:
            return np.zeros_like(d)
        coef = [np.linalg.lstsq(a[keep], ds[keep, c], rcond=None)[0] for c, a in enumerate(designs)]
        fit = np.stack([a @ co for a, co in zip(designs, coef, strict=True)], 1)
        r = ds - fit
        keep = np.sqrt(np.einsum("ic,ic->i", r, r)) < 0.5 * floor
    # A drift explains most of the pad once removed; a contact over most of it is no drift.
    if keep.mean() < 0.5 or np.median(np.sqrt(np.einsum("ic,ic->i", fit, fit))) <= _DRIFT_GATE * floor:
        return np.zeros_like(d)
    return np.stack(
        [
            sum(co[i] * b for i, b in enumerate(base)) + (0 if signed else co[3] * ref[..., c])
            for c, co in enumerate(coef)
        ],
        axis=-1,
    ).astype(np.float32)


def reconstruct_mask(
    rgb: object,
    reference: object | None,
    sensor: SensorDescription | None = None,
    *,
    rgb_upsample: int | None = None,
    threshold_sigma: float = 5.0,
    min_change: float | None = None,
    smooth: float = 0.125,
    marker_size: float | None = None,
    edge_shrink: float = 0.24,
    vote: float = 0.7,
    min_area: float = 0.5,
    fill_holes: bool = True,
) -> np.ndarray:
    """Contact mask from tactile frame(s) and the no-contact reference (see the module docstring).

    Args:
        rgb: one camera frame or ``(N, ...)`` frames of any size ``(H, W)``, RGB or grey, uint8, uint16 or
            float in ``[0, 1]``; with ``reference=None``, signed difference images (see :func:`as_frames`).
        reference: the no-contact image of the same sensor (e.g. an average of frames), or ``None``.
        sensor: the pad in physical units (mask shape, mm, markers, noise floor, region of interest);
            ``None``: the default sensor's 0.5 mm mask pixels and markers, for masks of ``H / rgb_upsample x
            W / rgb_upsample``.
        rgb_upsample: camera pixels per mask pixel along each axis: the masks are ``(round(H / u), round(W
            / u))`` instead of ``sensor.shape`` (only the output resolution changes). Default: ``sensor``'s
            shape, or ``DEFAULT_RGB_UPSAMPLE`` without a description.
        threshold_sigma: contact needs a colour change above this many noise standard deviations.
        min_change: ... and above this absolute change (intensity in ``[0, 1]``), > 0; default the
            description's ``min_change``.
        smooth: Gaussian smoothing of both images (mm, standard deviation); more for noisy frames.
        marker_size: diameter of the grey closing that removes marker dots (mm, larger than a blurred
            dot); default 2.29 marker diameters; ``0`` turns marker removal off.
        edge_shrink: how far the contact is shrunk to undo the gel's and the optics' spread (mm), by the
            vote and an erosion together.
        vote: fraction of a mask pixel's area that must be contact.
        min_area: smallest connected contact region kept (mm^2).
        fill_holes: fill holes enclosed by contact (off for an object face with a real hole).

    Returns:
        bool masks ``(rows, cols)``, or ``(N, rows, cols)`` for batched input.
    """
    if rgb_upsample is not None and (
        not isinstance(rgb_upsample, int | np.integer) or isinstance(rgb_upsample, bool) or rgb_upsample < 1
    ):
        raise InputError(f"argument 'rgb_upsample' must be an int >= 1, got {rgb_upsample!r}")
    if sensor is not None and not isinstance(sensor, SensorDescription):
        raise InputError(f"argument 'sensor' must be a SensorDescription, got {type(sensor).__name__}")
    for name, v, lo, hi in (
        ("threshold_sigma", threshold_sigma, 0.0, np.inf),
        ("min_change", 1.0 if min_change is None else min_change, 1e-6, np.inf),
        ("smooth", smooth, 0.0, np.inf),
        ("marker_size", 0.0 if marker_size is None else marker_size, 0.0, np.inf),
        ("edge_shrink", edge_shrink, 0.0, np.inf),
        ("vote", vote, 0.0, 1.0),
        ("min_area", min_area, 0.0, np.inf),
    ):
        if not (isinstance(v, int | float | np.number) and np.isfinite(v) and lo <= v <= hi):
            raise InputError(f"argument '{name}' must be a finite number in [{lo}, {hi}], got {v!r}")
    batched = np.ndim(rgb) == (np.ndim(reference) + 1 if reference is not None else 4)
    frames, ref = as_frames(rgb, reference)
    signed = ref is None
    n, h, w, nc = frames.shape
    if rgb_upsample is None and sensor is not None:
        rows, cols = sensor.shape
    else:
        u = DEFAULT_RGB_UPSAMPLE if rgb_upsample is None else int(rgb_upsample)
        rows, cols = max(1, round(h / u)), max(1, round(w / u))
    if sensor is None:
        sensor = SensorDescription.for_mask_shape((rows, cols))
    sensor.check_frame_shape((h, w))
    roi = sensor.roi
    if signed:
        ref = np.zeros((h, w, nc), np.float32)
    min_change = sensor.min_change if min_change is None else float(min_change)
    marker_size = _MARKER_CLOSING * sensor.marker_diameter if marker_size is None else marker_size

    px = sensor.camera_pixel((h, w))
    sigma0 = smooth / px
    closing = _disc(_odd(marker_size / px)) if marker_size > 0 else None
    mask_px = 0.5 * (sensor.pad_width / cols + sensor.pad_height / rows)
    by_vote = max(vote - 0.5, 0.0) * max(mask_px - px, 0.0)
    shrink = round(max(edge_shrink - by_vote, 0.0) / px)
    bridge = round(_BRIDGE_MM / px)
    min_pixels = min_area / ((sensor.pad_width / cols) * (sensor.pad_height / rows))

    def prepare(img: np.ndarray) -> np.ndarray:
        if sigma0 > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigma0, borderType=cv2.BORDER_REFLECT)
        if closing is not None:
            img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, closing, borderType=cv2.BORDER_REPLICATE)
            if signed:
                img = cv2.morphologyEx(img, cv2.MORPH_OPEN, closing, borderType=cv2.BORDER_REPLICATE)
        return img.reshape(h, w, nc)

    def blur(img: np.ndarray, extra: float) -> np.ndarray:
        return (
            cv2.GaussianBlur(img, (0, 0), extra, borderType=cv2.BORDER_REFLECT).reshape(img.shape) if extra > 0 else img
        )

    # A noisy frame and a clean reference do not cancel after the grey closing: it lifts noise (it takes
    # local maxima first), by less next to a marker (fewer bright neighbours), and leaves the noise
    # spatially correlated. So the frame is compared with the closing's *expected* output for the
    # reference carrying the frame's noise, estimated from a few noise draws (per noise level, cached),
    # and the threshold's noise floor is the measured spread of those draws.
    ref_noise = 0.0 if signed else estimate_noise(ref, roi)
    draws = np.random.default_rng(0).standard_normal((_NOISE_DRAWS, h, w, nc)).astype(np.float32)
    by_level: dict[int, tuple[np.ndarray, float, float]] = {}
    lo_clip = -1.0 if signed else 0.0

    def calibrate(frame_noise: float) -> tuple[np.ndarray, float, float]:
        """(expected prepared reference, extra smoothing, threshold floor) for a frame's noise std."""
        level = round(np.log(max(frame_noise, 1e-4)) / np.log(_NOISE_STEP))
        if level not in by_level:
            frame_noise = _NOISE_STEP**level
            # Smooth more when the noise is high, until the threshold's noise floor is about
            # min_change (a Gaussian of std sigma scales white noise by 1 / (2 sqrt(pi) sigma)).
            noise = np.hypot(frame_noise, ref_noise)
            sigma = threshold_sigma * noise / (2 * np.sqrt(np.pi) * min_change)
            sigma = min(max(sigma0, sigma), max(sigma0, _MAX_SMOOTH_MM / px))
            extra = float(np.sqrt(sigma**2 - sigma0**2))
            add = np.sqrt(max(frame_noise**2 - ref_noise**2, 0.0))
            noisy = np.stack([prepare(np.clip(ref + add * d, lo_clip, 1.0)) for d in draws])
            mean = noisy.mean(axis=0)
            # A frame's deviation from `mean` has (1 + 1/K) times the variance of one draw; a draw's
            # deviation from the mean of all K has (K - 1) / K times it.
            k = _NOISE_DRAWS
            dev = np.stack([blur(r, extra) for r in noisy - mean])
            spread = np.std(dev if roi is None else dev[:, roi]) * np.sqrt((k + 1) / (k - 1))
            by_level[level] = mean, extra, max(threshold_sigma * float(spread), min_change)
        return by_level[level]

    exact = h % rows == 0 and w % cols == 0
    out = np.empty((n, rows, cols), bool)
    for i, frame in enumerate(frames):
        mean, extra, floor = calibrate(estimate_noise(frame, roi))
        d = blur(prepare(frame) - mean, extra)
        d -= _drift(d, mean, floor, roi, signed)
        s = np.sqrt(np.einsum("ijc,ijc->ij", d, d))
        if roi is not None:
            s[~roi] = 0.0
        top = float(s.max())
        if top <= floor:
            out[i] = False
            continue
        s8 = np.round(s * (255.0 / top)).astype(np.uint8)
        otsu, _ = cv2.threshold(s8 if roi is None else s8[roi][None], 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        thr = max(otsu * top / 255.0, floor)
        m = (s > thr).astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        if fill_holes:
            m = _fill_holes(m, s > max(floor, _WEAK * thr), bridge)
        if shrink > 0:
            m = cv2.erode(m, _disc(2 * shrink + 1))
        if exact:
            share = m.reshape(rows, h // rows, cols, w // cols).mean(axis=(1, 3))
        else:
            share = cv2.resize(m.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)
        coarse = (share >= vote).astype(np.uint8)
        _, labels, stats, _ = cv2.connectedComponentsWithStats(coarse, connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_pixels
        keep[0] = False
        out[i] = keep[labels]
    return out if batched else out[0]
