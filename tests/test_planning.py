"""Planner: all-pairs next-hop tables vs. hand-made graphs and networkx; frontier sampling."""

from __future__ import annotations

import math

import networkx as nx
import pytest
import torch

from torchrl_sfl.landmarks.planning import extract_path, sample_frontier, shortest_path_tables

INF = float("inf")


def _weights(n: int, edges: dict[tuple[int, int], float]) -> torch.Tensor:
    w = torch.full((n, n), INF)
    for (i, j), v in edges.items():
        w[i, j] = v
    return w


# A directed graph where the fewest-hops path is not the cheapest one:
#   0 -> 1 (1), 1 -> 2 (1), 2 -> 5 (1)        cheap, 3 hops
#   0 -> 5 (10)                                 expensive, 1 hop
#   0 -> 3 (4), 3 -> 4 (0.5), 4 -> 5 (0.5)     5.0, 3 hops
#   5 -> 0 (2)                                  the way back
#   6: isolated
HAND = {
    (0, 1): 1.0, (1, 2): 1.0, (2, 5): 1.0, (0, 5): 10.0,
    (0, 3): 4.0, (3, 4): 0.5, (4, 5): 0.5, (5, 0): 2.0,
}


def test_hand_made_graph_paths_hops_and_distances():
    nh, hops, dist = shortest_path_tables(_weights(7, HAND))
    assert extract_path(nh, 0, 5) == [0, 1, 2, 5]
    assert nh[0, 5] == 1 and hops[0, 5] == 3 and dist[0, 5].item() == pytest.approx(3.0)
    assert extract_path(nh, 3, 1) == [3, 4, 5, 0, 1]
    assert hops[3, 1] == 4 and dist[3, 1].item() == pytest.approx(4.0)
    assert nh[3, 1] == 4
    # adjacent target: next hop is the target itself
    assert nh[0, 1] == 1 and hops[0, 1] == 1
    # diagonal: self, 0 hops, 0 distance (also for the isolated vertex)
    assert torch.equal(nh.diagonal(), torch.arange(7))
    assert hops.diagonal().tolist() == [0] * 7 and dist.diagonal().tolist() == [0.0] * 7
    # unreachable pairs: -1 next hop, -1 hops, inf distance, empty path
    for s, t in ((6, 0), (0, 6), (6, 5), (2, 6)):
        assert nh[s, t] == -1 and hops[s, t] == -1 and math.isinf(dist[s, t].item())
        assert extract_path(nh, s, t) == []
    assert extract_path(nh, 4, 4) == [4]
    assert nh.dtype == torch.long and hops.dtype == torch.long


def test_zero_weight_and_nan_edges():
    # a zero-weight edge is an edge (not a missing sparse entry); nan marks a missing edge
    w = _weights(3, {(0, 1): 0.0, (1, 2): 0.0})
    w[0, 2] = float("nan")
    nh, hops, dist = shortest_path_tables(w)
    assert extract_path(nh, 0, 2) == [0, 1, 2] and hops[0, 2] == 2
    assert dist[0, 2].item() == pytest.approx(0.0, abs=1e-9)
    assert nh[2, 0] == -1


def test_errors_and_empty():
    with pytest.raises(ValueError, match="non-negative"):
        shortest_path_tables(_weights(2, {(0, 1): -1.0}))
    with pytest.raises(ValueError, match="square"):
        shortest_path_tables(torch.zeros(2, 3))
    nh, hops, dist = shortest_path_tables(torch.zeros(0, 0))
    assert nh.shape == hops.shape == dist.shape == (0, 0)
    cyc = torch.tensor([[0, 1, 1], [0, 1, 0], [-1, -1, 2]])  # 0 -> 1 -> 0 -> ... bound for 2
    with pytest.raises(RuntimeError, match="cycle"):
        extract_path(cyc, 0, 2)


