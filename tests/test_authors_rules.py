"""The authors' traversal and graph rules, each an option beside ours (issue: ViZDoom machinery).

The traversal tests reuse the scripted 10-cell chain of ``test_frontier_policy`` (closed-form
SFs of the uniform random policy), where the SFS between a cell and a landmark is exact:
with ``reach_sfs=0.95`` a waypoint is reached only on its own cell.
"""

from __future__ import annotations

import pytest
import torch

from tests.test_frontier_policy import LEFT, RIGHT, _run, _setup
from torchrl_sfl.agents import SFLConfig
from torchrl_sfl.agents.build import graph_rule_kwargs
from torchrl_sfl.landmarks import LandmarkGraph, LandmarkGraphUpkeep
from torchrl_sfl.landmarks.graph import edge_weights, filter_edges
from torchrl_sfl.landmarks.sfs import window_median
from torchrl_sfl.policies.frontier import EXPLORE, GOAL, LANDMARK


def _sfs_policy(**kw):
    kw.setdefault("n_front", 40)
    kw.setdefault("n_explore", 3)
    return _setup(traversal="sfs", reach_sfs=0.95, **kw)


def test_sfs_traversal_follows_the_plan_and_reaches_waypoints_by_sfs():
    policy, g, _ = _sfs_policy(n_land=4)
    log = _run(policy, 0, 11)
    # the plan starts at the most similar landmark (0, already reached on cell 0), then 1, 2, 3
    assert [int(r["sfl_waypoint"]) for r in log[:9]] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert [int(r["sfl_hop_from"]) for r in log[:9]] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert [r["cell"] for r in log[:10]] == list(range(10))
    assert all(int(r["action"]) == RIGHT for r in log[:9])
    # landmark 3 (the frontier) is reached on cell 9 only (SFS 0.915 on cell 8 is below 0.95)
    assert log[9]["sfl_mode"] == EXPLORE and bool(log[9]["exploring"])
    assert all((r["failed_edge"] == -1).all() for r in log)


@pytest.mark.parametrize("n_land", [2, 3])
def test_sfs_traversal_replans_from_the_most_similar_landmark_after_a_failed_hop(n_land):
    # a wall between cells 1 and 2: the hop 0 -> 1 fails after n_land steps on cell 1; the
    # agent then re-plans without random steps: cell 1's most similar landmark is 0 (SFS 0.915),
    # so it walks back to cell 0 and sets off for landmark 1 again
    policy, g, _ = _sfs_policy(n_land=n_land)
    log = _run(policy, 0, n_land + 4, walls=frozenset({(1, 2)}))
    failed = [i for i, r in enumerate(log) if (r["failed_edge"] >= 0).all()]
    assert failed[0] == n_land and all(b - a == n_land + 1 for a, b in zip(failed, failed[1:]))
    assert log[n_land]["failed_edge"].tolist() == [0, 1]
    assert not any(bool(r["exploring"]) for r in log)  # no exploration: a re-plan
    assert all(int(r["sfl_mode"]) == LANDMARK for r in log)
    # the re-plan heads at once for the most similar landmark, with no hop into it
    assert int(log[n_land]["sfl_waypoint"]) == 0 and int(log[n_land]["action"]) == LEFT
    assert int(log[n_land]["sfl_hop_from"]) == -1
    assert log[n_land + 1]["cell"] == 0 and int(log[n_land + 1]["sfl_waypoint"]) == 1


def test_sfs_traversal_in_evaluation_replans_after_n_land_goal_mode_steps():
    n_land = 3
    policy, g, _ = _sfs_policy(n_land=n_land, mode="eval", unstick=True)
    log = _run(policy, 9, n_land + 3, goal=8)  # the goal's most similar landmark is 3 (cell 9)
    assert int(log[0]["sfl_goal_landmark"]) == 3
    assert int(log[0]["sfl_mode"]) == GOAL  # the plan's start is the target: arrived at once
    assert [int(r["sfl_mode"]) for r in log[1:n_land]] == [GOAL] * (n_land - 1)
    assert int(log[n_land]["sfl_mode"]) == LANDMARK and int(log[n_land]["sfl_target"]) == 3
    assert int(log[n_land]["sfl_waypoint"]) == 3  # the re-plan starts at cell 9's landmark
    assert int(log[n_land + 1]["sfl_mode"]) == GOAL  # reached at once: back to the goal
    assert not any(bool(r["exploring"]) for r in log)  # unstick's random steps are not used


