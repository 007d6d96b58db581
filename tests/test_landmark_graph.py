"""LandmarkGraph (Algorithm 2): counting, edges, filters, failures, additions, checkpoints."""

from __future__ import annotations

import networkx as nx
import pytest
import torch

from torchrl_sfl.landmarks.graph import LandmarkGraph, edge_threshold, edge_weights, filter_edges, symmetrize
from torchrl_sfl.landmarks.sfs import normalize
from torchrl_sfl.agents.config import SFLConfig

T, F = True, False


def _graph(n: int, capacity: int | None = None, **kw) -> LandmarkGraph:
    """A graph with ``n`` landmarks whose SFs are the one-hot vectors e_0..e_{n-1}."""
    C = capacity or n
    g = LandmarkGraph(capacity=C, obs_shape=(C,), sf_dim=C, obs_dtype=torch.float32, **kw)
    if n:
        eye = torch.eye(C)[:n]
        g.add(eye, eye)
    return g


def _record_counts(g: LandmarkGraph, N: list[list[int]]) -> None:
    """Record N[i][j] transitions i -> j through the public API."""
    src, dst = [], []
    for i, row in enumerate(N):
        for j, c in enumerate(row):
            src += [i] * c
            dst += [j] * c
    dst_t = torch.tensor(dst, dtype=torch.long)
    g.record(landmark=dst_t, localized=torch.ones_like(dst_t, dtype=torch.bool), transition_from=torch.tensor(src))


def _edges(g: LandmarkGraph) -> set[tuple[int, int]]:
    return {tuple(e) for e in g.adjacency.nonzero().tolist()}


# ------------------------------------------------------------------------- record
def test_record_counts_visits_and_transitions_exactly():
    g = _graph(3, capacity=5)
    # (landmark, localized, from, mask)
    steps = [
        (0, T, -1, T),  # visit 0, no previous landmark
        (1, T, 0, T),  # visit 1, 0 -> 1
        (1, T, 1, T),  # visit 1, same landmark: no transition
        (2, T, 1, F),  # visit 2, transition masked out (landmark-following step)
        (2, F, 1, T),  # not localised: neither visit nor transition
        (0, T, 2, T),  # visit 0, 2 -> 0
        (1, T, 0, T),  # visit 1, 0 -> 1 again
        (-1, F, 0, T),  # nothing
    ]
    lm, loc, frm, mask = (torch.tensor(c) for c in zip(*steps))
    g.record(landmark=lm, localized=loc, transition_from=frm, transition_mask=mask)
    assert g.visits.tolist() == [2.0, 3.0, 1.0, 0.0, 0.0]
    expected = torch.zeros(5, 5)
    expected[0, 1] = 2
    expected[2, 0] = 1
    assert torch.equal(g.counts, expected)
    # a second call accumulates; [envs, T]-shaped inputs are flattened
    g.record(
        landmark=lm.view(2, 4), localized=loc.view(2, 4), transition_from=frm.view(2, 4),
        transition_mask=mask.view(2, 4),
    )
    assert g.visits.tolist() == [4.0, 6.0, 2.0, 0.0, 0.0]
    assert torch.equal(g.counts, 2 * expected)
    # without transition_from only visits are counted
    g.record(landmark=torch.tensor([2]), localized=torch.tensor([True]))
    assert g.visits[2] == 3.0 and torch.equal(g.counts, 2 * expected)


def test_record_failed_edges():
    g = _graph(3)
    g.record(
        landmark=torch.tensor([0, 0, 0]),
        localized=torch.tensor([F, F, F]),
        failed_edges=torch.tensor([[0, 1], [-1, -1], [0, 1], [2, 0]]),
    )
    expected = torch.zeros(3, 3)
    expected[0, 1] = 2
    expected[2, 0] = 1
    assert torch.equal(g.failures, expected)
    assert g.visits.sum() == 0


