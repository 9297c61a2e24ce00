"""Fit the friction parameters from logged trajectories by least squares.

Makes logs with the friction model itself at known parameters (1 mm / 1 deg pose noise on the logged
object poses), fits ``F_max/M_max`` and ``mu`` from a prior off by 2x, and compares with the truth. On
your own logs: ``texterity fit-friction LOG... --out fit.json`` (``texterity_jax.apps.fit_logs``).

    python examples/fit_friction_from_logs.py [--fast]
"""

from __future__ import annotations

import argparse

import numpy as np

from texterity_jax.friction import FrictionParams, fit_friction, synthetic_data
from texterity_jax.objects import ObjectModel


def main(fast: bool = False) -> dict:
    """Fit from a 2x-off prior; return the relative errors of the fitted ratio and mu."""
    truth = FrictionParams(ratio=150.0, mu=0.4)
    hull = ObjectModel.builtin("usb").hull
    data, _ = synthetic_data(
        0,
        truth,
        hull,
        n_logs=40 if fast else 100,
        n_steps=80 if fast else 100,
        noise_trn=1e-3,
        noise_rot=np.deg2rad(1.0),
    )
    fit = fit_friction(data, FrictionParams(ratio=2 * truth.ratio, mu=truth.mu / 2))
    errors = {
        "ratio": abs(float(fit.params.ratio) / truth.ratio - 1),
        "mu": abs(float(fit.params.mu) / truth.mu - 1),
    }
    print(f"{'':8s} {'truth':>8s} {'fitted':>8s} {'std':>8s}")
    for name in ("ratio", "mu"):
        fitted, std = float(getattr(fit.params, name)), float(getattr(fit.std, name))
        print(f"{name:8s} {getattr(truth, name):8.3f} {fitted:8.3f} {std:8.3f}")
    return errors


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true")
    main(parser.parse_args().fast)