@pytest.mark.parametrize("seed", range(6))
def test_random_graphs_agree_with_networkx(seed):
    g = torch.Generator().manual_seed(seed)
    n = 9
    p = 0.15 + 0.05 * seed
    present = (torch.rand(n, n, generator=g) < p) & ~torch.eye(n, dtype=torch.bool)
    # integer weights: plenty of ties, so compare distances, not the exact path
    vals = torch.randint(1, 6, (n, n), generator=g).float()
    w = torch.where(present, vals, torch.full_like(vals, INF))
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    for i, j in present.nonzero().tolist():
        G.add_edge(i, j, weight=float(w[i, j]))
    nh, hops, dist = shortest_path_tables(w)
    for s in range(n):
        lengths = nx.single_source_dijkstra_path_length(G, s)
        for t in range(n):
            if t not in lengths:
                assert nh[s, t] == -1 and hops[s, t] == -1 and math.isinf(dist[s, t].item())
                continue
            assert dist[s, t].item() == pytest.approx(lengths[t])
            path = extract_path(nh, s, t)
            assert path[0] == s and path[-1] == t
            assert hops[s, t] == len(path) - 1
            cost = sum(float(w[a, b]) for a, b in zip(path, path[1:]))  # every step is an edge
            assert cost == pytest.approx(lengths[t])
            if s != t:
                # the next hop lies on a shortest path
                h = int(nh[s, t])
                assert float(w[s, h]) + dist[h, t].item() == pytest.approx(lengths[t])
    # without ties the path itself is networkx's
    w_unique = torch.where(present, vals + torch.rand(n, n, generator=g) * 1e-3, torch.full_like(vals, INF))
    nh, _, _ = shortest_path_tables(w_unique)
    G2 = nx.DiGraph()
    G2.add_nodes_from(range(n))
    for i, j in present.nonzero().tolist():
        G2.add_edge(i, j, weight=float(w_unique[i, j]))
    for s in range(n):
        for t in range(n):
            if nx.has_path(G2, s, t):
                assert extract_path(nh, s, t) == nx.dijkstra_path(G2, s, t)


# --------------------------------------------------------------- frontier sampling
def test_sample_frontier_frequencies_follow_inverse_visits():
    visits = torch.tensor([1.0, 2.0, 4.0, 0.0, 8.0, 3.0])  # 0 visits is treated as 1
    mask = torch.tensor([True, True, True, True, True, False])
    n = 40_000
    cand = mask.unsqueeze(0).expand(n, -1)
    idx = sample_frontier(visits, cand, generator=torch.Generator().manual_seed(0))
    assert idx.shape == (n,) and idx.dtype == torch.long
    assert not (idx == 5).any()  # outside the admissible set: never
    inv = torch.where(mask, 1.0 / visits.clamp_min(1.0), torch.zeros(6))
    p = inv / inv.sum()
    counts = torch.bincount(idx, minlength=6).float()
    expected = p * n
    ok = expected > 0
    chi2 = (((counts - expected) ** 2)[ok] / expected[ok]).sum().item()
    # 4 degrees of freedom: P(chi2 > 18.47) = 0.001
    assert chi2 < 18.47, f"chi2={chi2:.2f}, counts={counts.tolist()}, expected={expected.tolist()}"
    # and a direct tolerance on the most and least likely landmarks
    assert counts[0].item() / n == pytest.approx(p[0].item(), abs=0.01)
    assert counts[4].item() / n == pytest.approx(p[4].item(), abs=0.01)


def test_sample_frontier_respects_per_row_masks_and_empty_rows():
    visits = torch.tensor([1.0, 1.0, 1.0, 1.0])
    masks = torch.tensor(
        [[True, False, False, False], [False, True, True, False],
         [False, False, False, False], [True, True, True, True]]
    )
    B = 2000
    rows = masks.repeat(B, 1)
    idx = sample_frontier(visits, rows, generator=torch.Generator().manual_seed(1)).view(B, 4)
    assert (idx[:, 0] == 0).all()
    assert set(idx[:, 1].unique().tolist()) == {1, 2}
    assert (idx[:, 2] == -1).all()  # no candidate: -1
    assert set(idx[:, 3].unique().tolist()) == {0, 1, 2, 3}
    # the same generator seed gives the same draws
    a = sample_frontier(visits, rows, generator=torch.Generator().manual_seed(5))
    b = sample_frontier(visits, rows, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="candidates"):
        sample_frontier(visits, torch.ones(2, 3, dtype=torch.bool))
