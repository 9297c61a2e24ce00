"""Tactile sensor model: contact depth, contact mask and a synthetic RGB image for one relative pose.

Frames (as in ``texterity_jax.geometry``, ``docs/architecture.md``): the gripper frame's origin is the
centre of the sensor pad, x along the pad's width, y up. ``X = [x, y, theta]`` is the object pose in the
gripper frame. The contact mask is a ``rows x cols`` image of the pad; pixel ``(r, c)`` has its centre at gripper point

    x = -pad_width / 2 + (c + 0.5) * pad_width / cols,    y = +pad_height / 2 - (r + 0.5) * pad_height / rows

(image rows go down, gripper y goes up). That pixel sees the object-frame point ``q = X^-1 p``, where the
object's contact-face heightmap ``ObjectModel.face_depth`` (depth of the surface below the contact plane)
is sampled bilinearly; outside the heightmap the depth is ``FAR_DEPTH``. The gel is indented by
``max(penetration_depth - face_depth(q), 0)``: contact wherever the surface lies within the penetration
depth of the finger.

The RGB image comes from a camera with ``rgb_upsample`` times the mask's resolution along each axis
(``rgb_shape``; a real GelSlim camera has far more pixels than the contact masks the estimator uses), so
the reconstruction can place a contact edge to a fraction of a mask pixel. Its photometric model is
GelSight/GelSlim-like (see :func:`render_rgb`): the indentation is smoothed by the elastic gel, its normals
are shaded by coloured directional lights whose brightness falls off across the pad, the pressed membrane
darkens slightly, printed dark marker dots sit on top, then optical blur and pixel noise.

Every function renders ONE pose and is jitted; ``vmap`` over poses at the edge, or use
:func:`render_masks` for large pose sets.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.geometry import to_se2
from texterity_jax.objects import FAR_DEPTH, ObjectModel
from texterity_jax.sensing.description import DEFAULT_RGB_UPSAMPLE

__all__ = [
    "DEFAULT_RGB_UPSAMPLE",
    "SensorModel",
    "pixel_points",
    "render_depth",
    "render_mask",
    "render_soft_mask",
    "render_masks",
    "render_rgb",
    "render_rgb_frames",
    "reference_image",
]

_MARKER_SUPERSAMPLE = 4
"""Sub-samples per camera pixel side used to anti-alias the marker dots (area coverage)."""


@jdc.pytree_dataclass
class SensorModel:
    """Geometry and photometry of the tactile pad; build it with :meth:`SensorModel.create` (validated).

    ``shape`` and ``rgb_upsample`` are static (they set array shapes); every other field is a traced
    leaf, so changing a numeric knob never recompiles. Lengths are metres, colours and intensities in
    ``[0, 1]``.

    Attributes:
        shape: ``(rows, cols)`` of the contact mask (and depth map).
        rgb_upsample: camera pixels per mask pixel along each axis; RGB images are ``rgb_shape``.
        pad_width: pad extent along the gripper x axis (m).
        pad_height: pad extent along the gripper y axis (m).
        penetration_depth: the gel sees the object surface where ``face_depth < penetration_depth`` (m).
        soft_width: width of the sigmoid of :func:`render_soft_mask` (m of depth).
        light_directions: ``(L, 3)`` unit vectors from the membrane toward each light, in the gripper
            frame with z pointing from the membrane toward the camera (``z > 0``).
        light_colors: ``(L, 3)`` RGB colour of each light.
        background: ``(3,)`` ambient RGB colour of the gel (seen with all lights off).
        light_gradient: uneven lighting, ``g`` in ``[0, 1)``: light ``i`` is ``1 + g (p . a_i) / R``
            times as bright at pad point ``p`` as at the centre, with ``a_i`` its horizontal direction
            and ``R`` the pad's half diagonal.
        gel_sigma: standard deviation of the elastic smoothing of the indentation before shading (m).
        contact_darkening: fraction of brightness the membrane loses where it is indented by the full
            penetration depth (linear in the depth); it makes flat contacts visible.
        blur_sigma: standard deviation of the optical Gaussian blur (m on the pad).
        noise_std: standard deviation of the additive Gaussian noise of each camera pixel.
        marker_pitch: spacing of the square grid of printed marker dots (m); a dot sits at the pad centre.
        marker_radius: radius of a marker dot (m).
        marker_darkness: fraction of brightness a marker dot absorbs, in ``[0, 1]``.
    """

    shape: jdc.Static[tuple[int, int]] = (36, 48)
    rgb_upsample: jdc.Static[int] = DEFAULT_RGB_UPSAMPLE
    pad_width: jax.Array | float = 0.024
    pad_height: jax.Array | float = 0.018
    penetration_depth: jax.Array | float = 3e-4
    soft_width: jax.Array | float = 5e-5
    light_directions: jax.Array | tuple = (
        (0.819, 0.0, 0.574),
        (-0.410, 0.709, 0.574),
        (-0.410, -0.709, 0.574),
    )
    light_colors: jax.Array | tuple = ((0.55, 0.10, 0.06), (0.08, 0.50, 0.12), (0.06, 0.14, 0.58))
    background: jax.Array | tuple = (0.10, 0.12, 0.14)
    light_gradient: jax.Array | float = 0.25
    gel_sigma: jax.Array | float = 1.5e-4
    contact_darkening: jax.Array | float = 0.15
    blur_sigma: jax.Array | float = 1.5e-4
    noise_std: jax.Array | float = 0.01
    marker_pitch: jax.Array | float = 2.5e-3
    marker_radius: jax.Array | float = 3e-4
    marker_darkness: jax.Array | float = 0.6

    @classmethod
    def create(cls, **kwargs) -> SensorModel:
        """Validated constructor: keyword arguments are the fields (defaults as in the class).

        Checks every value on the host before any compilation and raises ``InputError`` (``TypeError``
        for unknown names) whose message names the offending field. Numeric fields come back as arrays
        of the default float dtype; light directions are normalised.
        """
        names = [f.name for f in jdc.fields(cls)]
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            raise TypeError(f"SensorModel.create: unknown field(s) {unknown}; fields are {names}")
        default = cls()
        values = {name: kwargs.get(name, getattr(default, name)) for name in names}

        def integer(v: object) -> bool:
            return isinstance(v, int | np.integer) and not isinstance(v, bool)

        shape = values["shape"]
        if not isinstance(shape, tuple | list) or len(shape) != 2 or not all(integer(n) for n in shape):
            raise InputError(f"SensorModel field 'shape' must be (rows, cols) of ints, got {shape!r}")
        if min(shape) < 2:
            raise InputError(f"SensorModel field 'shape' must have rows, cols >= 2, got {tuple(shape)}")
        up = values["rgb_upsample"]
        if not integer(up) or up < 1:
            raise InputError(f"SensorModel field 'rgb_upsample' must be an int >= 1, got {up!r}")

        def scalar(name: str, lo: float, hi: float = math.inf, lo_open: bool = False) -> float:
            try:
                v = float(np.asarray(values[name]))
            except (TypeError, ValueError):
                raise InputError(f"SensorModel field '{name}' must be a real scalar, got {values[name]!r}") from None
            below = v <= lo if lo_open else v < lo
            if not math.isfinite(v) or below or v > hi:
                hi_s = "" if hi == math.inf else f" and <= {hi}"
                raise InputError(
                    f"SensorModel field '{name}' must be finite, {'>' if lo_open else '>='} {lo}{hi_s}; got {v}"
                )
            return v

        out: dict[str, object] = {"shape": (int(shape[0]), int(shape[1])), "rgb_upsample": int(up)}
        for name in ("pad_width", "pad_height", "soft_width", "marker_pitch"):
            out[name] = scalar(name, 0.0, lo_open=True)
        out["penetration_depth"] = scalar("penetration_depth", 0.0, FAR_DEPTH / 2, lo_open=True)
        for name in ("gel_sigma", "blur_sigma", "noise_std"):
            out[name] = scalar(name, 0.0)
        out["light_gradient"] = scalar("light_gradient", 0.0, 0.99)
        out["contact_darkening"] = scalar("contact_darkening", 0.0, 1.0)
        out["marker_darkness"] = scalar("marker_darkness", 0.0, 1.0)
        out["marker_radius"] = scalar("marker_radius", 0.0, out["marker_pitch"] / 2)

        def array(name: str, want: tuple[int | None, int]) -> np.ndarray:
            try:
                a = np.asarray(values[name], dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"SensorModel field '{name}' must be a real array, got {values[name]!r}") from None
            if a.ndim != len(want) or any(w is not None and a.shape[i] != w for i, w in enumerate(want)):
                want_s = "(L, 3)" if want[0] is None else str(want)
                raise InputError(f"SensorModel field '{name}' must have shape {want_s}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise InputError(f"SensorModel field '{name}' must be finite, got {a.tolist()}")
            return a

        dirs = array("light_directions", (None, 3))
        if dirs.shape[0] < 1 or np.any(dirs[:, 2] <= 0):
            raise InputError(
                "SensorModel field 'light_directions' must hold >= 1 vector, each with z > 0 (lights shine"
                f" on the membrane from the camera side); got {dirs.tolist()}"
            )
        out["light_directions"] = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        colors = array("light_colors", (None, 3))
        if colors.shape != dirs.shape or np.any(colors < 0):
            raise InputError(
                "SensorModel field 'light_colors' must be non-negative, one row per light direction"
                f" (shape {dirs.shape}); got {colors.tolist()}"
            )
        out["light_colors"] = colors
        bg = array("background", (3,))
        if np.any(bg < 0) or np.any(bg > 1):
            raise InputError(f"SensorModel field 'background' must lie in [0, 1], got {bg.tolist()}")
        out["background"] = bg

        dtype = jnp.result_type(float)
        static = ("shape", "rgb_upsample")
        return cls(**{k: v if k in static else jnp.asarray(v, dtype=dtype) for k, v in out.items()})

    @property
    def rgb_shape(self) -> tuple[int, int]:
        """``(rows, cols) * rgb_upsample``: the camera image size of :func:`render_rgb`."""
        return self.shape[0] * self.rgb_upsample, self.shape[1] * self.rgb_upsample


def pixel_points(sensor: SensorModel, *, fine: bool = False) -> jax.Array:
    """Gripper-frame ``(x, y)`` of every pixel centre (m): ``(rows, cols, 2)``.

    With ``fine=True`` the camera pixels instead: ``(*sensor.rgb_shape, 2)``.
    """
    rows, cols = sensor.rgb_shape if fine else sensor.shape
    w, h = jnp.asarray(sensor.pad_width), jnp.asarray(sensor.pad_height)
    x = -w / 2 + (jnp.arange(cols) + 0.5) * (w / cols)
    y = h / 2 - (jnp.arange(rows) + 0.5) * (h / rows)
    xx, yy = jnp.meshgrid(x, y)
    return jnp.stack([xx, yy], axis=-1)


def _check_pose(X: jax.Array) -> jax.Array:
    X = jnp.asarray(X)
    if X.shape != (3,):
        raise InputError(f"argument 'X' must be one (3,) pose [x, y, theta], got shape {X.shape} (vmap for batches)")
    return X


class Face(NamedTuple):
    """The part of an ObjectModel the renderers read. Jitting on it rather than on the whole model means
    objects whose heightmaps have the same shape share compiled code (silhouettes, names don't count)."""

    depth: jax.Array  # (H, W) face_depth
    origin: jax.Array  # (2,) face_origin
    res: jax.Array  # face_res


def _face(obj: ObjectModel) -> Face:
    return Face(obj.face_depth, obj.face_origin, obj.face_res)


def sample_face(face: Face, q: jax.Array) -> jax.Array:
    """Bilinear sample of the heightmap at ``(..., 2)`` object-frame points -> ``(...)`` depth (m).

    Taps outside the heightmap read ``FAR_DEPTH``, so the surface fades out over one heightmap pixel at
    the map's border. Differentiable in ``q`` (piecewise linear).
    """
    h, w = face.depth.shape
    u = (q - face.origin) / face.res
    # Clip far-away points (keeps the integer cast in range); they only ever see FAR_DEPTH.
    col = jnp.clip(u[..., 0], -2.0, w + 1.0)
    row = jnp.clip(u[..., 1], -2.0, h + 1.0)
    c0, r0 = jnp.floor(col), jnp.floor(row)
    fc, fr = col - c0, row - r0
    c0, r0 = c0.astype(jnp.int32), r0.astype(jnp.int32)

    def tap(r: jax.Array, c: jax.Array) -> jax.Array:
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        v = face.depth[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]
        return jnp.where(inside, v, FAR_DEPTH)

    top = (1 - fc) * tap(r0, c0) + fc * tap(r0, c0 + 1)
    bottom = (1 - fc) * tap(r0 + 1, c0) + fc * tap(r0 + 1, c0 + 1)
    return (1 - fr) * top + fr * bottom


def _face_depth_seen(sensor: SensorModel, face: Face, X: jax.Array, fine: bool = False) -> jax.Array:
    """Object surface depth below its contact plane seen by each pixel (m), ``(rows, cols)``."""
    q = to_se2(_check_pose(X)).inverse().apply(pixel_points(sensor, fine=fine))
    return sample_face(face, q)


def render_depth(sensor: SensorModel, obj: ObjectModel, X: jax.Array, *, fine: bool = False) -> jax.Array:
    """Gel indentation depth ``max(penetration_depth - face_depth(X^-1 p), 0)`` (m).

    Args:
        sensor: the pad.
        obj: the object (its contact-face heightmap in the object frame).
        X: ``(3,)`` object pose in the gripper frame ``[x, y, theta]``.
        fine: sample the camera pixels (``sensor.rgb_shape``, the input :func:`render_rgb` wants)
            instead of the mask pixels (``sensor.shape``).

    Returns:
        ``(rows, cols)`` depth, or ``sensor.rgb_shape`` with ``fine=True``.
    """
    return _render_depth(sensor, _face(obj), X, bool(fine))


@functools.partial(jax.jit, static_argnums=3)
def _render_depth(sensor: SensorModel, face: Face, X: jax.Array, fine: bool) -> jax.Array:
    return jnp.maximum(sensor.penetration_depth - _face_depth_seen(sensor, face, X, fine), 0.0)


def render_mask(sensor: SensorModel, obj: ObjectModel, X: jax.Array) -> jax.Array:
    """Contact mask ``face_depth(X^-1 p) < penetration_depth`` -> ``(rows, cols)`` bool.

    Args: as :func:`render_depth` (``X`` is one ``(3,)`` pose in the gripper frame).
    """
    return _render_mask(sensor, _face(obj), X)


@jax.jit
def _render_mask(sensor: SensorModel, face: Face, X: jax.Array) -> jax.Array:
    return _face_depth_seen(sensor, face, X) < sensor.penetration_depth


def render_soft_mask(sensor: SensorModel, obj: ObjectModel, X: jax.Array) -> jax.Array:
    """Smooth contact mask ``sigmoid((penetration_depth - face_depth) / soft_width)`` -> ``(rows, cols)``.

    Values in ``[0, 1]``, differentiable w.r.t. ``X`` (the heightmap is sampled bilinearly, so the
    gradient is nonzero where the surface crosses the penetration depth and vanishes where the sigmoid
    saturates).

    Args: as :func:`render_depth` (``X`` is one ``(3,)`` pose in the gripper frame).
    """
    return _render_soft_mask(sensor, _face(obj), X)


@jax.jit
def _render_soft_mask(sensor: SensorModel, face: Face, X: jax.Array) -> jax.Array:
    return jax.nn.sigmoid((sensor.penetration_depth - _face_depth_seen(sensor, face, X)) / sensor.soft_width)


def render_masks(sensor: SensorModel, obj: ObjectModel, poses: jax.Array, batch_size: int = 1024) -> jax.Array:
    """Contact masks of many poses: ``(N, 3)`` poses in the gripper frame -> ``(N, rows, cols)`` bool.

    Vectorised over chunks of ``batch_size`` poses (``lax.map``), so the working memory is one chunk's
    intermediates (about ``batch_size * rows * cols * 50`` bytes) whatever ``N``.
    """
    poses = jnp.asarray(poses)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise InputError(f"argument 'poses' must have shape (N, 3), got {poses.shape}")
    if not isinstance(batch_size, int | np.integer) or batch_size < 1:
        raise InputError(f"argument 'batch_size' must be an int >= 1, got {batch_size!r}")
    return _render_masks(sensor, _face(obj), poses, int(batch_size))


@functools.partial(jax.jit, static_argnums=3)
def _render_masks(sensor: SensorModel, face: Face, poses: jax.Array, batch_size: int) -> jax.Array:
    return jax.lax.map(lambda X: _render_mask(sensor, face, X), poses, batch_size=batch_size)


def _blur_matrix(n: int, sigma_px: jax.Array) -> jax.Array:
    """``(n, n)`` row-normalised Gaussian blur along one axis (truncated at the image border)."""
    i = jnp.arange(n)
    s = jnp.maximum(sigma_px, 1e-3)
    k = jnp.exp(-0.5 * ((i[:, None] - i[None, :]) / s) ** 2)
    return k / jnp.sum(k, axis=1, keepdims=True)


def _blur(img: jax.Array, sigma: jax.Array, pixel: tuple[jax.Array, jax.Array]) -> jax.Array:
    """Gaussian blur of a ``(rows, cols, ...)`` image by ``sigma`` (m) with ``pixel = (dx, dy)`` (m)."""
    rows, cols = img.shape[:2]
    br, bc = _blur_matrix(rows, sigma / pixel[1]), _blur_matrix(cols, sigma / pixel[0])
    return jnp.einsum("ri,ij...,cj->rc...", br, img, bc)


def _marker_factor(sensor: SensorModel, marker_shift: jax.Array) -> jax.Array:
    """Brightness factor of the printed dots (1 off the dots) on the camera grid, ``rgb_shape``.

    Area-anti-aliased by supersampling; ``marker_shift`` (``(*rgb_shape, 2)``, m, gripper frame) moves
    the dots with the gel surface.
    """
    rows, cols = sensor.rgb_shape
    dx, dy = sensor.pad_width / cols, sensor.pad_height / rows
    n = _MARKER_SUPERSAMPLE
    offs = (jnp.arange(n) + 0.5) / n - 0.5
    sub = jnp.stack(jnp.meshgrid(offs * dx, -offs * dy), axis=-1).reshape(-1, 2)  # (n*n, 2)
    p = pixel_points(sensor, fine=True) - marker_shift
    p = p[:, :, None, :] + sub  # (rows, cols, n*n, 2)
    pitch = sensor.marker_pitch
    d2 = jnp.sum((p - pitch * jnp.round(p / pitch)) ** 2, axis=-1)
    coverage = jnp.mean(d2 < sensor.marker_radius**2, axis=-1)
    return 1.0 - sensor.marker_darkness * coverage


def _shade(sensor: SensorModel, depth: jax.Array, markers: bool, marker_shift: jax.Array) -> jax.Array:
    """Noise-free ``(*rgb_shape, 3)`` image before the optical blur."""
    rows, cols = sensor.rgb_shape
    pixel = (sensor.pad_width / cols, sensor.pad_height / rows)
    h = _blur(depth, sensor.gel_sigma, pixel)  # membrane displacement toward the camera (m)
    dh_drow, dh_dcol = jnp.gradient(h)
    # Gripper y points up, image rows down.
    normal = jnp.stack([-dh_dcol / pixel[0], dh_drow / pixel[1], jnp.ones_like(h)], axis=-1)
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)

    dirs = jnp.asarray(sensor.light_directions)
    colors = jnp.asarray(sensor.light_colors)
    horiz = dirs[:, :2] / jnp.maximum(jnp.linalg.norm(dirs[:, :2], axis=1, keepdims=True), 1e-12)
    half_diag = 0.5 * jnp.hypot(sensor.pad_width, sensor.pad_height)
    gain = 1.0 + sensor.light_gradient * (pixel_points(sensor, fine=True) @ horiz.T) / half_diag
    lambert = jnp.maximum(normal @ dirs.T, 0.0)  # (rows, cols, L)
    rgb = jnp.asarray(sensor.background) + (gain * lambert) @ colors
    rgb = rgb * (1.0 - sensor.contact_darkening * (h / sensor.penetration_depth))[..., None]
    if markers:
        rgb = rgb * _marker_factor(sensor, marker_shift)[..., None]
    return _blur(rgb, sensor.blur_sigma, pixel)


