"""Discrete pose estimator: model tables and heights, native Viterbi against brute force, a float64
NumPy reference and PGMax; online/offline agreement, padding, long logs, flat frames, shape errors."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from texterity_jax.discrete import (
    DiscreteConfig,
    DiscreteModel,
    cell_heights,
    decode,
    decode_batch,
    filter_step,
    init,
    path_log_prob,
)
from texterity_jax.geometry import Floor, compose, lowest_point

PIN = np.array([[-0.03, -0.004], [0.03, -0.004], [0.032, 0.0], [0.03, 0.004], [-0.03, 0.004]], np.float32)
FLOOR = Floor(height=-0.035, normal_angle=np.pi / 2 + 0.05)
DEFAULT = DiscreteConfig()


def lattice_grid(na: int, nx: int, ny: int, keep: float = 1.0, seed: int = 0, res: float = 0.005):
    """A regular (angle, x, y) grid with a random validity mask and its 3x3x3 neighbour table.

    Returns ``poses (S, 3)`` float32 and ``neighbors (S, 27)`` int32 (``-1`` off the grid or on an invalid
    cell; the angle wraps), the layout the lead's PoseGrid uses.
    """
    a, x, y = np.meshgrid(np.arange(na), np.arange(nx), np.arange(ny), indexing="ij")
    mask = np.random.default_rng(seed).random(a.shape) < keep
    index = np.full(a.shape, -1)
    index[mask] = np.arange(mask.sum())
    a, x, y = a[mask], x[mask], y[mask]
    poses = np.stack([(x - nx / 2) * res, (y - ny / 2) * res, a * 2 * np.pi / na - np.pi], axis=1)
    columns = []
    for da, dx, dy in itertools.product((-1, 0, 1), repeat=3):
        xx, yy = x + dx, y + dy
        inside = (xx >= 0) & (xx < nx) & (yy >= 0) & (yy < ny)
        columns.append(np.where(inside, index[(a + da) % na, xx.clip(0, nx - 1), yy.clip(0, ny - 1)], -1))
    return poses.astype(np.float32), np.stack(columns, axis=1).astype(np.int32)


SMALL = dict(na=8, nx=5, ny=5, keep=0.7, seed=1)
"""The shared small problem (~140 cells), decoded at ``T = 12`` (and 7) so that tests share compilations."""


def make_model(na, nx, ny, keep=1.0, seed=0, dense_stencil=True, config=None):
    poses, neighbors = lattice_grid(na, nx, ny, keep, seed)
    return DiscreteModel.create(poses, neighbors, PIN, FLOOR, config, dense_stencil), neighbors


def random_log(num_cells: int, num_steps: int, seed: int, scale: float = 2.0):
    """Random evidence ``(T, S)`` and a wandering gripper ``(T, 3)`` (a few mm, a few degrees)."""
    rng = np.random.default_rng(seed)
    evidence = scale * rng.standard_normal((num_steps, num_cells))
    walk = np.cumsum(rng.normal(0.0, [0.002, 0.002, 0.05], (num_steps, 3)), axis=0)
    return jnp.asarray(evidence, jnp.float32), jnp.asarray(walk, jnp.float32)


# ------------------------------------------------------------------ float64 NumPy reference


def heights_np(poses, gripper_poses, floor=FLOOR, hull=PIN):
    """``(T, S)`` float64 lowest-point heights, from scratch: o = g X, hull in W, min along the normal."""
    poses, g, hull = (np.asarray(v, np.float64) for v in (poses, gripper_poses, hull))
    c, s = np.cos(g[:, None, 2]), np.sin(g[:, None, 2])
    ox = g[:, None, 0] + c * poses[None, :, 0] - s * poses[None, :, 1]
    oy = g[:, None, 1] + s * poses[None, :, 0] + c * poses[None, :, 1]
    th = g[:, None, 2] + poses[None, :, 2]
    px = ox[..., None] + np.cos(th)[..., None] * hull[:, 0] - np.sin(th)[..., None] * hull[:, 1]
    py = oy[..., None] + np.sin(th)[..., None] * hull[:, 0] + np.cos(th)[..., None] * hull[:, 1]
    n = np.array([np.cos(floor.normal_angle), np.sin(floor.normal_angle)])
    return (px * n[0] + py * n[1]).min(-1) - floor.height


def log_normal_np(x, sigma):
    return -0.5 * (x / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)


def unaries_np(evidence, h, config):
    """``(T, S)`` float64 evidence plus the per-step floor-contact term (none when its sigma is inf)."""
    sigma = float(config.contact_sigma)
    return np.asarray(evidence, np.float64) + (log_normal_np(h, sigma) if np.isfinite(sigma) else 0.0)


def dense_log_transitions(neighbors, h_prev, h, sigma):
    """``(S, S)`` float64 log-weights ``[i, j]`` of moving from ``i`` to ``j``; ``-inf`` off the table."""
    allowed = np.zeros((len(neighbors),) * 2, bool)
    rows = np.repeat(np.arange(len(neighbors)), neighbors.shape[1])
    ok = neighbors.ravel() >= 0
    allowed[rows[ok], neighbors.ravel()[ok]] = True
    return np.where(allowed, log_normal_np(h[None, :] - h_prev[:, None], sigma), -np.inf)


def viterbi_np(neighbors, poses, evidence, gripper_poses, config=DEFAULT):
    """Textbook float64 Viterbi with backpointers and dense S x S tables: (path, score)."""
    h = heights_np(poses, gripper_poses)
    evidence = unaries_np(evidence, h, config)
    alpha = log_normal_np(h[0], config.prior_sigma) + evidence[0]
    back = []
    for t in range(1, len(evidence)):
        cand = alpha[:, None] + dense_log_transitions(neighbors, h[t - 1], h[t], config.height_sigma)
        back.append(cand.argmax(0))
        alpha = cand.max(0) + evidence[t]
    path = [int(alpha.argmax())]
    for b in reversed(back):
        path.append(int(b[path[-1]]))
    return np.array(path[::-1]), float(alpha.max())


def path_score_np(neighbors, poses, evidence, gripper_poses, path, config=DEFAULT):
    h = heights_np(poses, gripper_poses)
    evidence = unaries_np(evidence, h, config)
    total = log_normal_np(h[0, path[0]], config.prior_sigma) + evidence[0, path[0]]
    for t in range(1, len(path)):
        trans = dense_log_transitions(neighbors, h[t - 1], h[t], config.height_sigma)
        total += trans[path[t - 1], path[t]] + evidence[t, path[t]]
    return float(total)


def brute_force(neighbors, poses, evidence, gripper_poses, config=DEFAULT):
    """All S^T paths in float64 -> (best path, best score, max-marginal confidence of its cells)."""
    num_steps, num_cells = evidence.shape
    h = heights_np(poses, gripper_poses)
    evidence = unaries_np(evidence, h, config)
    paths = np.array(list(itertools.product(range(num_cells), repeat=num_steps)))
    score = log_normal_np(h[0, paths[:, 0]], config.prior_sigma) + evidence[0, paths[:, 0]]
    for t in range(1, num_steps):
        trans = dense_log_transitions(neighbors, h[t - 1], h[t], config.height_sigma)
        score = score + trans[paths[:, t - 1], paths[:, t]] + evidence[t, paths[:, t]]
    best = int(np.argmax(score))
    conf = []
    for t in range(num_steps):
        mm = np.full(num_cells, -np.inf)
        np.maximum.at(mm, paths[:, t], score)
        conf.append(np.exp(mm[paths[best, t]] - np.logaddexp.reduce(mm)))
    return paths[best], score[best], np.array(conf)


# ------------------------------------------------------------------ model


@pytest.mark.parametrize("dense_stencil", [True, False])
def test_heights_match_geometry(dense_stencil):
    model, _ = make_model(**SMALL, dense_stencil=dense_stencil)
    _, gripper_poses = random_log(model.num_cells, 5, seed=1)
    hull = jnp.asarray(PIN)

    @jax.jit
    def both(model, g):
        ref = jax.vmap(lambda x: lowest_point(compose(g, x), hull, FLOOR)[0])(model.poses)
        return cell_heights(model, g), ref, cell_heights(model, g, jnp.array([[3, 0], [7, 2]]))

    for g in gripper_poses:
        heights, ref, some = both(model, g)
        np.testing.assert_allclose(heights, ref, atol=2e-7)
        np.testing.assert_allclose(some, ref[np.array([[3, 0], [7, 2]])], atol=2e-7)
    np.testing.assert_allclose(heights, heights_np(model.poses, gripper_poses[-1:])[0], atol=2e-7)


def test_tables_and_lattice_detection():
    poses, neighbors = lattice_grid(8, 6, 5, keep=0.6, seed=3)
    model = DiscreteModel.create(poses, neighbors, PIN, FLOOR)
    assert model.lattice is not None and model.lattice.shape == (8, 6, 5)
    given_edges = {(i, int(j)) for i, row in enumerate(neighbors) for j in row if j >= 0}
    succ = {(i, int(j)) for i, row in enumerate(np.asarray(model.successors)) for j in row}
    pred = {(int(i), j) for j, row in enumerate(np.asarray(model.predecessors)) for i in row}
    assert succ == given_edges and pred == given_edges
    # A table that is not the lattice's neighbourhood, or cells off the lattice: index gathers.
    cut = neighbors.copy()
    cut[0, cut[0] != 0] = -1
    assert DiscreteModel.create(poses, cut, PIN, FLOOR).lattice is None
    jittered = poses + np.float32(1e-4) * (np.arange(len(poses)) % 2)[:, None]
    assert DiscreteModel.create(jittered, neighbors, PIN, FLOOR).lattice is None


def test_bad_inputs_name_the_argument():
    poses, neighbors = lattice_grid(3, 2, 2)
    with pytest.raises(ValueError, match="poses"):
        DiscreteModel.create(poses[:, :2], neighbors, PIN)
    with pytest.raises(ValueError, match="neighbors"):
        DiscreteModel.create(poses, neighbors[:-1], PIN)
    with pytest.raises(ValueError, match="neighbors"):
        DiscreteModel.create(poses, neighbors + len(poses), PIN)
    with pytest.raises(ValueError, match="neighbors: cell 0 has no neighbour"):
        DiscreteModel.create(poses, np.where(np.arange(len(poses))[:, None] == 0, -1, neighbors), PIN)
    with pytest.raises(ValueError, match="hull"):
        DiscreteModel.create(poses, neighbors, PIN[:, :1])
    model = DiscreteModel.create(poses, neighbors, PIN)
    evidence, gripper_poses = random_log(model.num_cells, 4, seed=0)
    with pytest.raises(ValueError, match="evidence"):
        decode(model, evidence[:, 1:], gripper_poses)
    with pytest.raises(ValueError, match="gripper_poses"):
        decode(model, evidence, gripper_poses[:3])
    with pytest.raises(ValueError, match="valid"):
        decode(model, evidence, gripper_poses, jnp.ones(5, bool))
    with pytest.raises(ValueError, match="evidence0"):
        init(model, evidence[:2], gripper_poses[0])
    with pytest.raises(ValueError, match="gripper_pose"):
        filter_step(model, init(model, evidence[0], gripper_poses[0]), evidence[1], gripper_poses[1, :2])
    with pytest.raises(ValueError, match="gripper_poses"):
        decode_batch(model, evidence[None], gripper_poses[None, :3])


# ------------------------------------------------------------------ exactness


@pytest.mark.parametrize("dense_stencil", [True, False])
def test_decode_is_exact_against_brute_force(dense_stencil):
    model, neighbors = make_model(3, 2, 1, dense_stencil=dense_stencil)  # S = 6, T = 4: 1296 paths
    assert (model.lattice is not None) == dense_stencil
    for seed in range(3):
        evidence, gripper_poses = random_log(6, 4, seed)
        path, score, conf = brute_force(neighbors, model.poses, evidence, gripper_poses)
        result = decode(model, evidence, gripper_poses)
        np.testing.assert_array_equal(result.path, path)
        np.testing.assert_allclose(result.score, score, rtol=1e-5)
        np.testing.assert_allclose(result.confidence, conf, atol=1e-5)
        np.testing.assert_allclose(path_log_prob(model, evidence, gripper_poses, result.path), score, rtol=1e-5)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.0, 5.0),
    prior_sigma=st.floats(0.002, 0.05),
    height_sigma=st.floats(0.001, 0.02),
    contact_sigma=st.one_of(st.just(np.inf), st.floats(0.002, 0.05)),
)
def test_decode_property_brute_force(seed, scale, prior_sigma, height_sigma, contact_sigma):
    config = DiscreteConfig(jnp.float32(prior_sigma), jnp.float32(height_sigma), jnp.float32(contact_sigma))
    model, neighbors = make_model(3, 2, 1, config=config)
    evidence, gripper_poses = random_log(6, 4, seed, scale)
    path, score, conf = brute_force(neighbors, model.poses, evidence, gripper_poses, config)
    result = decode(model, evidence, gripper_poses)
    # Ties (e.g. scale = 0) may pick another optimal path: compare scores, then the path's own score.
    np.testing.assert_allclose(result.score, score, rtol=1e-5, atol=1e-4)
    own = path_score_np(neighbors, model.poses, evidence, gripper_poses, np.asarray(result.path), config)
    np.testing.assert_allclose(own, score, rtol=1e-5, atol=1e-4)
    # Every optimal path has the same max-marginal confidence profile; float32 near-ties cost ~1e-3.
    np.testing.assert_allclose(result.confidence, conf, atol=2e-3)


def test_config_is_traced():
    model, _ = make_model(3, 2, 1, config=DiscreteConfig(jnp.float32(0.005), jnp.float32(0.003), jnp.float32(0.004)))
    evidence, gripper_poses = random_log(6, 4, seed=0)
    first = decode(model, evidence, gripper_poses)
    compiles = []

    def listener(event, *_, **__):
        if event.endswith("backend_compile_duration"):
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        wide = jdc.replace(model, config=DiscreteConfig(jnp.float32(0.05), jnp.float32(0.03), jnp.float32(0.04)))
        second = decode(wide, evidence, gripper_poses)
        jax.jit(lambda x: x + 1)(1.0)  # one compilation, so the listener is known to work
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert len(compiles) == 1
    assert float(second.score) != float(first.score)


@pytest.mark.parametrize("dense_stencil", [True, False])
def test_decode_matches_float64_reference(dense_stencil):
    model, neighbors = make_model(**SMALL, dense_stencil=dense_stencil)
    evidence, gripper_poses = random_log(model.num_cells, 12, seed=5)
    path, score = viterbi_np(neighbors, model.poses, evidence, gripper_poses)
    result = decode(model, evidence, gripper_poses)
    np.testing.assert_array_equal(result.path, path)
    np.testing.assert_allclose(result.score, score, rtol=1e-5)


def test_lattice_and_gather_agree():
    lattice, _ = make_model(**SMALL)
    gather, _ = make_model(**SMALL, dense_stencil=False)
    assert lattice.lattice is not None and gather.lattice is None
    evidence, gripper_poses = random_log(lattice.num_cells, 12, seed=6)
    a, b = decode(lattice, evidence, gripper_poses), decode(gather, evidence, gripper_poses)
    np.testing.assert_array_equal(a.path, b.path)
    np.testing.assert_allclose(a.score, b.score, rtol=1e-6)
    np.testing.assert_allclose(a.confidence, b.confidence, atol=1e-5)
    np.testing.assert_allclose(a.final_state.log_msg, b.final_state.log_msg, atol=1e-3)


@pytest.mark.parametrize("shape, keep", [((1, 4, 3), 1.0), ((2, 3, 4), 0.8), ((9, 7, 6), 0.4)])
def test_lattice_filter_step_matches_gather(shape, keep):
    """The dense stencil (padded box, angle wrap scattered along, compare-select max) against index gathers,
    step by step, with large gripper rotations and a first step from an empty state."""
    lattice, _ = make_model(*shape, keep=keep, seed=sum(shape))
    gather, _ = make_model(*shape, keep=keep, seed=sum(shape), dense_stencil=False)
    assert lattice.lattice is not None and gather.lattice is None
    rng = np.random.default_rng(len(shape) + shape[0])
    num_steps = 15
    evidence = jnp.asarray(3.0 * rng.standard_normal((num_steps, lattice.num_cells)), jnp.float32)
    walk = jnp.asarray(np.cumsum(rng.normal(0.0, [0.004, 0.004, 0.4], (num_steps, 3)), axis=0), jnp.float32)
    # A state that has absorbed nothing (all steps invalid): the next step applies the prior, as init does.
    empty = [decode(m, evidence[:2], walk[:2], jnp.zeros(2, bool)).final_state for m in (lattice, gather)]
    states = [filter_step(m, s, evidence[0], walk[0]) for m, s in zip((lattice, gather), empty, strict=True)]
    first = init(lattice, evidence[0], walk[0])
    np.testing.assert_allclose(states[0].log_msg, first.log_msg, rtol=1e-6, atol=1e-6)
    for t in range(1, num_steps):
        states = [filter_step(m, s, evidence[t], walk[t]) for m, s in zip((lattice, gather), states, strict=True)]
        a, b = states
        assert int(jnp.argmax(a.log_msg)) == int(jnp.argmax(b.log_msg))
        # float32 heights (~0.04 m, ulp ~4e-9 m) differ by rounding between the two layouts; the old
        # 27-slice stencil is off from the gathers by the same ~1.5e-5 here.
        np.testing.assert_allclose(a.log_msg, b.log_msg, rtol=1e-5, atol=5e-5)
        np.testing.assert_allclose(a.score, b.score, rtol=1e-6, atol=1e-5)
    a, b = decode(lattice, evidence, walk), decode(gather, evidence, walk)
    np.testing.assert_array_equal(a.path, b.path)
    np.testing.assert_allclose(a.score, b.score, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(a.confidence, b.confidence, atol=1e-5)


# ------------------------------------------------------------------ online / offline / padding


def test_online_filter_matches_decode_forward_pass():
    model, _ = make_model(**SMALL)
    evidence, gripper_poses = random_log(model.num_cells, 12, seed=2)
    valid = jnp.asarray(np.random.default_rng(0).random(12) < 0.7).at[0].set(True)
    state = init(model, evidence[0], gripper_poses[0])
    for t in range(1, 12):
        state = filter_step(model, state, evidence[t], gripper_poses[t], valid[t])
    final = decode(model, evidence, gripper_poses, valid).final_state
    np.testing.assert_allclose(state.log_msg, final.log_msg, atol=1e-4)
    np.testing.assert_allclose(state.score, final.score, rtol=1e-6)
    assert int(state.count) == int(final.count) == int(valid.sum())
    # The filtered message is the best score of a path ending in each cell.
    best_end = int(jnp.argmax(state.log_msg))
    assert int(decode(model, evidence, gripper_poses, valid).path[-1]) == best_end


def test_padding_and_batch_equal_unpadded_decodes():
    model, _ = make_model(**SMALL)
    lengths, num_steps = [12, 7, 12, 7], 12
    evidence, gripper_poses = random_log(model.num_cells, num_steps * len(lengths), seed=3)
    evidence = evidence.reshape(len(lengths), num_steps, -1)
    gripper_poses = gripper_poses.reshape(len(lengths), num_steps, 3)
    valid = jnp.arange(num_steps)[None, :] < jnp.asarray(lengths)[:, None]
    batch = decode_batch(model, evidence, gripper_poses, valid)
    chunked = decode_batch(model, evidence, gripper_poses, valid, batch_size=3)  # 3 + a remainder of 1
    for got, want in zip(jax.tree.leaves(chunked), jax.tree.leaves(batch), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
    for b, n in enumerate(lengths):
        alone = decode(model, evidence[b, :n], gripper_poses[b, :n])
        np.testing.assert_array_equal(batch.path[b, :n], alone.path)
        np.testing.assert_array_equal(batch.path[b, n:], alone.path[-1])  # the last valid cell
        np.testing.assert_allclose(batch.score[b], alone.score, rtol=1e-6)
        np.testing.assert_allclose(batch.confidence[b, :n], alone.confidence, atol=1e-6)
        np.testing.assert_allclose(batch.confidence[b, n:], alone.confidence[-1], atol=1e-6)
        np.testing.assert_allclose(batch.final_state.log_msg[b], alone.final_state.log_msg, atol=1e-4)
    # Gaps inside a log and invalid leading steps: the same as dropping those steps.
    keep = np.array([False, False, True, True, False, True, False, True, True, False, True, True])
    gapped = decode(model, evidence[0], gripper_poses[0], jnp.asarray(keep))
    dropped = decode(model, evidence[0][keep], gripper_poses[0][keep])
    np.testing.assert_array_equal(gapped.path[keep], dropped.path)
    np.testing.assert_array_equal(gapped.path[:2], -1)
    np.testing.assert_array_equal(gapped.confidence[:2], 0.0)
    np.testing.assert_allclose(gapped.score, dropped.score, rtol=1e-6)


def test_long_log_stays_finite_and_exact():
    model, neighbors = make_model(3, 3, 2, seed=0)
    evidence, gripper_poses = random_log(model.num_cells, 1500, seed=7, scale=3.0)
    result = decode(model, evidence, gripper_poses)
    assert np.all(np.isfinite(result.confidence)) and np.isfinite(result.score)
    assert np.all(np.isfinite(result.final_state.log_msg))
    path, score = viterbi_np(neighbors, model.poses, evidence, gripper_poses)
    np.testing.assert_allclose(result.score, score, rtol=1e-5)
    own = path_score_np(neighbors, model.poses, evidence, gripper_poses, np.asarray(result.path))
    np.testing.assert_allclose(own, score, rtol=1e-5)
    assert np.mean(np.asarray(result.path) == path) > 0.99


def test_flat_frames():
    model, neighbors = make_model(**SMALL)
    _, gripper_poses = random_log(model.num_cells, 12, seed=1)
    for value in (0.0, 7.0):
        evidence = jnp.full((12, model.num_cells), value, jnp.float32)
        result = decode(model, evidence, gripper_poses)
        path, score = viterbi_np(neighbors, model.poses, evidence, gripper_poses)
        np.testing.assert_allclose(result.score, score, rtol=1e-5)
        own = path_score_np(neighbors, model.poses, evidence, gripper_poses, np.asarray(result.path))
        np.testing.assert_allclose(own, score, rtol=1e-5)
        conf = np.asarray(result.confidence)
        assert np.all((conf > 0) & (conf <= 1 + 1e-6))
        state = filter_step(model, init(model, evidence[0], gripper_poses[0]), evidence[1], gripper_poses[1])
        assert np.all(np.isfinite(state.log_msg))


# ------------------------------------------------------------------ PGMax


@pytest.fixture(scope="module")
def pgmax():
    from texterity_jax.discrete import pgmax_backend

    return pgmax_backend


def assert_same_map(model, native, other, evidence, gripper_poses, atol=1e-4):
    """Same path, or where it differs an equally good feasible one; same confidence and final message."""
    np.testing.assert_allclose(other.score, native.score, rtol=1e-5, atol=atol)
    if not np.array_equal(other.path, native.path):
        own = path_log_prob(model, evidence, gripper_poses, other.path)
        np.testing.assert_allclose(own, native.score, rtol=1e-5, atol=atol)
    np.testing.assert_allclose(other.confidence, native.confidence, atol=1e-3)
    np.testing.assert_allclose(other.final_state.log_msg, native.final_state.log_msg, atol=1e-2)


def test_pgmax_matches_native(pgmax):
    model, _ = make_model(**SMALL)
    chain = pgmax.build_chain(model, 12)
    for seed in range(3):
        evidence, gripper_poses = random_log(model.num_cells, 12, seed)
        native = decode(model, evidence, gripper_poses)
        other = pgmax.decode_pgmax(model, evidence, gripper_poses, chain)
        np.testing.assert_array_equal(other.path, native.path)
        assert_same_map(model, native, other, evidence, gripper_poses)
    # Flat frames: many tied cells; decoding on the messages still gives a feasible optimal path.
    evidence = jnp.zeros((12, model.num_cells), jnp.float32)
    flat = pgmax.decode_pgmax(model, evidence, gripper_poses, chain)
    assert_same_map(model, decode(model, evidence, gripper_poses), flat, evidence, gripper_poses)
    with pytest.raises(ValueError, match="chain"):
        pgmax.decode_pgmax(model, evidence[:7], gripper_poses[:7], chain)
    with pytest.raises(ValueError, match="num_steps"):
        pgmax.build_chain(model, 1)
    with pytest.raises(ValueError, match="gripper_poses"):
        pgmax.decode_pgmax(model, evidence, gripper_poses[:, :2], chain)


def test_pgmax_tie_break_keeps_path_feasible(pgmax):
    # Two islands {0, 3} and {1, 2} of cells with equal heights and tied evidence: PGMax's per-variable
    # argmax (decode_map_states) stitches 0 -> 0 -> 2, which is no path; conditioning on messages is.
    poses = np.array([[0, 0, 0], [0.1, 0, 0], [0.105, 0, 0], [0.005, 0, 0]], np.float32)
    neighbors = np.array([[0, 3], [1, 2], [2, 1], [3, 0]], np.int32)
    model = DiscreteModel.create(poses, neighbors, PIN, Floor(height=-0.05))
    evidence = jnp.asarray([[0, 0, 0, 0], [1, 1, -5, -5], [-5, -5, 1, 1]], jnp.float32)
    gripper_poses = jnp.zeros((3, 3), jnp.float32)
    chain = pgmax.build_chain(model, 3)
    # With zero pairwise potentials all BP arithmetic is exact, so the ties are exact too.
    beliefs, _ = chain.run(jnp.zeros((2, len(chain.edges))), evidence)
    naive = jnp.argmax(beliefs, axis=1)
    np.testing.assert_array_equal(naive, [0, 0, 2])
    assert not np.isfinite(path_log_prob(model, evidence, gripper_poses, naive))
    result = pgmax.decode_pgmax(model, evidence, gripper_poses, chain)
    assert np.isfinite(path_log_prob(model, evidence, gripper_poses, result.path))
    assert_same_map(model, decode(model, evidence, gripper_poses), result, evidence, gripper_poses)


@pytest.mark.slow
@pytest.mark.parametrize("dense_stencil", [True, False])
def test_pgmax_matches_native_hundreds_of_states(pgmax, dense_stencil):
    model, _ = make_model(12, 8, 8, keep=0.5, seed=5, dense_stencil=dense_stencil)
    assert model.num_cells > 300
    evidence, gripper_poses = random_log(model.num_cells, 15, seed=9)
    native = decode(model, evidence, gripper_poses)
    other = pgmax.decode_pgmax(model, evidence, gripper_poses)
    np.testing.assert_array_equal(other.path, native.path)
    assert_same_map(model, native, other, evidence, gripper_poses)
