"""Online multi-hypothesis estimation: K estimator windows, one per mode of the tactile evidence, solved as one.

The sensed part of a grasp often looks the same turned half a turn, and the discrete filter's MAP, having
seen only the first frames, may favour the wrong twin; a single estimator window then follows it and the
controller acts on it. :class:`MultiHypothesis` carries ``K`` windows (``EstimatorState`` with a leading
``K`` axis), one per distinct mode of the filter's message (:func:`twin_modes`: the MAP, then the best cell
over ``pi / K`` away in angle from those picked, for ``K = 2`` the MAP's half-turn twin), each absorbing
the measurement of its own mode (``TactileFrontend.measure_cell``), stepped by one ``vmap`` of
``EstimatorController.step`` (on a CPU one after another: :attr:`MultiHypothesis.vmapped`). Each keeps a
running score, the online, recursive form of the offline half-turn tie rule (``apps.pipeline``'s
``half_turn_check``): its mode's forward message (the best path's log-probability ending there, as the
decode score offline), less the evidence of the steps where every hypothesis's mask registers (there the
evidence's difference is the grid's offset, not what the mask shows), less the sum of its windows' final
costs divided by the slots they hold (the friction model's, proprioception's and touch's negative
log-likelihood per step). Nothing uses the future.

Each step the hypotheses take the modes in the order of their scores, each the nearest mode left; one
whose nearest left lies over ``reseed_distance`` from its prediction has lost its mode and is re-seeded
there with a fresh window, starting at the leader's score. The controller plans on the leader, which
hands over only to a hypothesis ahead by ``switch_margin`` (so a fresh window's small cost does not flip
it back and forth).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc

from texterity_jax.discrete.model import DiscreteModel
from texterity_jax.estimation.estimator import Estimate, EstimatorController, EstimatorState, Goal
from texterity_jax.geometry import wrap_angle
from texterity_jax.metrics import nearest_twin, normalized_error
from texterity_jax.perception.frontend import FrontendState, TactileFrontend
from texterity_jax.perception.measurement import TWIN_LENGTH, TactileMeasurement

__all__ = ["HypothesesState", "MultiHypothesis", "twin_modes"]


class HypothesesState(NamedTuple):
    """The multi-hypothesis tracker's online state (a pytree of fixed shapes).

    estimator: the hypotheses' windows, ``EstimatorState`` with ``(K, ...)`` leaves. tie: ``(K,)`` summed
    evidence of each hypothesis's mode over the steps where every hypothesis registered. cost: ``(K,)``
    summed window costs per slot. leader: int32 the hypothesis the controller plans on. score: ``(K,)``
    the running scores of the last step. reseeds: ``(K,)`` int32 re-seeds so far.
    """

    estimator: EstimatorState
    tie: jax.Array
    cost: jax.Array
    leader: jax.Array
    score: jax.Array
    reseeds: jax.Array


def twin_modes(discrete: DiscreteModel, log_msg: jax.Array, count: int) -> tuple[jax.Array, jax.Array]:
    """``(count,)`` cells of distinct modes of the ``(S,)`` message: the MAP, then greedily the best cell over
    ``pi / count`` in angle from every cell picked (``count = 2``: the best of the MAP's other half-turn);
    and ``(count,)`` bool, the cell is a real mode (some cell was left to pick)."""
    theta = discrete.poses[:, 2]

    def pick(left, _):
        best = jnp.argmax(left)
        near = jnp.abs(wrap_angle(theta - theta[best])) <= jnp.pi / count
        return jnp.where(near, -jnp.inf, left), (best, left[best] > -jnp.inf)

    _, (cells, valid) = jax.lax.scan(pick, log_msg, None, length=count)
    return cells.astype(jnp.int32), valid


@jdc.pytree_dataclass
class MultiHypothesis:
    """Settings of the multi-hypothesis tracker (``count`` static; the rest traced).

    Attributes:
        count: hypotheses ``K`` (>= 2; a loop without a tracker is the single-hypothesis estimator).
        switch_margin: the leader hands over to a hypothesis whose score exceeds its own by this (log
            probability).
        reseed_distance: a hypothesis whose nearest free mode lies farther than this from its prediction
            (normalized error, 1 rad like 1 cm, ``metrics.normalized_error`` at ``TWIN_LENGTH``) is re-seeded.
        vmapped: the windows' estimator steps run in one ``vmap`` (``True``) or one after another (``False``;
            the same results up to round-off). ``None``: one after another where JAX's default backend is the
            CPU, whose small kernels cost by their number, not their size; under ``vmap`` the solver's loop
            runs until every window has stopped and its branches both run.
    """

    count: jdc.Static[int] = 2
    switch_margin: jax.Array | float = 2.0
    reseed_distance: jax.Array | float = 1.0
    vmapped: jdc.Static[bool | None] = None

    def empty_state(self, ctrl: EstimatorController) -> HypothesesState:
        """The state before the first measurement: ``K`` empty windows, level scores, hypothesis 0 leads."""
        K = self.count
        if K < 2:
            raise ValueError(f"MultiHypothesis count: expected >= 2 hypotheses, got {K}")
        if self.vmapped not in (None, True, False):
            raise ValueError(f"MultiHypothesis vmapped: expected True, False or None, got {self.vmapped!r}")
        empty = jax.tree.map(lambda a: jnp.broadcast_to(a, (K, *jnp.shape(a))), ctrl.empty_state())
        zeros = jnp.zeros(K)
        return HypothesesState(empty, zeros, zeros, jnp.int32(0), zeros, jnp.zeros(K, jnp.int32))

    def update(
        self,
        frontend: TactileFrontend,
        ctrl: EstimatorController,
        fstate: FrontendState,
        hs: HypothesesState,
        gripper_pose: jax.Array,
        evidence: jax.Array,
        goal: Goal,
        mask: jax.Array | None = None,
        plan: bool = True,
    ) -> tuple[FrontendState, HypothesesState, TactileMeasurement, Estimate]:
        """One online update of every hypothesis (``control.loop.update``'s arguments, ``hs`` for the
        single window): the front-end absorbs the frame with the leader's prediction, the hypotheses take
        the filter's modes (re-seeding those that lost theirs), each window absorbs its mode's measurement
        in one ``vmap``-ed :meth:`EstimatorController.step`, the scores advance and the leader may change.

        Returns the front-end state, the tracker's state, the leader's measurement (its ``discrete`` and
        ``hypotheses`` the front-end's) and the leader's estimate and plan."""
        K = self.count
        windows = hs.estimator
        predicted = jax.vmap(ctrl.predict, in_axes=(0, None))(windows, gripper_pose)
        fstate, front = frontend.step(fstate, gripper_pose, evidence, mask, predicted[hs.leader])
        log_msg = fstate.filter.log_msg
        cells, valid = twin_modes(frontend.discrete, log_msg, K)
        poses = frontend.discrete.poses[cells]
        twins = jax.vmap(lambda X: jax.vmap(lambda P: nearest_twin(X, P, TWIN_LENGTH, frontend.symmetries))(poses))(
            predicted
        )  # (K hypotheses, K modes, 3)
        dist = normalized_error(predicted[:, None], twins, TWIN_LENGTH)

        def take(claimed, k):
            j = jnp.argmin(dist[k] + jnp.where(claimed, 1e3, 0.0) + jnp.where(valid, 0.0, 1e6))
            return claimed.at[j].set(True), j

        order = jnp.argsort(-hs.score)
        _, picked = jax.lax.scan(take, jnp.zeros(K, bool), order)
        fresh = windows.count == 0
        mode = jnp.where(fresh, jnp.arange(K), jnp.zeros(K, jnp.int32).at[order].set(picked))
        reseed = ~fresh & valid[mode] & (dist[jnp.arange(K), mode] > self.reseed_distance)
        empty = ctrl.empty_state()
        windows = jax.tree.map(lambda e, w: jnp.where(reseed.reshape(-1, *[1] * e.ndim), e[None], w), empty, windows)
        tie = jnp.where(reseed, hs.tie[hs.leader], hs.tie)
        cost = jnp.where(reseed, hs.cost[hs.leader], hs.cost)
        anchor = jnp.where((reseed | fresh)[:, None], poses[mode], predicted)
        measurements = jax.vmap(lambda c, X: frontend.measure_cell(fstate, c, mask, X))(cells[mode], anchor)
        windows, estimates = self._each(lambda s, m: ctrl.step(s, gripper_pose, m, goal, plan), windows, measurements)
        both = jnp.all(measurements.registered)
        tie = tie + jnp.where(both, evidence[cells[mode]], 0.0)
        slots = jnp.maximum(jnp.sum(windows.filled, axis=1), 1)
        cost = cost + estimates.status.final_cost / slots
        score = log_msg[cells[mode]] - tie - cost
        best = jnp.argmax(score)
        leader = jnp.where(score[best] > score[hs.leader] + self.switch_margin, best, hs.leader).astype(jnp.int32)
        hs = HypothesesState(windows, tie, cost, leader, score, hs.reseeds + reseed)
        pick = lambda a: a[leader]  # noqa: E731
        measurement = jax.tree.map(pick, measurements)._replace(
            discrete=front.discrete, hypotheses=front.hypotheses, hypothesis_scores=front.hypothesis_scores
        )
        return fstate, hs, measurement, jax.tree.map(pick, estimates)

    def _each(self, fn, *trees):
        """``fn`` over the leading ``K`` axis of ``trees``: one ``vmap``, or ``lax.map`` (:attr:`vmapped`)."""
        vmapped = jax.default_backend() != "cpu" if self.vmapped is None else self.vmapped
        return jax.vmap(fn)(*trees) if vmapped else jax.lax.map(lambda args: fn(*args), trees)
