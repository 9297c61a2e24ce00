"""Residual functions of every factor of the continuous estimator-controller (TEXterity, Sec. III-C).

Each factor is one small pure function of single (unbatched) variables followed by its data, in the
signature :class:`texterity_jax.estimation.solver.FactorGroup` expects: ``residual(*variables, *data) -> (r,)``.
Variables: gripper pose ``g`` and object pose ``o`` (``(3,)`` SE(2) ``[x, y, theta]`` in W), contact
point ``c`` (``(2,)`` in W; the contact frame's orientation is the floor's, fixed, so only its position is
a variable), physics parameters ``v = [log(F_max/M_max), log(mu)]`` (``(2,)``, log so they stay positive).
Pose residuals are tangent vectors ``log(a^-1 b)`` in jaxlie order ``[vx, vy, omega]``. ``floor`` data is
``(2,)`` ``[height, normal_angle]``.

Estimation: F_gp, F_tac, F_cp, F_vp, F_fric, F_oc, F_cc, the F_floor hinge and the :func:`tie` of an unfilled
slot. Control: F_motion, F_cm, F_goal,go, F_goal,o, F_goal,c. The estimator stacks the factors of one measured
step (:func:`measured_step`), of one measured slot (:func:`measured_slot`), of one planned step
(:func:`planned_step`) and its goals (:func:`goals`) into one residual each: the solver linearises a group in
a fixed number of kernels whatever its size, so one stacked group costs less than its parts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from texterity_jax.friction.model import CONTACT_BAND, FrictionParams
from texterity_jax.friction.model import step as friction_step
from texterity_jax.geometry import (
    Floor,
    between,
    contact_vertex,
    planar_dot,
    relative,
    rotate,
    transform_points,
    wrap_angle,
)

__all__ = [
    "gripper_prior",
    "ESTIMATION_FACTORS",
    "tactile",
    "tactile_registered",
    "contact_prior",
    "contact_on_floor",
    "physics_prior",
    "friction",
    "contact_on_object",
    "contact_continuity",
    "tie",
    "motion",
    "contact_maintenance",
    "goal_relative",
    "goal_orientation",
    "goal_contact",
    "measured_step",
    "measured_slot",
    "planned_step",
    "goals",
]


def _floor(floor: jax.Array) -> Floor:
    return Floor(height=floor[0], normal_angle=floor[1])


def gripper_prior(g: jax.Array, g_measured: jax.Array) -> jax.Array:
    """F_gp (3,): the gripper pose against proprioception, ``log(g_meas^-1 g)``."""
    return between(g_measured, g)


def tactile(g: jax.Array, o: jax.Array, X_map: jax.Array) -> jax.Array:
    """F_tac (3,): the relative pose ``g^-1 o`` against the discrete MAP ``X_map``, ``log(X_map^-1 g^-1 o)``."""
    return between(X_map, relative(g, o))


def tactile_registered(g: jax.Array, o: jax.Array, X_reg: jax.Array, sqrt_info: jax.Array) -> jax.Array:
    """F_tac of a registered mask (3,): ``g^-1 o`` against the sub-cell measurement ``X_reg``
    (``perception.registration``), ``L^T log(X_reg^-1 g^-1 o)`` whitened by ``sqrt_info = L^T`` ``(3, 3)``,
    the upper Cholesky factor of the registration's information ``L L^T``."""
    return jnp.sum(sqrt_info * between(X_reg, relative(g, o)), axis=-1)  # L^T e (no tiny dot op)


def contact_prior(c: jax.Array, floor: jax.Array) -> jax.Array:
    """F_cp (1,): the first contact on the prior floor line (its height along the normal)."""
    return _floor(floor).signed_distance(c)[None]


def contact_on_floor(c: jax.Array, floor: jax.Array) -> jax.Array:
    """F_floor (1,): hinge ``max(0, d)`` on the contact's height ``d`` above the known floor: the gripper
    presses the object onto the floor, so a contact estimated above it is pulled back down (one-sided: a
    floor lower than the prior is not penalised)."""
    return jnp.maximum(0.0, _floor(floor).signed_distance(c))[None]


def physics_prior(v: jax.Array, v_prior: jax.Array) -> jax.Array:
    """F_vp (2,): ``v - v*`` in log parameters."""
    return v - v_prior


def friction(
    g_prev: jax.Array,
    o_prev: jax.Array,
    c_prev: jax.Array,
    g: jax.Array,
    o: jax.Array,
    v: jax.Array,
    hull: jax.Array,
    floor: jax.Array,
) -> jax.Array:
    """F_fric (3,): the object pose against the friction model's prediction, ``log(o*^-1 o)`` with
    ``o* = f(g_{i-1}, o_{i-1}, c_{i-1}, g_i, V)`` (``texterity_jax.friction.model.step``)."""
    pred = friction_step(
        g_prev, o_prev, c_prev, g, FrictionParams(ratio=jnp.exp(v[0]), mu=jnp.exp(v[1])), hull, _floor(floor)
    )
    return between(pred.o_next, o)


def contact_on_object(o: jax.Array, c: jax.Array, hull: jax.Array, floor: jax.Array) -> jax.Array:
    """F_oc (2,): the contact point is the object's lowest point (``c - p_low(o)`` in W); of a face on the
    floor, the end vertex nearest ``c`` (:data:`CONTACT_BAND`)."""
    floor = _floor(floor)
    points = transform_points(o, hull)
    return c - points[contact_vertex(points, floor.signed_distance(points), c, CONTACT_BAND)]


