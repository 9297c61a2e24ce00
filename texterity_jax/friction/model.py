"""Quasi-static planar friction: ellipsoidal limit surface at the grasp, point contact at the floor.

The forward model behind the paper's friction factor ``F_fric``: from the previous gripper, object and
contact state and the next gripper pose it predicts the next object pose and contact point,
``o_i* = f(g_{i-1}, o_{i-1}, c_{i-1}, g_i, V)`` with ``V = (F_max/M_max, mu_max)``; plus a ``lax.scan``
rollout over a gripper trajectory and the fit of ``V`` to logged trajectories.

Model of one step (frames of DESIGN.md: W with y up, floor normal ``n`` and tangent ``t`` from
``geometry.Floor``; the gripper frame's origin is the sensor pad centre):

* Limit surface at the grasp (ellipsoid centred at the pad centre): the object's slip twist in the gripper
  frame ``xi = [omega, vx, vy]`` (``vx, vy``: velocity of the object's point at the gripper origin) is
  parallel to ``[M / M_max^2, Fx / F_max^2, Fy / F_max^2]``, so ``xi = kappa * [r^2 M, Fx, Fy]`` with
  ``r = F_max / M_max`` (1/m) and ``kappa >= 0``: only the ratio matters. ``(M, F)`` is the load of the
  floor force on the grasp; the object slips the way it is pushed.
* Point contact at the floor (no moment about it): ``M = (l_gc x F)_z``, ``l_gc`` the vector from the
  gripper origin to the contact point, ``F = lambda (n + beta t)`` the floor force on the object,
  ``F_N = lambda``, ``F_T = lambda beta``.
* Contact kinematics: zero normal velocity ``v_{c,N} = 0``; stick: ``v_{c,T} = 0`` and
  ``|F_T| <= mu F_N``; slide: ``F_T = -mu F_N sign(v_{c,T})`` (on the cone edge, opposing the slip).

The DESIGN's linear systems, solved in closed form. Write ``p = kappa * lambda * (n + beta t)`` (the scaled
floor force, metres per step). The slip then moves the object's material point at ``c`` by ``A p`` with
``A = I + r^2 m m^T`` and ``m = z x l_gc`` (2x2, symmetric positive definite), and it turns the object by
``r^2 m . p``. Let ``u`` be the displacement the slip must supply: minus the displacement of ``c`` when the
object is carried rigidly by the gripper, minus the start gap of ``c`` above the floor (zero when ``c``
starts on the floor, as the estimator's contact-on-floor factor keeps it; otherwise the step closes the
gap, which keeps long rollouts from drifting). The stick system in ``(omega, kappa, kappa beta)`` is
``A p = u`` plus one decoupled equation for ``omega``; a sliding edge ``beta = sigma mu`` in
``(omega, s, kappa)`` is ``kappa A (n + sigma mu t) = u + s t`` (``s``: tangential contact displacement).
Sherman-Morrison solves the first, one division each edge.

Mode choice, in this order:

1. ``SEPARATE`` when the rigid carry lifts ``c`` off the floor (``n . u < 0``): the gripper is pulling
   away, the free motion needs no force; the object moves rigidly with the gripper.
2. ``STICK`` when ``A^-1 u`` lies in the friction cone.
3. The sliding edge whose solution has ``kappa >= 0`` and slips against its friction force
   (``SLIDE_NEG``: ``beta = +mu``, contact slides toward ``-t``; ``SLIDE_POS``: ``beta = -mu``).
4. ``INCONSISTENT`` when no test passes: the object then moves rigidly with the gripper (no slip, no
   force), and the result is flagged.

Whenever ``n . u >= 0`` exactly one of 2-3 is consistent (up to shared boundaries, where the solutions
agree): the cones ``A C``, ``cone(A e_+, t)`` and ``cone(A e_-, -t)`` (``C`` the friction cone,
``e_+- = n +- mu t``) tile the half-plane ``n . u >= 0`` because ``n.A e_+ + n.A e_- = 2 (1 + r^2 (m.n)^2)
> 0``. So with separation decided by the rigid carry, ``INCONSISTENT`` only flags numerical failure (a
test missing its tolerance); the rigid quasi-static model's real ambiguity is elsewhere: on some
pulling steps (``n . u < 0``) a wedged contact mode is consistent as well as free motion, and the model
chooses free motion, so the step map jumps where a wedging stick meets ``n . u = 0``. Apart from that and
contact switches the map is continuous (stick and slide agree on the cone edge, a zero-force slide agrees
with separation).

Contact switching: when a hull face reaches the floor (another vertex sinks below the contact's vertex),
a loaded object is turned about its contact vertex until the face lies on the floor, a free one is lifted
out of it, and the contact moves to the new vertex (``StepResult.switched``). Pressing a pivoting object
tends to bring a face down, so long rollouts often end on a face, the contact alternating between its ends
while the face stays flat.

Kinematics are exact, the limit surface first order: the object turns by ``omega`` about ``c`` and
``c`` moves by the solved contact displacement, so a sticking contact stays put and a loaded contact ends
on the floor exactly; ``slip_twist`` is the solved slip at the start configuration and matches the
actual change of the relative pose up to second order in the step.

References:
    TEXterity (Continuous Estimator, Eq. limit surface to friction cone, F_fric); Goyal et al. 1989,
    Chavan-Dafle et al. 2018 (limit surfaces).
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import optax
from jax import lax

from texterity_jax.geometry import Floor, between, contact_vertex, planar_dot, rotate, transform_points, wrap_angle

__all__ = [
    "Mode",
    "FrictionParams",
    "DEFAULT_PRIOR",
    "StepResult",
    "Rollout",
    "FrictionData",
    "FitStatus",
    "FitResult",
    "step",
    "rollout",
    "fit_friction",
    "synthetic_data",
    "SWITCH_TOL",
    "CONSISTENCY_RTOL",
    "CONTACT_BAND",
]

SWITCH_TOL = 1e-6
"""Contact switching (m): the contact moves to a new lowest hull vertex once it is this much lower than the
contact's own vertex."""