# ------------------------------------------------------------------------ edges
COUNTS = [
    [0, 3, 1, 0],
    [2, 0, 5, 0],
    [1, 4, 0, 2],
    [0, 0, 6, 0],
]


def test_rebuild_fixed_threshold_edges_and_tables():
    g = _graph(4, delta_edge=1.0)
    _record_counts(g, COUNTS)
    g.rebuild()
    # N_ij > 1
    assert _edges(g) == {(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}
    g = _graph(4, delta_edge=3)
    _record_counts(g, COUNTS)
    g.rebuild()
    assert _edges(g) == {(1, 2), (2, 1), (3, 2)}  # N_ij > 3
    # planning tables follow the edges: 3 reaches 1 through 2; 1 cannot reach 3 (no 2 -> 3)
    assert g.next_hop[3, 1] == 2 and g.hops[3, 1] == 2
    assert g.next_hop[1, 3] == -1 and g.hops[1, 3] == -1
    # 3 -> 2 -> 1 but 1 -> 0 has only 2 transitions: 0 is out of reach from 3
    assert g.reachable(torch.tensor([3, 0])).tolist() == [[F, T, T, T], [T, F, F, F]]


def test_rebuild_median_threshold_and_symmetric_counts():
    nz = torch.tensor([c for row in COUNTS for c in row if c > 0], dtype=torch.float)
    med = float(nz.median())  # lower median of the 8 non-zero counts: 2
    assert med == 2.0
    assert edge_threshold(torch.tensor(COUNTS, dtype=torch.float), "median") == med
    assert edge_threshold(torch.zeros(3, 3), "median") == 0.0
    g = _graph(4, delta_edge="median")
    _record_counts(g, COUNTS)
    g.rebuild()
    assert _edges(g) == {(0, 1), (1, 2), (2, 1), (3, 2)}  # N_ij > 2
    # symmetrised counts (ViZDoom): N + N^T = [[0,5,2,0],[5,0,9,0],[2,9,0,8],[0,0,8,0]],
    # median of the non-zero entries is 5 -> edges with N + N^T > 5
    g = _graph(4, delta_edge="median", symmetric=True)
    _record_counts(g, COUNTS)
    g.rebuild()
    assert _edges(g) == {(1, 2), (2, 1), (2, 3), (3, 2)}
    # the threshold only looks at valid landmarks: counts of empty slots never count
    with pytest.raises(ValueError, match="median"):
        edge_threshold(torch.zeros(1, 1), "mean")


def test_edge_weights_are_negative_log_transition_probabilities():
    counts = torch.tensor([[0.0, 3.0, 1.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    adj = counts > 0
    w = edge_weights(counts, adj)
    assert w[0, 1].item() == pytest.approx(-torch.log(torch.tensor(0.75)).item())
    assert w[0, 2].item() == pytest.approx(-torch.log(torch.tensor(0.25)).item())
    assert w[1, 0].item() == pytest.approx(0.0)
    assert torch.isinf(w[~adj]).all()
    # counts dropped by a filter do not take probability mass from kept edges
    adj2 = adj.clone()
    adj2[0, 2] = False
    assert edge_weights(counts, adj2)[0, 1].item() == pytest.approx(0.0)
    # large counts stay finite (the paper's exp(-N) would underflow)
    big = torch.tensor([[0.0, 1e6], [1e6, 0.0]])
    assert torch.isfinite(edge_weights(big, big > 0)[big > 0]).all()
    # the failure penalty adds per failure
    fails = torch.zeros(3, 3)
    fails[0, 1] = 2
    wp = edge_weights(counts, adj, failures=fails, failure_penalty=1.5)
    assert wp[0, 1].item() == pytest.approx(w[0, 1].item() + 3.0)
    assert wp[0, 2].item() == pytest.approx(w[0, 2].item())


def test_planner_prefers_frequent_transitions():
    # 0 -> 1 happened 9 times, 0 -> 2 once; 1 -> 3 and 2 -> 3 equal: the path to 3 goes via 1
    g = _graph(4, delta_edge=0)
    _record_counts(g, [[0, 9, 1, 0], [0, 0, 0, 4], [0, 0, 0, 4], [0, 0, 0, 0]])
    g.rebuild()
    assert g.next_hop[0, 3] == 1 and g.hops[0, 3] == 2


# ---------------------------------------------------------------------- filters
DENSE = [
    [0, 5, 3, 8, 1],
    [2, 0, 7, 4, 6],
    [9, 1, 0, 2, 3],
    [4, 6, 5, 0, 7],
    [1, 2, 0, 0, 0],  # only two outgoing edges
]


@pytest.mark.parametrize("k", [1, 2, 3])
def test_top_k_filter_keeps_exactly_the_top_k(k):
    g = _graph(5, delta_edge=0, top_k=k)
    _record_counts(g, DENSE)
    g.rebuild()
    adj = g.adjacency
    for i, row in enumerate(DENSE):
        nz = sorted(((c, j) for j, c in enumerate(row) if c > 0), reverse=True)
        expected = {j for _, j in nz[:k]}
        assert set(adj[i].nonzero().squeeze(1).tolist()) == expected, f"row {i}"
    # top_k >= number of landmarks disables the filter
    g = _graph(5, delta_edge=0, top_k=5)
    _record_counts(g, DENSE)
    g.rebuild()
    assert int(g.adjacency.sum()) == sum(c > 0 for row in DENSE for c in row)


def test_temporal_filter():
    counts = torch.ones(6, 6)
    valid = torch.ones(6, dtype=torch.bool)
    order = torch.tensor([0, 1, 2, 3, 4, 5])
    adj = filter_edges(counts, valid, threshold=0.0, order=order, temporal_window=2)
    expected = {(i, j) for i in range(6) for j in range(6) if i != j and abs(i - j) < 2}
    assert {tuple(e) for e in adj.nonzero().tolist()} == expected
    with pytest.raises(ValueError, match="order"):
        filter_edges(counts, valid, threshold=0.0, temporal_window=2)
    # in the graph: window = max(int(fraction * |L|), temporal_min) = max(int(0.1 * 6), 3) = 3
    g = _graph(6, delta_edge=0, temporal_filter=True, temporal_min=3)
    _record_counts(g, [[0 if i == j else 1 for j in range(6)] for i in range(6)])
    g.rebuild()
    assert _edges(g) == {(i, j) for i in range(6) for j in range(6) if i != j and abs(i - j) < 3}
    # the order is the insertion time: a landmark that replaced slot 0 is the newest
    g.add(torch.eye(6)[:1], torch.eye(6)[:1])  # full graph: replaces a least-visited slot
    replaced = int((g.order == g.order.max()).nonzero())
    assert g.order[replaced] == 6
    _record_counts(g, [[0 if i == j else 1 for j in range(6)] for i in range(6)])
    g.rebuild()
    gaps = {(i, j): abs(int(g.order[i]) - int(g.order[j])) for i in range(6) for j in range(6) if i != j}
    assert _edges(g) == {e for e, gap in gaps.items() if gap < 3}


def test_failed_edge_is_removed_and_forgotten_after_decay():
    # chain 0 <-> 1 <-> 2 plus a weak shortcut 0 <-> 2
    N = [[0, 5, 2, 0], [5, 0, 5, 0], [2, 5, 0, 0], [0, 0, 0, 0]]
    g = _graph(3, capacity=4, delta_edge=0, failure_decay=0.5, max_failures=1.0)
    _record_counts(g, N)
    g.rebuild()
    assert (0, 1) in _edges(g) and g.next_hop[0, 1] == 1
    g.record(landmark=torch.tensor([0]), localized=torch.tensor([F]),
             failed_edges=torch.tensor([[0, 1], [0, 1], [0, 1]]))
    # 3 failures decay by 0.5 per rebuild: 3 -> 1.5 -> 0.75; the edge is gone while >= 1
    present = []
    for _ in range(4):
        g.rebuild()
        present.append((0, 1) in _edges(g))
    assert present == [False, False, True, True]
    assert g.failures[0, 1].item() == pytest.approx(3 * 0.5**4)
    # only the failed direction is affected
    g2 = _graph(3, capacity=4, delta_edge=0)
    _record_counts(g2, N)
    g2.record(landmark=torch.tensor([0]), localized=torch.tensor([F]), failed_edges=torch.tensor([[0, 1]]))
    g2.rebuild()
    assert (0, 1) not in _edges(g2) and (1, 0) in _edges(g2)
    # with the edge removed the planner re-routes 0 -> 1 through the shortcut
    assert g2.next_hop[0, 1] == 2 and g2.hops[0, 1] == 2
    # default decay 0.25 (the authors' code): one failure is forgotten after one rebuild
    g3 = _graph(3, capacity=4, delta_edge=0)
    _record_counts(g3, N)
    g3.record(landmark=torch.tensor([0]), localized=torch.tensor([F]), failed_edges=torch.tensor([[0, 1]] * 4))
    present = []
    for _ in range(3):
        g3.rebuild()
        present.append((0, 1) in _edges(g3))
    assert present == [False, False, True]  # 4 -> 1 -> 0.25


def test_failure_penalty_reroutes_without_removing():
    # 0 -> 1 direct is the cheapest; with 1 failure and a penalty, 0 -> 2 -> 1 wins
    N = [[0, 5, 5], [0, 0, 0], [0, 5, 0]]
    g = _graph(3, delta_edge=0, max_failures=10.0, failure_penalty=5.0)
    _record_counts(g, N)
    g.rebuild()
    assert g.next_hop[0, 1] == 1
    g.record(landmark=torch.tensor([0]), localized=torch.tensor([F]), failed_edges=torch.tensor([[0, 1]]))
    g.rebuild()
    assert (0, 1) in _edges(g)  # kept (1 < max_failures) ...
    assert g.next_hop[0, 1] == 2  # ... but penalised


# ------------------------------------------------------------------- additions
def test_add_fills_free_slots_then_replaces_least_visited_and_clears_it():
    g = _graph(0, capacity=3)
    # fill the three slots: 0, 1, 2
    assert g.add(torch.eye(3), torch.eye(3)).tolist() == [0, 1, 2]
    assert int(g.num_landmarks) == 3 and g.order.tolist() == [0, 1, 2]
    g.record(landmark=torch.tensor([0] * 5 + [1] + [2] * 3), localized=torch.ones(9, dtype=torch.bool))
    _record_counts(g, [[0, 2, 2], [2, 0, 2], [2, 2, 0]])
    g.record(landmark=torch.tensor([0]), localized=torch.tensor([F]), failed_edges=torch.tensor([[1, 2], [0, 2]]))
    g.rebuild()
    assert _edges(g) == {(0, 1), (1, 0), (2, 0), (2, 1)}  # 1 -> 2 and 0 -> 2 failed
    v_before = g.visits.clone()
    assert v_before.argmin() == 1
    new_obs = torch.tensor([[0.5, 0.5, 0.0]])
    new_sf = normalize(torch.tensor([[1.0, 1.0, 0.0]]))
    assert g.add(new_obs, new_sf).tolist() == [1]  # slot 1 was the least visited
    assert torch.equal(g.obs[1], new_obs[0]) and torch.allclose(g.sf[1], new_sf[0])
    assert g.visits.tolist() == [v_before[0].item(), 0.0, v_before[2].item()]
    for name in ("counts", "failures"):
        t = getattr(g, name)
        assert t[1].sum() == 0 and t[:, 1].sum() == 0, name
    assert g.counts[0, 2] > 0 and g.counts[2, 0] > 0  # other counts kept
    assert g.failures[0, 2] > 0  # other failures kept
    assert not g.adjacency[1].any() and not g.adjacency[:, 1].any()
    assert g.next_hop[1].tolist() == [-1, 1, -1] and g.next_hop[:, 1].tolist() == [-1, 1, -1]
    assert g.hops[1].tolist() == [-1, 0, -1]
    assert g.order.tolist() == [0, 3, 2] and int(g.next_order) == 4
    with pytest.raises(ValueError, match="shape"):
        g.add(torch.zeros(1, 4), torch.zeros(1, 3))


def test_add_redundant_replaces_the_most_similar_landmark():
    g = LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=2, obs_dtype=torch.float32, replace="redundant")
    sf = normalize(torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.1, 1.0]]))  # 1 and 2 nearly equal
    g.add(torch.zeros(3, 1), sf)
    g.record(landmark=torch.tensor([1, 2, 2, 0, 0, 0]), localized=torch.ones(6, dtype=torch.bool))
    # least visited would be 1; the most redundant pair is (1, 2): argmax picks slot 1 first
    slot = g.add(torch.ones(1, 1), normalize(torch.tensor([[-1.0, 0.0]])))
    assert slot.tolist() == [1]
    # now 0's SF (1, 0) and 2's SF are far apart; make 0 redundant with the new one
    g2 = LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=2, obs_dtype=torch.float32, replace="redundant")
    g2.add(torch.zeros(3, 1), normalize(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.05]])))
    g2.record(landmark=torch.tensor([1, 1]), localized=torch.ones(2, dtype=torch.bool))
    assert g2.add(torch.ones(1, 1), normalize(torch.tensor([[-1.0, 0.0]]))).tolist() == [0]
    with pytest.raises(ValueError, match="replace"):
        LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=2, replace="oldest")


