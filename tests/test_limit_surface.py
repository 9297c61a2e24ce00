"""Tests of the p-norm limit surface, per-log friction fits and the excitation design.

Independent truths: the closed-form ellipsoid (the p-norm at p = 2), the quasi-static conditions checked
in NumPy float64 on the model's outputs (contact kinematics, friction cone, slip along the surface's
normal), central finite differences in float64, and fits of logs made by the model itself."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from estimation_helpers import HULL

from texterity_jax import friction as fr
from texterity_jax.errors import InputError
from texterity_jax.friction.excite import excite
from texterity_jax.geometry import Floor, compose, lowest_point

LOADED = (fr.Mode.STICK, fr.Mode.SLIDE_POS, fr.Mode.SLIDE_NEG)


def _configs(n: int, seed: int = 0):
    """``n`` random grasps whose lowest hull vertex touches the level floor, and one gripper step each:
    ``(g_prev, o_prev, c_prev, g_next)`` float64."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        X = np.array([rng.uniform(-5e-3, 5e-3), rng.uniform(-5e-3, 5e-3), rng.uniform(-np.pi, np.pi)])
        tilt = rng.uniform(-0.4, 0.4)
        d, c = lowest_point(
            jnp.asarray(compose(jnp.array([0.0, 0.0, tilt]), jnp.asarray(X))), jnp.asarray(HULL), Floor()
        )
        g = np.array([0.0, -float(d), tilt])
        o = np.asarray(compose(jnp.asarray(g), jnp.asarray(X)), np.float64)
        c = np.asarray(c, np.float64) - np.array([0.0, float(d)])
        step = rng.normal(size=3) * np.array([1e-3, 1e-3, 0.02])
        out.append((g, o, c, g + step))
    return out


def _pnorm_normal(wrench: np.ndarray, p: float) -> np.ndarray:
    """The p-norm surface's outward normal at ``wrench`` (float64 NumPy, up to scale)."""
    return np.sign(wrench) * np.abs(wrench) ** (p - 1)


def test_exponent_two_is_the_ellipsoid():
    """The p-norm path at p = 2 gives the closed-form ellipsoid's step (float64)."""
    with jax.enable_x64(True):
        for g0, o0, c0, g1 in _configs(60):
            ell = fr.step(g0, o0, c0, g1, fr.FrictionParams(180.0, 0.6), jnp.asarray(HULL))
            two = fr.step(g0, o0, c0, g1, fr.FrictionParams(180.0, 0.6, 2.0), jnp.asarray(HULL))
            assert int(ell.mode) == int(two.mode)
            np.testing.assert_allclose(two.o_next, ell.o_next, atol=1e-10)
            np.testing.assert_allclose(two.slip_twist, ell.slip_twist, atol=1e-9)
            np.testing.assert_allclose(two.force_dir, ell.force_dir, atol=1e-8)


@pytest.mark.parametrize("exponent", [3.0, 6.0, 16.0])
def test_pnorm_step_meets_the_quasi_static_conditions(exponent):
    """On random grasps (float64), a loaded step keeps the contact on the floor (and in place when it
    sticks), its force lies in the friction cone (on the edge against the slip when sliding), and the
    slip in the grasp is along the p-norm surface's normal at the grasp's load, in the object's axes."""
    ratio, mu = 200.0, 0.5
    params = fr.FrictionParams(ratio, mu, exponent)
    n, t = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    seen = set()
    with jax.enable_x64(True):
        for g0, o0, c0, g1 in _configs(80, seed=int(exponent)):
            res = fr.step(g0, o0, c0, g1, params, jnp.asarray(HULL))
            mode = fr.Mode(int(res.mode))
            if res.switched or mode not in LOADED:
                continue
            seen.add(mode)
            f = np.asarray(res.force_dir)
            assert f @ n > 0 and abs(np.linalg.norm(f) - 1) < 1e-12
            material = np.asarray(jnp.asarray(c0) - jnp.asarray(o0[:2]))
            rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # noqa: E731
            c_new = np.asarray(res.o_next[:2]) + rot(res.o_next[2] - o0[2]) @ material
            assert abs(c_new @ n) < 1e-12  # zero normal velocity
            if mode == fr.Mode.STICK:
                np.testing.assert_allclose(c_new, c0, atol=1e-12)
                assert abs(f @ t) <= mu * (f @ n) + 1e-9
            else:
                s = (c_new - c0) @ t
                np.testing.assert_allclose(f @ t, -np.sign(s) * mu * (f @ n), atol=1e-9)
            lever = c0 - g0[:2]
            moment = lever[0] * f[1] - lever[1] * f[0]
            f_obj = rot(o0[2]).T @ f
            normal = _pnorm_normal(np.array([ratio * moment, *f_obj]), exponent)
            slip_grip = np.array([ratio * normal[0], *(rot(o0[2] - g0[2]) @ normal[1:])])
            slip = np.asarray(res.slip_twist)
            scale = slip @ slip_grip / (slip_grip @ slip_grip)
            assert scale > 0
            np.testing.assert_allclose(slip, scale * slip_grip, atol=1e-9 * np.abs(slip).max())
    assert seen == set(LOADED), seen


