"""Quasi-static planar friction: a limit surface at the grasp (ellipsoid or p-norm), point contact at the floor.

The forward model behind the paper's friction factor ``F_fric``: from the previous gripper, object and
contact state and the next gripper pose it predicts the next object pose and contact point,
``o_i* = f(g_{i-1}, o_{i-1}, c_{i-1}, g_i, V)`` with ``V = (F_max/M_max, mu_max)``, plus a ``lax.scan``
rollout over a gripper trajectory (``(T, 3)`` poses in, ``(T, ...)`` states out) and the library's one
default prior on ``V`` (:data:`PRIOR`). Poses are ``(3,)`` ``[x, y, theta]`` and contact points ``(2,)``,
in W, metres and radians; ``F_max/M_max`` is in 1/m, ``mu`` has no unit.

Model of one step (frames as in the package docstring of ``texterity_jax``: W with x horizontal, y up;
the gripper frame's origin at the sensor pad centre; floor normal ``n`` and tangent ``t`` from
``geometry.Floor``):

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

Each mode is a small linear system, solved in closed form (no iterative solve, so the step is cheap to
vmap and to differentiate). Write ``p = kappa * lambda * (n + beta t)`` (the scaled
floor force, metres per step). The slip then moves the object's material point at ``c`` by ``A p`` with
``A = I + r^2 m m^T`` and ``m = z x l_gc`` (2x2, symmetric positive definite), and it turns the object by
``r^2 m . p``. Let ``u`` be the displacement the slip must supply: minus the displacement of ``c`` when the
object is carried rigidly by the gripper, minus the start gap of ``c`` above the floor (zero when ``c``
starts on the floor, as the estimator's contact-on-floor factor keeps it; otherwise the step closes the
gap, which keeps long rollouts from drifting). The stick system in ``(omega, kappa, kappa beta)`` is
``A p = u`` plus one decoupled equation for ``omega``; a sliding edge ``beta = sigma mu`` in
``(omega, s, kappa)`` is ``kappa A (n + sigma mu t) = u + s t`` (``s``: tangential contact displacement).
Sherman-Morrison solves the first, one division each edge. An edge whose ``A e`` lies along the floor
(``|n . A e|`` within :data:`EDGE_BAND` of ``|A e|``) makes the model ill-posed, its force scale unbounded;
there the division is regularised (:func:`_edge_kappa`) and the mode still chosen by the exact solve.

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

Limit surfaces: the ellipsoid above is the default (``FrictionParams.exponent = None``) and the
estimator's. A real grasp need not be one: MuJoCo's joint friction, for one, limits the moment and each
force component independently, a box. ``FrictionParams.exponent = p`` selects the p-norm surface
``|[ratio M, F_a, F_b]|_p = F_max`` with the force in the object's axes ``a, b`` (at ``p = 2`` the same
ellipsoid; as ``p`` grows, the box). Its slip is the surface's normal ``sign(w) |w|^(p-1)`` at the load
``w``, no longer linear in the load, so the stick force is found by bisection on its direction inside
the friction cone and polished by one Newton step (whose derivative is the implicit function theorem's);
the sliding edges stay a division each and the mode order and tests are the ellipsoid's. The p-norm path
is exact to float rounding and differentiable in ``ratio``, ``mu`` and ``p``.

References:
    TEXterity (Continuous Estimator, Eq. limit surface to friction cone, F_fric); Goyal et al. 1989,
    Chavan-Dafle et al. 2018 (limit surfaces).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
from jax import lax

from texterity_jax.geometry import Floor, contact_vertex, planar_dot, rotate, transform_points, wrap_angle

__all__ = [
    "Mode",
    "FrictionParams",
    "PRIOR",
    "StepResult",
    "Rollout",
    "step",
    "rollout",
    "SWITCH_TOL",
    "CONSISTENCY_RTOL",
    "CONTACT_BAND",
    "EDGE_BAND",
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


EDGE_BAND = 0.05
"""A sliding edge whose slip moves the contact within this (the sine of the angle) of the floor's tangent has
its force scale regularised (:func:`_edge_kappa`): there the quasi-static model is ill-posed (a slip along the
floor needs no press, so the press leaves the force undetermined) and the exact scale ``u_n / d_n`` and its
derivative grow without bound, enough to make an estimation window's normal equations indefinite in float32."""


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
    exponent: jax.Array | float | None = None
    """The limit surface's shape: ``None`` the ellipsoid (closed form, the estimator's default), a number
    ``p > 1`` the p-norm surface ``|[ratio M, F_a, F_b]|_p = F_max`` in the object's axes: 2 is the same
    ellipsoid, a large ``p`` tends to the box of independent joint limits (module doc, "Limit surfaces")."""

    @staticmethod
    def from_log(log_params: jax.Array) -> FrictionParams:
        """``(2,)`` ``[log ratio, log mu]`` (the ellipsoid), or ``(3,)`` with ``log(p - 1)`` (the p-norm
        surface) -> parameters: the fit's unconstrained parametrisation."""
        exponent = None if log_params.shape[-1] == 2 else 1.0 + jnp.exp(log_params[2])
        return FrictionParams(ratio=jnp.exp(log_params[0]), mu=jnp.exp(log_params[1]), exponent=exponent)

    def to_log(self) -> jax.Array:
        """``(2,)`` ``[log ratio, log mu]``, with ``log(p - 1)`` appended for a p-norm surface: ``(3,)``."""
        log = jnp.log(jnp.stack([jnp.asarray(self.ratio), jnp.asarray(self.mu)]))
        if self.exponent is None:
            return log
        return jnp.concatenate([log, jnp.log(jnp.asarray(self.exponent) - 1.0)[None]])


