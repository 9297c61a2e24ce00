"""PoseGrid: the discretised relative-pose space ``X = g^-1 o`` of an object seen by a sensor.

The dense grid has axes (angle, x, y): angles ``k * rot_res`` over the full turn (the angle axis wraps),
x and y symmetric about the pad centre and wide enough that any pose touching the pad is inside. A
cell is *valid* when the mask rendered at its centre pose is non-empty. Valid cells are numbered
``0 .. S-1``; ``dense_index`` maps (angle, x, y) to that number or -1.

References: TEXterity, Sec. III-B (5 mm / 10 deg grid, 5k-9k poses).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from texterity_jax.errors import InputError
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import SensorModel, render_masks

__all__ = ["PoseGrid", "NEIGHBOR_OFFSETS", "render_in_chunks"]

NEIGHBOR_OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int32)
"""``(27, 3)`` (d_angle, d_x, d_y) offsets of the 3x3x3 neighbourhood; row 13 is the cell itself."""


def render_in_chunks(fn, poses: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Apply a jitted per-pose renderer ``fn(X) -> array`` to ``(N, 3)`` poses in fixed-size chunks.

    Fixed chunk shapes (the last chunk padded) mean one compilation whatever N is; results come back as
    a NumPy array ``(N, ...)``.
    """
    poses = np.asarray(poses, dtype=np.float32)
    batched = jax.jit(jax.vmap(fn))
    out = []
    for start in range(0, len(poses), chunk):
        block = poses[start : start + chunk]
        pad = chunk - len(block)
        if pad:
            block = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)])
        out.append(np.asarray(batched(block))[: chunk - pad])
    return np.concatenate(out) if out else np.zeros((0,))