def test_pnorm_gradients_match_finite_differences():
    """d o_next / d (ratio, mu, p) against central differences in float64, in every loaded mode."""

    def o_next(x, g0, o0, c0, g1):
        return fr.step(g0, o0, c0, g1, fr.FrictionParams(x[0], x[1], x[2]), jnp.asarray(HULL)).o_next

    seen = set()
    with jax.enable_x64(True):
        jac = jax.jit(jax.jacfwd(o_next))
        for g0, o0, c0, g1 in _configs(40, seed=7):
            x = jnp.array([150.0, 0.6, 5.0])
            res = fr.step(g0, o0, c0, g1, fr.FrictionParams(*x), jnp.asarray(HULL))
            h = np.array([1e-4 * 150.0, 1e-7, 1e-6])
            fd, same = [], True
            for k in range(3):
                e = jnp.zeros(3).at[k].set(h[k])
                hi, lo = (fr.step(g0, o0, c0, g1, fr.FrictionParams(*(x + s * e)), jnp.asarray(HULL)) for s in (1, -1))
                same &= int(hi.mode) == int(lo.mode) == int(res.mode) and not (hi.switched or lo.switched)
                fd.append((np.asarray(hi.o_next) - np.asarray(lo.o_next)) / (2 * h[k]))
            if not same or int(res.mode) not in LOADED:
                continue
            np.testing.assert_allclose(jac(x, g0, o0, c0, g1), np.stack(fd, axis=1), rtol=1e-4, atol=1e-7)
            seen.add(int(res.mode))
    assert {int(m) for m in LOADED} <= seen, seen


def _logs(params_per_log, seed=0, n_steps=60):
    """Logs made by the model, each with its own parameters: ``FrictionData`` of ``B`` logs."""
    parts = [fr.synthetic_data(seed + i, p, HULL, 1, n_steps)[0] for i, p in enumerate(params_per_log)]
    stack = lambda name: np.concatenate([np.asarray(getattr(d, name)) for d in parts])  # noqa: E731
    return fr.FrictionData.from_arrays(stack("gripper"), stack("object"), stack("contact"), HULL, valid=stack("valid"))


def test_per_log_fit_recovers_each_log_and_equals_single_fits():
    """Per-log fits (one vmapped solve) recover each log's own parameters from noise-free model logs, and
    equal the logs' fits one at a time."""
    truth = [fr.FrictionParams(80.0, 0.3), fr.FrictionParams(160.0, 0.6), fr.FrictionParams(240.0, 0.9)]
    data = _logs(truth)
    fit = fr.fit_friction(data, fr.PRIOR, per_log=True, noise=1e-3)
    assert fit.params.ratio.shape == (3,)
    for i, p in enumerate(truth):
        one = fr.FrictionData.from_arrays(
            data.gripper[i : i + 1],
            data.object[i : i + 1],
            data.contact[i : i + 1],
            HULL,
            valid=np.asarray(data.valid[i : i + 1]),
        )
        single = fr.fit_friction(one, fr.PRIOR, noise=1e-3)
        np.testing.assert_allclose(fit.params.ratio[i], single.params.ratio, rtol=1e-4)
        np.testing.assert_allclose(fit.params.mu[i], single.params.mu, rtol=1e-4)
        if bool(fit.identified.ratio[i]):
            np.testing.assert_allclose(fit.params.ratio[i], p.ratio, rtol=0.03)
        if bool(fit.identified.mu[i]):
            np.testing.assert_allclose(fit.params.mu[i], p.mu, rtol=0.03)
    assert np.asarray(fit.identified.ratio).sum() >= 2
    # pooled under the all-logs fit: the logs inform both parameters, so a loose pooled prior changes little
    pooled = fr.fit_friction(data, fr.PRIOR, per_log=True, pooled_log_std=1.0, noise=1e-3)
    np.testing.assert_allclose(pooled.params.ratio, fit.params.ratio, rtol=0.03)


