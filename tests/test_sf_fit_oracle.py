"""The offline SF-fit benchmark on a tiny generated maze: it runs end to end, with held-out hop
pairs and both SF headings, and writes its rows."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("vizdoom")

from benchmarks import sf_fit_oracle  # noqa: E402


def test_sf_fit_oracle_runs_with_held_out_pairs_and_both_headings(tmp_path):
    out = tmp_path / "fit.json"
    sf_fit_oracle.main(["--map", "maze", "--steps", "1200", "--updates", "3", "--hops", "1", "--test-seed", "1",
                        "--phi-heading", "--oracle-spacing", "80", "--oracle-gaze", "80", "--json", str(out)])
    res = json.loads(out.read_text())
    assert [r["updates"] for r in res["rows"]] == [0, 3]
    policies = [h["policy"] for h in res["hops"]]
    assert policies == ["random actions", "SF policy, 3 updates", "SF Q-value of phi(target), 3 updates"]
    assert all(set(h["success"]) == {"25-75", "75-150", "150-250"} for h in res["hops"])
    assert res["args"]["test_seed"] == 1
