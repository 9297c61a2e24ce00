"""Sub-cell tactile measurement: register the observed contact mask to the object's imprint.

The discrete grid resolves the relative pose to a 5 mm / 10 deg cell; within the cell the mask still
says much more. A pixel on the rim of the observed contact region (in contact, with a 4-neighbour that is
not, or the other way round) has its centre about half a pixel inside (or outside) the imprint's
boundary. With ``d(q)`` the signed distance (m, negative inside) of an object-frame point to the imprint
region (the contact face within ``penetration_depth`` of the pad: exactly what a mask pixel tests), the
relative pose ``X`` is the least-squares solution of

    d(X^-1 p_i) = s_i h,   s_i = -1 for rim pixels in contact, +1 for rim pixels out of contact,

``h`` half a pixel, over the rim pixels ``p_i`` (gripper frame) that are not on the pad's border (the pad
clips the imprint there; that edge says nothing about the object). :func:`register` solves it by
Gauss-Newton with Levenberg damping and a Cauchy weight (reconstruction specks), from a start inside the
basin (a grid cell of the discrete MAP). The signed distance is bilinear on a grid, so ``d`` and its
gradient are cheap; with a hundred rim pixels the pose comes out to a fraction of a pixel.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import Face, SensorModel, pixel_points, sample_face

__all__ = ["Imprint", "Registration", "register"]

_MARGIN = 3e-3
"""Free border (m) added around the face heightmap so that the signed distance outside it is exact."""


@jdc.pytree_dataclass
class Imprint:
    """What :func:`register` needs of an object and a sensor.

    Attributes:
        sdf: ``(H, W)`` signed distance (m, negative inside) to the imprint region, at object-frame point
            ``origin + (col, row) * res``.
        origin: ``(2,)``. res: grid pixel size (m).
        pixels: ``(rows, cols, 2)`` gripper-frame pixel centres of the mask (``sensing.sensor.pixel_points``).
        half_pixel: half the mask pixel pitch (m).
    """

    sdf: jax.Array
    origin: jax.Array
    res: jax.Array
    pixels: jax.Array
    half_pixel: jax.Array

    @staticmethod
    def create(obj: ObjectModel, sensor: SensorModel) -> Imprint:
        """The imprint of ``obj`` on ``sensor`` (host-side; raises if no part of the face is sensed)."""
        res = float(obj.face_res)
        pad = int(np.ceil(_MARGIN / res))
        sensed = np.asarray(obj.face_depth) < float(sensor.penetration_depth)
        if not sensed.any():
            raise ValueError(
                f"object {obj.name!r}: no part of its contact face lies within the sensor's penetration_depth "
                f"{float(sensor.penetration_depth)} m"
            )
        region = np.pad(sensed, pad).astype(np.uint8)
        outside = cv2.distanceTransform(1 - region, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        inside = cv2.distanceTransform(region, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        # distanceTransform measures to the nearest pixel centre of the other set; the boundary lies half
        # a grid pixel short of it.
        sdf = np.where(region > 0, -(inside - 0.5), outside - 0.5) * res
        rows, cols = sensor.shape
        pitch = min(float(sensor.pad_width) / cols, float(sensor.pad_height) / rows)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return Imprint(
            sdf=f32(sdf),
            origin=f32(np.asarray(obj.face_origin) - pad * res),
            res=f32(res),
            pixels=f32(pixel_points(sensor)),
            half_pixel=f32(pitch / 2),
        )

    def distance(self, q: jax.Array) -> jax.Array:
        """Signed distance (m) of ``(..., 2)`` object-frame points to the imprint region."""
        return sample_face(Face(self.sdf, self.origin, self.res), q)


class Registration(NamedTuple):
    """Result of :func:`register`.

    X: ``(3,)`` registered relative pose (gripper frame). information: ``(3, 3)`` Gauss-Newton information
    of the rim residuals alone at ``X`` (their sigma taken as ``cauchy_scale``; the prior left out), in
    the coordinates ``[x, y, theta]``. rms: root-mean-square rim residual (m) at ``X``. rim: number of rim
    pixels used. converged: the last step moved less than 1 um / 1e-4 rad and there were at least
    ``min_rim`` rim pixels.
    """

    X: jax.Array
    information: jax.Array
    rms: jax.Array
    rim: jax.Array
    converged: jax.Array

    def fits(self, max_rms: float | jax.Array) -> jax.Array:
        """Whether the mask fits the imprint at ``X``: converged, rim residual at most ``max_rms`` (m)."""
        return (self.rms <= max_rms) & self.converged


def _rim(mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(rows, cols)`` bool mask -> rim weights ``(rows, cols)`` in {0, 1} and sides ``s`` in {-1, +1}.

    The mask is first cleaned by a 3x3 majority vote, so an isolated flipped pixel (sensor noise) does
    not make a rim of its own.
    """
    p = jnp.pad(mask.astype(jnp.float32), 1, mode="edge")
    rows, cols = mask.shape
    votes = sum(p[i : i + rows, j : j + cols] for i in range(3) for j in range(3))
    m = votes >= 5
    p = jnp.pad(m, 1, mode="edge")  # a neighbour beyond the pad border counts as equal: no rim there
    differs = (p[:-2, 1:-1] != m) | (p[2:, 1:-1] != m) | (p[1:-1, :-2] != m) | (p[1:-1, 2:] != m)
    return differs.astype(jnp.float32), jnp.where(m, -1.0, 1.0)