def test_sfs_traversal_is_validated():
    with pytest.raises(ValueError, match="traversal"):
        _setup(traversal="nearest")
    with pytest.raises(ValueError, match="reach_sfs"):
        _setup(traversal="sfs", reach_sfs=1.5)


def test_inclusive_threshold_keeps_edges_at_the_median():
    counts = torch.tensor([[0.0, 2.0, 1.0], [2.0, 0.0, 3.0], [1.0, 3.0, 0.0]])
    valid = torch.ones(3, dtype=torch.bool)
    strict = filter_edges(counts, valid, threshold=2.0)
    inclusive = filter_edges(counts, valid, threshold=2.0, inclusive=True)
    assert strict.sum() == 2 and inclusive.sum() == 4  # the two counts of 2 are kept
    assert not filter_edges(torch.zeros(2, 2), torch.ones(2, dtype=torch.bool), threshold=0.0, inclusive=True).any()


def _ring_graph(**kw) -> LandmarkGraph:
    """4 landmarks on a ring 0-1-2-3-0, 5 transitions each way on every edge."""
    g = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=4, obs_dtype=torch.long, delta_edge=1.0, **kw)
    g.add(torch.arange(4).view(-1, 1), torch.eye(4))
    src = torch.tensor([0, 1, 1, 2, 2, 3, 3, 0]).repeat(5)
    dst = torch.tensor([1, 0, 2, 1, 3, 2, 0, 3]).repeat(5)
    g.record(landmark=dst, localized=torch.ones_like(dst, dtype=torch.bool), transition_from=src)
    return g


def test_penalty_rule_keeps_a_failed_edge_but_plans_around_it_and_fades_it_by_subtraction():
    g = _ring_graph(**graph_rule_kwargs("authors"))
    g.rebuild()
    assert int(g.next_hop[0, 1]) == 1
    g.record(landmark=torch.tensor([0]), localized=torch.tensor([False]),
             failed_edges=torch.tensor([[0, 1], [0, 1]]))  # two failures: above max_failures=1
    g.rebuild()
    assert g.adjacency[0, 1]  # still an edge ...
    assert g.next_hop[0, 1].item() == 3 and g.hops[0, 1].item() == 3  # ... but the detour is cheaper
    assert g.failures[0, 1].item() == pytest.approx(1.75)  # 2 - 0.25
    g.rebuild()  # 1.75 > 1: still penalised, then 1.5
    assert g.next_hop[0, 1].item() == 3 and g.failures[0, 1].item() == pytest.approx(1.5)
    for _ in range(2):
        g.rebuild()
    assert g.failures[0, 1].item() == pytest.approx(1.0)
    g.rebuild()  # 1.0 is not above 1: the direct edge is back
    assert g.next_hop[0, 1].item() == 1


def test_remove_rule_drops_a_failed_edge_and_fades_it_by_a_factor():
    g = _ring_graph()
    g.rebuild()
    g.record(landmark=torch.tensor([0]), localized=torch.tensor([False]), failed_edges=torch.tensor([[0, 1]]))
    g.rebuild()
    assert not g.adjacency[0, 1] and g.failures[0, 1].item() == pytest.approx(0.25)
    g.rebuild()
    assert g.adjacency[0, 1]


def test_inverse_weights_prefer_the_more_travelled_path():
    counts = torch.tensor([[0.0, 10.0, 1.0], [10.0, 0.0, 10.0], [1.0, 10.0, 0.0]])
    adj = counts > 0
    w = edge_weights(counts, adj, rule="inverse")
    assert w[0, 1].item() == pytest.approx(0.1) and w[0, 2].item() == pytest.approx(1.0)
    g = LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=3, obs_dtype=torch.long, delta_edge=0.0,
                      weight_rule="inverse")
    g.add(torch.arange(3).view(-1, 1), torch.eye(3))
    g.counts.copy_(counts)
    g.rebuild()
    assert g.next_hop[0, 2].item() == 1  # 0.1 + 0.1 < 1.0
    with pytest.raises(ValueError, match="weight_rule"):
        LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=3, weight_rule="exp")


