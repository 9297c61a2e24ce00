import json

import pytest

from texterity_jax.cli import main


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


def test_unknown_object_is_named(tmp_path):
    with pytest.raises(SystemExit, match="--object 'hammer'"):
        main(["tactile", "--object", "hammer", "--pose", "0", "0", "0", "--out", str(tmp_path)])