PRIOR = FrictionParams(ratio=100.0, mu=0.5)
"""The library's default prior on ``V`` (and start point of a fit), for the estimator and for fitting:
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


class _Load(NamedTuple):
    """The limit surface's answer for one step, in floor coordinates ``(along t, along n)``."""

    mode: jax.Array
    """``()`` int32 ``Mode``."""
    slip: jax.Array
    """``(2,)`` the slip's translation at the pad centre (m per step)."""
    slip_omega: jax.Array
    """``()`` the slip's rotation (rad per step)."""
    s: jax.Array
    """``()`` the contact's tangential displacement (m; 0 unless sliding)."""
    force_dir: jax.Array
    """``(2,)`` unit floor-force direction (zeros without force)."""


def _choose_mode(un, tol, stick_ok, neg, pos):
    """The step's mode (module doc, "Mode choice") and ``pick(on_stick, on_neg, on_pos, otherwise)``, which
    selects the value of that mode: the same for every limit surface.

    ``stick_ok(slack)``: the stick solution lies in the friction cone up to ``slack``; ``neg`` and ``pos``:
    ``(kappa, s, solvable)`` of the sliding edges ``beta = +mu`` (toward -t) and ``beta = -mu``.
    """
    (kappa_neg, s_neg, neg_solvable), (kappa_pos, s_pos, pos_solvable) = neg, pos

    def loaded_mode(slack, otherwise):
        """The first loaded mode consistent up to ``slack`` (stick, slide toward -t, toward +t), else ``otherwise``."""
        stick = stick_ok(slack)
        neg_ok = neg_solvable & (kappa_neg >= -slack) & (s_neg <= slack)
        pos_ok = pos_solvable & (kappa_pos >= -slack) & (-s_pos <= slack)
        return jnp.where(
            stick, Mode.STICK, jnp.where(neg_ok, Mode.SLIDE_NEG, jnp.where(pos_ok, Mode.SLIDE_POS, otherwise))
        )

    # The exactly consistent mode where there is one (the slack would accept a neighbouring mode up to ``tol``
    # outside its cone, whose solution differs in proportion), the slack for rounding on the boundaries.
    mode = jnp.where(un < 0, Mode.SEPARATE, loaded_mode(0.0, loaded_mode(tol, Mode.INCONSISTENT))).astype(jnp.int32)
    stick, neg_mode, pos_mode = mode == Mode.STICK, mode == Mode.SLIDE_NEG, mode == Mode.SLIDE_POS

    def pick(on_stick, on_neg, on_pos, otherwise):
        return jnp.where(stick, on_stick, jnp.where(neg_mode, on_neg, jnp.where(pos_mode, on_pos, otherwise)))

    return mode, pick


