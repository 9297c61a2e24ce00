"""Continuous estimator-controller: one least-squares window whose past steps estimate and whose future
steps plan the gripper motion toward a goal, solved by Levenberg-Marquardt, slid with marginalisation.

Window layout (fixed shapes, so sliding never recompiles): ``N = past + future`` states of gripper pose
``g``, object pose ``o`` and contact point ``c`` plus the physics parameters ``v`` (one ``(2,)`` slot, log
``F_max/M_max`` and log ``mu``). Slots ``0 .. past-1`` are measured steps, slot ``past-1`` is the current
step ``t``; slots ``past .. N-1`` are the plan ``t+1 .. t+future``. The window is right-aligned: at the
start of an episode the slots before the first step are *unfilled* and only tie themselves to their
successor. Each step the window slides by one: the oldest state is marginalised (Schur complement) into a
Gaussian prior on the next-oldest state and ``v``, the new measurement fills slot ``past-1`` and the plan
shifts forward, warm-starting the solve.

Touch enters only as a :class:`~texterity_jax.perception.frontend.TactileMeasurement` per step (the
discrete MAP and the mask registered from it): the estimator runs no tactile stage itself. Its
:meth:`EstimatorController.predict` gives the front-end the predicted relative pose that picks a symmetric
twin.

Factors (``estimation.factors``): past slots carry F_gp (proprioception), F_tac (the discrete MAP, Cauchy-robust,
its sigma scaled by ``1/sqrt(confidence)``) and the registered tactile factor, F_cp (floor prior on the
episode's first contact), F_vp (prior on ``V``; it touches no dropped state, so it is never marginalised);
every consecutive pair carries F_fric, F_cc and every slot F_oc; the current slot carries the F_floor hinge.
Future pairs carry F_fric, F_cc, F_oc, F_motion and the F_cm hinge; the last slot carries the switchable
goals F_goal,go / F_goal,o / F_goal,c.

Each step solves two problems: the estimation problem over the past slots and ``v``, whose solution is the
estimate, then the plan with the current slot held at the estimate, so that a goal the plan cannot reach
within the horizon does not pull the estimate toward it.

References: TEXterity Sec. III-C; Kim et al., "Simultaneous tactile estimation and control of extrinsic
contact" (2023) for F_cc, F_oc, F_gp, F_motion.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.estimation import factors
from texterity_jax.estimation.solver import (
    DensePrior,
    FactorGroup,
    Linearization,
    LMConfig,
    Problem,
    SolveStatus,
    Values,
    covariance,
    full_precision,
    marginalize_linearized,
    solve_and_linearize,
    touching,
)
from texterity_jax.friction.model import FrictionParams
from texterity_jax.friction.model import step as friction_step
from texterity_jax.geometry import (
    Floor,
    compose,
    lowest_point,
    relative,
    to_se2,
    to_xyt,
    wrap_angle,
)
from texterity_jax.perception.measurement import TWIN_LENGTH, TactileMeasurement

__all__ = [
    "EstimatorConfig",
    "OFFLINE_LM",
    "Goal",
    "EstimatorController",
    "EstimatorState",
    "Estimate",
    "registered_sqrt_info",
    "goal_twin",
]

OFFLINE_LM = LMConfig(max_iterations=12, cost_rtol=1e-5)
"""The estimation solve's settings for offline estimation, which has no deadline (``EstimatorConfig(lm=
OFFLINE_LM)``): more iterations and a tighter stop than online, so the last window of a long log ends
within a fraction of a millimetre of the full batch solution."""
_OFF = 1e6
"""Sigma of a switched-off goal component (its residual then weighs nothing)."""


def _window_slots(values: Values, slots: slice) -> Values:
    """The ``slots`` of a window's ``g``, ``o``, ``c`` with its ``v``: a sub-window's values."""
    return Values.create(
        se2={name: values[name][slots] for name in ("g", "o")}, euclidean={"c": values["c"][slots], "v": values["v"]}
    )


def _push(a: jax.Array, x) -> jax.Array:
    """``(P, ...)`` past slots moved one slot toward the past, ``x`` the new last."""
    return jnp.concatenate([a[1:], jnp.broadcast_to(jnp.asarray(x, a.dtype), a.shape[1:])[None]])


def _slide(a: jax.Array) -> jax.Array:
    """``(N, ...)`` window slots moved one slot toward the past, the last repeated."""
    return _push(a, a[-1])


@jdc.pytree_dataclass
class EstimatorConfig:
    """Window sizes (static) and factor noise (traced: tuning never recompiles). Units: m, rad.

    Attributes:
        past: measured steps in the window (the current one included).
        future: planned steps.
        sigma_gp / sigma_tac / sigma_oc / sigma_cc / sigma_cp / sigma_vp / sigma_motion: noise of
            proprioception, the discrete MAP, contact-on-object, contact continuity, the first contact's floor
            prior, the prior on ``[log ratio, log mu]`` and the planned motion's smoothness.
        tac_loss_scale: Cauchy scale of the tactile factors (in sigmas): a wrong MAP costs little.
        sigma_fric / sigma_fric_plan: F_fric noise ``[x, y, theta]`` on measured steps (model mismatch) and
            on planned steps (how far a plan may depart from the model).
        registration_weight: the registered tactile factor holds the registration's information scaled by
            this (rim pixels are not independent) and by the MAP's confidence.
        cm_epsilon: the F_cm margin: the plan pushes the contact at least this far into the floor per step;
            small, because every step of push slides the object along the grasp.
        pivot_margin: the controller rolls the grasp about the floor contact before a turn against the floor's
            push until that turn needs at most the estimated friction over this margin (``control.pivot``; 0:
            never).
        pivot_steady: the roll waits until this many latest slots of the window registered the tactile image
            within ``control.pivot.STEADY_ROT`` of the estimated angle: a roll about a look-alike's contact
            lifts the object off the floor.
        sigma_cm: sigma of the F_cm hinge and of the F_floor hinge on the current contact; tight, so the
            plan cannot trade a lift off the floor for the goal.
        sigma_goal_relative / sigma_goal_orientation / sigma_goal_contact: goal sigmas, a tenth to a
            sixteenth of the success tolerances so the goals win against motion smoothness.
        sigma_tie: the tie of unfilled slots to their successor.
        lm: the estimation solve's settings: few iterations, since each step warm-starts from the last.
        plan_lm: the planning solve's settings; a rejected step raises the damping by ``lambda_up``.
    """

    past: jdc.Static[int] = 20
    future: jdc.Static[int] = 10
    sigma_gp: jax.Array = jdc.field(default_factory=lambda: jnp.array([2e-4, 2e-4, 2e-3]))
    sigma_tac: jax.Array = jdc.field(default_factory=lambda: jnp.array([2.5e-3, 2.5e-3, 0.08]))
    tac_loss_scale: jax.Array | float = 2.0
    sigma_fric: jax.Array = jdc.field(default_factory=lambda: jnp.array([3e-4, 3e-4, 6e-3]))
    sigma_fric_plan: jax.Array = jdc.field(default_factory=lambda: jnp.array([3e-4, 3e-4, 6e-3]))
    sigma_oc: jax.Array | float = 2e-4
    sigma_cc: jax.Array | float = 2e-4
    sigma_cp: jax.Array | float = 1e-3
    sigma_vp: jax.Array = jdc.field(default_factory=lambda: jnp.array([0.5, 0.5]))
    sigma_motion: jax.Array = jdc.field(default_factory=lambda: jnp.array([2e-3, 2e-3, 0.03]))
    registration_weight: jax.Array | float = 0.25
    cm_epsilon: jax.Array | float = 3e-5
    pivot_margin: jax.Array | float = 2.0
    pivot_steady: jax.Array | int = 3
    sigma_cm: jax.Array | float = 5e-5
    sigma_goal_relative: jax.Array = jdc.field(default_factory=lambda: jnp.array([5e-4, 5e-4, 5e-3]))
    sigma_goal_orientation: jax.Array | float = 5e-3
    sigma_goal_contact: jax.Array | float = 1.25e-4
    sigma_tie: jax.Array | float = 1e-3
    lm: LMConfig = jdc.field(default_factory=lambda: LMConfig(max_iterations=6, cost_rtol=1e-3))
    plan_lm: LMConfig = jdc.field(default_factory=lambda: LMConfig(max_iterations=6, cost_rtol=1e-5, lambda_up=10.0))


@jdc.pytree_dataclass
class Goal:
    """The manipulation objective at the end of the horizon; each part switchable (1 on, 0 off).

    Attributes:
        relative: ``(3,)`` goal relative pose ``X_goal`` (object in the gripper frame).
        relative_mask: ``(3,)`` which tangent components ``[vx, vy, omega]`` of ``log(X_goal^-1 X)`` count.
        orientation: goal object orientation in W (rad). use_orientation: 0 / 1.
        contact: ``(2,)`` goal contact point in W. use_contact: 0 / 1.
    """

    relative: jax.Array
    relative_mask: jax.Array
    orientation: jax.Array
    use_orientation: jax.Array
    contact: jax.Array
    use_contact: jax.Array

    @staticmethod
    def create(relative=None, relative_mask=(1.0, 1.0, 1.0), orientation=None, contact=None) -> Goal:
        """``relative=None`` switches the relative goal off; likewise ``orientation`` and ``contact``."""
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return Goal(
            relative=f(np.zeros(3) if relative is None else relative),
            relative_mask=f(np.zeros(3) if relative is None else relative_mask),
            orientation=f(0.0 if orientation is None else orientation),
            use_orientation=f(orientation is not None),
            contact=f(np.zeros(2) if contact is None else contact),
            use_contact=f(contact is not None),
        )


class EstimatorState(NamedTuple):
    """Everything the online loop carries (a pytree of fixed shapes)."""

    values: Values
    """the window's variables ``g (N,3)``, ``o (N,3)``, ``c (N,2)``, ``v (1,2)``."""
    g_measured: jax.Array
    """``(P, 3)`` measured gripper poses of the past slots."""
    X_map: jax.Array
    """``(P, 3)`` discrete MAP relative poses fed to F_tac (``TactileMeasurement.X_map``)."""
    map_weight: jax.Array
    """``(P,)`` confidence of each MAP in [0, 1]; 0 = no tactile factor at that slot."""
    X_reg: jax.Array
    """``(P, 3)`` the MAP registered to each slot's mask (``TactileMeasurement.X_reg``)."""
    reg_sqrt_info: jax.Array
    """``(P, 3, 3)`` upper Cholesky factor of each registration's weighted information; zero where the
    slot's mask was not registered (its registered tactile factor is then off)."""
    filled: jax.Array
    """``(P,)`` bool: the slot holds a measured step."""
    first_slot: jax.Array
    """int32 slot of the episode's first step (carries F_cp), -1 once marginalised."""
    prior: DensePrior
    """marginal prior on slot 0 (``g, o, c``) and ``v``."""
    count: jax.Array
    """int32 steps absorbed."""
    marginal: Linearization
    """normal equations ``(D,)``, ``(D, D)`` of the factors touching slot 0 at ``values``, from the last
    solve's final linearisation: the next slide marginalises slot 0 from them without linearising again."""