@jdc.pytree_dataclass
class PoseGrid:
    """Valid cells of the discretised relative-pose space, with the dense index and neighbours.

    Attributes:
        poses: ``(S, 3)`` centre pose ``[x, y, theta]`` of each valid cell, in the gripper frame.
        cell_index: ``(S, 3)`` (angle, x, y) dense index of each valid cell.
        dense_index: ``(A, Nx, Ny)`` valid-cell number, -1 where the cell is not valid.
        neighbors: ``(S, 27)`` valid-cell numbers of the 3x3x3 neighbourhood in ``NEIGHBOR_OFFSETS``
            order (angle wraps, x and y do not), -1 where the neighbour is not valid.
        masks: ``(S, rows, cols)`` bool contact mask rendered at each cell centre.
        angles, xs, ys: the dense axes (rad, m, m).
        trans_res, rot_res: the cell size (m, rad).
    """

    poses: jax.Array
    cell_index: jax.Array
    dense_index: jax.Array
    neighbors: jax.Array
    masks: jax.Array
    angles: jax.Array
    xs: jax.Array
    ys: jax.Array
    trans_res: jdc.Static[float]
    rot_res: jdc.Static[float]

    @property
    def num_cells(self) -> int:
        """``S``, the number of valid cells (rows of ``poses``)."""
        return int(self.poses.shape[0])

    @property
    def dense_shape(self) -> tuple[int, int, int]:
        """``(A, Nx, Ny)``: the dense grid's angle, x and y sizes (the shape of ``dense_index``)."""
        return tuple(int(n) for n in self.dense_index.shape)

    @classmethod
    def build(
        cls,
        obj: ObjectModel,
        sensor: SensorModel,
        trans_res: float = 5e-3,
        rot_res: float = np.deg2rad(10.0),
        chunk: int = 1024,
    ) -> PoseGrid:
        """Enumerate the dense grid, render every cell centre and keep the cells the pad touches.

        Args:
            obj: the object model.
            sensor: the tactile sensor model (pad size, resolution, penetration depth).
            trans_res: translation cell size (m), default 5 mm.
            rot_res: rotation cell size (rad), default 10 deg; must divide the full turn.
            chunk: poses rendered per compiled batch.
        """
        if not (np.isfinite(trans_res) and 1e-4 <= trans_res <= 0.05):
            raise InputError(f"PoseGrid trans_res: expected a cell size in metres in [1e-4, 0.05], got {trans_res!r}")
        n_angles = 2 * np.pi / rot_res if rot_res > 0 else np.inf
        if not (np.isfinite(n_angles) and abs(n_angles - round(n_angles)) < 1e-6 and round(n_angles) >= 3):
            raise InputError(
                f"PoseGrid rot_res: expected a positive angle (rad) dividing 2*pi into >= 3 bins, got {rot_res!r}"
            )
        n_angles = int(round(n_angles))
        reach = float(np.max(np.linalg.norm(np.asarray(obj.hull), axis=1)))
        half_x = sensor.pad_width / 2 + reach
        half_y = sensor.pad_height / 2 + reach
        nx, ny = int(np.ceil(half_x / trans_res)), int(np.ceil(half_y / trans_res))
        xs = trans_res * np.arange(-nx, nx + 1)
        ys = trans_res * np.arange(-ny, ny + 1)
        angles = rot_res * np.arange(n_angles)
        aa, ii, jj = np.meshgrid(np.arange(n_angles), np.arange(len(xs)), np.arange(len(ys)), indexing="ij")
        dense = np.stack([aa.ravel(), ii.ravel(), jj.ravel()], axis=1)
        dense_poses = np.stack([xs[dense[:, 1]], ys[dense[:, 2]], angles[dense[:, 0]]], axis=1)
        masks = np.asarray(render_masks(sensor, obj, jnp.asarray(dense_poses, jnp.float32), batch_size=chunk))
        valid = masks.reshape(len(masks), -1).any(axis=1)
        if not valid.any():
            raise InputError(
                f"PoseGrid: no pose of object {obj.name!r} touches the sensor pad; check the mesh convention "
                "(contact face at the largest z) and the sensor's penetration_depth"
            )
        dense_index = np.full((n_angles, len(xs), len(ys)), -1, dtype=np.int32)
        cell_index = dense[valid].astype(np.int32)
        dense_index[cell_index[:, 0], cell_index[:, 1], cell_index[:, 2]] = np.arange(len(cell_index))
        nb = cell_index[:, None, :] + NEIGHBOR_OFFSETS[None]
        nb[..., 0] %= n_angles
        inside = (nb[..., 1] >= 0) & (nb[..., 1] < len(xs)) & (nb[..., 2] >= 0) & (nb[..., 2] < len(ys))
        nb = np.clip(nb, 0, None)
        nb[..., 1] = np.minimum(nb[..., 1], len(xs) - 1)
        nb[..., 2] = np.minimum(nb[..., 2], len(ys) - 1)
        neighbors = np.where(inside, dense_index[nb[..., 0], nb[..., 1], nb[..., 2]], -1).astype(np.int32)
        return cls(
            poses=jnp.asarray(dense_poses[valid], dtype=jnp.float32),
            cell_index=jnp.asarray(cell_index),
            dense_index=jnp.asarray(dense_index),
            neighbors=jnp.asarray(neighbors),
            masks=jnp.asarray(masks[valid]),
            angles=jnp.asarray(angles, dtype=jnp.float32),
            xs=jnp.asarray(xs, dtype=jnp.float32),
            ys=jnp.asarray(ys, dtype=jnp.float32),
            trans_res=float(trans_res),
            rot_res=float(rot_res),
        )

    def nearest_cell(self, X: jax.Array) -> jax.Array:
        """Valid-cell number of the dense cell containing ``(..., 3)`` relative poses (-1 if not valid).

        jittable; angles are wrapped, positions outside the grid clip to its border cells.
        """
        a = jnp.round(X[..., 2] / self.rot_res).astype(jnp.int32) % self.dense_index.shape[0]
        i = jnp.clip(jnp.round((X[..., 0] - self.xs[0]) / self.trans_res).astype(jnp.int32), 0, self.xs.shape[0] - 1)
        j = jnp.clip(jnp.round((X[..., 1] - self.ys[0]) / self.trans_res).astype(jnp.int32), 0, self.ys.shape[0] - 1)
        return self.dense_index[a, i, j]