CONTACT_BAND = 1e-4
"""The contact's vertex (m): of the hull vertices within this of the lowest, the one nearest the contact point
(``geometry.contact_vertex``; F_oc's too). With a face (nearly) on the floor, a band of ``SWITCH_TOL`` let a
contact point or a pose a micrometre off move the vertex to the face's other end, so the step's prediction
(and F_oc) jumped by the face's length and every step of an estimation solve near it was rejected."""

CONSISTENCY_RTOL = 1e-4
"""Slack of the mode tests, relative to the size of the needed slip displacement ``|u|_1``: covers
rounding on the boundaries between modes, where neighbouring solutions agree. Used only where no mode is
consistent without it: stick accepted just outside its cone (force ratio 0.2001 against mu = 0.2) turned the
object 1e-4 rad away from the slide that was consistent."""


class Mode(enum.IntEnum):
    """Contact mode of a step (stored as ``int32``)."""

    NONE = -1
    """No step: entry 0 of a rollout."""
    STICK = 0
    """The contact point stays put; the floor force is inside the friction cone."""
    SLIDE_POS = 1
    """The contact point slides along ``+t`` (floor tangent); the force is on the edge ``beta = -mu``."""
    SLIDE_NEG = 2
    """The contact point slides along ``-t``; the force is on the edge ``beta = +mu``."""
    SEPARATE = 3
    """The gripper carries the contact point off the floor; no force, the object moves with the gripper."""
    INCONSISTENT = 4
    """No mode test passed (numerical failure only, see the module doc); the object moves rigidly with the
    gripper, the force is zero."""


@jdc.pytree_dataclass
class FrictionParams:
    """The physics parameters ``V`` of the paper (both leaves traced: vmap over them freely)."""

    ratio: jax.Array | float
    """``F_max / M_max`` at the grasp (1/m): the largest pure force over the largest pure moment the grasp
    resists before sliding; about 50-300 for objects of a few centimetres."""
    mu: jax.Array | float
    """``mu_max``: friction coefficient between the object and the floor."""

    @staticmethod
    def from_log(log_params: jax.Array) -> FrictionParams:
        """``(2,)`` ``[log ratio, log mu]`` -> parameters (the fit's positive parametrisation)."""
        return FrictionParams(ratio=jnp.exp(log_params[0]), mu=jnp.exp(log_params[1]))

    def to_log(self) -> jax.Array:
        """``(2,)`` ``[log ratio, log mu]``."""
        return jnp.log(jnp.stack([jnp.asarray(self.ratio), jnp.asarray(self.mu)]))


DEFAULT_PRIOR = FrictionParams(ratio=100.0, mu=0.5)
"""Prior (and start point) on ``V`` when none is given, for the estimator and for fitting:
``F_max/M_max = 100`` 1/m (mid-range for grasped objects of a few centimetres, see
``FrictionParams.ratio``), ``mu = 0.5``; priors need not be accurate (paper Sec. III)."""


class StepResult(NamedTuple):
    """One quasi-static step."""

    o_next: jax.Array
    """``(3,)`` object pose in W after the step."""
    c_next: jax.Array
    """``(2,)`` contact point in W after the step: the same material point of the object (for a loaded
    contact, on the floor), or, when the step switched contact, the new lowest hull vertex."""
    mode: jax.Array
    """``()`` int32 ``Mode``."""
    force_dir: jax.Array
    """``(2,)`` unit direction of the floor force on the object, in W; zeros when there is no force
    (``SEPARATE``, ``INCONSISTENT``); the normal for a stick at zero motion."""
    slip_twist: jax.Array
    """``(3,)`` the object's slip in the grasp, ``[omega, vx, vy]`` in the gripper frame at the start of
    the step (paper order, not jaxlie's): ``g^-1 o`` goes to about ``Exp(slip) g^-1 o`` (plus the lift of
    a switching step)."""
    switched: jax.Array
    """``()`` bool: the contact's hull vertex (the lowest before the step; of a face on the floor, the end
    nearest ``c_prev``) is no longer the lowest after the step, by more than ``SWITCH_TOL``: a hull face
    reached the floor. A loaded object is then turned
    about its old contact vertex until the face lies on the floor, and the contact moves to the face's
    other end; a free object is lifted out of the floor and the contact moves to its lowest vertex. (The
    point contact cannot carry both ends of a face; this projection stands in for the second contact.)"""


class Rollout(NamedTuple):
    """A trajectory of ``T`` states; entry ``i > 0`` comes from the step ``i-1 -> i``."""

    object: jax.Array
    """``(T, 3)`` object poses in W, ``object[0] = o0``."""
    contact: jax.Array
    """``(T, 2)`` contact points in W, ``contact[0] = c0``."""
    mode: jax.Array
    """``(T,)`` int32 ``Mode`` of the step that ends at ``i``; ``mode[0] = Mode.NONE``."""
    force_dir: jax.Array
    """``(T, 2)`` floor-force directions in W (see ``StepResult``); ``force_dir[0] = 0``."""
    slip_twist: jax.Array
    """``(T, 3)`` slip twists ``[omega, vx, vy]`` in the gripper frame; ``slip_twist[0] = 0``."""
    switched: jax.Array
    """``(T,)`` bool contact switches (see ``StepResult``); ``switched[0] = False``."""


def _turn_about(pose: jax.Array, angle: jax.Array, pivot: jax.Array) -> jax.Array:
    """``(3,)`` pose in W turned by ``angle`` about the point ``pivot`` ``(2,)`` in W."""
    return jnp.concatenate([pivot + rotate(angle, pose[:2] - pivot), wrap_angle(pose[2:] + angle)])