class Estimate(NamedTuple):
    """The current estimate and plan (poses in W unless said otherwise).

    gripper, object: ``(3,)``; relative: ``(3,)`` ``X = g^-1 o``; contact: ``(2,)``; params: the estimated
    friction parameters; plan: ``(future, 3)`` planned gripper poses ``t+1 ..``; status: the estimation
    solve; plan_status: the planning solve (future slots only, conditioned on the estimate).
    """

    gripper: jax.Array
    object: jax.Array
    relative: jax.Array
    contact: jax.Array
    params: FrictionParams
    plan: jax.Array
    status: SolveStatus
    plan_status: SolveStatus


def _step_variables(to: jax.Array) -> list[tuple[str, jax.Array]]:
    """The variables of the steps ``to - 1`` to ``to`` (``(M,)`` slots): both slots' ``g``, ``o``, ``c``, then
    ``v`` (of :func:`factors.measured_step` and :func:`factors.planned_step`)."""
    prev = to - 1
    v = jnp.zeros(to.shape[0], jnp.int32)
    return [("g", prev), ("o", prev), ("c", prev), ("g", to), ("o", to), ("c", to), ("v", v)]


def registered_sqrt_info(X_reg: jax.Array, information: jax.Array, weight, sigma_tac: jax.Array) -> jax.Array:
    """``(3, 3)`` upper factor ``L^T`` whitening ``factors.tactile_registered`` at the registered pose ``X_reg``.

    ``information`` (``TactileMeasurement.information``) is in ``[x, y, theta]`` of the
    gripper frame; the factor's residual ``log(X_reg^-1 X)`` is in the frame of ``X_reg``, so it is rotated
    there: ``|L^T log(X_reg^-1 X)|^2 ~ weight * d^T information d`` for a small gripper-frame offset ``d``
    of ``X``. A ridge of ``(100 sigma_tac)^-2`` keeps directions the rim does not fix factorisable.
    """
    c, s = jnp.cos(X_reg[2]), jnp.sin(X_reg[2])
    to_local = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    info = weight * to_local.T @ (0.5 * (information + information.T)) @ to_local
    return jnp.linalg.cholesky(info + 1e-4 * jnp.diag(sigma_tac**-2)).T