def _sf_fn(obs: torch.Tensor) -> torch.Tensor:
    return normalize(obs.float())


def test_add_candidates_respects_delta_add_and_n_cand():
    d = 4
    e = torch.eye(d)
    near_e0 = torch.tensor([[0.99, 0.1, 0.0, 0.0]])  # SFS to e0 ~0.995 >= delta_add
    cands = torch.cat([e[0:1], e[1:2], near_e0, e[1:2], e[2:3]])
    # delta_add = 0.9: e0 and near_e0 are covered by landmark e0; the second e1 is covered
    # by the first one once it is added in the same call; e1 and e2 are added.
    for n_cand, expected in ((5, 2), (2, 2), (1, 1)):
        g = LandmarkGraph(capacity=8, obs_shape=(d,), sf_dim=d, obs_dtype=torch.float32, delta_add=0.9, n_cand=n_cand)
        g.add(e[:1], e[:1])
        g.offer_candidates(cands)
        assert g.add_candidates(_sf_fn) == expected
        assert int(g.num_landmarks) == 1 + expected
        sf = g.sf[g.valid]
        sim = sf @ sf.T - 2 * torch.eye(sf.shape[0])
        assert sim.max() < 0.9  # no two landmarks closer than delta_add
        added = {tuple(o.tolist()) for o in g.obs[g.valid][1:]}
        assert added <= {tuple(e[1].tolist()), tuple(e[2].tolist())}
        # the candidate buffer is emptied
        assert g.add_candidates(_sf_fn) == 0
    # an empty graph accepts its first candidate unconditionally
    g = LandmarkGraph(capacity=8, obs_shape=(d,), sf_dim=d, obs_dtype=torch.float32, delta_add=0.9, n_cand=1)
    g.offer_candidates(e[:1])
    assert g.add_candidates(_sf_fn) == 1 and int(g.num_landmarks) == 1
    with pytest.raises(ValueError, match="n_cand"):
        LandmarkGraph(capacity=8, obs_shape=(d,), sf_dim=d, n_cand=0)


