"""The rebuild benchmark on tiny graphs: it runs, and the on-demand paths it times give the
same tables as the all-pairs ones the previous rebuild computed."""

from __future__ import annotations

import torch

from benchmarks.bench_graph_rebuild import main, plan_round, power_law_exponent, synthetic_graph
from torchrl_sfl.landmarks.planning import next_hop_tables


def test_benchmark_runs_and_checks_both_implementations(tmp_path):
    out = main(["--sizes", "40", "80", "--repeats", "1", "--reference", "--no-memory",
                "--json", str(tmp_path / "bench.json")])
    assert [r["size"] for r in out["rows"]] == [40, 80]
    assert all(r["tables_equal"] for r in out["rows"])
    assert (tmp_path / "bench.json").exists()
    assert out["rows"][1]["new"]["max_hops"] > 5  # the layout gives long paths
    assert {"rebuild", "plan", "all_pairs", "total"} <= set(out["rows"][0]["new"])


def test_synthetic_graph_is_reproducible_and_plan_round_reads_the_tables():
    a, b = synthetic_graph(60, seed=3), synthetic_graph(60, seed=3)
    assert torch.equal(a.counts, b.counts) and not torch.equal(a.counts, synthetic_graph(60, seed=4).counts)
    a.rebuild()
    reach, nh, hops = plan_round(a, seed=0)
    full_nh, full_hops = next_hop_tables(a.edge_weight)
    assert reach.shape == (8, 60) and nh.shape == hops.shape == (8,)
    gen = torch.Generator().manual_seed(0)
    source, target = torch.randint(0, 60, (8,), generator=gen), torch.randint(0, 60, (8,), generator=gen)
    assert torch.equal(nh, full_nh[source, target]) and torch.equal(hops, full_hops[source, target])
    assert torch.equal(reach, full_hops[source] >= 0)
    assert a.paths().num_columns == len(set(target.tolist()))  # only the targets asked for
    assert abs(power_law_exponent([1, 2], [3.0, 3.0])) < 1e-12
