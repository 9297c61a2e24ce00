import dataclasses
import json

import numpy as np
import pytest

from texterity_jax import logs
from texterity_jax.apps.cli import main
from texterity_jax.estimation.estimator import OFFLINE_LM


def test_tactile_command_writes_images_and_summary(tmp_path):
    out = tmp_path / "tac"
    # The stud's flange at the pad centre: a T-shaped contact of known area.
    assert main(["tactile", "--object", "stud", "--pose", "-0.0075", "0.0", "0.0", "--out", str(out)]) == 0
    for name in ("mask.png", "depth.png", "rgb.png", "reference.png", "reconstructed_mask.png"):
        assert (out / name).stat().st_size > 100
    summary = json.loads((out / "tactile.json").read_text())
    assert summary["object"] == "stud"
    # Flat 6 mm wide shaft across the 24 mm pad plus the 10 x 3 mm flange: about 150 mm^2 of contact.
    assert 110 < summary["mask_area_mm2"] < 190
    assert summary["iou"] > 0.85


def test_unknown_object_is_named(tmp_path, capsys):
    assert main(["tactile", "--object", "hammer", "--pose", "0", "0", "0", "--out", str(tmp_path / "t")]) == 2
    assert capsys.readouterr().err.startswith("texterity tactile: error: --object 'hammer': not a built-in object")


@pytest.fixture(scope="module")
def aux_logs(tmp_path_factory) -> list[str]:
    """Two kinematic logs of 8 steps of the audio plug."""
    logs = tmp_path_factory.mktemp("aux_logs")
    args = ["simulate", "--kinematic", "--object", "aux", "--episodes", "2", "--steps", "8", "--out", str(logs)]
    assert main(args) == 0
    return sorted(str(p) for p in logs.glob("*.npz"))


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_simulate_then_estimate_with_both_backends(tmp_path, aux_logs):
    files = aux_logs
    assert len(files) == 2
    results = {}
    for backend in ("native", "pgmax"):
        out = tmp_path / f"{backend}.json"
        assert main(["estimate", *files, "--stage", "discrete", "--backend", backend, "--out", str(out)]) == 0
        results[backend] = json.loads(out.read_text())
    native, pgmax = results["native"], results["pgmax"]
    assert [e["path"] for e in native["logs"]] == files
    for a, b in zip(native["logs"], pgmax["logs"], strict=True):
        assert a["steps"] == 8 and len(a["discrete"]) == 8
        # The two backends decode the same MAP path (same model, exact max-product on a chain).
        assert a["discrete"] == b["discrete"]
        assert set(a["errors"]) == {"single_shot", "discrete"}
    # The simulated logs carry ground truth: per-log errors and their mean are reported, and fusing the
    # stream with the floor beats the single frame (measured 0.14 vs 0.98).
    summary = native["summary"]
    for stage in ("single_shot", "discrete"):
        for key, value in summary[stage].items():
            assert value == pytest.approx(np.mean([e["errors"][stage][key] for e in native["logs"]])), (stage, key)
    assert summary["discrete"]["normalized_error"] < 0.4
    assert summary["discrete"]["normalized_error"] < 0.5 * summary["single_shot"]["normalized_error"]


def test_frames_without_contact_are_warned_about_and_flagged(tmp_path, aux_logs, capsys):
    """A log whose masks are all empty (a good one's gripper path, no RGB frames) and a good log: one warning line
    naming the empty one and its count, its frames flagged low_confidence, the good log's none."""
    good = logs.load(aux_logs[0])
    bare = dataclasses.replace(good, rgb=None, rgb_reference=None, masks=np.zeros_like(good.masks))
    empty = logs.save(bare, tmp_path / "no_contact.npz")
    out = tmp_path / "estimate.json"
    capsys.readouterr()
    assert main(["estimate", aux_logs[0], str(empty), "--out", str(out)]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert warnings == [
        f"texterity estimate: warning: log file {str(empty)!r}: 8 of 8 frames have an empty contact mask (no "
        "contact, so no tactile evidence); their estimates are flagged low_confidence"
    ]
    entries = json.loads(out.read_text())["logs"]
    assert [e["empty_masks"] for e in entries] == [int((~good.masks.any(axis=(1, 2))).sum()), 8]
    assert entries[1]["low_confidence"] == [True] * 8
    assert entries[0]["low_confidence"] == (~good.masks.any(axis=(1, 2))).tolist()


def test_a_pose_off_the_pad_is_warned_about(tmp_path, capsys):
    out = tmp_path / "tac"
    assert main(["tactile", "--object", "stud", "--pose", "1", "0", "0", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [
        "texterity tactile: warning: --pose 1 0 0: the object's imprint misses the sensor pad (no contact); the "
        "frames show the bare pad"
    ]
    assert "IoU n/a (no contact)" in captured.out
    summary = json.loads((out / "tactile.json").read_text())
    assert summary["contact"] is False and summary["mask_area_px"] == 0 and summary["iou"] is None


@pytest.mark.slow  # compile-heavy: keeps the default run under 15 minutes on 2 cores
def test_estimate_continuous_stage(tmp_path):
    logs = tmp_path / "logs"
    args = ["simulate", "--kinematic", "--object", "stud", "--episodes", "2", "--steps", "30", "--seed", "3"]
    assert main([*args, "--out", str(logs)]) == 0
    files = sorted(str(p) for p in logs.glob("*.npz"))
    out = tmp_path / "continuous.json"
    assert main(["estimate", *files, "--stage", "continuous", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    for entry in payload["logs"]:
        assert len(entry["continuous"]) == 30
        assert set(entry["errors"]) == {"single_shot", "discrete", "continuous"}
        assert entry["friction"]["ratio"] > 0 and entry["friction"]["mu"] > 0
        # some solves stop before the offline cap (measured 9.1 and 10.8 iterations of 12)
        assert 1.0 <= entry["solver"]["mean_iterations"] < OFFLINE_LM.max_iterations
        assert entry["solver"]["converged_share"] > 0
    summary = payload["summary"]
    # Kinematic logs slide at random, against the friction model the estimator's F_fric assumes, so no
    # refinement over the grid is claimed here (that is measured on physics logs): the estimate must stay
    # near the truth and near the discrete one (measured 0.20 vs 0.16; single shot 0.89).
    assert summary["continuous"]["normalized_error"] < 0.3
    assert summary["continuous"]["normalized_error"] < 0.5 * summary["single_shot"]["normalized_error"]
    # --friction: a fit's parameters become the estimator's prior (same programs: the prior is data)
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"groups": [{"object": "stud", "ratio": {"fitted": 180.0}, "mu": {"fitted": 0.7}}]}))
    again = tmp_path / "with_fit.json"
    assert main(["estimate", *files, "--stage", "continuous", "--friction", str(fit), "--out", str(again)]) == 0
    for entry, before in zip(json.loads(again.read_text())["logs"], payload["logs"], strict=True):
        assert entry["friction"]["prior"] == {"ratio": 180.0, "mu": pytest.approx(0.7)}
        assert before["friction"]["prior"] == {"ratio": 100.0, "mu": 0.5}
        assert entry["friction"]["ratio"] != before["friction"]["ratio"]
