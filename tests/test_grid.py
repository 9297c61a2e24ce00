import jax
import numpy as np
import pytest

from texterity_jax.objects import ObjectModel
from texterity_jax.perception.grid import NEIGHBOR_OFFSETS, PoseGrid
from texterity_jax.sensing.sensor import SensorModel, render_mask


@pytest.fixture(scope="module")
def usb_grid():
    obj = ObjectModel.builtin("usb")
    sensor = SensorModel.create()
    return obj, sensor, PoseGrid.build(obj, sensor)


def test_valid_cells_are_exactly_the_touching_ones(usb_grid):
    obj, sensor, grid = usb_grid
    assert grid.dense_shape[0] == 36  # 10 deg bins
    assert np.all(np.asarray(grid.masks).reshape(grid.num_cells, -1).any(axis=1))
    dense = np.asarray(grid.dense_index)
    invalid = np.argwhere(dense < 0)
    rng = np.random.default_rng(0)
    for a, i, j in invalid[rng.choice(len(invalid), 40, replace=False)]:
        X = np.array([grid.xs[i], grid.ys[j], grid.angles[a]])
        assert not bool(render_mask(sensor, obj, X).any())
    # The grid is wide enough: its border cells never touch the pad.
    assert np.all(dense[:, 0, :] < 0) and np.all(dense[:, -1, :] < 0)
    assert np.all(dense[:, :, 0] < 0) and np.all(dense[:, :, -1] < 0)


def test_neighbour_table_matches_dense_lookup_with_angle_wrap(usb_grid):
    _, _, grid = usb_grid
    dense = np.asarray(grid.dense_index)
    A, Nx, Ny = dense.shape
    cells = np.asarray(grid.cell_index)
    nbrs = np.asarray(grid.neighbors)
    assert np.all(nbrs[:, 13] == np.arange(grid.num_cells))  # the cell itself
    for s in np.random.default_rng(1).choice(grid.num_cells, 200, replace=False):
        for k, (da, di, dj) in enumerate(NEIGHBOR_OFFSETS):
            a, i, j = cells[s] + (da, di, dj)
            expected = dense[a % A, i, j] if (0 <= i < Nx and 0 <= j < Ny) else -1
            assert nbrs[s, k] == expected
    wrapped = np.nonzero(cells[:, 0] == 0)[0]
    assert len(wrapped) and np.any(cells[nbrs[wrapped, 0], 0] == A - 1)  # angle 0 neighbours angle 350


def test_nearest_cell_round_trip(usb_grid):
    _, _, grid = usb_grid
    poses = np.asarray(grid.poses)
    jitter = np.random.default_rng(2).uniform(-0.45, 0.45, size=poses.shape) * [
        grid.trans_res,
        grid.trans_res,
        grid.rot_res,
    ]
    found = np.asarray(jax.jit(grid.nearest_cell)(poses + jitter))
    np.testing.assert_array_equal(found, np.arange(grid.num_cells))
    assert int(grid.nearest_cell(np.array([1.0, 1.0, 0.0]))) == -1


def test_bad_resolution_is_named():
    obj, sensor = ObjectModel.builtin("pin"), SensorModel.create()
    with pytest.raises(ValueError, match="rot_res"):
        PoseGrid.build(obj, sensor, rot_res=np.deg2rad(7.0))
    with pytest.raises(ValueError, match="trans_res"):
        PoseGrid.build(obj, sensor, trans_res=5.0)
