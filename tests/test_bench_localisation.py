"""The localisation benchmark at a tiny size: it runs, checks the previous localisation it keeps
against the current one, and times packed against one-at-a-time evaluation."""

from __future__ import annotations

import torch

from benchmarks.bench_localisation import (
    _implementation,
    _previous_compute,
    _step_td,
    main,
    power_law_exponent,
    synthetic_localiser,
)
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform


def test_benchmark_runs_and_compares_both_localisations_and_both_evaluations(tmp_path):
    out = main(["--sizes", "60", "120", "--dim", "16", "--envs", "3", "--rounds", "1", "--repeats", "2",
                "--eval-envs", "2", "--eval-episodes", "5", "--eval-rounds", "1", "--eval-slots", "8",
                "--json", str(tmp_path / "b.json"), "--markdown", str(tmp_path / "b.md")])
    assert [r["size"] for r in out["rows"]] == [60, 120] and all(r["outputs_equal"] for r in out["rows"])
    assert out["rows"][1]["history_bytes_per_step"] == 3 * 8 * 120 * 4
    assert set(out["exponents"]) == {"matmul", "new", "previous", "new_minus_matmul"}
    ev = out["evaluation"]
    assert ev["episodes_equal"] and ev["episodes"] == 5 and set(ev["ratio_to_single"]) == {"single", "packed", "auto"}
    assert "| L | SFS matmul |" in (tmp_path / "b.md").read_text() and (tmp_path / "b.json").exists()


def test_the_previous_copy_localises_like_the_transform():
    t = synthetic_localiser(50, dim=8, rule="authors", seed=1)
    g = torch.Generator().manual_seed(2)
    state_new, state_old = {}, {}
    for step in range(12):
        sf = torch.randn(4, 7, 8, generator=g)
        new = t(_step_td(sf, state_new))
        with _implementation("previous"):
            assert LandmarkGraphTransform._compute is _previous_compute
            old = t(_step_td(sf, state_old))
        for k in ("landmark", "landmark_sfs", "localized", "sfs", "sfs_count", "landmark_last"):
            assert torch.equal(new[k], old[k]), (step, k)
        state_new = {k: new[k] for k in t.state_spec().keys()}
        state_old = {k: old[k] for k in t.state_spec().keys()}
    assert abs(power_law_exponent([1, 2], [3.0, 3.0])) < 1e-12