def _switch_contact(o_prev, c_prev, o_next, moved, loaded, hull, floor: Floor):
    """Contact switching after a step -> ``(o_next, c_next, switched)``.

    Vertex against vertex (robust to a contact point and a pose a little off each other, as in noisy
    estimates): the contact's vertex ``P`` (before the step, of the vertices within ``CONTACT_BAND`` of the
    lowest, the one nearest ``c_prev``) against the lowest vertex after the step. When that is lower by
    more than ``SWITCH_TOL`` a hull face has reached the floor, and the point contact cannot carry its
    second contact. A loaded object is turned about ``P`` until the first vertex on the sinking side is
    level with ``P`` (the face lies on the floor; relative to ``P``, so noise in ``o_prev`` moves both
    alike) and the contact moves to that vertex; a free object is lifted out of the floor along ``n``.
    """
    n, t = floor.normal(), floor.tangent()
    before = transform_points(o_prev, hull)
    old = contact_vertex(before, floor.signed_distance(before), c_prev, CONTACT_BAND)
    vertices = transform_points(o_next, hull)
    dist = floor.signed_distance(vertices)
    low = jnp.argmin(dist)
    switched = dist[low] < dist[old] - SWITCH_TOL

    pivot = vertices[old]
    rel_t, rel_n = planar_dot(vertices - pivot, t), planar_dot(vertices - pivot, n)
    side = jnp.where(rel_t[low] >= 0, 1.0, -1.0)
    sinking = (rel_n < -SWITCH_TOL) & (rel_t * side > 0)
    # angle that levels each sinking vertex with the pivot (0 for the others; no atan2(0, 0) anywhere)
    level = jnp.arctan2(jnp.where(sinking, -rel_n, 0.0), jnp.where(sinking, rel_t * side, 1.0))
    new = jnp.argmax(level)
    turn = switched & loaded & jnp.any(sinking)
    angle = jnp.where(turn, side * level[new], 0.0)
    turned = _turn_about(o_next, angle, pivot)

    lift = jnp.where(switched & ~turn, jnp.maximum(-dist[low], 0.0), 0.0) * n
    o_out = jnp.where(turn, turned, o_next.at[:2].add(lift))
    c_turned = pivot + rotate(angle, vertices[new] - pivot)
    c_out = jnp.where(turn, c_turned, jnp.where(switched, vertices[low] + lift, moved))
    return o_out, c_out, switched


@jax.jit
def step(
    g_prev: jax.Array,
    o_prev: jax.Array,
    c_prev: jax.Array,
    g_next: jax.Array,
    params: FrictionParams,
    hull: jax.Array,
    floor: Floor = Floor(),  # noqa: B008 - an immutable pytree
) -> StepResult:
    """Predict the object pose and contact point after one gripper step (the model of the module doc).

    Args:
        g_prev: ``(3,)`` gripper pose ``[x, y, theta]`` in W at the start of the step.
        o_prev: ``(3,)`` object pose in W at the start.
        c_prev: ``(2,)`` contact point in W at the start (the material point of the object that touches
            the floor; normally on the floor).
        g_next: ``(3,)`` gripper pose in W at the end of the step.
        params: the friction parameters.
        hull: ``(K, 2)`` convex hull of the object's silhouette in the object frame (for contact switching).
        floor: the floor line.

    Returns:
        ``StepResult``; finite for finite inputs, with finite gradients at mode boundaries and at zero
        gripper motion (jit, vmap and differentiate freely).
    """
    dtype = jnp.result_type(g_prev, o_prev, c_prev, g_next, float)
    n, t = floor.normal().astype(dtype), floor.tangent().astype(dtype)
    ratio_sq = jnp.asarray(params.ratio, dtype) ** 2
    mu = jnp.asarray(params.mu, dtype)

    # 2-vectors below are in floor coordinates (along t, along n), where the friction cone is upright.
    omega_grip = wrap_angle(g_next[2] - g_prev[2])  # the gripper's motion g_next g_prev^-1, in W
    lever = c_prev - g_prev[:2]  # l_gc (W)
    v_rigid = g_next[:2] + rotate(omega_grip, lever) - c_prev  # displacement of c carried rigidly (W)
    vt, vn = planar_dot(t, v_rigid), planar_dot(n, v_rigid)
    gap = planar_dot(n, c_prev) - floor.height
    ut, un = -vt, -(vn + gap)  # displacement of c the slip must supply
    mt, mn = -planar_dot(n, lever), planar_dot(t, lever)  # m = z x l_gc, so that (l_gc x F)_z = m . F
    tol = lax.stop_gradient(CONSISTENCY_RTOL * (jnp.abs(ut) + jnp.abs(un)))

    # Stick: A p = u by Sherman-Morrison, accepted inside the cone |F_T| <= mu F_N.
    k = ratio_sq * (mt * ut + mn * un) / (1.0 + ratio_sq * (mt**2 + mn**2))
    pt_stick, pn_stick = ut - k * mt, un - k * mn

    def edge(sigma: float):
        """Sliding edge beta = sigma mu: kappa A e = u + s t with e = (sigma mu, 1) -> kappa, s, solvable."""
        et = sigma * mu
        m_e = mt * et + mn
        ae_t, ae_n = et + ratio_sq * mt * m_e, 1.0 + ratio_sq * mn * m_e
        solvable = jnp.abs(ae_n) > jnp.finfo(dtype).eps
        kappa = un / jnp.where(solvable, ae_n, 1.0)
        return kappa, kappa * ae_t - ut, solvable

    kappa_neg, s_neg, neg_solvable = edge(1.0)  # F_T = +mu F_N: the contact slides toward -t
    kappa_pos, s_pos, pos_solvable = edge(-1.0)

    def loaded_mode(slack, otherwise):
        """The first loaded mode consistent up to ``slack`` (stick, slide toward -t, toward +t), else ``otherwise``."""
        stick_ok = jnp.abs(pt_stick) <= mu * pn_stick + slack
        neg_ok = neg_solvable & (kappa_neg >= -slack) & (s_neg <= slack)
        pos_ok = pos_solvable & (kappa_pos >= -slack) & (-s_pos <= slack)
        return jnp.where(
            stick_ok, Mode.STICK, jnp.where(neg_ok, Mode.SLIDE_NEG, jnp.where(pos_ok, Mode.SLIDE_POS, otherwise))
        )

    # The exactly consistent mode where there is one (the slack would accept a neighbouring mode up to ``tol``
    # outside its cone, whose solution differs in proportion), the slack for rounding on the boundaries.
    mode = jnp.where(un < 0, Mode.SEPARATE, loaded_mode(0.0, loaded_mode(tol, Mode.INCONSISTENT))).astype(jnp.int32)
    stick, neg, pos = mode == Mode.STICK, mode == Mode.SLIDE_NEG, mode == Mode.SLIDE_POS
    loaded = stick | neg | pos

    def pick(on_stick, on_neg, on_pos, otherwise):
        return jnp.where(stick, on_stick, jnp.where(neg, on_neg, jnp.where(pos, on_pos, otherwise)))

    pt = pick(pt_stick, kappa_neg * mu, -kappa_pos * mu, 0.0)  # scaled floor force p = kappa F
    pn = pick(pn_stick, kappa_neg, kappa_pos, 0.0)
    s = pick(0.0, s_neg, s_pos, 0.0)
    v_contact = jnp.where(loaded, s, vt) * t + jnp.where(loaded, -gap, vn) * n  # exact kinematics
    slip_omega = ratio_sq * (mt * pt + mn * pn)
    omega = omega_grip + slip_omega

    # the object turns by omega about c, and c moves by v_contact
    o_next = _turn_about(o_prev, omega, c_prev).at[:2].add(v_contact)

    o_next, c_next, switched = _switch_contact(o_prev, c_prev, o_next, c_prev + v_contact, loaded, hull, floor)

    # force direction: the stick force normalised (double where: the normal at zero force), or an edge
    nonzero = pt_stick**2 + pn_stick**2 > jnp.finfo(dtype).eps ** 4
    st, sn = jnp.where(nonzero, pt_stick, 0.0), jnp.where(nonzero, pn_stick, 1.0)
    norm_stick, norm_edge = jnp.sqrt(st**2 + sn**2), jnp.sqrt(1.0 + mu**2)
    ft = pick(st / norm_stick, mu / norm_edge, -mu / norm_edge, 0.0)
    fn = pick(sn / norm_stick, 1.0 / norm_edge, 1.0 / norm_edge, 0.0)
    slip_twist = jnp.concatenate([slip_omega[None], rotate(-g_prev[2], pt * t + pn * n)])
    return StepResult(
        o_next=o_next,
        c_next=c_next,
        mode=mode,
        force_dir=ft * t + fn * n,
        slip_twist=slip_twist,
        switched=switched,
    )