def test_slot_temporal_order_compares_storage_indices_not_insertion_times():
    kw = dict(capacity=12, obs_shape=(1,), sf_dim=12, obs_dtype=torch.long, delta_edge=0.0, temporal_filter=True,
              temporal_min=2, replace="least_visited")
    for order, expect in (("insertion", False), ("slot", True)):
        g = LandmarkGraph(temporal_order=order, **kw)
        g.add(torch.arange(12).view(-1, 1), torch.eye(12))
        g.visits.fill_(1.0)
        g.visits[1] = 0.0
        g.add(torch.tensor([[20]]), torch.eye(12)[1:2])  # replaces slot 1: inserted last
        g.counts[0, 1] = g.counts[1, 0] = 3.0
        g.rebuild()
        # slot 1 is next to slot 0 by index, but 12 insertions after it
        assert bool(g.adjacency[0, 1]) is expect, order


def test_rebuild_once_skips_the_second_rebuild_of_a_period():
    batch_keys = dict(landmark=torch.full((1, 4), -1), localized=torch.zeros(1, 4, dtype=torch.bool),
                      landmark_from=torch.full((1, 4), -1), failed_edge=torch.full((1, 4, 2), -1),
                      exploring=torch.ones(1, 4, dtype=torch.bool), landmark_sfs=torch.full((1, 4), -1.0))
    from tensordict import TensorDict

    rebuilds = {}
    for once in (False, True):
        g = LandmarkGraph(capacity=8, obs_shape=(1,), sf_dim=2, obs_dtype=torch.float32)
        upkeep = LandmarkGraphUpkeep(g, n_add=8, n_update=8, n_form_edges=8, rebuild_once=once)
        counts, frames = [], 0
        for t in range(4):
            frames += 4
            obs = torch.full((1, 4, 1), float(t))
            batch = TensorDict({"pixels": obs, **batch_keys}, [1, 4])
            sf = lambda o: torch.nn.functional.normalize(torch.cat([o, torch.ones_like(o)], 1), dim=1)  # noqa: E731
            counts.append(upkeep.step(batch, frames=frames, state_sf_fn=sf)["rebuilds"])
        rebuilds[once] = counts
    assert rebuilds[False] == [1, 2, 0, 2]  # landmark 0, then an addition and a formation each period
    assert rebuilds[True] == [1, 1, 0, 1]


def test_authors_window_median_is_the_true_median_and_the_last_value_while_filling():
    h = torch.tensor([[[0.2], [0.4], [0.6], [0.8]], [[0.2], [0.4], [0.6], [0.8]]])
    count = torch.tensor([4, 3])
    assert window_median(h, count, rule="authors").squeeze(1).tolist() == pytest.approx([0.5, 0.8])
    assert window_median(h, count, rule="lower").squeeze(1).tolist() == pytest.approx([0.4, 0.6])
    with pytest.raises(ValueError, match="rule"):
        window_median(h, count, rule="upper")


def test_config_rules_and_edge_filter_are_validated_and_built():
    from torchrl_sfl.agents.build import build_sfl_modules, edge_filter_kwargs
    from torchrl_sfl.modules import MiniGridEncoder

    assert SFLConfig(rules="authors", edge_filter="temporal-slot").rules == "authors"
    with pytest.raises(ValueError, match="rules"):
        SFLConfig(rules="paper")
    for bad in ("order", 0, True):
        with pytest.raises(ValueError, match="edge_filter"):
            SFLConfig(edge_filter=bad)
    with pytest.raises(ValueError, match="rules"):
        graph_rule_kwargs("paper")
    assert edge_filter_kwargs(None) == {}
    assert edge_filter_kwargs("temporal") == {"temporal_filter": True, "temporal_order": "insertion"}
    assert SFLConfig.preset("vizdoom-random").edge_filter == 5
    assert SFLConfig.preset("vizdoom-fixed").edge_filter == "temporal"
    assert SFLConfig.preset("vizdoom-cpu-fixed").edge_filter is None

    def build(**kw):
        cfg = SFLConfig.preset("minigrid-fourroom", **kw)
        return build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)

    _, g, train, ev = build(rules="authors", edge_filter="temporal-slot", delta_local=0.8)
    assert (g.failure_rule, g.weight_rule, g.inclusive_threshold) == ("penalty", "inverse", True)
    assert g.temporal_filter and g.temporal_order == "slot" and g.top_k is None
    assert train.traversal == ev.traversal == "sfs" and train.reach_sfs == pytest.approx(0.8)
    assert train.localizer.median_rule == "authors"
    _, g, train, _ = build(edge_filter=3)
    assert (g.failure_rule, g.top_k, g.temporal_filter) == ("remove", 3, False)
    assert train.traversal == "localized" and train.localizer.median_rule == "lower"
