"""Planar geometry: SE(2) poses as ``(x, y, theta)`` arrays, the floor line.

Frames, the same in every module (``docs/architecture.md``): world W has x horizontal and y up. ``g`` is
the gripper pose in W (origin at the centre of the sensor pad, x along the pad's width, y up), ``o`` the
object pose in W and ``X = g^-1 o`` the relative pose (object in the gripper frame). At the library's API
boundary a pose is a ``(..., 3)`` array ``[x, y, theta]`` (metres, radians).

The group operations that residuals, the friction model and the solver's retraction differentiate or run
in their loops (:func:`compose`, :func:`relative`, :func:`between`, :func:`retract`,
:func:`transform_points`, :func:`rotate`) are written out in ``cos`` / ``sin`` arithmetic: jaxlie's ``SE2``
multiplies 2 x 2 matrices, and under ``vmap`` and forward-mode Jacobians each product becomes a batched
``dot`` that XLA cannot fuse with its neighbours (on a CPU every such kernel costs microseconds of launch
overhead). ``tests/test_geometry.py`` checks them against jaxlie in float64; jaxlie (:func:`to_se2`) stays
where nothing is differentiated in a loop (the window's warm start, sensor rendering, gripper commands).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import jaxlie

__all__ = [
    "Floor",
    "to_se2",
    "to_xyt",
    "compose",
    "relative",
    "between",
    "retract",
    "transform_points",
    "rotate",
    "planar_dot",
    "wrap_angle",
    "pose_offset",
    "lowest_point",
    "contact_vertex",
]


def to_se2(pose: jax.Array) -> jaxlie.SE2:
    """``(..., 3)`` ``[x, y, theta]`` -> ``jaxlie.SE2`` with the same batch axes."""
    pose = jnp.asarray(pose)
    return jaxlie.SE2.from_xy_theta(pose[..., 0], pose[..., 1], pose[..., 2])


def to_xyt(pose: jaxlie.SE2) -> jax.Array:
    """``jaxlie.SE2`` -> ``(..., 3)`` ``[x, y, theta]`` with theta in (-pi, pi]."""
    xy = pose.translation()
    theta = pose.rotation().as_radians()
    return jnp.concatenate([xy, theta[..., None]], axis=-1)


def compose(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a * b`` for ``(..., 3)`` poses (broadcasting); the angle wrapped into [-pi, pi)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    xy = transform_points(a, b[..., :2])
    return jnp.concatenate([xy, wrap_angle(a[..., 2:] + b[..., 2:])], axis=-1)


def relative(g: jax.Array, o: jax.Array) -> jax.Array:
    """Relative pose ``X = g^-1 o`` (object in the gripper frame) from ``(..., 3)`` poses in W
    (broadcasting); the angle wrapped into [-pi, pi)."""
    g, o = jnp.asarray(g), jnp.asarray(o)
    xy = rotate(-g[..., 2], o[..., :2] - g[..., :2])
    return jnp.concatenate([xy, wrap_angle(o[..., 2:] - g[..., 2:])], axis=-1)


def between(a: jax.Array, b: jax.Array) -> jax.Array:
    """Tangent-space error ``log(a^-1 b)`` as ``(..., 3)`` ``[vx, vy, omega]`` (jaxlie order).

    Written out rather than ``jaxlie.SE2.log``: in float32 jaxlie's log loses ~1e-3 relative precision
    at angles of a few milliradians, exactly the size of residuals near an optimum. Here
    ``u = [[h cot h, h], [-h, h cot h]] R_a^T (t_b - t_a)`` with ``h = omega / 2`` and a Taylor branch
    (double ``where``) near zero, so values and gradients stay accurate and finite.
    """
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    tx, ty = c * dx + s * dy, -s * dx + c * dy
    omega = wrap_angle(b[..., 2] - a[..., 2])
    h = 0.5 * omega
    small = jnp.abs(h) < 1e-3
    h_safe = jnp.where(small, 1.0, h)
    cot = jnp.where(small, 1.0 - h**2 / 3.0, h_safe / jnp.tan(h_safe))
    return jnp.stack([cot * tx + h * ty, -h * tx + cot * ty, omega], axis=-1)


def retract(a: jax.Array, delta: jax.Array) -> jax.Array:
    """``a * Exp(delta)`` for ``(..., 3)`` poses and tangents ``[vx, vy, omega]`` (jaxlie order, broadcasting):
    the inverse of :func:`between` (``between(a, retract(a, d)) == d``). ``Exp`` moves by
    ``V(omega) [vx, vy]`` with ``V = [[s, -k], [k, s]]``, ``s = sin(omega) / omega``,
    ``k = (1 - cos(omega)) / omega``, by their Taylor series near zero (double ``where``)."""
    a, delta = jnp.asarray(a), jnp.asarray(delta)
    w = delta[..., 2]
    small = jnp.abs(w) < 1e-3
    w_safe = jnp.where(small, 1.0, w)
    sinc = jnp.where(small, 1.0 - w**2 / 6.0, jnp.sin(w_safe) / w_safe)
    cosc = jnp.where(small, 0.5 * w - w**3 / 24.0, (1.0 - jnp.cos(w_safe)) / w_safe)
    vx, vy = delta[..., 0], delta[..., 1]
    step = jnp.stack([sinc * vx - cosc * vy, cosc * vx + sinc * vy], axis=-1)
    return jnp.concatenate([transform_points(a, step), wrap_angle(a[..., 2:] + delta[..., 2:])], axis=-1)


def transform_points(pose: jax.Array, points: jax.Array) -> jax.Array:
    """Map ``(N, 2)`` points from a frame into its parent frame by ``(3,)`` pose -> ``(N, 2)`` (also
    ``(..., 2)`` points by ``(..., 3)`` poses, broadcasting)."""
    return rotate(pose[..., 2], points) + pose[..., :2]


def rotate(theta: jax.Array, vectors: jax.Array) -> jax.Array:
    """``(..., 2)`` vectors turned by ``theta`` (rad; broadcasting against ``vectors[..., 0]``)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    x, y = vectors[..., 0], vectors[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], axis=-1)