def _edge_kappa(un, d, dtype) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A sliding edge whose slip moves the contact by ``kappa d`` (``(2,)`` floor coordinates), needing the
    normal displacement ``un``: ``(exact, regularised, solvable)`` force scales. ``exact = un / d_n`` decides
    the mode; ``regularised`` is the same wherever ``|d_n| >= EDGE_BAND |d|``, and inside that band divides by
    ``|d_n|`` held smoothly (C1) above half the band, so the step stays bounded and differentiable where
    ``d_n`` crosses zero. ``solvable``: ``d_n`` is not zero."""
    solvable = jnp.abs(d[1]) > jnp.finfo(dtype).eps
    exact = un / jnp.where(solvable, d[1], 1.0)
    size_sq = d @ d
    nonzero = size_sq > jnp.finfo(dtype).tiny
    band = jnp.where(nonzero, EDGE_BAND * jnp.sqrt(jnp.where(nonzero, size_sq, 1.0)), 1.0)
    a = jnp.abs(d[1])
    held = jnp.where(d[1] >= 0, 1.0, -1.0) * (0.5 * band + 0.5 * a**2 / band)
    return exact, un / jnp.where(a >= band, d[1], held), solvable


def _ellipsoid_load(ut, un, mt, mn, params: FrictionParams, tol, dtype) -> _Load:
    """The ellipsoid's modes in closed form (module doc): Sherman-Morrison for stick, a division per edge."""
    ratio_sq = jnp.asarray(params.ratio, dtype) ** 2
    mu = jnp.asarray(params.mu, dtype)

    # Stick: A p = u by Sherman-Morrison, accepted inside the cone |F_T| <= mu F_N.
    k = ratio_sq * (mt * ut + mn * un) / (1.0 + ratio_sq * (mt**2 + mn**2))
    pt_stick, pn_stick = ut - k * mt, un - k * mn

    def edge(sigma: float):
        """Sliding edge beta = sigma mu: kappa A e = u + s t with e = (sigma mu, 1) -> the mode test's
        (kappa, s, solvable) and the regularised (kappa, s) (:func:`_edge_kappa`)."""
        et = sigma * mu
        m_e = mt * et + mn
        ae_t, ae_n = et + ratio_sq * mt * m_e, 1.0 + ratio_sq * mn * m_e
        exact, kappa, solvable = _edge_kappa(un, jnp.stack([ae_t, ae_n]), dtype)
        return (exact, exact * ae_t - ut, solvable), (kappa, kappa * ae_t - ut)

    neg, (kappa_neg, s_neg) = edge(1.0)  # F_T = +mu F_N: the contact slides toward -t
    pos, (kappa_pos, s_pos) = edge(-1.0)

    mode, pick = _choose_mode(
        un,
        tol,
        lambda slack: jnp.abs(pt_stick) <= mu * pn_stick + slack,  # inside the cone |F_T| <= mu F_N
        neg,
        pos,
    )

    pt = pick(pt_stick, kappa_neg * mu, -kappa_pos * mu, 0.0)  # scaled floor force p = kappa F
    pn = pick(pn_stick, kappa_neg, kappa_pos, 0.0)
    s = pick(0.0, s_neg, s_pos, 0.0)
    slip_omega = ratio_sq * (mt * pt + mn * pn)

    # force direction: the stick force normalised (double where: the normal at zero force), or an edge
    nonzero = pt_stick**2 + pn_stick**2 > jnp.finfo(dtype).eps ** 4
    st, sn = jnp.where(nonzero, pt_stick, 0.0), jnp.where(nonzero, pn_stick, 1.0)
    norm_stick, norm_edge = jnp.sqrt(st**2 + sn**2), jnp.sqrt(1.0 + mu**2)
    ft = pick(st / norm_stick, mu / norm_edge, -mu / norm_edge, 0.0)
    fn = pick(sn / norm_stick, 1.0 / norm_edge, 1.0 / norm_edge, 0.0)
    return _Load(mode, jnp.stack([pt, pn]), slip_omega, s, jnp.stack([ft, fn]))


_BISECTIONS = 32
"""Bisection steps for the stick force of a p-norm surface on ``[-mu, mu]``: below float32 resolution."""