def test_novel_candidate_order_is_farthest_point_selection():
    # landmark at angle 0; candidates at 10, 100, 45 and 60 degrees in a plane, offered in
    # that order. "newest" tries 60 (added), 45 (cos 15 deg to 60: covered), 100 (added).
    # "novel" picks the least similar to all landmarks each time: 100 (best cos -0.17),
    # then 45 (best cos 0.71, against 60's 0.77 to the new landmark at 100).
    ang = torch.tensor([10.0, 100.0, 45.0, 60.0]).deg2rad()
    cands = torch.stack([ang.cos(), ang.sin()], dim=1)
    for order, n_cand, expected in (("novel", 2, [100, 45]), ("newest", 2, [60, 100]), ("novel", 1, [100])):
        g = LandmarkGraph(capacity=8, obs_shape=(2,), sf_dim=2, obs_dtype=torch.float32, delta_add=0.9,
                          n_cand=n_cand, candidate_order=order)
        g.add(torch.tensor([[1.0, 0.0]]), torch.tensor([[1.0, 0.0]]))
        g.offer_candidates(cands)
        assert g.add_candidates(_sf_fn) == len(expected)
        got = [round(float(torch.atan2(o[1], o[0]).rad2deg())) for o in g.obs[g.valid][1:]]
        assert got == expected, (order, got)
    # the threshold still applies: candidates all within delta_add of a landmark are not added
    g = LandmarkGraph(capacity=8, obs_shape=(2,), sf_dim=2, obs_dtype=torch.float32, delta_add=0.9,
                      candidate_order="novel")
    g.add(torch.tensor([[1.0, 0.0]]), torch.tensor([[1.0, 0.0]]))
    g.offer_candidates(cands[:1])  # 10 degrees: cos 0.985 >= 0.9
    assert g.add_candidates(_sf_fn) == 0
    with pytest.raises(ValueError, match="candidate_order"):
        LandmarkGraph(capacity=2, obs_shape=(2,), sf_dim=2, candidate_order="oldest")


