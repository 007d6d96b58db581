"""Planner: all-pairs next-hop tables vs. hand-made graphs, networkx and the previous loop
implementation; tree depths; frontier sampling."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from torchrl_sfl.landmarks import planning
from torchrl_sfl.landmarks.planning import (
    ShortestPaths,
    extract_path,
    next_hop_tables,
    sample_frontier,
    shortest_path_tables,
    tree_depths,
)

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


# ------------------------------------------------- tables vs. reference implementations
def _previous_hop_loop(next_hop: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The hop counts of the first implementation: one full ``(L, L)`` pass per hop."""
    L = next_hop.shape[0]
    reach = np.isfinite(dist)
    hops = np.where(reach, 0, -1).astype(np.int64)
    cur = np.where(reach, np.broadcast_to(np.arange(L)[:, None], (L, L)), -1)
    tgt = np.broadcast_to(np.arange(L)[None, :], (L, L))
    active = reach & (cur != tgt)
    for _ in range(L):
        if not active.any():
            break
        cur = np.where(active, next_hop[np.where(active, cur, 0), tgt], cur)
        hops = hops + active
        active = active & (cur != tgt)
    return hops


def _previous_tables(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The implementation before the pointer jumping, kept as the reference: dense csr
    conversion, Dijkstra from every target, then one full (L, L) pass per hop."""
    w = weights.detach().cpu().double().numpy()
    finite = np.isfinite(w)
    L = w.shape[0]
    w = np.where(finite, np.maximum(w, 1e-12), 0.0)
    np.fill_diagonal(w, 0.0)
    dist_t, pred_t = dijkstra(csr_matrix(w.T), directed=True, return_predecessors=True)
    dist = dist_t.T
    next_hop = pred_t.T.astype(np.int64)
    next_hop[next_hop < 0] = -1
    np.fill_diagonal(next_hop, np.arange(L))
    hops = _previous_hop_loop(next_hop, dist)
    return torch.from_numpy(next_hop), torch.from_numpy(hops), torch.from_numpy(dist).float()


def _random_weights(n: int, *, seed: int, directed: bool, zero_fraction: float = 0.0) -> torch.Tensor:
    """Sparse random weights (distinct floats, so no ties) on three parts: an edge may lead
    from a part only to itself or, when directed, to a later part, so some pairs are
    unreachable (undirected: the parts are separate components)."""
    g = torch.Generator().manual_seed(seed)
    present = torch.rand(n, n, generator=g) < min(1.0, 3.0 / max(n, 1))
    part = torch.arange(n) % 3
    present &= (part.unsqueeze(1) <= part.unsqueeze(0)) if directed else (part.unsqueeze(1) == part.unsqueeze(0))
    vals = 0.01 + torch.rand(n, n, generator=g, dtype=torch.float64)
    vals = torch.where(torch.rand(n, n, generator=g) < zero_fraction, torch.zeros_like(vals), vals)
    if not directed:
        upper = torch.ones(n, n, dtype=torch.bool).triu(1)
        present = torch.where(upper, present, present.T)
        vals = torch.where(upper, vals, vals.T)
    return torch.where(present, vals, torch.full_like(vals, INF)).float()


SIZES = [1, 2, 50, 300]


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("directed", [True, False])
@pytest.mark.parametrize("zero_fraction", [0.0, 0.2])
@pytest.mark.parametrize("blocks", ["default", "small"])
def test_tables_equal_the_previous_loop_implementation(n, directed, zero_fraction, blocks, monkeypatch):
    if blocks == "small":  # several target blocks and several pointer-jumping blocks per target block
        monkeypatch.setattr(planning, "_TARGET_BLOCK", 7)
        monkeypatch.setattr(planning, "_CACHE_PAIRS", 3 * n)
    w = _random_weights(n, seed=n + 10 * directed, directed=directed, zero_fraction=zero_fraction)
    got = shortest_path_tables(w)
    want = _previous_tables(w)
    for name, a, b in zip(("next_hop", "hops", "dist"), got, want):
        assert a.dtype == b.dtype and a.shape == b.shape == (n, n), name
        assert torch.equal(a, b), name
    assert (got[1] >= 0).sum() < n * n or n == 1  # some pairs are unreachable
    nh, hops = next_hop_tables(w)
    assert torch.equal(nh, got[0]) and torch.equal(hops, got[1])


def test_tables_equal_the_previous_implementation_with_ties():
    # integer weights with zeros: many equal-length paths; the same Dijkstra tie-breaking
    g = torch.Generator().manual_seed(3)
    n = 60
    present = torch.rand(n, n, generator=g) < 0.08
    vals = torch.randint(0, 4, (n, n), generator=g).float()
    w = torch.where(present, vals, torch.full_like(vals, INF))
    w[5, 5] = 0.5  # a self-loop is not an edge
    w[1, 2] = float("nan")
    for a, b in zip(shortest_path_tables(w), _previous_tables(w)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("directed", [True, False])
def test_tables_agree_with_networkx_paths_without_ties(n, directed):
    w = _random_weights(n, seed=100 + n, directed=directed)
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    for i, j in torch.isfinite(w).nonzero().tolist():
        if i != j:
            G.add_edge(i, j, weight=float(w[i, j]))
    nh, hops, dist = shortest_path_tables(w)
    want_nh, want_hops = np.full((n, n), -1), np.full((n, n), -1)
    want_dist = np.full((n, n), INF)
    for s, (lengths, paths) in nx.all_pairs_dijkstra(G):
        for t, path in paths.items():
            want_nh[s, t] = path[1] if len(path) > 1 else s
            want_hops[s, t] = len(path) - 1
            want_dist[s, t] = lengths[t]
    assert np.array_equal(nh.numpy(), want_nh)
    assert np.array_equal(hops.numpy(), want_hops)
    assert np.allclose(dist.numpy(), want_dist, rtol=1e-6, atol=0.0)  # inf where unreachable, on both sides
    # following the table walks networkx's path
    for s, t in [(0, n - 1), (n - 1, 0), (n // 2, n // 3)]:
        if want_hops[s, t] >= 0:
            assert extract_path(nh, s, t) == nx.dijkstra_path(G, s, t)


def _walk_depths(pred: np.ndarray, roots: np.ndarray) -> np.ndarray:
    depth = np.full(pred.shape, -1)
    for i, root in enumerate(roots):
        for v in range(pred.shape[1]):
            d, u = 0, v
            while u != root and pred[i, u] >= 0:
                u, d = pred[i, u], d + 1
            if u == root:
                depth[i, v] = d
    return depth


@pytest.mark.parametrize("cache_pairs", [None, 1, 40])
def test_tree_depths_match_walking_up_each_tree(cache_pairs, monkeypatch):
    if cache_pairs is not None:
        monkeypatch.setattr(planning, "_CACHE_PAIRS", cache_pairs)
    rng = np.random.default_rng(0)
    n, rows = 40, 9
    pred = np.full((rows, n), -9999, dtype=np.int32)
    roots = rng.choice(n, size=rows)
    for i, root in enumerate(roots):
        # a random tree over a random subset, grown from the root: chains and branches
        members = [int(root)]
        for v in rng.permutation([u for u in range(n) if u != root])[: rng.integers(0, n)]:
            parent = members[-1] if rng.random() < 0.7 else members[rng.integers(len(members))]
            pred[i, v] = parent
            members.append(int(v))
    got = tree_depths(pred, roots)
    assert got.dtype == np.int32
    assert np.array_equal(got, _walk_depths(pred, roots))
    assert got.max() > 10  # long chains: several pointer-jumping rounds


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


# ---------------------------------------------------------------- on-demand tables
def _landmark_weights(L: int, density: float, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Random sparse non-negative weights (some zero, some ties) and a validity mask whose
    invalid slots have no edges, as in a landmark graph."""
    w = torch.randint(0, 4, (L, L), generator=gen).float() * 0.5
    w[torch.rand(L, L, generator=gen) > density] = float("inf")
    valid = torch.rand(L, generator=gen) > 0.2
    w[~valid], w[:, ~valid] = float("inf"), float("inf")
    return w, valid


@pytest.mark.parametrize("L", [1, 2, 9, 40, 150])
def test_shortest_paths_on_demand_equal_the_all_pairs_tables(L, monkeypatch):
    monkeypatch.setattr(planning, "_TARGET_BLOCK", 5)  # several Dijkstra blocks, store growth
    gen = torch.Generator().manual_seed(L)
    for density in (0.02, 0.1, 0.5):
        w, valid = _landmark_weights(L, density, gen)
        nh, hops = next_hop_tables(w)
        nh[~valid], hops[~valid] = -1, -1
        paths = ShortestPaths(w, valid)
        for _ in range(4):  # queries in several rounds, repeated and new targets
            s, t = torch.randint(0, L, (2, 13), generator=gen)
            assert torch.equal(paths.next_hop(s, t), nh[s, t])
            assert torch.equal(paths.hops(s, t), hops[s, t])
            src = torch.cat([s[:6], torch.tensor([-1])])
            reach = paths.reachable(src)
            assert torch.equal(reach[:6], (hops[s[:6]] >= 0) & valid)
            assert not reach[6].any()
        assert paths.num_columns <= L
        full_nh, full_hops = paths.tables()
        assert torch.equal(full_nh, nh) and torch.equal(full_hops, hops)


def test_shortest_paths_computes_only_the_columns_asked_for():
    inf = float("inf")
    w = torch.full((6, 6), inf)
    for i in range(5):  # a chain 0 -> 1 -> ... -> 5
        w[i, i + 1] = 1.0
    paths = ShortestPaths(w)
    assert paths.num_columns == 0
    assert paths.next_hop(torch.tensor([[0, 1], [2, 5]]), torch.tensor([[5, 5], [5, 5]])).tolist() == [[1, 2], [3, 5]]
    assert paths.num_columns == 1
    assert paths.hops(torch.tensor([0, 5]), torch.tensor([3, 0])).tolist() == [3, -1]
    assert paths.num_columns == 3
    assert paths.reachable(torch.tensor([3])).tolist() == [[False, False, False, True, True, True]]
    assert paths.num_rows == 1


def test_graph_paths_follow_rebuilds_adds_and_synced_buffers():
    from torchrl_sfl.landmarks.graph import LandmarkGraph

    def chain_graph():
        g = LandmarkGraph(capacity=5, obs_shape=(1,), sf_dim=5, delta_edge=0)
        g.add(torch.zeros(4, 1, dtype=torch.uint8), torch.eye(5)[:4])
        for a, b in [(0, 1), (1, 2), (2, 3)]:
            g.record(landmark=torch.tensor([b]), localized=torch.tensor([True]), transition_from=torch.tensor([a]))
        return g

    g = chain_graph()
    assert g.next_hop_at(torch.tensor([0]), torch.tensor([3])).tolist() == [-1]  # no edges before a rebuild
    g.rebuild()
    assert g.next_hop_at(torch.tensor([0]), torch.tensor([3])).tolist() == [1]
    assert g.hops_at(torch.tensor([0]), torch.tensor([3])).tolist() == [3]
    assert g.reachable(torch.tensor([1]))[0].tolist() == [False, True, True, True, False]
    version = int(g.tables_version)
    g.add(torch.zeros(1, 1, dtype=torch.uint8), torch.eye(5)[4:])  # a free slot: nothing cut
    assert int(g.tables_version) == version + 1
    assert g.hops_at(torch.tensor([0, 4]), torch.tensor([3, 4])).tolist() == [3, 0]
    # an actor's copy of the graph gets the learner's buffers (as update_policy_weights_ does)
    actor = LandmarkGraph(capacity=5, obs_shape=(1,), sf_dim=5, delta_edge=0)
    assert actor.reachable(torch.tensor([0])).sum() == 0
    for name, buf in g.named_buffers():
        actor.get_buffer(name).copy_(buf)
    assert actor.next_hop_at(torch.tensor([0]), torch.tensor([3])).tolist() == [1]
    assert torch.equal(actor.next_hop, g.next_hop) and torch.equal(actor.hops, g.hops)


def test_graph_loads_checkpoints_that_stored_full_tables():
    from torchrl_sfl.landmarks.graph import LandmarkGraph

    g = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=4, delta_edge=0, symmetric=True)
    g.add(torch.zeros(3, 1, dtype=torch.uint8), torch.eye(4)[:3])
    g.record(landmark=torch.tensor([1, 2]), localized=torch.tensor([True, True]), transition_from=torch.tensor([0, 1]))
    g.rebuild()
    old = {k: v for k, v in g.state_dict().items() if k not in ("edge_weight", "tables_version")}
    old["next_hop"], old["hops"] = g.next_hop.clone(), g.hops.clone()  # the former format
    h = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=4, delta_edge=0, symmetric=True)
    h.load_state_dict(old)
    assert torch.equal(h.edge_weight, g.edge_weight)
    assert torch.equal(h.next_hop, g.next_hop) and torch.equal(h.hops, g.hops)