def _pnorm_flow(force, m, axes, ratio, exponent):
    """The p-norm surface's slip for a floor force ``(2,)`` (floor coordinates), up to a positive scale.

    The load on the grasp is ``w = [ratio M, F . a, F . b]`` (``M = m . F``, the moment about the pad
    centre; ``a, b`` the object's axes, ``axes (2, 2)``); the surface is ``|w|_p = F_max``, and the slip is
    its normal ``sign(w) |w|^(p-1)`` (w scaled by its largest entry first, so no power overflows).
    Returns ``(displacement (2,), translation (2,), omega)``: the slip's displacement of the contact point,
    its translation at the pad centre and its rotation.
    """
    w = jnp.stack([ratio * (m @ force), axes[0] @ force, axes[1] @ force])
    scale = jnp.max(jnp.abs(w))
    w = w / jnp.where(scale > 0, scale, 1.0)
    nonzero = w != 0
    magnitude = jnp.where(nonzero, jnp.exp((exponent - 1.0) * jnp.log(jnp.where(nonzero, jnp.abs(w), 1.0))), 0.0)
    normal = jnp.sign(w) * magnitude
    translation = normal[1] * axes[0] + normal[2] * axes[1]
    omega = ratio * normal[0]
    return translation + omega * m, translation, omega


def _clockwise(a, b):
    """Clockwise angle from ``a`` to ``b`` (2-vectors), in ``[0, 2 pi)``."""
    return jnp.mod(jnp.arctan2(a[1] * b[0] - a[0] * b[1], a @ b), 2 * jnp.pi)


