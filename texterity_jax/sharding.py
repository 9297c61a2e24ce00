"""Data parallelism over this process's devices: a 1-D ``batch`` mesh, padding, sharding and unpadding.

The batched entry points (``apps.pipeline.estimate_discrete`` / ``estimate_continuous``,
``sim.rollout.rollout``, ``control.loop.run_episodes``) run one jitted, vmapped program over a leading axis
of independent items (logs, episodes). Given a ``devices`` argument they call:

* :func:`batch_mesh`: a 1-D :class:`jax.sharding.Mesh` with axis ``"batch"`` over the chosen devices
  (default every local device, ``jax.local_devices()``);
* :func:`shard_batch`: pads the leading axis of every array to a multiple of the device count with copies
  of the last item (real inputs, so the padding computes finite values; the items do not interact, so it
  never changes the real items' results) and places it with ``NamedSharding(mesh, P("batch"))``: XLA's
  SPMD partitioner then runs each device on its own slice of the batch;
* :func:`replicate`: the shared, unbatched arguments (models, parameters) as a full copy on every device;
* :func:`unpad`: drops the padding from the outputs.

With one device the mesh is that device, nothing is padded and the results are those of the unsharded
call. With several, each item's result is what one device computes for the per-device batch; where XLA's
float32 round-off depends on the batch size (the MJX rollout), it can differ from one device's whole batch
by that round-off (``tests/test_sharding.py``). On CPU host devices (``XLA_FLAGS=
--xla_force_host_platform_device_count=N``) with jaxlib 0.10, leave some unused for programs with batched
LAPACK calls (the LM solver's Cholesky): those wait on XLA:CPU's intra-op pool, which has one thread per
host device, and deadlock when every device is busy.

Several hosts: start every process with ``jax.distributed.initialize()`` and let each run its own share
of the items (:func:`process_share`) on its local devices; the items are independent, so no data crosses
hosts (``docs/architecture.md``, "Batches, devices and threads").
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = [
    "BATCH_AXIS",
    "Devices",
    "resolve_devices",
    "batch_mesh",
    "padded_size",
    "pad_batch",
    "shard_batch",
    "replicate",
    "unpad",
    "process_share",
]

BATCH_AXIS = "batch"
"""Name of the mesh axis the batch is split over."""

Devices = int | Sequence[jax.Device] | Mesh | None
"""What a ``devices=`` argument takes: ``None`` (every local device), a count ``n`` (the first ``n`` local
devices), a sequence of distinct local devices, or a ready 1-D mesh with axis ``"batch"``."""

T = TypeVar("T")


def resolve_devices(devices: Devices = None) -> list[jax.Device]:
    """The devices a ``devices=`` argument names (:data:`Devices`), as a non-empty list.

    Raises:
        ValueError: naming ``devices``: a count below 1 or above the number of local devices, an empty or
            repeated sequence, something that is not a device, or a mesh without the single axis ``"batch"``.
    """
    local = jax.local_devices()
    if devices is None:
        return list(local)
    if isinstance(devices, Mesh):
        if devices.axis_names != (BATCH_AXIS,):
            raise ValueError(f"devices: expected a 1-D mesh with axis {BATCH_AXIS!r}, got axes {devices.axis_names}")
        return list(devices.devices.flat)
    if isinstance(devices, (bool, float, str)):
        raise ValueError(f"devices: expected None, a device count or a sequence of devices, got {devices!r}")
    if isinstance(devices, (int, np.integer)):
        if not 1 <= devices <= len(local):
            hint = (
                "; on a CPU, set XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX starts"
                if local[0].platform == "cpu"
                else ""
            )
            raise ValueError(
                f"devices: expected a count from 1 to {len(local)} (the local {local[0].platform} devices), "
                f"got {devices}{hint}"
            )
        return list(local[: int(devices)])
    devices = list(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise ValueError(f"devices: expected a non-empty sequence of jax devices, got {devices!r}")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices: expected distinct devices, got {devices!r}")
    return devices


def batch_mesh(devices: Devices = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over :func:`resolve_devices` ``(devices)`` (a mesh is returned as is)."""
    if isinstance(devices, Mesh):
        resolve_devices(devices)
        return devices
    return Mesh(np.array(resolve_devices(devices)), (BATCH_AXIS,))


def padded_size(n: int, multiple: int) -> int:
    """``n`` rounded up to a multiple of ``multiple`` (at least ``multiple``)."""
    if n < 1 or multiple < 1:
        raise ValueError(f"padded_size: expected n >= 1 and multiple >= 1, got {n}, {multiple}")
    return -(-n // multiple) * multiple


def _batch_size(tree) -> int:
    sizes = {np.shape(a)[0] if np.ndim(a) else None for a in jax.tree.leaves(tree)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"expected arrays with one common leading batch axis, got leading sizes {sizes}")
    return sizes.pop()


def pad_batch(tree: T, multiple: int) -> tuple[T, int]:
    """Pad the leading axis ``B`` of every array leaf of ``tree`` to :func:`padded_size` ``(B, multiple)``
    with copies of the last item (NumPy leaves stay NumPy, others become ``jax.Array``).

    Returns:
        ``(padded, B)``: leaves ``(B_pad, ...)`` and the original batch size.
    """
    n = _batch_size(tree)
    extra = padded_size(n, multiple) - n
    if extra == 0:
        return tree, n

    def pad(a):
        xp = np if isinstance(a, np.ndarray) else jnp
        return xp.concatenate([a, xp.repeat(a[-1:], extra, axis=0)])

    return jax.tree.map(pad, tree), n


def shard_batch(tree: T, devices: Devices = None) -> tuple[T, int]:
    """Pad ``tree``'s leading batch axis (:func:`pad_batch`) to a multiple of the device count and place it
    split over :func:`batch_mesh` ``(devices)`` (``NamedSharding(mesh, P("batch"))``).

    Args:
        tree: a pytree of ``(B, ...)`` arrays (one common ``B``).
        devices: see :data:`Devices`.

    Returns:
        ``(sharded, B)``: ``(B_pad, ...)`` ``jax.Array`` leaves, each device holding ``B_pad / n_devices``
        items, and ``B`` for :func:`unpad`.
    """
    mesh = batch_mesh(devices)
    padded, n = pad_batch(tree, mesh.size)
    return jax.device_put(padded, NamedSharding(mesh, P(BATCH_AXIS))), n


def replicate(tree: T, devices: Devices = None) -> T:
    """Every array leaf of ``tree`` (any shape) copied onto each device of :func:`batch_mesh` ``(devices)``
    (``NamedSharding(mesh, P())``): the unbatched arguments of a sharded call. Python scalars stay as they
    are (weakly typed under ``jit``, and placed wherever the computation runs)."""
    sharding = NamedSharding(batch_mesh(devices), P())
    put = lambda a: jax.device_put(a, sharding) if isinstance(a, (jax.Array, np.ndarray)) else a  # noqa: E731
    return jax.tree.map(put, tree)


def unpad(tree: T, n: int) -> T:
    """The first ``n`` items along the leading axis of every leaf: ``(B_pad, ...)`` -> ``(n, ...)``."""
    return jax.tree.map(lambda a: a if a.shape[0] == n else a[:n], tree)


def process_share(items: Sequence[T]) -> list[T]:
    """This process's share of ``items`` when several processes run (``jax.distributed.initialize``):
    every ``jax.process_count()``-th item from ``jax.process_index()``; all of them in a single process."""
    return list(items)[jax.process_index() :: jax.process_count()]
