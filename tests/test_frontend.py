"""The tactile front-end (``perception.frontend.TactileFrontend``) against the stages built on it: its per-frame
evidence is what the offline discrete estimate decodes (``pipeline.estimate_discrete``), its online step
followed by the estimator's is the closed loop's update (``control.loop.update``), and its measurement's
contract (no mask: not registered; hypotheses distinct, the MAP first).

One small problem shared by every test: the aux object on a coarse grid (10 mm / 20 deg cells, the occupancy
single-shot model, no temperature calibration, as ``test_sharding``) and two kinematic episodes
(``sim.kinematic``) of 8 and 6 steps whose masks are rendered at the true relative poses with a few
flipped pixels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import assert_identical

from texterity_jax import friction as fr
from texterity_jax.apps.pipeline import estimate_discrete
from texterity_jax.control.loop import update
from texterity_jax.discrete import DiscreteModel, decode_batch
from texterity_jax.estimation.estimator import EstimatorConfig, EstimatorController, Goal
from texterity_jax.geometry import Floor, pose_offset, relative
from texterity_jax.logs import Log, sensor_to_dict
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.frontend import FrontendConfig, TactileFrontend
from texterity_jax.perception.grid import PoseGrid
from texterity_jax.perception.prepare import Prepared
from texterity_jax.perception.single_shot import SingleShotModel
from texterity_jax.sensing.sensor import SensorModel, render_masks
from texterity_jax.sim.kinematic import kinematic_episode

STEPS = (8, 6)
"""Steps of the two logs: the estimator's window of 4 past slots slides in the first."""
CELL = np.array([5e-3, 5e-3, np.deg2rad(10.0)])
"""The scale by which ``mode_check.distinct_modes`` calls hypotheses distinct (1.5 of it on some axis)."""
HYPOTHESES = 3

raw_evidence = jax.jit(TactileFrontend.raw_evidence)
frontend_step = jax.jit(TactileFrontend.step)
loop_update = jax.jit(update)


@jax.jit
def by_hand(fe, ctrl, fstate, state, gripper_pose, evidence, goal, mask):
    """The closed loop's update spelled out: the estimator's twin prediction, the front-end's step, the
    estimator's step (planning)."""
    fstate, measurement = fe.step(fstate, gripper_pose, evidence, mask, ctrl.predict(state, gripper_pose))
    state, estimate = ctrl.step(state, gripper_pose, measurement, goal, True)
    return fstate, state, measurement, estimate


@pytest.fixture(scope="module")
def problem():
    """``(prep, frontend, logs, masks)``: the models, their front-end (``FrontendConfig(hypotheses=3)``, the
    mode check on) and the two logs with their ``(T, rows, cols)`` masks."""
    obj, sensor, floor = ObjectModel.builtin("aux"), SensorModel.create(), Floor()
    grid = PoseGrid.build(obj, sensor, trans_res=1e-2, rot_res=np.deg2rad(20.0))
    single_shot = SingleShotModel.build(grid, obj, sensor, subcells="occupancy")
    prep = Prepared(obj, sensor, floor, grid, single_shot, DiscreteModel.from_grid(grid, obj, floor), {})
    rng = np.random.default_rng(0)
    logs, masks = [], []
    for i, steps in enumerate(STEPS):
        ep = kinematic_episode(obj, sensor, floor, jax.random.PRNGKey(10 + i), steps, np.asarray(grid.poses))
        m = np.asarray(render_masks(sensor, obj, jnp.asarray(ep.relative, jnp.float32)))
        m = m ^ (rng.uniform(size=m.shape) < 0.005)
        log = Log(
            timestamps=0.1 * np.arange(steps, dtype=np.float64),
            gripper_poses=ep.gripper,
            object={"name": obj.name},
            sensor=sensor_to_dict(sensor),
            floor={"height": float(floor.height), "normal_angle": float(floor.normal_angle)},
            masks=m,
            object_poses=ep.object,
            contacts=ep.contacts,
        ).validate()
        logs.append(log)
        masks.append(m)
    return prep, prep.frontend(FrontendConfig(hypotheses=HYPOTHESES)), logs, masks