@pytest.mark.slow
def test_fit_recovers_the_exponent_of_a_pnorm_plant():
    """Logs made with a p = 6 surface: the p-norm fit recovers ratio, mu and p; its residual is below the
    ellipsoid fit's."""
    truth = fr.FrictionParams(150.0, 0.5, 6.0)
    data = fr.synthetic_data(3, truth, HULL, 6, 60)[0]
    pnorm = fr.fit_friction(data, fr.FrictionParams(100.0, 0.4, 3.0), noise=1e-3)
    ellipse = fr.fit_friction(data, fr.FrictionParams(100.0, 0.4), noise=1e-3)
    np.testing.assert_allclose(pnorm.params.ratio, truth.ratio, rtol=0.05)
    assert bool(pnorm.identified.exponent)
    np.testing.assert_allclose(pnorm.params.exponent, truth.exponent, rtol=0.02)
    assert float(pnorm.residual_rms) < 0.5 * float(ellipse.residual_rms)


def test_fit_lifts_contacts_that_sink_into_the_floor():
    """A compliant floor's penetration (the whole log 50 um low) is not a gap to close: the fit still
    recovers the parameters."""
    truth = fr.FrictionParams(150.0, 0.5)
    data = fr.synthetic_data(5, truth, HULL, 4, 30)[0]
    sink = np.array([0.0, -5e-5])
    sunk = fr.FrictionData.from_arrays(
        np.asarray(data.gripper) + np.array([0.0, -5e-5, 0.0]),
        np.asarray(data.object) + np.array([0.0, -5e-5, 0.0]),
        np.asarray(data.contact) + sink,
        HULL,
        valid=np.asarray(data.valid),
    )
    fit = fr.fit_friction(sunk, fr.PRIOR, noise=1e-3)
    np.testing.assert_allclose(fit.params.ratio, truth.ratio, rtol=0.05)


def test_fit_rejects_bad_options():
    data = _logs([fr.FrictionParams(120.0, 0.5)])
    with pytest.raises(InputError, match="pooled_log_std needs per_log"):
        fr.fit_friction(data, fr.PRIOR, pooled_log_std=0.3)
    with pytest.raises(InputError, match="exponent"):
        fr.fit_friction(data, fr.FrictionParams(100.0, 0.5, 1.0))


@pytest.mark.slow
def test_excitation_identifies_what_a_press_does_not():
    """The designed motion's predicted std beats a press's; rolled out by the model with parameters off
    the design's prior, its log identifies ratio and mu within 10 %."""
    g0 = np.array([0.0, 0.03, 0.2])
    X = np.array([0.002, -0.02, 0.3])
    o0 = np.asarray(compose(jnp.asarray(g0), jnp.asarray(X)))
    d, c0 = lowest_point(jnp.asarray(o0), jnp.asarray(HULL), Floor())
    o0 = o0 - np.array([0.0, float(d), 0.0])
    g0 = g0 - np.array([0.0, float(d), 0.0])
    c0 = np.asarray(c0) - np.array([0.0, float(d)])
    ex = excite(g0, o0, c0, fr.PRIOR, HULL, steps=10)
    assert np.all(np.asarray(ex.std) < 0.5 * np.asarray(ex.prior_std))
    truth = fr.FrictionParams(140.0, 0.7)
    roll = fr.rollout(ex.gripper, jnp.asarray(o0, jnp.float32), jnp.asarray(c0, jnp.float32), truth, jnp.asarray(HULL))
    data = fr.FrictionData.from_arrays(ex.gripper[None], roll.object[None], roll.contact[None], HULL)
    fit = fr.fit_friction(data, fr.PRIOR, noise=3e-4, face_tol=None)
    np.testing.assert_allclose(fit.params.ratio, truth.ratio, rtol=0.1)
    np.testing.assert_allclose(fit.params.mu, truth.mu, rtol=0.1)


def test_excite_rejects_bad_input():
    with pytest.raises(InputError, match="g0"):
        excite(np.array([0.0, np.nan, 0.0]), np.zeros(3), np.zeros(2), fr.PRIOR, HULL)
    with pytest.raises(InputError, match="steps"):
        excite(np.zeros(3), np.zeros(3), np.zeros(2), fr.PRIOR, HULL, steps=1)
