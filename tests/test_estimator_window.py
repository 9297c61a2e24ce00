"""The estimator's sliding window with marginalisation against a full-batch LM over the whole log.

The window side is ``EstimatorController.step`` itself, unchanged, run online over a 200-step log (20 past
+ 10 future slots, the estimator's default sigmas and LM settings, no goal): each slide marginalises the
dropped state into a prior on the next one and ``V`` (``solver.marginalize``), exactly what users run.
Its tactile input is one ``TactileMeasurement`` per step, as the front-end hands it over; here it carries
the log's MAPs (truth + noise) and their confidences directly (``estimation_helpers.tactile_measurement``:
no registration), so no discrete filter runs.

The full batch is the estimator's own estimation problem over all 200 past slots
(``EstimatorController.window_problem`` with ``past=200``, the same MAPs and confidences), so both sides
have the same factors. Without marginalisation (the dropped states simply forgotten) the last window
would solve the factors of its own 20 steps and nothing else: the same problem with only the last 20
slots measured (the estimator's right-aligned start-up layout: unmeasured slots are tied to their
successor and carry no information), warm-started from the final window.

The log is a pivoting motion on the friction-model plant that keeps the object on one contact vertex and
in contact (stick and slide, no separation, no contact switch). Its last 30 MAPs have confidence 0.1
(an ambiguous tactile patch: ``sigma_tac`` x 3.2), so that the last window needs its history: with full
confidence everywhere 20 steps of MAPs pin the relative pose about as well as 200 (the friction factor's
per-step noise gives the poses a memory of ~10 steps) and forgetting costs only 0.1-0.7 mm / 0.1-0.7 deg.

Measured (this log, noise seed 0): marginalised 0.02 mm / 0.07 deg from the full batch, forgotten
0.67 mm / 1.3 deg. Over noise seeds 0-3 the marginalised gap is 0.33 / 0.95 / 0.14 / 0.17 times the
tolerance and the forgotten one 6.7 / 4.8 / 1.3 / 1.4 times: the marginal prior is a linearisation, and
where a step of F_fric sits on its stick / slide boundary when it is dropped, the information it passes
on about ``V`` (mu matters only when sliding) depends on the side; seed 1 ends with mu 0.38 against the
full batch's 0.47.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import HULL, PRIOR, TRUTH, measured_state, noisy_measurements, pose_gaps, tactile_measurement

from texterity_jax import friction as fr
from texterity_jax.estimation.estimator import OFFLINE_LM, EstimatorConfig, EstimatorController, Goal
from texterity_jax.estimation.solver import LMConfig, Status, solve
from texterity_jax.geometry import Floor, compose, lowest_point, relative

pytestmark = pytest.mark.slow  # ~1.5 min: two big compilations (the online step, the 210-slot batch)

T = 200
TOL_TRN, TOL_ROT = 2e-4, float(np.deg2rad(0.2))
FULL_LM = LMConfig(max_iterations=200, cost_rtol=1e-9)
GOAL = Goal.create()  # no goal: the plan only keeps pushing into the floor


def pivot_log(steps: int = T):
    """A gripper pivoting the object about its floor contact (+-14 deg, period 100 steps) while moving
    along the floor (+-2 mm, period 70) and pressing 0.05 mm per step, on the friction-model plant.

    Returns ``(gripper, object, modes, switched)``: ``(T, 3)`` true poses in W, the ``(T-1,)`` contact modes
    of the steps and the ``(T,)`` contact-switch flags.
    """
    floor = Floor()
    X0 = np.array([0.0, -0.01, 0.8])
    g0 = np.array([0.0, 0.03, 0.0])
    d, _ = lowest_point(compose(g0, X0), jnp.asarray(HULL), floor)
    g0 = g0 - np.array([0.0, float(d), 0.0])  # the object rests on the floor
    o0 = np.asarray(compose(g0, X0))
    c0 = np.asarray(lowest_point(jnp.asarray(o0), jnp.asarray(HULL), floor)[1])
    t = np.arange(steps)
    angle = 0.25 * np.sin(2 * np.pi * t / 100)
    rot = np.stack([np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle)], -1).reshape(steps, 2, 2)
    xy = c0 + np.einsum("tij,j->ti", rot, g0[:2] - c0)  # rotation about the contact point
    xy[:, 0] += 2e-3 * np.sin(2 * np.pi * t / 70)
    xy[:, 1] -= 5e-5 * t
    gripper = np.concatenate([xy, (g0[2] + angle)[:, None]], axis=1)
    roll = fr.rollout(jnp.asarray(gripper), jnp.asarray(o0), jnp.asarray(c0), TRUTH, jnp.asarray(HULL), floor)
    return gripper, np.asarray(roll.object, np.float64), np.asarray(roll.mode[1:]), np.asarray(roll.switched)


@jax.jit
def run_online(ctrl: EstimatorController, g_measured: jax.Array, measurements):
    """``ctrl.step`` over the log (one ``lax.scan`` over the ``(T, ...)`` measurements) -> final state and the
    per-step status of the estimation solve."""

    def body(s, xs):
        s, est = ctrl.step(s, xs[0], xs[1], GOAL)
        return s, est.status.status

    return jax.lax.scan(body, ctrl.empty_state(), (g_measured, measurements))


def _gaps(values, start: int, ref, ref_start: int, count: int) -> dict:
    """Largest differences between slots ``start ..`` of ``values`` and ``ref_start ..`` of ``ref`` (``count``
    slots): gripper, object and relative poses and contact points; translations in m, rotations in rad."""
    a, b = slice(start, start + count), slice(ref_start, ref_start + count)
    g_trn, g_rot = pose_gaps(values["g"][a], ref["g"][b])
    o_trn, o_rot = pose_gaps(values["o"][a], ref["o"][b])
    x_trn, x_rot = pose_gaps(relative(values["g"][a], values["o"][a]), relative(ref["g"][b], ref["o"][b]))
    c_trn = float(np.abs(np.asarray(values["c"][a], np.float64) - np.asarray(ref["c"][b], np.float64)).max())
    trn, rot = max(g_trn, o_trn, x_trn, c_trn), max(g_rot, o_rot, x_rot)
    return {"trn": trn, "rot": rot, "normalized": max(trn / TOL_TRN, rot / TOL_ROT)}


def test_sliding_window_with_marginalisation_matches_the_full_batch():
    gripper, objects, modes, switched = pivot_log()
    assert np.all(modes <= fr.Mode.SLIDE_NEG) and not switched.any()  # the log stays in contact, one vertex
    assert 0.2 < np.mean(modes == fr.Mode.STICK) < 0.8  # and both sticks and slides: V is observable
    g_meas, X_map = noisy_measurements(np.random.default_rng(0), gripper, objects)
    g_meas, X_map = g_meas.astype(np.float32), X_map.astype(np.float32)
    weights = np.where(np.arange(T) >= T - 30, 0.1, 1.0).astype(np.float32)
    # the offline solver settings: the window converged at each step, so what is left is the marginalisation's
    ctrl = EstimatorController.create(HULL, Floor(), PRIOR, EstimatorConfig(lm=OFFLINE_LM))
    P = ctrl.config.past

    final, statuses = run_online(ctrl, g_meas, tactile_measurement(X_map, weights))
    assert np.all(np.asarray(statuses) != Status.FAILED)
    assert int(final.count) == T and int(final.first_slot) == -1  # every step absorbed, the first marginalised
    np.testing.assert_array_equal(np.asarray(final.map_weight), weights[-P:])  # the window holds the last P

    full_ctrl = dataclasses.replace(ctrl, config=dataclasses.replace(ctrl.config, past=T))
    batch = measured_state(full_ctrl, g_meas, X_map, weights)
    full, status = solve(full_ctrl.window_problem(batch), full_ctrl.estimation_values(batch.values), FULL_LM)
    assert int(status.status) == Status.CONVERGED

    marginalised = _gaps(final.values, 0, full, T - P, P)

    # Forgetting instead: only the last P slots measured, no first-contact prior, warm-started from the
    # final window; solved with the same compiled program as the full batch.
    filled = np.arange(T) >= T - P
    forget = measured_state(full_ctrl, g_meas, X_map, weights, filled=filled, first_contact=False)
    src = np.concatenate([np.zeros(T - P, int), np.arange(P)])
    warm = full_ctrl.estimation_values(forget.values).set(
        **{k: final.values[k][src] for k in ("g", "o", "c")}, v=final.values["v"]
    )
    forgot, status = solve(full_ctrl.window_problem(forget), warm, FULL_LM)
    assert int(status.status) == Status.CONVERGED
    forgotten = _gaps(forgot, T - P, full, T - P, P)

    def show(name, gap, v):
        ratio, mu = np.exp(np.asarray(v[0], np.float64))
        print(f"{name:14s} {gap['trn'] * 1e3:8.4f} mm {np.rad2deg(gap['rot']):8.4f} deg   V = ({ratio:.1f}, {mu:.3f})")

    print(f"\nfinal window against the full batch over {T} steps (V true {TRUTH.ratio}, {TRUTH.mu})")
    show("marginalised", marginalised, final.values["v"])
    show("forgotten", forgotten, forgot["v"])
    show("full batch", {"trn": 0.0, "rot": 0.0}, full["v"])
    assert marginalised["trn"] < TOL_TRN and marginalised["rot"] < TOL_ROT, marginalised
    assert forgotten["normalized"] > 3.0, forgotten  # forgetting is measurably worse: > 3x the tolerance