def register(
    imprint: Imprint,
    mask: jax.Array,
    X0: jax.Array,
    iterations: int = 8,
    cauchy_scale: float = 5e-4,
    min_rim: int = 12,
    prior_sigma: tuple[float, float, float] = (2.5e-3, 2.5e-3, 0.09),
    coarse_scale: float | None = 2e-3,
) -> Registration:
    """Register an observed ``(rows, cols)`` contact mask to the imprint, from the relative pose ``X0``.

    Args:
        imprint: the object's :class:`Imprint` on this sensor.
        mask: observed contact mask (bool or {0, 1}).
        X0: ``(3,)`` start (gripper frame), e.g. the discrete MAP cell: within a few mm and ~10 deg.
        iterations: Gauss-Newton steps (static).
        cauchy_scale: Cauchy loss scale (m) on the rim residuals.
        min_rim: fewer rim pixels than this leave the result flagged not converged.
        prior_sigma: ``(3,)`` Gaussian prior (m, m, rad) around ``X0`` (half a grid cell): directions the rim
            does not fix (a strip whose ends the pad cuts off) stay at ``X0``.
        coarse_scale: when given, a first pass of ``iterations`` steps with this Cauchy scale (m) and twice
            ``prior_sigma`` brings a start up to a grid cell off into the basin of the final pass, which a
            fine scale alone reaches from few starts on an L-shaped imprint (``benchmarks/README.md``).
            ``None``: one pass.

    Returns:
        :class:`Registration`; with no rim pixel at all ``X`` is ``X0``. Works under jit and vmap.
    """
    if coarse_scale is not None:
        wide = tuple(2.0 * p for p in prior_sigma)
        X0 = register(imprint, mask, X0, iterations, coarse_scale, min_rim, wide, None).X
    weight, side = _rim(mask)
    target = side * imprint.half_pixel
    pixels = imprint.pixels

    def residuals(X):
        c, s = jnp.cos(X[2]), jnp.sin(X[2])
        d = pixels - X[:2]
        q = jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
        return (imprint.distance(q) - target).ravel()

    w_rim = weight.ravel()
    n_rim = jnp.sum(w_rim)
    X0 = jnp.asarray(X0, jnp.float32)
    prior_info = 1.0 / jnp.square(jnp.asarray(prior_sigma, jnp.float32))

    def cost(X):
        rim = jnp.sum(w_rim * jnp.log1p(jnp.square(residuals(X) / cauchy_scale)))
        return rim + 0.5 * jnp.sum(prior_info * jnp.square(X - X0)) * cauchy_scale**2

    def normal_equations(X):
        r = residuals(X)
        J = jax.jacfwd(residuals)(X)
        w = w_rim / (1.0 + jnp.square(r / cauchy_scale))  # IRLS weight of the Cauchy loss
        return (J * w[:, None]).T @ J, (J * w[:, None]).T @ r

    def body(_, carry):
        X, current, lam, _moved = carry
        H, g = normal_equations(X)
        H = H + jnp.diag(prior_info) * cauchy_scale**2
        g = g + prior_info * (X - X0) * cauchy_scale**2
        step = -jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)), g)
        step = jnp.where(jnp.all(jnp.isfinite(step)), step, 0.0)
        trial = cost(X + step)
        better = trial <= current
        X_new = jnp.where(better, X + step, X)
        moved = jnp.where(better, jnp.maximum(jnp.max(jnp.abs(step[:2])) / 1e-6, jnp.abs(step[2]) / 1e-4), 0.0)
        return X_new, jnp.where(better, trial, current), jnp.where(better, lam * 0.3, lam * 10.0), moved

    start = (X0, cost(X0), jnp.float32(1e-3), jnp.float32(jnp.inf))
    X, _, _, moved = jax.lax.fori_loop(0, iterations, body, start)
    X = jnp.where(n_rim > 0, X, X0)
    r = residuals(X)
    rms = jnp.sqrt(jnp.sum(w_rim * r**2) / jnp.maximum(n_rim, 1.0))
    H, _ = normal_equations(X)
    return Registration(
        X=X,
        information=H / cauchy_scale**2,
        rms=rms,
        rim=n_rim.astype(jnp.int32),
        converged=(moved < 1.0) & (n_rim >= min_rim),
    )
