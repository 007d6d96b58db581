"""The rebuild benchmark on tiny graphs: it runs, and the previous implementation it keeps as
the reference gives the same tables as the current one."""

from __future__ import annotations

import torch

from benchmarks.bench_graph_rebuild import (
    _previous_shortest_path_tables,
    main,
    power_law_exponent,
    synthetic_graph,
)
from torchrl_sfl.landmarks.planning import shortest_path_tables


def test_benchmark_runs_and_checks_both_implementations(tmp_path):
    out = main(["--sizes", "40", "80", "--repeats", "1", "--reference", "--no-memory",
                "--json", str(tmp_path / "bench.json")])
    assert [r["size"] for r in out["rows"]] == [40, 80]
    assert all(r["tables_equal"] for r in out["rows"])
    assert (tmp_path / "bench.json").exists()
    assert out["rows"][1]["new"]["max_hops"] > 5  # the layout gives long paths


def test_synthetic_graph_is_reproducible_and_the_reference_copy_matches():
    a, b = synthetic_graph(60, seed=3), synthetic_graph(60, seed=3)
    assert torch.equal(a.counts, b.counts) and not torch.equal(a.counts, synthetic_graph(60, seed=4).counts)
    a.rebuild()
    for x, y in zip(_previous_shortest_path_tables(a._weights), shortest_path_tables(a._weights)):
        assert torch.equal(x, y)
    assert abs(power_law_exponent([1, 2], [3.0, 3.0])) < 1e-12
