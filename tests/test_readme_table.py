"""The READMEs' benchmark block is the one ``benchmarks/tables.py`` generates from ``benchmarks/results``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import tables  # noqa: E402


@pytest.mark.parametrize("path", tables.TARGETS, ids=lambda p: str(p.relative_to(tables.ROOT)))
def test_readme_block_matches_results(path):
    expected = tables.render()
    actual = tables.current_block(path.read_text(encoding="utf-8"), path)
    assert actual == expected, f"{path.name} is out of date: run `python -m benchmarks.tables`"


def test_every_number_comes_from_the_results(tmp_path):
    """Change a measured value in a copy of the results: the block changes with it."""
    for f in tables.RESULTS_DIR.glob("*.json"):
        (tmp_path / f.name).write_text(f.read_text())
    solver = tmp_path / "solver_micro.json"
    if not solver.exists():
        pytest.skip("no solver_micro.json")
    data = json.loads(solver.read_text())
    data["solve"]["median_ms"] = 123456.0
    solver.write_text(json.dumps(data))
    assert "123 s median" in tables.render(tmp_path)


def test_missing_files_leave_their_rows_out(tmp_path):
    empty = tables.render(tmp_path)
    assert empty.startswith(tables.BEGIN) and empty.endswith(tables.END)
    assert "|" not in empty
    (tmp_path / "friction_gpu.json").write_text((tables.RESULTS_DIR / "friction_gpu.json").read_text())
    block = tables.render(tmp_path)
    assert "friction rollouts" in block and "discrete" not in block.split("Machines:")[0].lower()
    assert "NVIDIA" in block.split("Machines:")[1]


def test_splice_replaces_only_the_block():
    text = f"before\n{tables.BEGIN}\nold\n{tables.END}\nafter\n"
    assert (
        tables.splice(text, f"{tables.BEGIN}\nnew\n{tables.END}")
        == f"before\n{tables.BEGIN}\nnew\n{tables.END}\nafter\n"
    )
    with pytest.raises(ValueError):
        tables.splice("no markers", "x")