def goal_twin(goal: Goal, symmetries: jax.Array, g: jax.Array, o: jax.Array) -> Goal:
    """The twin of ``goal`` nearest the gripper and object poses ``g``, ``o`` (``(3,)`` in W).

    For an object with symmetries (``(M, 3)`` ``ObjectModel.symmetries``) every twin ``X_goal S`` of the goal
    grasp, with the world-angle goal turned by ``S``'s angle, is the same configuration, and an estimate
    may sit on another twin than the one the goal was given in: the plan then heads for the nearest
    instead of turning the object half a turn. Only the goal's active components count in the distance
    (1 rad like 1 cm, as the tactile factor's twin choice).
    """
    twins = jax.vmap(lambda S: compose(goal.relative, S))(symmetries)
    turned = goal.orientation + symmetries[:, 2]
    X = relative(g, o)
    mask = goal.relative_mask
    dist = (
        mask[2] * jnp.abs(wrap_angle(twins[:, 2] - X[2]))
        + jnp.linalg.norm(mask[:2] * (twins[:, :2] - X[:2]), axis=1) / (0.5 * TWIN_LENGTH)
        + goal.use_orientation * jnp.abs(wrap_angle(turned - o[2]))
    )
    k = jnp.argmin(dist)
    return jdc.replace(goal, relative=twins[k], orientation=wrap_angle(turned[k]))


