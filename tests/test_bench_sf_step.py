"""The SF-step benchmark at a tiny size: every variant runs on the same shapes, and its table
names them."""

from __future__ import annotations

import json

import pytest

from benchmarks.bench_sf_step import VARIANTS, case_shape, main


def test_bench_sf_step_runs_every_variant(tmp_path):
    path = tmp_path / "s.json"
    results = main(["--cases", "minigrid", "vizdoom-pretrained", "--rounds", "1", "--steps", "1",
                    "--json", str(path)])
    assert [r["case"] for r in results] == ["minigrid", "vizdoom-pretrained"]
    for r in results:
        assert set(r["ms_per_step"]) == set(VARIANTS) and all(v > 0 for v in r["ms_per_step"].values())
        assert r["speedup"][VARIANTS[0]] == pytest.approx(1.0)
    mg, vd = results
    assert (mg["feature_dim"], mg["num_actions"], mg["batch_norm"]) == (64, 4, False)
    assert (vd["num_actions"], vd["hidden"], vd["batch_norm"], vd["transitions"]) == (7, [512, 256], True, 128)
    assert json.loads(path.read_text())["meta"]["command"].startswith("python benchmarks/bench_sf_step.py")


def test_oracle_cases_take_their_width_from_the_maps():
    pytest.importorskip("scipy")
    _, d_test1, _ = case_shape("vizdoom-oracle-test1")
    _, d_sgm, _ = case_shape("vizdoom-oracle-sgm")
    assert d_sgm > 3 * d_test1  # the SGM-Map is about four times Test-1's area
    with pytest.raises(ValueError, match="unknown case"):
        case_shape("atari")
