"""The tactile front-end: one contact mask in, one tactile measurement out, online and offline alike.

Per step the front-end scores the mask over the pose grid (single shot), re-ranks the strongest
hypotheses by registering the mask from each (``mode_check``), fuses the evidence over time with the
discrete max-product filter (online) or takes the offline Viterbi decode's cell, refines the MAP below
the cell size, picks the symmetric twin nearest the estimator's prediction, and registers the mask from
it. The result, a :class:`TactileMeasurement`, is all the continuous estimator sees of touch.

Relative poses ``X = g^-1 o`` are ``[x, y, theta]`` of the object in the gripper frame (m, rad).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc

from texterity_jax.discrete.model import DiscreteModel
from texterity_jax.discrete.viterbi import FilterState
from texterity_jax.discrete.viterbi import filter_step as discrete_step
from texterity_jax.discrete.viterbi import init as discrete_init
from texterity_jax.geometry import pose_offset, wrap_angle
from texterity_jax.metrics import nearest_twin
from texterity_jax.perception import mode_check
from texterity_jax.perception.measurement import TWIN_LENGTH, TactileMeasurement
from texterity_jax.perception.registration import Imprint, register
from texterity_jax.perception.single_shot import SingleShotModel, log_likelihood

__all__ = ["FrontendConfig", "FrontendState", "TactileFrontend"]


@jdc.pytree_dataclass
class FrontendConfig:
    """Settings of the tactile front-end (static fields fix shapes; the others are traced).

    Attributes:
        discrete_every: the measurement carries the discrete MAP (non-zero confidence) every this many steps.
        refine_map: the MAP is refined below the cell size (the message-weighted mean of its one-step
            neighbourhood) instead of the cell centre.
        check_modes: hypotheses per frame checked by registration before the filter takes the evidence
            (``mode_check``); 0 switches the check off.
        check_bonus: log-likelihood added near each hypothesis whose registration fits.
        registration_max_rms: a registration fits when its rim residual is at most this (m).
        registration_floor_sigma: scale (m) of the check's floor test of each fitting registered pose
            (``mode_check.FLOOR_SIGMA``; ``inf``: none).
        hypotheses: distinct modes of the filter's message reported per step (the MAP first).
    """

    discrete_every: jdc.Static[int] = 1
    refine_map: jdc.Static[bool] = True
    check_modes: jdc.Static[int] = mode_check.MODES
    check_bonus: jax.Array | float = mode_check.BONUS
    registration_max_rms: jax.Array | float = mode_check.MAX_RMS
    registration_floor_sigma: jax.Array | float = mode_check.FLOOR_SIGMA
    hypotheses: jdc.Static[int] = 2


class FrontendState(NamedTuple):
    """The front-end's online state: the discrete filter's state and the number of steps absorbed."""

    filter: FilterState
    count: jax.Array


@jdc.pytree_dataclass
class TactileFrontend:
    """Mask -> evidence -> hypotheses -> :class:`TactileMeasurement` for one object and sensor (a pytree).

    Attributes:
        config: the front-end's settings.
        discrete: the discrete model (its ``poses`` are the grid cells).
        symmetries: ``(M, 3)`` object-frame transforms under which the object looks the same (identity
            first, ``ObjectModel.symmetries``).
        single_shot: the single-shot model that scores masks, or ``None`` (evidence is then passed in).
        imprint: the object's imprint on the sensor for registration, or ``None`` (no registration, no
            mode check).
    """

    config: FrontendConfig
    discrete: DiscreteModel
    symmetries: jax.Array
    single_shot: SingleShotModel | None = None
    imprint: Imprint | None = None

    @staticmethod
    def create(
        discrete: DiscreteModel,
        symmetries=None,
        single_shot: SingleShotModel | None = None,
        imprint: Imprint | None = None,
        config: FrontendConfig | None = None,
    ) -> TactileFrontend:
        """``symmetries`` default: none (the identity)."""
        return TactileFrontend(
            config=FrontendConfig() if config is None else config,
            discrete=discrete,
            symmetries=jnp.zeros((1, 3), jnp.float32) if symmetries is None else jnp.asarray(symmetries, jnp.float32),
            single_shot=single_shot,
            imprint=imprint,
        )

    # ------------------------------------------------------------------ evidence
    def raw_evidence(self, mask: jax.Array) -> jax.Array:
        """``(S,)`` single-shot log-likelihood of a ``(rows, cols)`` contact mask over the grid cells."""
        if self.single_shot is None:
            raise ValueError("TactileFrontend.raw_evidence: the front-end has no single_shot model")
        return log_likelihood(self.single_shot, mask)

    def check(self, evidence: jax.Array, mask: jax.Array | None, gripper_pose: jax.Array) -> jax.Array:
        """``(S,)`` evidence with its strongest hypotheses checked by registration to the mask
        (``mode_check``); unchanged without a mask, an imprint or ``check_modes``."""
        cfg = self.config
        if mask is None or self.imprint is None or cfg.check_modes == 0:
            return evidence
        return mode_check.check_modes(
            self.discrete,
            self.imprint,
            evidence,
            mask,
            gripper_pose,
            cfg.check_modes,
            cfg.check_bonus,
            cfg.registration_max_rms,
            cfg.registration_floor_sigma,
        ).evidence

    def evidence(self, mask: jax.Array, gripper_pose: jax.Array, raw: jax.Array | None = None) -> jax.Array:
        """``(S,)`` the evidence the discrete stage takes for a mask: the single-shot log-likelihood (or
        ``raw``) checked by registration. ``discrete.decode_batch`` on it is the offline discrete estimate."""
        return self.check(self.raw_evidence(mask) if raw is None else raw, mask, gripper_pose)

    # ------------------------------------------------------------------ online
    def empty_state(self) -> FrontendState:
        """The state before the first frame."""
        filt = discrete_init(self.discrete, jnp.zeros(self.discrete.num_cells), jnp.zeros(3))
        return FrontendState(filter=filt, count=jnp.int32(0))

    def step(
        self,
        state: FrontendState,
        gripper_pose: jax.Array,
        evidence: jax.Array,
        mask: jax.Array | None = None,
        predicted: jax.Array | None = None,
    ) -> tuple[FrontendState, TactileMeasurement]:
        """Absorb one frame online: check the ``(S,)`` evidence against the ``(rows, cols)`` mask, advance
        the discrete filter with the measured ``(3,)`` gripper pose in W, and measure.

        ``predicted``: the estimator's ``(3,)`` predicted relative pose of this step
        (``EstimatorController.predict``), which picks the MAP's symmetric twin; ignored at the first step.
        """
        evidence = self.check(evidence, mask, gripper_pose)
        fresh = state.count == 0
        filt = jax.lax.cond(
            fresh,
            lambda: discrete_init(self.discrete, evidence, gripper_pose),
            lambda: discrete_step(self.discrete, state.filter, evidence, gripper_pose),
        )
        log_msg = filt.log_msg
        cells = mode_check.distinct_modes(self.discrete, log_msg, self.config.hypotheses)  # the MAP first
        best = cells[0]
        confidence = 1.0 / jnp.sum(jnp.exp(log_msg - log_msg[best]))
        hypotheses = (self.discrete.poses[cells], log_msg[cells] - log_msg[best])
        X_ref = self._refined_map(log_msg, best)
        measurement = self._measure(X_ref, confidence, hypotheses, mask, predicted, state.count)
        return FrontendState(filter=filt, count=state.count + 1), measurement

    def smoothed(
        self,
        state: FrontendState,
        cell: jax.Array,
        confidence: jax.Array,
        mask: jax.Array | None = None,
        predicted: jax.Array | None = None,
    ) -> tuple[FrontendState, TactileMeasurement]:
        """Measure one step offline from the whole log's Viterbi decode: its ``()`` MAP ``cell`` and max-marginal
        ``confidence`` (``discrete.decode_batch`` on :meth:`evidence`) instead of the filter's, which has
        not seen the future. The filter does not run (its state only counts steps)."""
        X = self.discrete.poses[cell]
        scores = jnp.zeros(self.config.hypotheses).at[1:].set(-jnp.inf)
        hyps = jnp.broadcast_to(X, (self.config.hypotheses, 3))
        measurement = self._measure(X, confidence, (hyps, scores), mask, predicted, state.count)
        return state._replace(count=state.count + 1), measurement

    def measure_cell(
        self,
        state: FrontendState,
        cell: jax.Array,
        mask: jax.Array | None = None,
        predicted: jax.Array | None = None,
    ) -> TactileMeasurement:
        """The measurement of this step had the filter's ``()`` ``cell`` been its MAP: the cell refined,
        its symmetric twin nearest ``predicted``, the mask registered from it, and its confidence within
        its half of the grid (the cells within a quarter turn of its angle), so that a mode and its
        half-turn twin are each measured as if the other were ruled out. ``state``: the front-end state
        after :meth:`step` (its filter holds this step's message); the hypothesis fields are the cell's
        alone. One hypothesis of a multi-hypothesis tracker (``control.hypotheses``)."""
        log_msg = state.filter.log_msg
        theta = self.discrete.poses[:, 2]
        half = jnp.abs(wrap_angle(theta - theta[cell])) <= jnp.pi / 2
        confidence = 1.0 / jnp.sum(jnp.where(half, jnp.exp(log_msg - log_msg[cell]), 0.0))
        hypotheses = (self.discrete.poses[cell][None], jnp.zeros(1))
        X_ref = self._refined_map(log_msg, cell)
        return self._measure(X_ref, confidence, hypotheses, mask, predicted, state.count - 1)

    def _refined_map(self, log_msg: jax.Array, best: jax.Array) -> jax.Array:
        """``(3,)`` the MAP cell moved to the mean of its one-step neighbourhood (``DiscreteModel.successors``,
        duplicates of the padding counted once) weighted by ``softmax(log_msg)``; angles averaged as offsets
        from the MAP's. With ``refine_map`` off: the MAP cell ``best``."""
        X_best = self.discrete.poses[best]
        if not self.config.refine_map:
            return X_best
        nbrs = self.discrete.successors[best]
        first = ~jnp.any(jnp.tril(nbrs[:, None] == nbrs[None, :], k=-1), axis=1)
        w = jax.nn.softmax(jnp.where(first, log_msg[nbrs], -jnp.inf))
        return X_best + w @ pose_offset(self.discrete.poses[nbrs], X_best)

    def _measure(self, X_ref, confidence, hypotheses, mask, predicted, count) -> TactileMeasurement:
        """The measurement of a step whose MAP is ``X_ref`` with ``confidence``; ``hypotheses``: ``(K, 3)``
        cell poses (the MAP cell first) and their ``(K,)`` scores."""
        cfg = self.config
        fresh = count == 0
        if predicted is not None:
            X_map = jnp.where(fresh, X_ref, nearest_twin(predicted, X_ref, TWIN_LENGTH, self.symmetries))
        else:
            X_map = X_ref
        confidence = jnp.where((count % cfg.discrete_every) == 0, confidence, 0.0)
        X_reg, information, registered = X_map, jnp.zeros((3, 3)), jnp.asarray(False)
        if mask is not None and self.imprint is not None:
            reg = register(self.imprint, mask, X_map)
            X_reg, information = reg.X, reg.information
            registered = (reg.rms <= cfg.registration_max_rms) & (reg.rim > 0)
        return TactileMeasurement(
            X_map=X_map,
            confidence=confidence,
            X_reg=X_reg,
            information=information,
            registered=registered,
            discrete=hypotheses[0][0],
            hypotheses=hypotheses[0],
            hypothesis_scores=hypotheses[1],
        )