def _pnorm_load(ut, un, mt, mn, params: FrictionParams, axes, tol, dtype) -> _Load:
    """The p-norm surface's modes: a sliding edge in closed form as for the ellipsoid; stick by bisection
    for the force direction ``(beta, 1)`` whose slip displaces the contact along ``u`` (the slip's
    direction turns monotonically with the force's, since it is the gradient of a convex function of the
    force), then one Newton step, which polishes it and makes gradients follow the implicit function theorem."""
    ratio = jnp.asarray(params.ratio, dtype)
    mu = jnp.asarray(params.mu, dtype)
    p = jnp.asarray(params.exponent, dtype)
    m = jnp.stack([mt, mn])
    u = jnp.stack([ut, un])
    moving = u @ u > jnp.finfo(dtype).tiny
    u_dir = jnp.where(moving, u, jnp.stack([jnp.zeros((), dtype), jnp.ones((), dtype)]))

    def flow(beta):
        return _pnorm_flow(jnp.stack([beta, jnp.ones_like(beta)]), m, axes, ratio, p)

    lo_flow, hi_flow = flow(-mu)[0], flow(mu)[0]
    sweep, target = _clockwise(lo_flow, hi_flow), _clockwise(lo_flow, u_dir)

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        short = _clockwise(lo_flow, flow(mid)[0]) < target
        return jnp.where(short, mid, lo), jnp.where(short, hi, mid)

    lo, hi = lax.fori_loop(0, _BISECTIONS, bisect, (-mu, mu))
    beta0 = lax.stop_gradient(0.5 * (lo + hi))

    def misfit(beta):
        d = flow(beta)[0]
        return (d[0] * u_dir[1] - d[1] * u_dir[0]) / jnp.sqrt(d @ d)

    value, slope = jax.jvp(misfit, (beta0,), (jnp.ones_like(beta0),))
    slope = lax.stop_gradient(jnp.where(jnp.abs(slope) > jnp.finfo(dtype).eps, slope, 1.0))
    beta = beta0 - value / slope  # a Newton step: the bisection polished, and the implicit gradient backward
    d_stick, v_stick, w_stick = flow(beta)
    kappa_stick = (u @ d_stick) / (d_stick @ d_stick)

    def edge(sigma: float):
        d, v, w = flow(sigma * mu)
        exact, kappa, solvable = _edge_kappa(un, d, dtype)
        return (exact, exact * d[0] - ut, solvable), (kappa * d[0] - ut, kappa * v, kappa * w)

    neg, (s_neg, v_neg, w_neg) = edge(1.0)
    pos, (s_pos, v_pos, w_pos) = edge(-1.0)
    u_norm = jnp.sqrt(u @ u)

    def stick_ok(slack):
        angle_slack = slack / jnp.maximum(u_norm, jnp.finfo(dtype).tiny)
        return (target <= sweep + angle_slack) | (2 * jnp.pi - target <= angle_slack) | ~moving

    mode, pick = _choose_mode(un, tol, stick_ok, neg, pos)

    slip = pick(kappa_stick * v_stick, v_neg, v_pos, jnp.zeros(2, dtype))
    slip_omega = pick(kappa_stick * w_stick, w_neg, w_pos, 0.0)
    s = pick(0.0, s_neg, s_pos, 0.0)
    f_stick = jnp.stack([beta, jnp.ones_like(beta)])
    norm_edge = jnp.sqrt(1.0 + mu**2)
    ft = pick(beta / jnp.sqrt(f_stick @ f_stick), mu / norm_edge, -mu / norm_edge, 0.0)
    fn = pick(1.0 / jnp.sqrt(f_stick @ f_stick), 1.0 / norm_edge, 1.0 / norm_edge, 0.0)
    return _Load(mode, slip, slip_omega, s, jnp.stack([ft, fn]))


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
        params: the friction parameters; ``params.exponent`` ``None`` is the ellipsoid (closed form), a
            number the p-norm surface (module doc, "Limit surfaces").
        hull: ``(K, 2)`` convex hull of the object's silhouette in the object frame (for contact switching).
        floor: the floor line.

    Returns:
        ``StepResult``; finite for finite inputs, with finite gradients at mode boundaries and at zero
        gripper motion (jit, vmap and differentiate freely).
    """
    dtype = jnp.result_type(g_prev, o_prev, c_prev, g_next, float)
    n, t = floor.normal().astype(dtype), floor.tangent().astype(dtype)

    # 2-vectors below are in floor coordinates (along t, along n), where the friction cone is upright.
    omega_grip = wrap_angle(g_next[2] - g_prev[2])  # the gripper's motion g_next g_prev^-1, in W
    lever = c_prev - g_prev[:2]  # l_gc (W)
    v_rigid = g_next[:2] + rotate(omega_grip, lever) - c_prev  # displacement of c carried rigidly (W)
    vt, vn = planar_dot(t, v_rigid), planar_dot(n, v_rigid)
    gap = planar_dot(n, c_prev) - floor.height
    ut, un = -vt, -(vn + gap)  # displacement of c the slip must supply
    mt, mn = -planar_dot(n, lever), planar_dot(t, lever)  # m = z x l_gc, so that (l_gc x F)_z = m . F
    tol = lax.stop_gradient(CONSISTENCY_RTOL * (jnp.abs(ut) + jnp.abs(un)))

    if params.exponent is None:
        load = _ellipsoid_load(ut, un, mt, mn, params, tol, dtype)
    else:
        # the object's axes in floor coordinates: the p-norm surface is not isotropic in the force
        a = jnp.stack([jnp.cos(o_prev[2]), jnp.sin(o_prev[2])])
        b = jnp.stack([-a[1], a[0]])
        axes = jnp.stack(
            [jnp.stack([planar_dot(t, a), planar_dot(n, a)]), jnp.stack([planar_dot(t, b), planar_dot(n, b)])]
        )
        load = _pnorm_load(ut, un, mt, mn, params, axes, tol, dtype)
    mode = load.mode
    loaded = (mode == Mode.STICK) | (mode == Mode.SLIDE_NEG) | (mode == Mode.SLIDE_POS)
    v_contact = jnp.where(loaded, load.s, vt) * t + jnp.where(loaded, -gap, vn) * n  # exact kinematics
    omega = omega_grip + load.slip_omega

    # the object turns by omega about c, and c moves by v_contact
    o_next = _turn_about(o_prev, omega, c_prev).at[:2].add(v_contact)

    o_next, c_next, switched = _switch_contact(o_prev, c_prev, o_next, c_prev + v_contact, loaded, hull, floor)

    slip_twist = jnp.concatenate([load.slip_omega[None], rotate(-g_prev[2], load.slip[0] * t + load.slip[1] * n)])
    return StepResult(
        o_next=o_next,
        c_next=c_next,
        mode=mode,
        force_dir=load.force_dir[0] * t + load.force_dir[1] * n,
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
