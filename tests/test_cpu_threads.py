"""XLA's CPU intra-op pool sized by ``cpu_threads.limit_intra_op_threads``: each case starts a fresh Python,
since the pool is sized once per process."""

import json
import os
import subprocess
import sys

import pytest

from texterity_jax.cpu_threads import intra_op_threads, limit_intra_op_threads

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux's sched_setaffinity")


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


_REPORT = """
import json, os
import jax.numpy as jnp
float(jnp.ones(4).sum())  # a computation, so every runtime thread is up
tasks = os.listdir("/proc/self/task")
print(json.dumps({"pool": pool, "workers": intra_op_threads(), "original": original,
                  "threads": {t: sorted(os.sched_getaffinity(int(t))) for t in tasks}}))
"""


def test_pool_of_one_keeps_every_cpu():
    """The pool starts with one worker, and the process's threads (the pool's, the caller's and the rest)
    keep every CPU the process had."""
    report = _run(
        "import os\nfrom texterity_jax.cpu_threads import limit_intra_op_threads, intra_op_threads\n"
        "original = sorted(os.sched_getaffinity(0))\npool = limit_intra_op_threads(1)\n" + _REPORT
    )
    assert report["pool"] == report["workers"] == 1
    assert len(report["threads"]) > 1
    assert all(cpus == report["original"] for cpus in report["threads"].values()), report


def test_default_pool_has_a_worker_per_cpu():
    """Without the call XLA's pool has one worker per CPU (what the call changes; the count's independent
    check: the thread names it reads are the pool's)."""
    report = _run(
        "import os\nfrom texterity_jax.cpu_threads import intra_op_threads\n"
        "original = sorted(os.sched_getaffinity(0))\npool = None\n" + _REPORT
    )
    assert report["workers"] == len(report["original"])


def test_too_late_and_bad_counts_are_refused():
    """This test process has started JAX already: the pool is sized, so the call refuses; a count that is
    not a positive integer is refused first."""
    import jax.numpy as jnp

    float(jnp.ones(2).sum())
    assert intra_op_threads() >= 1
    with pytest.raises(RuntimeError, match="already started"):
        limit_intra_op_threads(1)
    for bad in (0, -1, 1.5, True, "1"):
        with pytest.raises(ValueError, match="threads"):
            limit_intra_op_threads(bad)