def contact_continuity(c_prev: jax.Array, c: jax.Array, floor: jax.Array) -> jax.Array:
    """F_cc (1,): consecutive contacts lie on the same (flat) floor line: ``n . (c_i - c_{i-1})``."""
    return planar_dot(_floor(floor).normal(), c - c_prev)[None]


def tie(g: jax.Array, o: jax.Array, c: jax.Array, g_next: jax.Array, o_next: jax.Array, c_next: jax.Array):
    """(8,) residual tying an unfilled slot to its successor (keeps the window well posed at the start)."""
    return jnp.concatenate([between(g_next, g), between(o_next, o), c - c_next])


def motion(g_prev: jax.Array, g: jax.Array) -> jax.Array:
    """F_motion (3,): gripper motion between consecutive steps, ``log(g_{i-1}^-1 g_i)`` (smoothness)."""
    return between(g_prev, g)


def contact_maintenance(
    g_prev: jax.Array, c_prev: jax.Array, g: jax.Array, epsilon: jax.Array, floor: jax.Array
) -> jax.Array:
    """F_cm (1,): hinge ``max(0, zeta + eps)`` on the contact point carried rigidly by the gripper motion,
    so the plan keeps pushing into the floor (``zeta <= -eps``). ``zeta`` is the larger of the carried
    point's normal displacement (the paper's: push deeper than where the contact is) and its height above
    the known floor (a contact estimated above the floor, the object lifted off it, is pushed back down
    to it rather than only ``eps`` below where it floats)."""
    floor = _floor(floor)
    carried = g[:2] + rotate(g[2] - g_prev[2], c_prev - g_prev[:2])  # c_prev moved by g g_prev^-1
    zeta = jnp.maximum(planar_dot(floor.normal(), carried - c_prev), floor.signed_distance(carried))
    return jnp.maximum(0.0, zeta + epsilon[0])[None]


def goal_relative(g: jax.Array, o: jax.Array, X_goal: jax.Array) -> jax.Array:
    """F_goal,go (3,): the relative pose at the end of the horizon against the goal grasp."""
    return between(X_goal, relative(g, o))


def goal_orientation(o: jax.Array, theta_goal: jax.Array) -> jax.Array:
    """F_goal,o (1,): the object's orientation in W against the goal (wrapped, rad)."""
    return wrap_angle(o[2] - theta_goal[0])[None]


def goal_contact(c: jax.Array, c_goal: jax.Array, floor: jax.Array) -> jax.Array:
    """F_goal,c (1,): the contact location along the floor against the goal contact point."""
    return planar_dot(_floor(floor).tangent(), c - c_goal)[None]


def measured_step(
    g_prev: jax.Array,
    o_prev: jax.Array,
    c_prev: jax.Array,
    g: jax.Array,
    o: jax.Array,
    c: jax.Array,
    v: jax.Array,
    hull: jax.Array,
    floor: jax.Array,
) -> jax.Array:
    """One step of the estimation window stacked (12,): F_fric (3), F_cc (1) and the :func:`tie` of its first
    slot to its second (8), in that order (the estimator switches the rows: F_fric and F_cc where both slots
    are measured, the tie where the first is not)."""
    return jnp.concatenate(
        [
            friction(g_prev, o_prev, c_prev, g, o, v, hull, floor),
            contact_continuity(c_prev, c, floor),
            tie(g_prev, o_prev, c_prev, g, o, c),
        ]
    )


def measured_slot(
    g: jax.Array, o: jax.Array, c: jax.Array, g_measured: jax.Array, hull: jax.Array, floor: jax.Array
) -> jax.Array:
    """One slot of the estimation window stacked (5,): F_gp (3) and F_oc (2), in that order."""
    return jnp.concatenate([gripper_prior(g, g_measured), contact_on_object(o, c, hull, floor)])


def planned_step(
    g_prev: jax.Array,
    o_prev: jax.Array,
    c_prev: jax.Array,
    g: jax.Array,
    o: jax.Array,
    c: jax.Array,
    v: jax.Array,
    hull: jax.Array,
    floor: jax.Array,
    epsilon: jax.Array,
) -> jax.Array:
    """One planned step's factors stacked (10,): F_fric (3), F_oc at its end (2), F_cc (1), F_motion (3) and
    the F_cm hinge (1), in that order."""
    return jnp.concatenate(
        [
            friction(g_prev, o_prev, c_prev, g, o, v, hull, floor),
            contact_on_object(o, c, hull, floor),
            contact_continuity(c_prev, c, floor),
            motion(g_prev, g),
            contact_maintenance(g_prev, c_prev, g, epsilon, floor),
        ]
    )


def goals(
    g: jax.Array,
    o: jax.Array,
    c: jax.Array,
    X_goal: jax.Array,
    theta_goal: jax.Array,
    c_goal: jax.Array,
    floor: jax.Array,
) -> jax.Array:
    """F_goal,go (3), F_goal,o (1) and F_goal,c (1) stacked (5,), in that order (the estimator switches each
    factor's rows by the goal)."""
    return jnp.concatenate(
        [goal_relative(g, o, X_goal), goal_orientation(o, theta_goal), goal_contact(c, c_goal, floor)]
    )


ESTIMATION_FACTORS = (
    measured_slot,
    tactile,
    contact_prior,
    physics_prior,
    measured_step,
)
"""The residuals that hold the paper's factors of a measured window (F_gp and F_oc in :func:`measured_slot`,
F_tac, F_cp, F_vp, and F_fric and F_cc in :func:`measured_step`, whose tie rows are off once every slot is
measured): the estimation graph of the GTSAM benchmark. The estimator's window adds the F_floor hinge on its
current contact (:func:`contact_on_floor`), one scalar factor; the GTSAM tests solve that whole window on both
sides."""