@jax.jit
def rollout(
    gripper_trajectory: jax.Array,
    o0: jax.Array,
    c0: jax.Array,
    params: FrictionParams,
    hull: jax.Array,
    floor: Floor = Floor(),  # noqa: B008 - an immutable pytree
) -> Rollout:
    """Roll the step model along a gripper trajectory (``lax.scan``).

    Args:
        gripper_trajectory: ``(T, 3)`` gripper poses in W.
        o0: ``(3,)`` object pose in W at ``t = 0``.
        c0: ``(2,)`` contact point in W at ``t = 0``.
        params: friction parameters.
        hull: ``(K, 2)`` object hull in the object frame.
        floor: the floor line.

    Returns:
        ``Rollout`` of ``T`` states. vmap over trajectories (``in_axes=(0, 0, 0, None, None, None)``),
        over parameters (``in_axes=(None, None, None, 0, None, None)``) or both.
    """

    def body(state, grips):
        o, c = state
        res = step(grips[0], o, c, grips[1], params, hull, floor)
        return (res.o_next, res.c_next), res

    _, res = lax.scan(body, (o0, c0), (gripper_trajectory[:-1], gripper_trajectory[1:]))

    def prepend(first, rest):
        return jnp.concatenate([jnp.asarray(first, rest.dtype)[None], rest])

    return Rollout(
        object=prepend(o0, res.o_next),
        contact=prepend(c0, res.c_next),
        mode=prepend(Mode.NONE, res.mode),
        force_dir=prepend(jnp.zeros(2), res.force_dir),
        slip_twist=prepend(jnp.zeros(3), res.slip_twist),
        switched=prepend(False, res.switched),
    )