def render_rgb(
    sensor: SensorModel,
    depth: jax.Array,
    key: jax.Array | None = None,
    *,
    markers: bool = True,
    marker_shift: jax.Array | tuple[float, float] = (0.0, 0.0),
) -> jax.Array:
    """Synthetic GelSight/GelSlim-style camera image of a gel indentation.

    Model, per camera pixel: the indentation ``depth`` is smoothed by a Gaussian of ``gel_sigma`` (the
    elastic gel); its normals (from the depth gradient) are shaded by ``L`` coloured Lambertian
    directional lights on the ``background`` colour, each light brighter on its own side of the pad
    (``light_gradient``); the brightness drops by ``contact_darkening * depth / penetration_depth``; dark
    marker dots multiply it; then Gaussian optical blur (``blur_sigma``), additive Gaussian noise
    (``noise_std``, only when ``key`` is given) and clipping to ``[0, 1]``.

    Args:
        sensor: the pad (its photometric fields).
        depth: ``sensor.rgb_shape`` gel indentation depth (m) on the camera grid, e.g.
            ``render_depth(sensor, obj, X, fine=True)``.
        key: PRNG key for the pixel noise; ``None`` renders noise-free.
        markers: draw the printed marker grid.
        marker_shift: displacement of the marker dots (m, gripper frame), broadcastable to
            ``(*rgb_shape, 2)``: ``(2,)`` for a uniform shear, or a per-pixel field.

    Returns:
        ``(*rgb_shape, 3)`` float32 RGB in ``[0, 1]``.
    """
    shape = sensor.rgb_shape
    depth = jnp.asarray(depth)
    if depth.shape != shape:
        raise InputError(
            f"argument 'depth' must have the camera shape sensor.rgb_shape = {shape}, got {depth.shape};"
            " render it with render_depth(sensor, obj, X, fine=True)"
        )
    marker_shift = jnp.asarray(marker_shift)
    try:
        ok = np.broadcast_shapes(marker_shift.shape, (*shape, 2)) == (*shape, 2)
    except ValueError:
        ok = False
    if not ok:
        raise InputError(f"argument 'marker_shift' must broadcast to {(*shape, 2)}, got shape {marker_shift.shape}")
    return _render_rgb(sensor, depth, key, jnp.broadcast_to(marker_shift, (*shape, 2)), bool(markers))