_PRIOR_SLOTS = (("g", 0), ("o", 0), ("c", 0), ("v", 0))
_KEEP_SLOTS = (("g", 1), ("o", 1), ("c", 1), ("v", 0))
_DROP_SLOTS = (("g", 0), ("o", 0), ("c", 0))


@jdc.pytree_dataclass
class EstimatorController:
    """The estimator-controller for one object and floor (a pytree: jit/vmap freely).

    Attributes:
        config: window sizes and noise.
        hull: ``(K, 2)`` object hull in the object frame.
        floor_params: ``(2,)`` ``[height, normal_angle]`` of the floor prior.
        v_prior: ``(2,)`` prior ``[log F_max/M_max, log mu]``.
        symmetries: ``(M, 3)`` object-frame transforms ``S`` under which the object looks the same
            (``ObjectModel.symmetries``, identity first): the goal's twin nearest the estimate is pursued.
    """

    config: EstimatorConfig
    hull: jax.Array
    floor_params: jax.Array
    v_prior: jax.Array
    symmetries: jax.Array

    @staticmethod
    def create(
        hull,
        floor: Floor,
        prior: FrictionParams,
        config: EstimatorConfig | None = None,
        symmetries=None,
    ) -> EstimatorController:
        """``hull``: ``(K, 2)`` in the object frame; ``symmetries``: the object's ``(M, 3)``
        ``ObjectModel.symmetries`` (default: none)."""
        hull = jnp.asarray(hull, jnp.float32)
        return EstimatorController(
            config=EstimatorConfig() if config is None else config,
            hull=hull,
            floor_params=jnp.stack(
                [jnp.asarray(floor.height, jnp.float32), jnp.asarray(floor.normal_angle, jnp.float32)]
            ),
            v_prior=FrictionParams(jnp.float32(prior.ratio), jnp.float32(prior.mu)).to_log(),
            symmetries=jnp.zeros((1, 3), jnp.float32) if symmetries is None else jnp.asarray(symmetries, jnp.float32),
        )

    @property
    def floor(self) -> Floor:
        """The floor prior as a :class:`~texterity_jax.geometry.Floor`."""
        return Floor(height=self.floor_params[0], normal_angle=self.floor_params[1])

    # ------------------------------------------------------------------ problem
    def estimation_values(self, values: Values) -> Values:
        """The measured slots ``0 .. past-1`` and ``v`` of a window's ``values``: the unknowns of
        :meth:`window_problem`."""
        return _window_slots(values, slice(None, self.config.past))

    def window_problem(self, s: EstimatorState) -> Problem:
        """The estimation problem of the window, whose solution is the estimate: over the ``past`` measured
        slots and ``v`` (:meth:`estimation_values`), F_gp, F_tac (MAP and registered), F_cp, F_vp, F_fric,
        F_oc, F_cc, the ties of unfilled slots (F_fric, F_cc and the tie stacked per step, F_gp and F_oc per
        slot: :meth:`_measured_steps`, :meth:`_measured_slots`), the F_floor hinge on the current slot's contact (sigma
        ``sigma_cm``) and the marginal prior ``s.prior``. No planned slot and no control factor: the plan is
        solved after it, conditioned on it (:meth:`plan_window`)."""
        cfg = self.config
        P = cfg.past
        f32 = jnp.float32
        past = jnp.arange(P)
        pairs = jnp.arange(1, P)
        filled = s.filled.astype(f32)
        tac_sigma = cfg.sigma_tac / jnp.sqrt(jnp.maximum(s.map_weight, 1e-3))[:, None]
        registered = jnp.any(s.reg_sqrt_info != 0, axis=(1, 2)).astype(f32)
        first = jnp.maximum(s.first_slot, 0)[None]
        groups = (
            self._measured_slots(past, s.g_measured, filled),
            FactorGroup.create(
                factors.tactile,
                [("g", past), ("o", past)],
                (s.X_map,),
                tac_sigma,
                loss="cauchy",
                loss_scale=cfg.tac_loss_scale,
                active=filled * (s.map_weight > 0),
            ),
            FactorGroup.create(
                factors.tactile_registered,
                [("g", past), ("o", past)],
                (s.X_reg, jnp.sqrt(s.map_weight)[:, None, None] * s.reg_sqrt_info),
                jnp.ones(3),
                loss="cauchy",
                loss_scale=cfg.tac_loss_scale,
                active=filled * (s.map_weight > 0) * registered,
            ),
            FactorGroup.create(
                factors.contact_prior,
                [("c", first)],
                (self.floor_params[None],),
                jnp.atleast_1d(cfg.sigma_cp),
                active=(s.first_slot >= 0).astype(f32)[None],
            ),
            FactorGroup.create(factors.physics_prior, [("v", jnp.array([0]))], (self.v_prior[None],), cfg.sigma_vp),
            self._measured_steps(pairs, filled),
            FactorGroup.create(
                factors.contact_on_floor,
                [("c", past[-1:])],
                (self.floor_params[None],),
                jnp.atleast_1d(cfg.sigma_cm),
                active=filled[-1:],
            ),
            s.prior.factor(),
        )
        return Problem(groups)

    def plan_window(self, values: Values, goal: Goal) -> tuple[Problem, Values, np.ndarray]:
        """The planning problem, conditioned on the estimate: the slots ``P-1 .. N-1`` of the window's
        ``values`` (local ``0 .. F``; the current slot and ``v`` held) with F_fric, F_oc, F_cc of the planned
        steps, F_motion, the F_cm hinge and the goals on the last slot. Returns ``(problem, values, free)``,
        ``free`` the static ``(8 (F + 1) + 2,)`` bool of the tangent entries that move (the planned slots)."""
        cfg = self.config
        F = cfg.future
        planned = jnp.arange(1, F + 1)
        local = _window_slots(values, slice(cfg.past - 1, None))
        free = np.zeros(local.tangent_dim, bool)
        free[local.slot_indices([(name, i) for name in ("g", "o", "c") for i in range(1, F + 1)])] = True
        groups = (self._planned_steps(planned), self._goals(F, goal))
        return Problem(groups), local, free

    def _hull_floor(self, m: int) -> tuple[jax.Array, jax.Array]:
        """The object's hull ``(m, H, 2)`` and floor ``(m, 2)``, one row per instance of a group."""
        return jnp.broadcast_to(self.hull, (m, *self.hull.shape)), jnp.broadcast_to(self.floor_params, (m, 2))

    def _measured_steps(self, to: jax.Array, filled: jax.Array) -> FactorGroup:
        """F_fric, F_cc and the tie of each window step ``to - 1`` to ``to`` (``(M,)`` slots), stacked
        (:func:`factors.measured_step`): F_fric and F_cc where both ends are ``filled`` (``(P,)``), the tie
        where the first is not."""
        cfg = self.config
        m = to.shape[0]
        measured = (filled[to - 1] * filled[to])[:, None]
        return FactorGroup.create(
            factors.measured_step,
            _step_variables(to),
            self._hull_floor(m),
            jnp.concatenate(
                [jnp.broadcast_to(cfg.sigma_fric, (3,)), jnp.atleast_1d(cfg.sigma_cc), jnp.full(8, cfg.sigma_tie)]
            ),
            active=jnp.concatenate(
                [jnp.broadcast_to(measured, (m, 4)), jnp.broadcast_to(1.0 - filled[to - 1, None], (m, 8))], axis=1
            ),
        )

    def _measured_slots(self, slots: jax.Array, g_measured: jax.Array, filled: jax.Array) -> FactorGroup:
        """F_gp and F_oc at each of the ``(M,)`` slots, stacked (:func:`factors.measured_slot`), on where the
        slot is ``filled``; ``g_measured`` ``(M, 3)`` the proprioception."""
        cfg = self.config
        m = slots.shape[0]
        return FactorGroup.create(
            factors.measured_slot,
            [("g", slots), ("o", slots), ("c", slots)],
            (g_measured, *self._hull_floor(m)),
            jnp.concatenate([jnp.broadcast_to(cfg.sigma_gp, (3,)), jnp.full(2, cfg.sigma_oc)]),
            active=filled[slots],
        )

    def _planned_steps(self, to: jax.Array) -> FactorGroup:
        """F_fric, F_oc, F_cc, F_motion and the F_cm hinge of each planned step ``to - 1`` to ``to`` (``(F,)``
        slots), stacked (:func:`factors.planned_step`)."""
        cfg = self.config
        m = to.shape[0]
        sigma = jnp.concatenate(
            [
                jnp.broadcast_to(cfg.sigma_fric_plan, (3,)),
                jnp.full(2, cfg.sigma_oc),
                jnp.atleast_1d(cfg.sigma_cc),
                jnp.broadcast_to(cfg.sigma_motion, (3,)),
                jnp.atleast_1d(cfg.sigma_cm),
            ]
        )
        return FactorGroup.create(
            factors.planned_step,
            _step_variables(to),
            (*self._hull_floor(m), jnp.full((m, 1), cfg.cm_epsilon, jnp.float32)),
            sigma,
        )

    def _goals(self, last: int, goal: Goal) -> FactorGroup:
        """F_goal,go, F_goal,o and F_goal,c on slot ``last``, stacked (:func:`factors.goals`), each switched
        by the goal."""
        cfg = self.config
        f32 = jnp.float32
        sigma = jnp.concatenate(
            [
                jnp.where(goal.relative_mask > 0, cfg.sigma_goal_relative, _OFF),
                jnp.atleast_1d(cfg.sigma_goal_orientation),
                jnp.atleast_1d(cfg.sigma_goal_contact),
            ]
        )
        relative_on = (goal.relative_mask.sum() > 0).astype(f32)
        rows = jnp.stack([relative_on, relative_on, relative_on, goal.use_orientation, goal.use_contact])
        slot = jnp.array([last])
        return FactorGroup.create(
            factors.goals,
            [("g", slot), ("o", slot), ("c", slot)],
            (goal.relative[None], goal.orientation[None, None], goal.contact[None], self.floor_params[None]),
            sigma,
            active=rows[None],
        )

    # ------------------------------------------------------------------ online
    def _warm_start(self, values: Values, gripper_pose: jax.Array) -> Values:
        """The last solution slid by a step, as the next solve's start. The new current slot ``P-1``: the
        measured gripper pose, the object pose that the friction model predicts for it from the last current
        slot at the estimated ``v``, and that pose's lowest point as the contact (F_oc's). The planned slots
        follow the last plan, carried rigidly by the new slot's corrections (the gripper's
        ``g_meas g_pred^-1``; the object's ``o_new o_pred^-1``, the contact with it), so their steps keep the
        plan's relative motions. Where the gripper went where it was planned to, this is the last solution
        slid; where it did not (a log recorded without this plan), the solve does not start from an object
        pose predicted for a gripper pose that never happened."""
        P = self.config.past
        g, o, c = (_slide(values[name]) for name in ("g", "o", "c"))
        pred = friction_step(
            values["g"][P - 1],
            values["o"][P - 1],
            values["c"][P - 1],
            gripper_pose,
            FrictionParams.from_log(values["v"][0]),
            self.hull,
            self.floor,
        )
        carry_g = to_se2(gripper_pose) @ to_se2(g[P - 1]).inverse()
        carry_o = to_se2(pred.o_next) @ to_se2(o[P - 1]).inverse()
        contact = lowest_point(pred.o_next, self.hull, self.floor)[1]
        future = slice(P, None)
        return values.set(
            g=g.at[future].set(to_xyt(carry_g @ to_se2(g[future]))).at[P - 1].set(gripper_pose),
            o=o.at[future].set(to_xyt(carry_o @ to_se2(o[future]))).at[P - 1].set(pred.o_next),
            c=c.at[future].set(jax.vmap(carry_o.apply)(c[future])).at[P - 1].set(contact),
        )

    def empty_state(self) -> EstimatorState:
        """The state before the first measurement (``count == 0``): :meth:`step` then starts the episode."""
        cfg = self.config
        P, N = cfg.past, cfg.past + cfg.future
        values = Values.create(
            se2={"g": jnp.zeros((N, 3)), "o": jnp.zeros((N, 3))},
            euclidean={"c": jnp.zeros((N, 2)), "v": self.v_prior[None]},
        )
        D = self.estimation_values(values).tangent_dim
        return EstimatorState(
            values=values,
            g_measured=jnp.zeros((P, 3)),
            X_map=jnp.zeros((P, 3)),
            map_weight=jnp.zeros(P),
            X_reg=jnp.zeros((P, 3)),
            reg_sqrt_info=jnp.zeros((P, 3, 3)),
            filled=jnp.zeros(P, bool),
            first_slot=jnp.int32(P),
            prior=DensePrior.create(values, _PRIOR_SLOTS),
            count=jnp.int32(0),
            marginal=Linearization(jnp.float32(0), jnp.zeros(D), jnp.zeros((D, D))),
        )

    def init(
        self, gripper_pose: jax.Array, measurement: TactileMeasurement, goal: Goal, plan: bool = True
    ) -> tuple[EstimatorState, Estimate]:
        """Start an episode from the first measurement (see :meth:`step`)."""
        return self.step(self.empty_state(), gripper_pose, measurement, goal, plan)

    def online_step(self, plan: bool = True) -> Callable[..., tuple[EstimatorState, Estimate]]:
        """:meth:`step` compiled with this controller bound in, for an online loop: a jitted
        ``(state, gripper_pose, measurement, goal) -> (state, estimate)`` (``plan`` as in :meth:`step`).

        Bit-identical to ``jax.jit(EstimatorController.step)``; each call passes only the state, the
        measurement and the goal. The controller's arrays are compiled in behind an optimization barrier,
        so that XLA computes with them exactly as with arguments instead of folding them. Build it once per
        controller (each call of this method compiles anew); :meth:`step` stays the one to ``vmap``,
        ``scan`` or differentiate.
        """
        ctrl = self

        def bound(s: EstimatorState, gripper_pose, measurement: TactileMeasurement, goal: Goal):
            return jax.lax.optimization_barrier(ctrl).step(s, gripper_pose, measurement, goal, plan)

        return jax.jit(bound)

    def _solve(self, s: EstimatorState, goal: Goal, plan: bool) -> tuple[EstimatorState, Estimate]:
        """Estimate, then plan: LM on :meth:`window_problem` (the estimate, its status and the linearisation
        for the next marginalisation), then on :meth:`plan_window`, conditioned on the estimate. Apart, so a
        goal the plan cannot reach within the horizon does not pull the estimate toward it, and each solve
        has only its own slots' unknowns. The plan starts at the last plan, slid by a step
        (:meth:`_warm_start`). ``plan=False`` skips the second (pure estimation: the plan is then that slid
        last plan and ``plan_status`` the estimation's)."""
        cfg = self.config
        P = cfg.past
        goal = goal_twin(goal, self.symmetries, s.values["g"][P - 1], s.values["o"][P - 1])
        problem = self.window_problem(s)
        past, status, marginal = solve_and_linearize(
            problem, self.estimation_values(s.values), cfg.lm, touching(problem, _DROP_SLOTS)
        )
        values = s.values.set(v=past["v"], **{name: s.values[name].at[:P].set(past[name]) for name in ("g", "o", "c")})
        plan_status = status
        if plan and cfg.future > 0:
            plan_problem, plan_init, free = self.plan_window(values, goal)
            future, plan_status, _ = solve_and_linearize(plan_problem, plan_init, cfg.plan_lm, free=jnp.asarray(free))
            values = values.set(**{name: values[name].at[P:].set(future[name][1:]) for name in ("g", "o", "c")})
        s = s._replace(values=values, marginal=marginal)
        g, o = values["g"][P - 1], values["o"][P - 1]
        est = Estimate(
            gripper=g,
            object=o,
            relative=relative(g, o),
            contact=values["c"][P - 1],
            params=FrictionParams.from_log(values["v"][0]),
            plan=values["g"][P:],
            status=status,
            plan_status=plan_status,
        )
        return s, est

    def friction_log_std(self, s: EstimatorState) -> jax.Array:
        """``(2,)`` posterior std of ``v = [log F_max/M_max, log mu]`` in the window of ``s`` (after
        :meth:`step`): the Laplace approximation of :meth:`window_problem` at its estimate, the marginal prior
        of the steps that left the window and F_vp included. A relative std (0.1: known to about 10 %);
        ``sigma_vp`` where no step informed it. Costs one linearisation and factorisation of the window."""
        cov = covariance(self.window_problem(s), self.estimation_values(s.values), (("v", 0),))
        return jnp.sqrt(jnp.diag(cov))

    def predict(self, s: EstimatorState, gripper_pose: jax.Array) -> jax.Array:
        """``(3,)`` the relative pose that the friction model predicts for the measured ``(3,)`` gripper pose
        from the last estimate (meaningless before the first step): the front-end's choice of twin."""
        return relative(gripper_pose, self._warm_start(s.values, gripper_pose)["o"][self.config.past - 1])

    @full_precision
    def step(
        self,
        s: EstimatorState,
        gripper_pose: jax.Array,
        measurement: TactileMeasurement,
        goal: Goal,
        plan: bool = True,
    ) -> tuple[EstimatorState, Estimate]:
        """Absorb one step (measured gripper pose ``(3,)`` in W, the front-end's tactile measurement), slide,
        re-solve.

        ``plan`` (static under ``jax.jit(..., static_argnames="plan")``; a Python bool): also solve for the
        plan toward ``goal``; ``False`` for pure estimation (half the solver work, e.g. offline smoothing)."""
        if not isinstance(plan, bool):
            raise TypeError(
                "EstimatorController.step: plan must be a Python bool (static); under jax.jit pass "
                f"static_argnames='plan' or use online_step(plan), got {type(plan).__name__}"
            )
        cfg = self.config
        full = s.filled[0]
        prior = jax.lax.cond(
            full,
            lambda: marginalize_linearized(
                s.marginal, self.estimation_values(s.values), _DROP_SLOTS, _KEEP_SLOTS
            ).with_slots(_PRIOR_SLOTS),
            lambda: s.prior,
        )
        fresh = s.count == 0
        v = self._warm_start(s.values, gripper_pose)
        m = measurement
        upper = registered_sqrt_info(m.X_reg, m.information, cfg.registration_weight, cfg.sigma_tac)
        ok = m.registered & jnp.all(jnp.isfinite(upper))
        X_reg = jnp.where(ok, m.X_reg, m.X_map)
        reg_sqrt_info = jnp.where(ok, upper, 0.0)
        o_new = compose(gripper_pose, X_reg)
        c_new = lowest_point(o_new, self.hull, self.floor)[1]
        start = lambda a, x: jnp.where(fresh, jnp.broadcast_to(x, a.shape), a)  # noqa: E731
        values = v.set(g=start(v["g"], gripper_pose), o=start(v["o"], o_new), c=start(v["c"], c_new))
        s = EstimatorState(
            values=values,
            g_measured=_push(s.g_measured, gripper_pose),
            X_map=_push(s.X_map, m.X_map),
            map_weight=_push(s.map_weight, m.confidence),
            X_reg=_push(s.X_reg, X_reg),
            reg_sqrt_info=_push(s.reg_sqrt_info, reg_sqrt_info),
            filled=_push(s.filled, True),
            first_slot=jnp.where(s.first_slot >= 0, s.first_slot - 1, -1).astype(jnp.int32),
            prior=prior,
            count=s.count + 1,
            marginal=s.marginal,
        )
        return self._solve(s, goal, plan)