@jdc.pytree_dataclass
class FrictionData:
    """Logged trajectories for fitting, padded to a common length. Build with ``from_arrays``."""

    gripper: jax.Array
    """``(B, T, 3)`` gripper poses in W."""
    object: jax.Array
    """``(B, T, 3)`` object poses in W (estimated or measured)."""
    contact: jax.Array
    """``(B, T, 2)`` contact points in W."""
    valid: jax.Array
    """``(B, T)`` bool; a step ``t -> t+1`` counts when both ends are valid."""
    hull: jax.Array
    """``(K, 2)`` object hull in the object frame."""
    floor: Floor
    """The floor line."""

    @staticmethod
    def from_arrays(
        gripper,
        object,
        contact,
        hull,
        floor: Floor | None = None,
        valid=None,
    ) -> FrictionData:
        """Validate and pack logs. Entries outside ``valid`` may hold anything (NaN padding included);
        they are replaced by zeros so that masked steps cannot put NaN into gradients.

        Args:
            gripper: ``(B, T, 3)`` gripper poses in W.
            object: ``(B, T, 3)`` object poses in W.
            contact: ``(B, T, 2)`` contact points in W.
            hull: ``(K, 2)`` object hull in the object frame, ``K >= 3``.
            floor: the floor line (default: ``Floor()``, y = 0).
            valid: ``(B, T)`` bool mask (default: all valid).

        Raises:
            ValueError: a shape, dtype or value problem; the message names the field.
        """
        floor = Floor() if floor is None else floor
        if not isinstance(floor, Floor):
            raise ValueError(f"FrictionData.floor: expected a geometry.Floor, got {type(floor).__name__}")
        g = _as_float("gripper", gripper)
        if g.ndim != 3 or g.shape[-1] != 3:
            raise ValueError(f"FrictionData.gripper: expected shape (B, T, 3), got {g.shape}")
        b, t = g.shape[:2]
        if t < 2:
            raise ValueError(f"FrictionData.gripper: need T >= 2 steps per log, got shape {g.shape}")
        o = _as_float("object", object)
        c = _as_float("contact", contact)
        for name, arr, width in (("object", o, 3), ("contact", c, 2)):
            if arr.shape != (b, t, width):
                raise ValueError(
                    f"FrictionData.{name}: expected shape (B, T, {width}) = {(b, t, width)} to match "
                    f"gripper, got {arr.shape}"
                )
        if valid is None:
            mask = np.ones((b, t), dtype=bool)
        else:
            mask = np.asarray(valid)
            if mask.dtype != np.bool_:
                raise ValueError(f"FrictionData.valid: expected a bool array, got dtype {mask.dtype}")
            if mask.shape != (b, t):
                raise ValueError(f"FrictionData.valid: expected shape (B, T) = {(b, t)}, got {mask.shape}")
        if not np.any(mask[:, :-1] & mask[:, 1:]):
            raise ValueError("FrictionData.valid: no two consecutive valid entries, so no step to fit")
        for name, arr in (("gripper", g), ("object", o), ("contact", c)):
            bad = ~np.isfinite(arr).all(axis=-1) & mask
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise ValueError(
                    f"FrictionData.{name}: non-finite value at log {i}, step {j} (marked valid); "
                    "mark it invalid or fix the log"
                )
        h = _as_float("hull", hull)
        if h.ndim != 2 or h.shape[1] != 2 or h.shape[0] < 3:
            raise ValueError(f"FrictionData.hull: expected shape (K, 2) with K >= 3, got {h.shape}")
        if not np.isfinite(h).all():
            raise ValueError("FrictionData.hull: non-finite vertex")

        def pack(arr):
            return jnp.asarray(np.where(mask[..., None], arr, 0.0))

        return FrictionData(
            gripper=pack(g),
            object=pack(o),
            contact=pack(c),
            valid=jnp.asarray(mask),
            hull=jnp.asarray(h),
            floor=floor,
        )


def _as_float(name: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"FrictionData.{name}: expected a numeric array ({exc})") from exc
    return arr


class FitStatus(enum.IntEnum):
    """How ``fit_friction`` ended (stored as ``int32``)."""

    CONVERGED = 0
    """The last Levenberg-Marquardt step was below ``xtol`` (log units)."""
    MAX_ITERS = 1
    """``max_iters`` Levenberg-Marquardt iterations ran without that."""


class FitResult(NamedTuple):
    """Result record of ``fit_friction`` (never raises for a bad fit: read ``status``)."""

    params: FrictionParams
    """The fitted parameters (posterior mode)."""
    std: FrictionParams
    """Standard deviation of each parameter in its own units, from the curvature of the objective (data and
    prior) at the optimum: Gauss-Newton, widened along a parameter whose objective is flatter on one side
    (probed at +-2 std; a one-sided bound such as ``mu`` on stick-only logs). ``std = value * std_log``
    (delta method on the log parametrisation). It assumes residuals of std ``noise``."""
    identified: FrictionParams
    """Bool leaves: ``std / value < identified_rel_std``. A parameter the data do not inform keeps about
    ``prior_log_std`` relative spread (1 by default), far above the threshold."""
    loss_history: jax.Array
    """``(adam_steps + max_iters,)`` objective after each iteration (Adam: at its iterate;
    Levenberg-Marquardt: at the best point so far, so never increasing); entries after the last
    iteration repeat the final value."""
    status: jax.Array
    """``()`` int32 ``FitStatus``."""
    iterations: jax.Array
    """``()`` int32 Adam steps plus Levenberg-Marquardt iterations run (one objective evaluation each; the
    four probes for ``std`` come on top)."""
    residual_rms: jax.Array
    """``()`` RMS of the scaled residual components over the counted steps at the optimum (compare with
    ``noise``)."""
    steps: jax.Array
    """``()`` int32 steps counted: valid, and not on a face (``face_tol``)."""


def _on_face(obj: jax.Array, hull: jax.Array, floor: Floor, face_tol, face_len) -> jax.Array:
    """``(B, T)`` bool: the object pose lies on a face, i.e. a hull vertex at least ``face_len`` from the
    lowest one is within ``face_tol`` of its height above the floor."""
    pts = transform_points(obj[..., None, :], hull)  # (B, T, K, 2)
    height = floor.signed_distance(pts)
    low = jnp.take_along_axis(pts, jnp.argmin(height, axis=-1)[..., None, None], axis=-2)
    far = jnp.sum((pts - low) ** 2, axis=-1) > face_len**2
    near = height - jnp.min(height, axis=-1, keepdims=True) < face_tol
    return jnp.any(far & near, axis=-1)


