"""Bring your own mesh: from an STL file to a tactile image, a pose grid and a discrete estimate.

Builds a small L-shaped bracket with trimesh (stand-in for your CAD export, in millimetres), loads it with
``ObjectModel.from_mesh(path, scale=1e-3)``, renders what the sensor sees, and runs a short synthetic
episode through the estimator. Bad meshes (open, empty, wrong units) raise ``MeshError`` naming the file.

    python examples/your_own_mesh.py [--fast] [--mesh FILE.stl --scale 1e-3]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import numpy as np
import trimesh

from texterity_jax.apps.pipeline import estimate_discrete
from texterity_jax.geometry import Floor, relative
from texterity_jax.metrics import error_summary
from texterity_jax.objects import ObjectModel
from texterity_jax.perception.prepare import prepare
from texterity_jax.sensing.sensor import SensorModel, render_mask
from texterity_jax.sim.kinematic import episode_log, kinematic_episode


def bracket_stl(path: Path) -> Path:
    """Write an L-shaped bracket (36 x 6 mm bar with a 6 x 14 mm foot, 5 mm thick) as an STL in mm."""
    outline = np.array([[-18, -3], [12, -3], [12, -17], [18, -17], [18, -3], [18, 3], [-18, 3]], float)
    triangles = np.array([[0, 1, 4], [0, 4, 5], [0, 5, 6], [1, 2, 3], [1, 3, 4]])
    trimesh.creation.extrude_triangulation(outline, triangles, height=5.0).export(path)
    return path


def main(fast: bool = False, mesh: Path | None = None, scale: float = 1e-3) -> dict:
    """Load the mesh, render one tactile mask, estimate one episode; return the errors and facts."""
    with tempfile.TemporaryDirectory() as tmp:
        path = mesh or bracket_stl(Path(tmp) / "bracket.stl")
        obj = ObjectModel.from_mesh(path, scale=scale)
    sensor, floor = SensorModel.create(), Floor()
    mask = np.asarray(render_mask(sensor, obj, np.array([0.0, 0.0, 0.3], np.float32)))
    prep = prepare(obj, sensor, floor, calibration_frames=40 if fast else 200)
    k_ep, k_obs = jax.random.split(jax.random.PRNGKey(7))
    episode = kinematic_episode(obj, sensor, floor, k_ep, 20 if fast else 80, np.asarray(prep.grid.poses))
    log = episode_log(episode, obj, sensor, floor, k_obs)
    (est,) = estimate_discrete(prep, [log])
    truth = np.asarray(relative(log.gripper_poses, log.object_poses))
    errors = {
        stage: error_summary(getattr(est, stage), truth, float(obj.l_obj), symmetries=obj.symmetries)
        for stage in ("single_shot", "discrete")
    }
    print(
        f"{obj.name}: l_obj {float(obj.l_obj) * 1e3:.1f} mm, {len(obj.symmetries)} symmetric pose(s), "
        f"{prep.grid.num_cells} grid cells, contact mask {int(mask.sum())} px"
    )
    for stage, e in errors.items():
        print(
            f"  {stage:12s} normalized error {e['normalized_error']:.3f} "
            f"({e['translation_error_mm']:.1f} mm / {e['rotation_error_deg']:.1f} deg)"
        )
    return {"l_obj": float(obj.l_obj), "mask_px": int(mask.sum()), "cells": prep.grid.num_cells, "errors": errors}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true")
    parser.add_argument("--mesh", type=Path, default=None)
    parser.add_argument("--scale", type=float, default=1e-3)
    args = parser.parse_args()
    main(args.fast, args.mesh, args.scale)