def planar_dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """Dot product of ``(..., 2)`` vectors (broadcasting), written out: XLA fuses it, a tiny ``dot`` it
    does not."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def wrap_angle(theta: jax.Array) -> jax.Array:
    """Wrap angles into [-pi, pi)."""
    return (theta + jnp.pi) % (2 * jnp.pi) - jnp.pi


def pose_offset(a: jax.Array, b: jax.Array) -> jax.Array:
    """Coordinate-wise ``a - b`` of ``(..., 3)`` poses ``[x, y, theta]`` (broadcasting), the angle wrapped:
    the offset of grid cells or nearby poses in their common frame (not the SE(2) ``between``)."""
    return jnp.concatenate([a[..., :2] - b[..., :2], wrap_angle(a[..., 2:] - b[..., 2:])], axis=-1)


@jdc.pytree_dataclass
class Floor:
    """The environment: a flat floor line ``{p in W : n . p = height}``.

    Attributes:
        height: offset of the line along its normal, metres (with the normal up, the floor's y).
        normal_angle: direction of the floor normal in W, radians (``pi/2`` = pointing up).
    """

    height: jax.Array | float = 0.0
    normal_angle: jax.Array | float = jnp.pi / 2

    def normal(self) -> jax.Array:
        """``(2,)`` unit normal in W, pointing out of the floor."""
        return jnp.stack([jnp.cos(self.normal_angle), jnp.sin(self.normal_angle)])

    def tangent(self) -> jax.Array:
        """``(2,)`` unit tangent in W (the normal turned by -90 deg, +x for a level floor)."""
        return jnp.stack([jnp.sin(self.normal_angle), -jnp.cos(self.normal_angle)])

    def signed_distance(self, points: jax.Array) -> jax.Array:
        """``(..., 2)`` points in W -> ``(...,)`` signed distance above the floor (m)."""
        return planar_dot(points, self.normal()) - self.height

    def contact_frame(self, point: jax.Array) -> jax.Array:
        """``(..., 2)`` contact point in W -> ``(..., 3)`` contact frame ``c`` (orientation = normal - pi/2,
        so the frame's x is the floor tangent and its y the floor normal)."""
        theta = jnp.broadcast_to(jnp.asarray(self.normal_angle) - jnp.pi / 2, point.shape[:-1])
        return jnp.concatenate([point, theta[..., None]], axis=-1)


def lowest_point(o: jax.Array, hull: jax.Array, floor: Floor) -> tuple[jax.Array, jax.Array]:
    """The object's point closest to the floor.

    Args:
        o: ``(3,)`` object pose in W.
        hull: ``(K, 2)`` convex-hull vertices of the silhouette in the object frame.
        floor: the floor line.

    Returns:
        ``(distance, point)``: signed distance of the lowest point above the floor (m, negative when
        penetrating) and the ``(2,)`` point in W.
    """
    pts = transform_points(o, hull)
    d = floor.signed_distance(pts)
    i = jnp.argmin(d)
    return d[i], pts[i]


def contact_vertex(points: jax.Array, heights: jax.Array, near: jax.Array, band: jax.Array | float) -> jax.Array:
    """Index of the hull vertex that carries a contact: of the vertices within ``band`` (m) of the lowest,
    the one nearest ``near``.

    With a face (nearly) on the floor, several vertices are (nearly) lowest and the plain lowest one jumps
    between them under any rotation; this keeps the contact where it is until another vertex is lower by
    more than ``band``.

    Args:
        points: ``(K, 2)`` hull vertices in W.
        heights: ``(K,)`` their signed distances above the floor (m).
        near: ``(2,)`` the contact point in W.
        band: height band (m).

    Returns:
        ``()`` int32 vertex index.
    """
    offsets = points - near
    candidate = heights <= jnp.min(heights) + band
    return jnp.argmin(jnp.where(candidate, offsets[:, 0] ** 2 + offsets[:, 1] ** 2, jnp.inf))
