"""benchmarks/compare_runs.py: the paired figures of docs/results.md."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import benchmarks.compare_runs as compare_runs


def _runs(root: Path, success: dict[int, float]) -> Path:
    for k, s in success.items():
        (root / f"seed{k}").mkdir(parents=True)
        (root / f"seed{k}" / "result.json").write_text(json.dumps({"seed": k, "success": s}))
    return root


def test_paired_difference_counts_and_pool(tmp_path, capsys):
    a = _runs(tmp_path / "a", {0: 0.5, 1: 1.0, 2: 0.2, 10: 0.9})
    b = _runs(tmp_path / "b", {0: 0.7, 1: 0.9, 2: 0.2, 3: 1.0})  # seeds 0-2 pair; 3 and 10 do not
    held = _runs(tmp_path / "held", {20: 1.0})
    compare_runs.main([str(a), str(b), "--pool", str(held)])
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "seeds [0, 1, 2]"
    # differences +20, -10, 0: mean +3.3, SE = std([20, -10, 0]) / sqrt(3) = 15.275 / 1.732 = 8.8
    assert out[3] == "B - A: +3.3 (SE 8.8); up 1, down 1"
    assert out[4].startswith("pooled seeds [0, 1, 2, 20]: 70.0 ± ")  # (70 + 90 + 20 + 100) / 4


def test_bad_input_names_the_problem(tmp_path):
    a = _runs(tmp_path / "a", {0: 0.5})
    b = _runs(tmp_path / "b", {1: 0.5})
    with pytest.raises(SystemExit, match="share no seed"):
        compare_runs.main([str(a), str(b)])
    with pytest.raises(SystemExit, match="no finished runs"):
        compare_runs.main([str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match="repeats seeds"):
        compare_runs.main([str(a), "--pool", str(a)])
