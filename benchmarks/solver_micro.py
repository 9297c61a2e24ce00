"""Micro-benchmark of :func:`texterity_jax.estimation.solver.solve` on an estimator-sized window.

The window: ``T`` steps x 3 SE(2) poses (gripper ``g``, object ``o``, contact frame ``c``) + one 2-vector
of parameters ``V``, with five factor types shaped like the estimator's (a unary pose prior, a binary
relative-pose factor, a binary contact factor, a 7-variable step-to-step "motion" factor touching both
steps and ``V``, and a smoothness factor) plus the marginal :class:`DensePrior` on step 0 and ``V``:
about 150 factors, tangent dimension ``9 T + 2``. The residuals are stand-ins (the real ones live in
``factors.py``); what is measured is the solver: linearisation, assembly, Cholesky, loop.

Run from the repository root: ``python -m benchmarks.solver_micro [--steps 30] [--iterations 5]
[--repeats 20]``; prints median and minimum times after warm-up (``solve``: ``--iterations`` LM iterations
with every tolerance off; ``solve_1_iteration``: one warm-started real-time step) and writes
``benchmarks/results/solver_micro.json``.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import sample_times, write_result
from texterity_jax.estimation.solver import FactorGroup, LMConfig, Problem, Values, linearize, marginalize, solve
from texterity_jax.geometry import between, compose, relative, transform_points


def pose_prior(x, z):
    """``(3,)``: tangent error of pose ``x`` from its measurement ``z``."""
    return between(z, x)


def relative_pose(g, o, x_meas):
    """``(3,)``: the object in the gripper frame ``g^-1 o`` against a measured relative pose."""
    return between(x_meas, relative(g, o))


def contact_on_object(o, c, p_obj):
    """``(2,)``: the contact point ``c[:2]`` equals a point fixed in the object frame."""
    return transform_points(o, p_obj[None])[0] - c[:2]


def motion(g0, o0, c0, g1, o1, c1, v):
    """``(3,)``: a nonlinear step-to-step coupling of both steps and the parameters ``v``."""
    slip = between(relative(g0, o0), relative(g1, o1))
    roll = c1[:2] - c0[:2]
    return jnp.stack([slip[0] - v[0] * roll[0], slip[1] - v[1] * roll[1], slip[2] + 0.1 * (c1[2] - c0[2])])


def smooth(a, b):
    """``(3,)``: tangent difference between consecutive poses."""
    return between(a, b)


def build_window(steps: int, seed: int = 0) -> tuple[Problem, Values]:
    """A random window of ``steps`` steps: the problem and a perturbed initial guess."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)
    g = np.stack([0.002 * t, 0.05 - 0.001 * t, 0.01 * np.sin(0.2 * t)], axis=1)
    x_rel = np.stack([0.01 + 0.0005 * t, -0.02 + 0.0002 * t, 0.3 + 0.01 * t], axis=1)
    o = np.asarray(compose(g, x_rel))
    p_obj = np.tile([0.0, -0.03], (steps, 1))
    c = np.concatenate([np.asarray(transform_points(o, p_obj[:, None])[:, 0]), np.zeros((steps, 1))], axis=1)
    truth = {"g": g, "o": o, "c": c}
    noisy = {k: v + rng.normal(0.0, 0.002, v.shape) for k, v in truth.items()}
    values = Values.create(se2=noisy, euclidean={"V": np.array([[1.0, 1.0]])})
    i0, i1 = np.arange(steps - 1), np.arange(1, steps)
    prev = [(n, i0) for n in "goc"]
    nxt = [(n, i1) for n in "goc"]
    factors = (
        FactorGroup.create(pose_prior, [("g", t)], (g + rng.normal(0.0, 0.001, g.shape),), [1e-3, 1e-3, 1e-2]),
        FactorGroup.create(
            relative_pose, [("g", t), ("o", t)], (x_rel,), [2e-3, 2e-3, 2e-2], loss="huber", loss_scale=2.0
        ),
        FactorGroup.create(contact_on_object, [("o", t), ("c", t)], (p_obj,), [1e-3, 1e-3]),
        FactorGroup.create(motion, [*prev, *nxt, ("V", np.zeros(steps - 1, int))], (), [5e-3, 5e-3, 5e-2]),
        FactorGroup.create(smooth, [("o", i0), ("o", i1)], (), [0.05, 0.05, 0.5]),
    )
    slots = (("g", 0), ("o", 0), ("c", 0), ("V", 0))
    prior = marginalize(
        Problem(factors), values, drop=(("g", 0), ("o", 0), ("c", 0)), keep=(("g", 1), ("o", 1), ("c", 1), ("V", 0))
    ).with_slots(slots)
    return Problem((*factors, prior.factor())), values


def timings(fn, repeats: int, warmup: int = 3) -> dict[str, float]:
    """Median and minimum wall time (ms) of ``fn()`` after ``warmup`` calls (the minimum estimates the
    unloaded time on a busy host)."""
    times = sample_times(fn, repeats, warmup)
    return {"median_ms": 1e3 * float(np.median(times)), "min_ms": 1e3 * float(np.min(times))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    problem, values = build_window(args.steps)
    num_factors = sum(fg.num_factors for fg in problem.factors)
    # All tolerances off: exactly ``iterations`` LM iterations every call.
    config = LMConfig(max_iterations=args.iterations, cost_rtol=0.0, grad_tol=0.0, step_tol=0.0)
    one_step = LMConfig(max_iterations=1, cost_rtol=0.0, grad_tol=0.0, step_tol=0.0)

    t0 = time.perf_counter()
    _, status = jax.block_until_ready(solve(problem, values, config))
    compile_s = time.perf_counter() - t0
    h = linearize(problem, values)[2]
    chol = jax.jit(lambda a: jax.scipy.linalg.cho_factor(a + jnp.eye(a.shape[0]), lower=True)[0])
    rows = {
        "steps": args.steps,
        "tangent_dim": values.tangent_dim,
        "factors": num_factors,
        "iterations": int(status.iterations),
        "cost": [float(status.initial_cost), float(status.final_cost)],
        "compile_s": compile_s,
        "solve": timings(lambda: solve(problem, values, config), args.repeats),
        "solve_1_iteration": timings(lambda: solve(problem, values, one_step), args.repeats),
        "linearize": timings(lambda: linearize(problem, values), args.repeats),
        "cholesky": timings(lambda: chol(h), args.repeats),
        "load_average_1min": os.getloadavg()[0],
    }
    for k, v in rows.items():
        print(f"{k:>18}: {v}")
    print(f"wrote {write_result('solver_micro', rows)}")


if __name__ == "__main__":
    main()
