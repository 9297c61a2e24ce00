"""``texterity demo``: the closed-loop regrasp of the Allen key reaches its goal from touch alone (slow:
one closed-loop compilation, about 3-5 min on a 2-core CPU)."""

import json

import pytest

from texterity_jax.apps.cli import main
from texterity_jax.apps.demo import DEMO_GOAL
from texterity_jax.control.goals import GOALS, Category


def test_demo_goal_is_the_allen_key_regrasp():
    gc = GOALS[DEMO_GOAL]
    assert gc.object == "allen_key" and gc.category == Category.RELATIVE_ORIENTATION


@pytest.mark.slow
def test_demo_reaches_its_goal_and_writes_its_figures(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    for name in ("silhouettes.png", "silhouettes.gif", "errors.png"):
        assert (out / name).stat().st_size > 1000, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["object"] == "allen_key" and summary["finite"]
    assert summary["success"], summary
    errors = summary["errors"]
    # touch alone, below the discrete grid's cell and far below the single shot
    assert errors["continuous"]["normalized_error"] < 0.5 * errors["discrete"]["normalized_error"]
    assert errors["discrete"]["normalized_error"] < errors["single_shot"]["normalized_error"]
