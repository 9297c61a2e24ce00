"""The READMEs' benchmark blocks are the ones ``benchmarks/tables.py`` generates from ``benchmarks/results``:
the full tables in ``benchmarks/README.md``, the summary (headline rows) in the top-level ``README.md``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import tables  # noqa: E402


@pytest.mark.parametrize("path", tables.TARGETS, ids=lambda p: str(p.relative_to(tables.ROOT)))
def test_readme_block_matches_results(path):
    expected = tables.render(summary=tables.SUMMARY[path])
    actual = tables.current_block(path.read_text(encoding="utf-8"), path)
    assert actual == expected, f"{path.name} is out of date: run `python -m benchmarks.tables`"


def test_top_readme_gets_the_summary_and_benchmarks_readme_the_full_tables():
    assert tables.SUMMARY == {tables.ROOT / "README.md": True, tables.ROOT / "benchmarks" / "README.md": False}
    full, summary = tables.render(), tables.render(summary=True)
    full_rows = {line for line in full.splitlines() if line.startswith("| ")}
    summary_rows = [line for line in summary.splitlines() if line.startswith("| ") and "---" not in line]
    assert set(summary_rows) <= full_rows  # the summary's rows are the full tables' rows, not a rewording
    assert len(summary_rows) < len(full_rows) / 2
    if (tables.RESULTS_DIR / "discrete.json").exists():
        assert "vs PGMax" in summary and "filter_step" not in summary
    if (tables.RESULTS_DIR / "estimator.json").exists():
        assert "GTSAM" in summary and "windows/s" not in summary
    if (tables.RESULTS_DIR / "mjx_validation.json").exists():
        assert "Table I" in summary and "Table II" in summary and "the paper's" in summary
        assert "6 objects (all)" in full and "6 objects (all)" not in summary
    assert "friction rollout" in full and "friction rollout" not in summary


def test_every_number_comes_from_the_results(tmp_path):
    """Change a measured value in a copy of the results: both renderings change with it."""
    for f in tables.RESULTS_DIR.glob("*.json"):
        (tmp_path / f.name).write_text(f.read_text())
    solver = tmp_path / "solver_micro.json"
    estimator = tmp_path / "estimator.json"
    assert solver.exists() and estimator.exists(), "benchmarks/results lacks solver_micro.json / estimator.json"
    data = json.loads(solver.read_text())
    data["solve"]["median_ms"] = 123456.0
    solver.write_text(json.dumps(data))
    assert "123 s median" in tables.render(tmp_path)
    data = json.loads(estimator.read_text())
    data["gtsam"]["gtsam_fixed_lag"]["median_ms"] = 98765.0
    data["gtsam"].pop("ratio_fixed_lag", None)
    estimator.write_text(json.dumps(data))
    assert "vs 98.8 s" in tables.render(tmp_path, summary=True)


def test_missing_files_leave_their_rows_out(tmp_path):
    for summary in (False, True):
        empty = tables.render(tmp_path, summary)
        assert empty.startswith(tables.BEGIN) and empty.endswith(tables.END)
        assert "|" not in empty
    (tmp_path / "friction_gpu.json").write_text((tables.RESULTS_DIR / "friction_gpu.json").read_text())
    block = tables.render(tmp_path)
    assert "friction rollouts" in block and "discrete" not in block.split("Machines:")[0].lower()
    assert "NVIDIA" in block.split("Machines:")[1]
    assert "|" not in tables.render(tmp_path, summary=True)  # no headline row from the friction results


def test_splice_replaces_only_the_block():
    text = f"before\n{tables.BEGIN}\nold\n{tables.END}\nafter\n"
    assert (
        tables.splice(text, f"{tables.BEGIN}\nnew\n{tables.END}")
        == f"before\n{tables.BEGIN}\nnew\n{tables.END}\nafter\n"
    )
    with pytest.raises(ValueError):
        tables.splice("no markers", "x")