@functools.partial(jax.jit, static_argnums=4)
def _render_rgb(
    sensor: SensorModel, depth: jax.Array, key: jax.Array | None, marker_shift: jax.Array, markers: bool
) -> jax.Array:
    rgb = _shade(sensor, depth, markers, marker_shift)
    if key is not None:
        rgb = rgb + sensor.noise_std * jax.random.normal(key, rgb.shape, dtype=rgb.dtype)
    return jnp.clip(rgb, 0.0, 1.0).astype(jnp.float32)


def reference_image(sensor: SensorModel, key: jax.Array | None = None, markers: bool = True) -> jax.Array:
    """The no-contact camera image (zero depth; same lighting gradients and markers): ``(*rgb_shape, 3)``.

    With ``key=None`` it is noise-free, like the average of many frames that a real reference is.
    """
    return render_rgb(sensor, jnp.zeros(sensor.rgb_shape), key, markers=markers)


@jax.jit
def render_rgb_frames(sensor: SensorModel, obj: ObjectModel, poses: jax.Array, keys: jax.Array) -> jax.Array:
    """RGB frames of many poses: ``(N, 3)`` relative poses and ``(N,)`` PRNG keys ->
    ``(N, *sensor.rgb_shape, 3)`` float32 in [0, 1] (camera-resolution depth, noise from each key)."""
    return jax.vmap(lambda X, k: render_rgb(sensor, render_depth(sensor, obj, X, fine=True), k))(poses, keys)
