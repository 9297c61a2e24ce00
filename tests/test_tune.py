"""``apps.tune`` and ``texterity tune``: bad input named before any compilation; a short fit on kinematic
logs moves every parameter with a finite gradient and reports held-out errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from texterity_jax.apps.cli import main
from texterity_jax.apps.tune import tune
from texterity_jax.errors import InputError
from texterity_jax.logs import Log


def _log(object_poses=None) -> Log:
    return Log(
        timestamps=np.arange(3.0),
        gripper_poses=np.zeros((3, 3)),
        object={"name": "aux"},
        sensor={},
        floor={},
        masks=np.zeros((3, 4, 4), bool),
        object_poses=object_poses,
    )


def test_bad_input_is_named():
    with pytest.raises(InputError, match="training and held-out logs"):
        tune(None, [_log(np.zeros((3, 3)))], [])
    with pytest.raises(InputError, match="steps >= 0, learning_rate > 0 and check_every >= 1"):
        tune(None, [_log(np.zeros((3, 3)))], [_log(np.zeros((3, 3)))], learning_rate=0.0)
    with pytest.raises(InputError, match="held out.*no object poses"):
        tune(None, [_log(np.zeros((3, 3)))], [_log()])


@pytest.mark.slow
def test_tune_command_fits_and_reports(tmp_path):
    logs = tmp_path / "logs"
    args = ["simulate", "--kinematic", "--object", "aux", "--episodes", "4", "--steps", "8", "--out", str(logs)]
    assert main(args) == 0
    files = sorted(str(p) for p in logs.glob("*.npz"))
    out = tmp_path / "tune.json"
    assert main(["tune", *files[:2], "--held-out", files[2], "--steps", "2", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert len(report["loss"]) == 2 and np.all(np.isfinite(report["loss"])) and report["chosen_step"] == 2
    assert np.isfinite(report["held_out_before"]) and np.isfinite(report["held_out_after"])
    for name, value in report["hand_set"].items():
        assert np.all(np.asarray(report["tuned"][name]) != np.asarray(value)), name  # every parameter moved
    # A validation log chooses between the hand-set values (step 0) and the last step's, by its error.
    args = ["tune", *files[:2], "--held-out", files[2], "--validation", files[3], "--steps", "2", "--out", str(out)]
    assert main(args) == 0
    checked = json.loads(out.read_text())
    (step0, error0), (step2, error2) = checked["validation_errors"]
    assert (step0, step2) == (0, 2) and checked["chosen_step"] == (0 if error0 <= error2 else 2)


def test_error_is_taken_against_the_nearest_twin():
    """A symmetric object's estimate that is the truth's twin has no error (as Table I scores it)."""
    import jax.numpy as jnp

    from texterity_jax.apps.tune import _smooth_error
    from texterity_jax.geometry import compose
    from texterity_jax.objects import ObjectModel

    obj = ObjectModel.builtin("pin")
    assert obj.symmetries.shape[0] > 1
    truth = jnp.asarray([[0.002, -0.001, 0.3]])
    twin = compose(truth, obj.symmetries[1])
    assert float(_smooth_error(twin, truth, obj.l_obj, obj.symmetries)[0]) < 1e-3
    no_symmetry = jnp.zeros((1, 3))
    assert float(_smooth_error(twin, truth, obj.l_obj, no_symmetry)[0]) > 1.0
