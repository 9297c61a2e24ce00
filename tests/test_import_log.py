"""`texterity import` / `calibrate-sensor`: a simulated log exported to frames + CSV comes back the same."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from sensing_helpers import box_object

from texterity_jax import logs
from texterity_jax.apps.import_log import export_log, import_log, read_frames, read_poses
from texterity_jax.errors import InputError
from texterity_jax.sensing.sensor import SensorModel
from texterity_jax.sim.kinematic import observe


@pytest.fixture(scope="module")
def simulated_log():
    sensor = SensorModel.create()
    rel = np.array([[0.0, 0.0, 0.3], [0.002, -0.001, 0.5], [0.004, 0.001, -0.2]])
    rgb, ref, masks = observe(sensor, box_object(), rel, jax.random.PRNGKey(3))
    assert masks.any(axis=(1, 2)).all()
    return logs.Log(
        timestamps=np.array([0.0, 0.1, 0.2]),
        gripper_poses=np.array([[0.01, 0.02, 0.1], [0.011, 0.019, 0.12], [0.012, 0.018, 0.14]]),
        object={"name": "pin"},
        sensor=logs.sensor_to_dict(sensor),
        floor={"height": 0.0, "normal_angle": 0.0},
        rgb=rgb,
        rgb_reference=ref,
        masks=masks,
    )


def test_export_then_import_gives_the_same_log(simulated_log, tmp_path):
    files = export_log(simulated_log, tmp_path / "rec")
    back = import_log(
        files["frames"], files["poses"], files["reference"], files["sensor"], {"name": "pin"}, tmp_path / "log.npz"
    )
    loaded = logs.load(tmp_path / "log.npz")
    np.testing.assert_array_equal(loaded.masks, simulated_log.masks)
    np.testing.assert_array_equal(back.masks, simulated_log.masks)
    np.testing.assert_array_equal(loaded.timestamps, simulated_log.timestamps)
    np.testing.assert_array_equal(loaded.gripper_poses, simulated_log.gripper_poses)
    a, b = loaded.sensor_model(), simulated_log.sensor_model()
    assert a.shape == b.shape and a.rgb_upsample == b.rgb_upsample
    for f in ("pad_width", "pad_height", "marker_pitch", "marker_radius", "noise_std", "penetration_depth"):
        assert float(getattr(a, f)) == float(getattr(b, f)), f


def test_poses_csv_units_and_errors(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("t_ms,x_mm,y_mm,theta_deg\n0,1,2,90\n100,3,4,-90\n")
    t, g = read_poses(p)
    np.testing.assert_allclose(t, [0.0, 0.1])
    np.testing.assert_allclose(g, [[1e-3, 2e-3, np.pi / 2], [3e-3, 4e-3, -np.pi / 2]])
    p.write_text("t,x,y,theta\n0,1,2,3\n")
    with pytest.raises(InputError, match="t_s or t_ms"):
        read_poses(p)
    p.write_text("t_s,x_m,y_m,theta_rad\n0,1,nan,3\n")
    with pytest.raises(InputError, match="NaN"):
        read_poses(p)


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "texterity_jax.apps.cli", *args], capture_output=True, text=True, cwd=cwd
    )


def test_calibrate_sensor_cli_measures_markers_and_floor(tmp_path):
    from texterity_jax.outputs import write_png
    from texterity_jax.sensing.artefacts import artefact_set
    from texterity_jax.sensing.description import SensorDescription
    from texterity_jax.sensing.reconstruct import reconstruct_mask

    drifted = artefact_set("no_contact", 4, seed=5)
    write_png(tmp_path / "ref.png", drifted.reference)
    names = [str(write_png(tmp_path / f"f{i}.png", f)) for i, f in enumerate(drifted.frames[:2])]
    args = ["--reference", str(tmp_path / "ref.png"), "--shape", "36", "48", "--pad-mm", "24", "18"]
    r = _cli("calibrate-sensor", *names, *args, "--out", str(tmp_path / "s.json"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    got = SensorDescription.load(tmp_path / "s.json")
    # The sensor model's default dots: 0.6 mm diameter at a 2.5 mm pitch.
    assert got.marker_pitch == pytest.approx(2.5, rel=0.03)
    assert got.marker_diameter == pytest.approx(0.6, rel=0.2)
    assert 0.0 < got.min_change < 0.1
    # The frames it did not see give empty masks too.
    assert not reconstruct_mask(drifted.frames[2:], drifted.reference, got).any()


def _import(files: dict, out, cwd):
    """``texterity import`` of ``export_log``'s ``files`` (object pin) into ``out``, in a subprocess."""
    args = ["--poses", str(files["poses"]), "--reference", str(files["reference"]), "--sensor", str(files["sensor"])]
    return _cli("import", str(files["frames"]), *args, "--object", "pin", "--out", str(out), cwd=cwd)