def test_candidate_buffer_keeps_the_newest_candidates():
    d = 6
    e = torch.eye(d)
    g = LandmarkGraph(
        capacity=8, obs_shape=(d,), sf_dim=d, obs_dtype=torch.float32, delta_add=0.5, n_cand=8, candidate_capacity=3
    )
    g.offer_candidates(e[:2])
    g.offer_candidates(e[2:5])  # 5 offered, room for 3: e2, e3, e4 remain
    assert g.add_candidates(_sf_fn) == 3
    assert {int(o.argmax()) for o in g.obs[g.valid]} == {2, 3, 4}


def test_refresh_sf_recomputes_valid_slots_only():
    g = _graph(2, capacity=4)
    sentinel = g.sf[2:].clone()
    g.refresh_sf(lambda obs: normalize(obs.flip(-1) + 1.0))
    assert torch.allclose(g.sf[:2], normalize(torch.eye(4)[:2].flip(-1) + 1.0))
    assert torch.equal(g.sf[2:], sentinel)
    # in batches smaller than the number of landmarks, same result
    g2 = _graph(3, capacity=4)
    g2.refresh_sf(lambda obs: normalize(obs + 0.5), batch_size=2)
    assert torch.allclose(g2.sf[:3], normalize(torch.eye(4)[:3] + 0.5))