def _step_residuals(log_params, data: FrictionData, length_scale, counted) -> jax.Array:
    """``(B, T-1, 3)`` SE(2) residuals ``log(o_pred^-1 o_logged)`` (jaxlie order ``[vx, vy, omega]``) with
    translation divided by ``length_scale``; zero where the ``(B, T-1)`` mask ``counted`` is off."""
    params = FrictionParams.from_log(log_params)

    def one(g0, o0, c0, g1, o1):
        pred = step(g0, o0, c0, g1, params, data.hull, data.floor).o_next
        return between(pred, o1)

    res = jax.vmap(jax.vmap(one))(
        data.gripper[:, :-1],
        data.object[:, :-1],
        data.contact[:, :-1],
        data.gripper[:, 1:],
        data.object[:, 1:],
    )
    res = res * jnp.stack([1.0 / length_scale, 1.0 / length_scale, jnp.ones_like(length_scale)])
    return jnp.where(counted[..., None], res, 0.0)


class _FitState(NamedTuple):
    it: jax.Array  # objective evaluations so far
    lm_iters: jax.Array
    trial: jax.Array  # (2,) log-parameters to evaluate next
    opt_state: optax.OptState
    theta: jax.Array  # (2,) best (accepted) log-parameters so far
    objective: jax.Array
    hess: jax.Array  # (2, 2) Gauss-Newton Hessian at theta (data and prior)
    grad: jax.Array  # (2,) gradient at theta
    rss: jax.Array  # sum of squared scaled residuals at theta
    lam: jax.Array  # Levenberg-Marquardt damping
    converged: jax.Array
    probe: jax.Array  # -1 while optimising, then 0..4: the probes of the objective around theta
    rise: jax.Array  # (4,) objective rise at theta +- 2 std_j e_j
    history: jax.Array


def _probe_offsets(hess: jax.Array) -> jax.Array:
    """``(4, 2)``: ``+2 std_j e_j`` then ``-2 std_j e_j`` with the Gauss-Newton std of ``hess``."""
    steps = 2.0 * jnp.sqrt(jnp.diag(jnp.linalg.inv(hess)))
    return jnp.concatenate([jnp.diag(steps), -jnp.diag(steps)])


def _one_sided_std(hess: jax.Array, rise: jax.Array) -> jax.Array:
    """``(2,)`` std of the log-parameters: Gauss-Newton, widened where the objective is flatter on one side.

    A parameter the data bound from one side only (``mu`` on logs that only stick, fitted from a prior
    below the truth, ends on the edge ``mu = max |beta|``) has a steep Gauss-Newton curvature from the
    bounding side and none from the other. With ``rise`` the objective's rise at ``+-2`` Gauss-Newton std
    along each axis, where the flatter side's secant curvature is below ``H_jj`` the std grows by
    ``sqrt(H_jj / secant)``; for a quadratic objective nothing changes.
    """
    std_gn = jnp.sqrt(jnp.diag(jnp.linalg.inv(hess)))
    secant = 2.0 * jnp.minimum(rise[:2], rise[2:]) / (2.0 * std_gn) ** 2
    flatter = jnp.diag(hess) / jnp.maximum(secant, jnp.finfo(secant.dtype).tiny)
    return std_gn * jnp.sqrt(jnp.maximum(flatter, 1.0))


@functools.partial(jax.jit, static_argnames=("adam_steps", "max_iters"))
def _fit(
    theta_prior,
    data,
    counted,
    noise,
    prior_log_std,
    length_scale,
    adam_lr,
    xtol,
    rel_std,
    *,
    adam_steps: int,
    max_iters: int,
):
    """Adam, then Levenberg-Marquardt, then four probes of the objective (for ``_one_sided_std``), all in
    one ``while_loop`` with a single evaluation per iteration (residuals and their forward-mode Jacobian
    at ``trial``), which keeps the compiled program small. Levenberg-Marquardt acceptance is deferred:
    the step proposed in one iteration is evaluated in the next and kept there if it lowers the objective.
    """
    opt = optax.adam(adam_lr)
    dtype = theta_prior.dtype

    def residuals(theta):
        r = _step_residuals(theta, data, length_scale, counted).reshape(-1)
        return r, r

    def body(state: _FitState) -> _FitState:
        jac, r = jax.jacfwd(residuals, has_aux=True)(state.trial)
        prior_res = (state.trial - theta_prior) / prior_log_std
        rss = r @ r
        objective = 0.5 * (rss / noise**2 + prior_res @ prior_res)
        hess = jac.T @ jac / noise**2 + jnp.eye(2, dtype=dtype) / prior_log_std**2
        grad = jac.T @ r / noise**2 + prior_res / prior_log_std
        adam = state.it < adam_steps
        probing = state.probe >= 0
        lm = ~adam & ~probing
        # Adam always moves on; Levenberg-Marquardt keeps the trial only if it is better; probes never.
        accept = adam | (lm & (objective < state.objective))
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        theta, best, hess, grad, rss = (
            keep(state.trial, state.theta),
            keep(objective, state.objective),
            keep(hess, state.hess),
            keep(grad, state.grad),
            keep(rss, state.rss),
        )
        rise = jnp.where(probing, state.rise.at[jnp.maximum(state.probe, 0)].set(objective - best), state.rise)
        lam = jnp.where(lm, jnp.clip(jnp.where(accept, 0.3, 10.0) * state.lam, 1e-9, 1e9), state.lam)
        delta = -jnp.linalg.solve(hess + lam * jnp.diag(jnp.diag(hess)), grad)
        updates, opt_state = opt.update(grad, state.opt_state)
        lm_iters = state.lm_iters + lm
        converged = state.converged | (lm & (jnp.max(jnp.abs(delta)) < xtol))
        probe = jnp.where(probing, state.probe + 1, jnp.where(~adam & (converged | (lm_iters >= max_iters)), 0, -1))
        offsets = _probe_offsets(hess)
        trial = jnp.where(
            adam,
            optax.apply_updates(theta, updates),
            jnp.where(probe >= 0, theta + offsets[jnp.clip(probe, 0, 3)], theta + delta),
        )
        history = state.history.at[state.it].set(best, mode="drop")  # probes land past the end or get reset
        return _FitState(
            state.it + 1, lm_iters, trial, opt_state, theta, best, hess, grad, rss, lam, converged, probe, rise, history
        )

    def cond(state: _FitState) -> jax.Array:
        return state.probe < 4

    inf = jnp.asarray(jnp.inf, dtype)
    init = _FitState(
        it=jnp.asarray(0),
        lm_iters=jnp.asarray(0),
        trial=theta_prior,
        opt_state=opt.init(theta_prior),
        theta=theta_prior,
        objective=inf,
        hess=jnp.eye(2, dtype=dtype),
        grad=jnp.zeros(2, dtype),
        rss=inf,
        lam=jnp.asarray(1e-3, dtype),
        converged=jnp.asarray(False),
        probe=jnp.asarray(-1),
        rise=jnp.zeros(4, dtype),
        history=jnp.zeros(adam_steps + max_iters, dtype),
    )
    final = lax.while_loop(cond, body, init)
    iterations = adam_steps + final.lm_iters
    history = jnp.where(jnp.arange(adam_steps + max_iters) < iterations, final.history, final.objective)
    std_log = _one_sided_std(final.hess, final.rise)
    value = jnp.exp(final.theta)
    n_res = 3 * jnp.sum(counted)
    return FitResult(
        params=FrictionParams.from_log(final.theta),
        std=FrictionParams(ratio=value[0] * std_log[0], mu=value[1] * std_log[1]),
        identified=FrictionParams(ratio=std_log[0] < rel_std, mu=std_log[1] < rel_std),
        loss_history=history,
        status=jnp.where(final.converged, FitStatus.CONVERGED, FitStatus.MAX_ITERS).astype(jnp.int32),
        iterations=iterations.astype(jnp.int32),
        residual_rms=jnp.sqrt(final.rss / n_res),
        steps=jnp.sum(counted).astype(jnp.int32),
    )


