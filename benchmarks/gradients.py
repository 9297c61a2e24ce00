"""Backward pass of one receding-horizon update against its forward pass.

The update is ``EstimatorController.step`` (estimation solve, then the plan) on the estimator benchmark's
friction-model log (20 past + 10 future slots, the window full), its measurements from the tactile front-end.
The backward pass is ``jax.grad`` of a loss on the estimate and the plan with respect to the estimator's
parameters (``sigma_tac``, ``sigma_gp``, ``sigma_fric`` and the friction prior ``v_prior``) and to the incoming
state's marginal linearisation (what a whole log's backward pass carries from update to update); its time is
that of ``jax.value_and_grad`` minus the forward's. ``--batch N`` also times the backward pass vmapped over
``N`` windows (on a GPU the batched column).

The plan's solve runs a fixed budget of iterations (``plan_lm.max_iterations``, a real-time iteration) and
mostly stops on it unconverged, where the implicit rule gives no gradient; so the update is timed twice: as
configured (gradients through the estimate; ``plan_converged`` says how often the plan's passed too), and
with the plan's solve differentiated by unrolling its iterations (``plan_lm.backward="unrolled"``), the
gradient of the plan that was actually computed.

    python benchmarks/gradients.py [--batch N] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import estimator as bench  # noqa: E402
from common import machine_info, sample_times, write_result  # noqa: E402

from texterity_jax.estimation.solver import Status  # noqa: E402
from texterity_jax.outputs import write_json  # noqa: E402

STEPS = 40
WARM = 25
"""Updates before the timed ones: past the 20th the window is full and slides."""


def _parameters(ctrl):
    cfg = ctrl.config
    return {"sigma_tac": cfg.sigma_tac, "sigma_gp": cfg.sigma_gp, "sigma_fric": cfg.sigma_fric, "v_prior": ctrl.v_prior}


def _with(ctrl, params):
    """``ctrl`` with the parameters of :func:`_parameters` replaced."""
    sigmas = {name: params[name] for name in ("sigma_tac", "sigma_gp", "sigma_fric")}
    return dataclasses.replace(ctrl, config=dataclasses.replace(ctrl.config, **sigmas), v_prior=params["v_prior"])


def _unrolled_plan(ctrl):
    """``ctrl`` with its plan's solve differentiated by unrolling its ``max_iterations`` iterations."""
    lm = ctrl.config.plan_lm
    lm = dataclasses.replace(lm, backward="unrolled", unrolled_iterations=int(lm.max_iterations))
    return dataclasses.replace(ctrl, config=dataclasses.replace(ctrl.config, plan_lm=lm))


def _time_update(ctrl, goal, weights, states, g, measurements, timed, repeats):
    """Median forward and ``value_and_grad`` times (ms) of one update over the ``timed`` steps, the shares
    of converged estimation and plan solves, and the loss."""

    def loss(params, marginal, s, gp, m):
        _, est = _with(ctrl, params).step(s._replace(marginal=marginal), gp, m, goal)
        return jnp.dot(weights, jnp.concatenate([est.relative * jnp.array([1e3, 1e3, 10.0]), est.plan.reshape(-1)]))

    forward = jax.jit(lambda params, s, gp, m: _with(ctrl, params).step(s, gp, m, goal))
    backward = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    params = _parameters(ctrl)
    estimates = [forward(params, states[t], g[t], measurements[t])[1] for t in timed]

    def cycle(fn, arguments):
        it = iter(arguments * (repeats // len(arguments) + 2))
        return lambda: jax.block_until_ready(fn(*next(it)))

    fwd_args = [(params, states[t], g[t], measurements[t]) for t in timed]
    bwd_args = [(params, states[t].marginal, states[t], g[t], measurements[t]) for t in timed]
    fwd_ms = 1e3 * statistics.median(sample_times(cycle(forward, fwd_args), repeats=repeats))
    total_ms = 1e3 * statistics.median(sample_times(cycle(backward, bwd_args), repeats=repeats))
    shares = {
        name: float(np.mean([int(getattr(e, field).status) == Status.CONVERGED for e in estimates]))
        for name, field in (("estimation_converged", "status"), ("plan_converged", "plan_status"))
    }
    return fwd_ms, total_ms, shares, loss


def _times(fwd_ms: float, total_ms: float) -> dict:
    return {
        "forward_ms": fwd_ms,
        "value_and_grad_ms": total_ms,
        "backward_ms": total_ms - fwd_ms,
        "backward_over_forward": (total_ms - fwd_ms) / fwd_ms,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=0, help="also time the backward pass vmapped over N windows")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None, help="results file (default results/gradients.json)")
    args = parser.parse_args()

    logs = bench.make_logs(1, STEPS)
    model = bench.lattice_model()
    frontend, ctrl = bench.frontend(model), bench.controller()
    goal = bench.goal_for(logs, 0)
    g = logs["g"][0]
    evidence = bench.evidence_for(model, logs["X_noisy"][0])
    measurements = bench.measurements_for(frontend, ctrl, goal, g, evidence, plan=True)
    step = jax.jit(lambda c, s, gp, m: c.step(s, gp, m, goal))
    states = [ctrl.empty_state()]
    for t in range(STEPS - 1):
        states.append(step(ctrl, states[-1], g[t], measurements[t])[0])
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(3 + 3 * ctrl.config.future,)))

    timed = list(range(WARM, STEPS))
    fwd_ms, total_ms, shares, loss = _time_update(ctrl, goal, weights, states, g, measurements, timed, args.repeats)
    result = {
        "update": "EstimatorController.step, 20 past + 10 future slots, plan on",
        **_times(fwd_ms, total_ms),
        **shares,
        "repeats": args.repeats,
    }
    print(
        f"forward {fwd_ms:.2f} ms, value_and_grad {total_ms:.2f} ms, backward {total_ms - fwd_ms:.2f} ms "
        f"({result['backward_over_forward']:.2f}x forward); {100 * shares['estimation_converged']:.0f} % of "
        f"estimates and {100 * shares['plan_converged']:.0f} % of plans converged"
    )
    fwd_u, total_u, _, _ = _time_update(
        _unrolled_plan(ctrl), goal, weights, states, g, measurements, timed, args.repeats
    )
    result["plan_unrolled"] = _times(fwd_u, total_u)
    print(
        f"plan unrolled: forward {fwd_u:.2f} ms, backward {total_u - fwd_u:.2f} ms "
        f"({result['plan_unrolled']['backward_over_forward']:.2f}x forward)"
    )
    if args.batch:
        stack = lambda *a: jax.tree.map(lambda *x: jnp.stack(x), *a)  # noqa: E731
        pick = [timed[i % len(timed)] for i in range(args.batch)]
        batch = stack(*[(states[t].marginal, states[t], g[t], measurements[t]) for t in pick])
        batched = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1)), in_axes=(None, 0, 0, 0, 0)))
        params = _parameters(ctrl)
        times = sample_times(lambda: jax.block_until_ready(batched(params, *batch)), repeats=max(3, args.repeats // 4))
        result["batched_backward"] = {"batch": args.batch, "median_ms": 1e3 * statistics.median(times)}
        print(
            f"vmapped value-free backward over {args.batch} windows: {result['batched_backward']['median_ms']:.1f} ms"
        )
    if args.out is None:
        print(write_result("gradients", result))
    else:
        print(write_json(args.out, {"machine": machine_info(), **result}))


if __name__ == "__main__":
    main()
