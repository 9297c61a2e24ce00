"""XLA's CPU intra-op thread pool, sized for latency-bound online use.

XLA runs a jitted program's kernels on an intra-op pool of one worker per CPU that the process may use.
It sizes the pool once, from the process's CPU affinity, when JAX starts its backends; JAX has no setting
for it (``taskset -c 0 python ...`` is the usual workaround, which also confines the Python thread to that
CPU). An online update of the estimator-controller is about two thousand kernels of a few microseconds
each, so how the pool's workers hand them over matters: with the default pool a process may settle, as it
starts, into a mode where every update is markedly slower, and a pool of one worker avoids that mode
(``benchmarks/README.md``, Design history). :func:`limit_intra_op_threads` starts the backends with a smaller
pool and leaves the process on every CPU it had.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["limit_intra_op_threads", "intra_op_threads"]

_WORKER_NAME = "tf_XLAEigen"
"""The name XLA gives its intra-op pool's threads (jaxlib 0.10)."""
_TASKS = Path("/proc/self/task")


def _thread_ids() -> set[int]:
    return {int(p.name) for p in _TASKS.iterdir()}


def intra_op_threads() -> int:
    """The number of XLA intra-op pool workers in this process (threads named ``tf_XLAEigen``; 0 before
    JAX has started its backends). Linux only."""
    count = 0
    for tid in _thread_ids():
        try:
            count += (_TASKS / str(tid) / "comm").read_text().strip() == _WORKER_NAME
        except FileNotFoundError:  # the thread ended meanwhile
            pass
    return count


def limit_intra_op_threads(threads: int = 1) -> int:
    """Start JAX's backends with an XLA CPU intra-op pool of ``threads`` workers.

    While the backends start, the calling thread is confined to ``threads`` of the CPUs it may use, so XLA
    sizes its pool to them; then the calling thread and every thread started meanwhile get the process's
    original CPUs back: the workers, the Python thread and everything else still run on every CPU. Call it
    at the top of a script, before any JAX computation (the pool is sized once per process). Linux only.

    Args:
        threads: workers (>= 1). With as many CPUs as this or fewer, the backends start as they would.

    Returns:
        The pool's size as started (:func:`intra_op_threads`).

    Raises:
        ValueError: ``threads`` is not a positive integer.
        RuntimeError: JAX's backends have already started (the pool is sized), or the platform has no
            ``sched_setaffinity``.
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads: expected a positive integer, got {threads!r}")
    if not hasattr(os, "sched_setaffinity") or not _TASKS.is_dir():
        raise RuntimeError("limit_intra_op_threads needs Linux (os.sched_setaffinity and /proc/self/task)")
    if intra_op_threads() > 0:
        raise RuntimeError(
            "limit_intra_op_threads: JAX's backends have already started, so XLA's CPU pool is sized; call it "
            "before any JAX computation (at the top of the script)"
        )
    import jax

    allowed = os.sched_getaffinity(0)
    before = _thread_ids()
    os.sched_setaffinity(0, sorted(allowed)[:threads])
    try:
        jax.devices()
    finally:
        os.sched_setaffinity(0, allowed)
        for tid in _thread_ids() - before:
            try:
                os.sched_setaffinity(tid, allowed)
            except ProcessLookupError:  # the thread ended meanwhile
                pass
    return intra_op_threads()