def test_decoding_the_frontends_evidence_is_the_pipelines_discrete_estimate(problem):
    """``discrete.decode_batch`` of each log alone on ``TactileFrontend.evidence`` of each frame (the
    single-shot likelihood checked by registration) is ``pipeline.estimate_discrete``'s batched decode of
    both logs: the same MAP cell at every step, the same confidences (measured 4e-6 apart); its single
    shot is the raw evidence's best cell. The check is not idle here: it re-weights some frame's evidence."""
    prep, fe, logs, masks = problem
    estimates = estimate_discrete(prep, logs, masks=masks, frontend=fe.config)
    evidence = jax.jit(TactileFrontend.evidence)
    checked_somewhere = False
    for log, m, est in zip(logs, masks, estimates, strict=True):
        g = jnp.asarray(log.gripper_poses, jnp.float32)
        raw = jnp.stack([raw_evidence(fe, jnp.asarray(mask)) for mask in m])
        ev = jnp.stack([evidence(fe, jnp.asarray(mask), g[t]) for t, mask in enumerate(m)])
        checked_somewhere |= bool(jnp.any(ev != raw))
        res = decode_batch(fe.discrete, ev[None], g[None], jnp.ones((1, len(m)), bool))
        path = np.asarray(res.path[0])
        assert path.shape == est.cells.shape == (len(m),)
        np.testing.assert_array_equal(path, est.cells)
        # the confidences to float32 round-off (frame by frame against vmapped over the padded batch)
        np.testing.assert_allclose(np.asarray(res.confidence[0]), est.confidence, rtol=0, atol=2e-5)
        np.testing.assert_array_equal(np.asarray(fe.discrete.poses)[path], est.discrete)
        np.testing.assert_array_equal(np.asarray(prep.grid.poses)[np.argmax(raw, axis=1)], est.single_shot)
    assert checked_somewhere


@pytest.fixture(scope="module")
def controller(problem):
    """The estimator-controller of the aux object (4 past, 2 planned slots; the library's prior) and a goal
    turning the first log's start grasp by 0.2 rad."""
    prep, _, logs, _ = problem
    ctrl = EstimatorController.create(
        prep.obj.hull, prep.floor, fr.PRIOR, EstimatorConfig(past=4, future=2), prep.obj.symmetries
    )
    X0 = np.asarray(relative(logs[0].gripper_poses[0], logs[0].object_poses[0]))
    goal = Goal.create(relative=X0 + np.array([0.0, 0.0, 0.2]), relative_mask=(0.0, 0.0, 1.0))
    return ctrl, goal


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_frontend_step_then_estimator_step_is_the_loops_update(problem, controller):
    """Each step: the estimator's twin prediction, ``TactileFrontend.step`` on the frame's raw evidence and
    mask, then ``EstimatorController.step`` on its measurement give the same numbers as
    ``control.loop.update``: states, measurement and estimate, bit for bit (each side jitted whole: XLA's
    fusion across a jit boundary moves float32 round-off, measured 2e-12 m in a contact point), over a
    log whose window slides and whose masks register."""
    _, fe, logs, masks = problem
    ctrl, goal = controller
    g = jnp.asarray(logs[0].gripper_poses, jnp.float32)
    ref = got = (fe.empty_state(), ctrl.empty_state())
    registered = []
    for t, mask in enumerate(masks[0]):
        mask = jnp.asarray(mask)
        ev = raw_evidence(fe, mask)
        fs, s, meas, est = by_hand(fe, ctrl, *got, g[t], ev, goal, mask)
        got = (fs, s)
        fs_ref, s_ref, meas_ref, est_ref = loop_update(fe, ctrl, *ref, g[t], ev, goal, mask)
        ref = (fs_ref, s_ref)
        assert_identical((got, meas, est), (ref, meas_ref, est_ref), f"step {t}")
        registered.append(bool(meas.registered))
    assert int(got[0].count) == len(masks[0]) and int(got[1].first_slot) == -1  # the window slid
    assert any(registered), registered
    assert int(est.plan_status.iterations) > 0  # the plan was solved