# ---------------------------------------------------------------- read side
def test_localize_and_reachable():
    g = _graph(3, capacity=4)
    q = normalize(torch.tensor([[0.9, 0.1, 0.0, 0.0], [0.0, 0.2, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))
    s, idx = g.localize(q)
    assert idx.tolist() == [0, 2, 0]  # the 3rd query is orthogonal to all: ties go to slot 0
    assert torch.isneginf(s[:, 3]).all()
    # no edges yet: each landmark reaches only itself, an unknown source reaches nothing
    assert g.reachable(torch.tensor([1, -1])).tolist() == [[F, T, F, F], [F, F, F, F]]


# ------------------------------------------------------------ checkpoint / export
def test_state_dict_round_trip():
    g = _graph(3, capacity=5, delta_edge=0)
    _record_counts(g, [[0, 2, 0], [1, 0, 3], [0, 1, 0]])
    g.record(landmark=torch.tensor([0, 1, 1]), localized=torch.ones(3, dtype=torch.bool),
             failed_edges=torch.tensor([[2, 1]]))
    g.offer_candidates(torch.rand(2, 5, generator=torch.Generator().manual_seed(0)))
    g.rebuild()
    sd = g.state_dict()
    h = _graph(0, capacity=5, delta_edge=0)
    h.load_state_dict(sd)
    for k, v in g.state_dict().items():
        assert torch.equal(h.state_dict()[k], v), k
    assert int(h.num_landmarks) == 3
    q = normalize(torch.rand(4, 5, generator=torch.Generator().manual_seed(1)))
    assert torch.equal(h.localize(q)[1], g.localize(q)[1])
    # the restored graph keeps working identically
    for x in (g, h):
        x.add(torch.eye(5)[3:4], torch.eye(5)[3:4])
        x.rebuild()
    assert torch.equal(g.next_hop, h.next_hop) and torch.equal(g.order, h.order)
    assert g.add_candidates(_sf_fn) == h.add_candidates(_sf_fn)
    expected_keys = {"obs", "sf", "valid", "visits", "counts", "failures", "order", "adjacency", "edge_weight",
                     "tables_version"}
    assert expected_keys <= set(sd.keys())
    # a state dict with other buffers is refused (checkpoints carry a format version instead of shims)
    with pytest.raises(RuntimeError, match="successes"):
        h.load_state_dict({**sd, "successes": torch.zeros(5, 5)})


def test_to_networkx():
    g = _graph(3, capacity=5, delta_edge=1)
    _record_counts(g, [[0, 2, 0], [1, 0, 3], [0, 4, 0]])
    g.record(landmark=torch.tensor([0, 1, 1]), localized=torch.ones(3, dtype=torch.bool))
    g.record(landmark=torch.tensor([0]), localized=torch.tensor([F]), failed_edges=torch.tensor([[1, 2]] * 4))
    g.rebuild()  # 1 -> 2 removed by 4 failures; decay leaves 1.0
    nxg = g.to_networkx()
    assert isinstance(nxg, nx.DiGraph)
    assert sorted(nxg.nodes) == [0, 1, 2]
    assert {i: d["order"] for i, d in nxg.nodes(data=True)} == {0: 0, 1: 1, 2: 2}
    # visits: 2 + 1 from the transitions into 1, 0, ... recorded above
    assert {i: d["visits"] for i, d in nxg.nodes(data=True)} == {i: g.visits[i].item() for i in range(3)}
    assert set(nxg.edges) == {(0, 1), (2, 1)}
    assert nxg.edges[2, 1]["count"] == 4.0 and nxg.edges[0, 1]["count"] == 2.0
    assert nxg.edges[0, 1]["failures"] == 0.0
    assert set(nxg.edges[0, 1]) == {"count", "failures"}
    # networkx paths agree with the planner's tables
    assert nx.has_path(nxg, 2, 1) and not nx.has_path(nxg, 1, 2)
    assert g.hops[1, 2] == -1 and g.hops[2, 1] == 1


def test_constructor_validation():
    for kw, match in (
        (dict(capacity=0), "capacity"),
        (dict(delta_add=1.5), "delta_add"),
        (dict(delta_edge=-1.0), "delta_edge"),
        (dict(delta_edge="mean"), "delta_edge"),
        (dict(n_cand=0), "n_cand"),
        (dict(replace="oldest"), "replace"),
        (dict(candidate_order="oldest"), "candidate_order"),
    ):
        args = dict(capacity=3, obs_shape=(1,), sf_dim=2)
        args.update(kw)
        with pytest.raises(ValueError, match=match):
            LandmarkGraph(**args)


def test_planning_tables_with_a_ban_are_the_rebuilt_tables_minus_that_edge():
    g = _graph(4, capacity=4)
    chain = torch.tensor([[0, 5, 0, 0], [5, 0, 5, 0], [0, 5, 0, 5], [0, 0, 5, 0]], dtype=torch.float32)
    g.counts.copy_(chain)
    g.counts[0, 2] = 9.0  # a shortcut 0 -> 2
    g.rebuild()
    nh, hops = g.planning_tables()
    assert torch.equal(nh, g.next_hop) and torch.equal(hops, g.hops) and g.next_hop[0, 3] == 2
    g.counts[0, 1] += 100.0  # counts keep growing after the rebuild: the tables must not move
    nh, _ = g.planning_tables()
    assert torch.equal(nh, g.next_hop)
    banned = torch.zeros(4, 4, dtype=torch.bool)
    banned[0, 2] = True
    nh_b, hops_b = g.planning_tables(banned)
    assert nh_b[0, 3] == 1 and hops_b[0, 3] == 3 and g.next_hop[0, 3] == 2
    # failure counts ban like a mask: any count above 0 removes the edge, 0 leaves it
    counts = torch.zeros(4, 4)
    counts[0, 2] = 0.5
    assert torch.equal(g.planning_tables(counts)[0], nh_b)
    assert torch.equal(g.planning_tables(torch.zeros(4, 4))[0], g.next_hop)
    # with no other way the target is unreachable
    banned[1, 2] = True
    nh_c, hops_c = g.planning_tables(banned)
    assert nh_c[0, 3] == -1 and hops_c[0, 3] == -1 and nh_c[3, 0] == 2


def test_sfs_floor_drops_edges_between_dissimilar_landmarks():
    """``min_sfs`` keeps an edge only when its landmarks' SFS is at least the floor."""
    counts = torch.tensor([[0.0, 5.0, 5.0], [5.0, 0.0, 5.0], [5.0, 5.0, 0.0]])
    valid = torch.ones(3, dtype=torch.bool)
    sim = torch.tensor([[1.0, 0.6, 0.1], [0.6, 1.0, 0.3], [0.1, 0.3, 1.0]])
    adj = filter_edges(counts, valid, threshold=0.0, sfs=sim, min_sfs=0.3)
    assert adj.tolist() == [[False, True, False], [True, False, True], [False, True, False]]
    assert filter_edges(counts, valid, threshold=0.0).sum() == 6  # no floor: every edge
    with pytest.raises(ValueError, match="min_sfs needs"):
        filter_edges(counts, valid, threshold=0.0, min_sfs=0.3)


def test_graph_rebuild_applies_the_sfs_floor():
    """A counted transition between two orthogonal landmarks forms no edge under a floor."""
    sf = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.8, 0.6]])
    for floor, expected in ((None, 2), (0.5, 1)):
        g = LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=2, delta_edge=0, min_edge_sfs=floor)
        g.add(torch.zeros(3, 1, dtype=torch.uint8), sf)
        g.record(landmark=torch.tensor([1, 2]), localized=torch.tensor([True, True]),
                 transition_from=torch.tensor([0, 0]))
        g.rebuild()
        assert int(g.adjacency.sum()) == expected
        assert bool(g.adjacency[0, 2])  # SFS 0.8: kept either way
    with pytest.raises(ValueError, match="min_edge_sfs=2.0"):
        LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=2, min_edge_sfs=2.0)
    with pytest.raises(ValueError, match="edge_min_sfs=1.5"):
        SFLConfig(edge_min_sfs=1.5)


@pytest.mark.parametrize("block", [1, 3, 512])
def test_symmetrize_equals_counts_plus_transpose(block):
    counts = torch.randint(0, 5, (7, 7), generator=torch.Generator().manual_seed(0)).float()
    assert torch.equal(symmetrize(counts, block=block), counts + counts.T)