def test_import_cli_rejects_mismatched_poses(simulated_log, tmp_path):
    files = export_log(simulated_log, tmp_path)
    files["poses"].write_text("t_s,x_m,y_m,theta_rad\n0,0,0,0\n")
    r = _import(files, tmp_path / "l.npz", tmp_path)
    assert r.returncode != 0 and "1 rows" in r.stderr and not (tmp_path / "l.npz").exists()


@pytest.mark.slow
def test_simulated_log_round_trip_gives_the_same_estimates(tmp_path):
    assert (
        _cli(
            "simulate",
            "--kinematic",
            "--object",
            "pin",
            "--episodes",
            "1",
            "--steps",
            "6",
            "--out",
            str(tmp_path / "sim"),
            cwd=tmp_path,
        ).returncode
        == 0
    )
    original = tmp_path / "sim" / "episode_0000.npz"
    files = export_log(logs.load(original), tmp_path / "rec")
    r = _import(files, tmp_path / "imported.npz", tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("original", "imported"):
        log = original if name == "original" else tmp_path / "imported.npz"
        r = _cli("estimate", str(log), "--out", str(tmp_path / f"{name}.json"), cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("original", "imported"))
    ea, eb = a["logs"][0], b["logs"][0]
    for key in ("single_shot", "discrete"):
        np.testing.assert_array_equal(np.asarray(ea[key]), np.asarray(eb[key]))


def test_frames_from_a_video_file(tmp_path):
    import cv2

    writer = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    frames = read_frames(tmp_path / "v.avi")
    assert frames.shape == (5, 48, 64, 3) and frames.dtype == np.uint8
    np.testing.assert_allclose(frames[:, 10, 10, 0], 40 * np.arange(5), atol=4)  # MJPG is lossy
    with pytest.raises(InputError, match="does not exist"):
        read_frames(tmp_path / "missing")


def test_sensor_description_json_round_trip_and_errors(tmp_path):
    from texterity_jax.sensing.description import SensorDescription

    roi = np.zeros((40, 60), bool)
    roi[5:35, 10:50] = True
    d = SensorDescription(shape=(10, 15), pad_width=15.0, pad_height=10.0, min_change=0.02, roi=roi, model={"a": 1})
    back = SensorDescription.load(d.save(tmp_path / "s.json"))
    np.testing.assert_array_equal(back.roi, roi)
    assert (back.shape, back.pad_width, back.min_change, back.model) == ((10, 15), 15.0, 0.02, {"a": 1})
    raw = json.loads((tmp_path / "s.json").read_text())
    for change, match in (
        ({"marker_diameter_mm": 3.0}, "'marker_diameter'"),
        ({"shape": [0, 4]}, "'shape'"),
        ({"pad_width_mm": -1}, "'pad_width'"),
        ({"colour": 1}, "unknown field"),
    ):
        (tmp_path / "bad.json").write_text(json.dumps({**raw, **change}))
        with pytest.raises(InputError, match=match):
            SensorDescription.load(tmp_path / "bad.json")