def test_a_measurement_without_a_mask_is_not_registered(problem):
    """Without a mask (online and from the offline decode's cell) the registered pose is the MAP itself with
    no information; the same frame with its mask registers, off the MAP. A front-end without an imprint
    registers nothing even with the mask."""
    prep, fe, logs, masks = problem
    g0, mask = jnp.asarray(logs[0].gripper_poses[0], jnp.float32), jnp.asarray(masks[0][0])
    ev = raw_evidence(fe, mask)
    step, smoothed = frontend_step, jax.jit(TactileFrontend.smoothed)
    _, bare = step(fe, fe.empty_state(), g0, ev, None, None)
    _, decoded = smoothed(fe, fe.empty_state(), jnp.argmax(ev), jnp.float32(1.0), None, None)
    for meas in (bare, decoded):
        assert not bool(meas.registered)
        np.testing.assert_array_equal(np.asarray(meas.X_reg), np.asarray(meas.X_map))
        np.testing.assert_array_equal(np.asarray(meas.information), np.zeros((3, 3)))
    _, with_mask = step(fe, fe.empty_state(), g0, ev, mask, None)
    assert bool(with_mask.registered)
    assert np.abs(np.asarray(pose_offset(with_mask.X_reg, with_mask.X_map))).max() > 1e-5
    assert np.linalg.eigvalsh(np.asarray(with_mask.information)).max() > 0
    no_imprint = TactileFrontend.create(prep.discrete, prep.obj.symmetries, prep.single_shot, config=fe.config)
    _, blind = step(no_imprint, no_imprint.empty_state(), g0, ev, mask, None)
    assert not bool(blind.registered)
    np.testing.assert_array_equal(np.asarray(blind.X_reg), np.asarray(blind.X_map))


def test_hypotheses_are_distinct_and_the_map_comes_first(problem):
    """At every online step of both logs: ``FrontendConfig.hypotheses`` cells of the filter's message, each
    1.5 cells of ``distinct_modes``' scale from the others on some axis, in order of their log-message; the
    first is the MAP cell (``TactileMeasurement.discrete``, the message's best) with score 0, the scores
    are the cells' log-messages relative to it."""
    _, fe, logs, masks = problem
    poses = np.asarray(fe.discrete.poses)
    for log, m in zip(logs, masks, strict=True):
        fs = fe.empty_state()
        for t, mask in enumerate(m):
            mask = jnp.asarray(mask)
            g = jnp.asarray(log.gripper_poses[t], jnp.float32)
            fs, meas = frontend_step(fe, fs, g, raw_evidence(fe, mask), mask, None)
            hyps, scores = np.asarray(meas.hypotheses), np.asarray(meas.hypothesis_scores)
            log_msg = np.asarray(fs.filter.log_msg)
            assert hyps.shape == (HYPOTHESES, 3) and scores.shape == (HYPOTHESES,)
            np.testing.assert_array_equal(hyps[0], poses[np.argmax(log_msg)])
            np.testing.assert_array_equal(hyps[0], np.asarray(meas.discrete))
            assert scores[0] == 0.0 and np.all(np.diff(scores) <= 0) and np.all(np.isfinite(scores))
            for k in range(HYPOTHESES):
                cell = np.flatnonzero(np.all(poses == hyps[k], axis=1))
                assert len(cell) == 1, (t, k)
                np.testing.assert_allclose(scores[k], log_msg[cell[0]] - log_msg.max(), rtol=0, atol=1e-5)
                for j in range(k):
                    gap = np.abs(np.asarray(pose_offset(jnp.asarray(hyps[k]), jnp.asarray(hyps[j])))) / CELL
                    assert gap.max() >= 1.5, (t, j, k, hyps)