def fit_friction(
    data: FrictionData,
    prior: FrictionParams,
    *,
    prior_log_std: float = 1.0,
    noise: float = 0.02,
    length_scale: float | None = None,
    adam_steps: int = 100,
    adam_lr: float = 0.05,
    max_iters: int = 50,
    xtol: float = 1e-5,
    identified_rel_std: float = 0.2,
    face_tol: float | None = 2e-3,
    face_len: float = 3e-3,
) -> FitResult:
    """Fit ``V = (F_max/M_max, mu)`` to logged trajectories by one-step prediction.

    Objective (a negative log-posterior in ``theta = [log ratio, log mu]``, so both stay positive)::

        0.5 * sum_valid |r_bt / noise|^2 + 0.5 * |(theta - log prior) / prior_log_std|^2,
        r_bt = log(step(g_bt, o_bt, c_bt, g_b,t+1).o_next^-1 o_b,t+1)  with [vx, vy] / length_scale.

    Dividing translation by ``length_scale`` (default ``l_obj / 2`` from the hull, as in the paper's
    normalised error ``e_rot + e_trn / (l_obj / 2)``) makes a rotation error of one radian and a
    displacement of half the object weigh the same. ``adam_steps`` of optax Adam (robust from a far
    prior; the residuals are only piecewise smooth in ``theta`` where modes switch) are followed by
    Levenberg-Marquardt (the 2x2 Gauss-Newton system with forward-mode Jacobians) to convergence, then
    four probes of the objective for the std (see ``FitResult.std``); all in one jitted ``while_loop``.
    This function validates its arguments on the host and is not itself jittable; vmap over logs by
    stacking them into ``data``.

    ``identified`` uses ``std / value < identified_rel_std`` (default 0.2: the data pin the value to 20 %
    at one std); with the default weak prior a parameter the data do not inform reports about 100 %.

    Args:
        data: the logs (``FrictionData.from_arrays``).
        prior: prior parameters (also the start point).
        prior_log_std: prior std of each log-parameter (1.0: weak, a factor e).
        noise: std of one scaled residual component (radians, or length_scale units), e.g. 0.02 for about
            1 deg / 0.4 mm on a 4 cm object; it weighs the data against the prior and scales ``std``.
        length_scale: metres per radian in the residual (default ``l_obj / 2``).
        adam_steps, adam_lr: the Adam warm-up (log units).
        max_iters, xtol: Levenberg-Marquardt limit and step tolerance (log units).
        identified_rel_std: a parameter is ``identified`` when ``std / value`` is below this.
        face_tol, face_len: leave out steps where the logged object lies on a face at either end (a hull
            vertex at least ``face_len`` (m) from the lowest one within ``face_tol`` (m) of its height);
            ``None`` counts every valid step. There the point contact holds only through the geometric
            projection of ``StepResult.switched``, not through friction, and pose noise of 1 mm / 1 deg
            biased the fitted ratio by 9-31 % on the built-in objects when such steps counted.

    Raises:
        ValueError: a non-positive or non-finite prior, or no step left to count.

    Returns:
        ``FitResult``.
    """
    for name in ("ratio", "mu"):
        value = np.asarray(getattr(prior, name))
        if not (np.all(np.isfinite(value)) and np.all(value > 0)):
            raise ValueError(f"fit_friction: prior.{name} must be positive and finite, got {value}")
    if length_scale is None:
        hull = data.hull
        length_scale = 0.5 * jnp.max(jnp.linalg.norm(hull[:, None] - hull[None], axis=-1))
    counted = data.valid[:, :-1] & data.valid[:, 1:]
    if face_tol is not None:
        face = _on_face(data.object, data.hull, data.floor, face_tol, face_len)
        counted = counted & ~face[:, :-1] & ~face[:, 1:]
    if not bool(jnp.any(counted)):
        raise ValueError(
            "fit_friction: no valid step off a face is left to fit; check data.valid or pass face_tol=None"
        )
    dtype = data.object.dtype
    return _fit(
        prior.to_log().astype(dtype),
        data,
        counted,
        jnp.asarray(noise, dtype),
        jnp.asarray(prior_log_std, dtype),
        jnp.asarray(length_scale, dtype),
        jnp.asarray(adam_lr, dtype),
        jnp.asarray(xtol, dtype),
        jnp.asarray(identified_rel_std, dtype),
        adam_steps=adam_steps,
        max_iters=max_iters,
    )


def synthetic_data(
    seed: int | np.random.Generator,
    params: FrictionParams,
    hull,
    n_logs: int,
    n_steps: int,
    floor: Floor | None = None,
    *,
    grasp_depth: tuple[float, float] = (0.01, 0.04),
    step_length: float = 1e-3,
    step_angle: float = float(np.deg2rad(1.0)),
    lift: float = 0.25,
    noise_trn: float = 0.0,
    noise_rot: float = 0.0,
) -> tuple[FrictionData, Rollout]:
    """Logs made by the model itself: for tests, benchmarks, and for checking that a planned motion
    identifies the parameters before recording it. Inputs are drawn on the host (NumPy); the rollouts
    run as one vmapped ``rollout``.

    Each log starts with a random grasp: the gripper tilted by up to 0.3 rad from the floor, the object
    at a uniform orientation in the grasp with its lowest point on the floor, and the pad centre a random
    point inside the silhouette about ``grasp_depth`` above the floor (the best of 32 draws). The gripper
    then moves by i.i.d. steps in the floor frame: tangential ``U(-1, 1) * step_length``, normal
    ``U(-1, lift) * step_length`` (mostly pressing), rotation ``U(-1, 1) * step_angle``.

    Args:
        seed: NumPy seed or generator.
        params: the true parameters.
        hull: ``(K, 2)`` object hull in the object frame.
        n_logs, n_steps: ``B`` logs of ``T`` poses each.
        floor: the floor line (default ``Floor()``).
        grasp_depth: range of the pad centre's height above the floor at the start (m).
        step_length, step_angle: gripper step scale (m, rad).
        lift: largest upward normal step, as a fraction of ``step_length``.
        noise_trn, noise_rot: std of the Gaussian noise put on the logged object poses (m on x, y; rad on
            theta) and on the logged contacts (m, along the floor).

    Returns:
        ``(data, truth)``: the (noisy) ``FrictionData`` and the noise-free ``Rollout`` with ``(B, T, ...)``
        leaves.
    """
    rng = np.random.default_rng(seed)
    floor = Floor() if floor is None else floor
    hull_np = np.asarray(hull, dtype=np.float64)
    angle, height = float(floor.normal_angle), float(floor.height)
    n, t = np.array([np.cos(angle), np.sin(angle)]), np.array([np.sin(angle), -np.cos(angle)])
    n_draws = 32

    theta_g = angle - np.pi / 2 + rng.uniform(-0.3, 0.3, n_logs)
    theta_o = theta_g[:, None] + rng.uniform(-np.pi, np.pi, (n_logs, n_draws))
    turned = np.stack([np.zeros_like(theta_o), np.zeros_like(theta_o), theta_o], axis=-1)
    rotated = np.asarray(transform_points(turned[..., None, :], hull_np), dtype=np.float64)  # (B, draws, K, 2)
    lowest = np.take_along_axis(rotated, np.argmin(rotated @ n, axis=-1)[..., None, None], axis=2)[:, :, 0]
    offset = height * n - lowest  # puts the lowest point on the floor
    weights = rng.dirichlet(np.ones(len(hull_np)), (n_logs, n_draws))
    pad = np.einsum("bdk,bdkx->bdx", weights, rotated) + offset
    depth = pad @ n - height
    best = np.argmin(np.abs(depth - rng.uniform(*grasp_depth, (n_logs, 1))), axis=1)
    pick = np.arange(n_logs), best
    o0 = np.concatenate([offset[pick], theta_o[pick][:, None]], axis=-1)
    c0 = lowest[pick] + offset[pick]

    inc = (
        np.stack([rng.uniform(-1, 1, (n_logs, n_steps - 1)), rng.uniform(-1, lift, (n_logs, n_steps - 1))], axis=-1)
        * step_length
    )
    xy = pad[pick][:, None] + np.concatenate(
        [np.zeros((n_logs, 1, 2)), np.cumsum(inc[..., :1] * t + inc[..., 1:] * n, axis=1)], axis=1
    )
    turn = np.cumsum(rng.uniform(-1, 1, (n_logs, n_steps - 1)) * step_angle, axis=1)
    theta = theta_g[:, None] + np.concatenate([np.zeros((n_logs, 1)), turn], axis=1)
    gripper = np.concatenate([xy, theta[..., None]], axis=-1)
    truth = _rollout_batch(jnp.asarray(gripper), jnp.asarray(o0), jnp.asarray(c0), params, jnp.asarray(hull_np), floor)

    obj = np.asarray(truth.object) + np.array([noise_trn, noise_trn, noise_rot]) * rng.standard_normal(
        (n_logs, n_steps, 3)
    )
    con = np.asarray(truth.contact) + noise_trn * rng.standard_normal((n_logs, n_steps, 1)) * t
    return FrictionData.from_arrays(gripper, obj, con, hull_np, floor), truth


_rollout_batch = jax.jit(jax.vmap(rollout, in_axes=(0, 0, 0, None, None, None)))
"""``rollout`` vmapped over (gripper trajectory, o0, c0)."""
