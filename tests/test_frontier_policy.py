"""FrontierExplorationPolicy: the per-env mode machine on a scripted tabular chain.

The world is a 10-cell chain (actions left, right, stay); the SF model is a lookup table of
the closed-form successor features of the uniform random policy (one-hot features), so
localisation and the SF navigation policy are exact and the test drives the policy step by
step like an env would, carrying only the state the policy's primer declares.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sfl.landmarks import LandmarkGraph, state_sf
from torchrl_sfl.policies.frontier import (
    EXPLORE,
    GOAL,
    LANDMARK,
    FrontierExplorationPolicy,
    _EnvState,
    _HopUpdate,
    _Location,
    _PlanningTables,
)
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

N_CELLS, LEFT, RIGHT, STAY = 10, 0, 1, 2
LANDMARK_CELLS = (0, 3, 6, 9)  # landmark i sits on cell 3 i


def _chain_sf(gamma: float = 0.9) -> torch.Tensor:
    P = np.zeros((3, N_CELLS, N_CELLS))
    for s in range(N_CELLS):
        for a, step in enumerate((-1, 1, 0)):
            P[a, s, min(max(s + step, 0), N_CELLS - 1)] = 1.0
    M = np.linalg.inv(np.eye(N_CELLS) - gamma * P.mean(axis=0))
    return torch.tensor(np.eye(N_CELLS)[:, None] + gamma * np.einsum("asj,jk->sak", P, M), dtype=torch.float32)


class TableSF(nn.Module):
    """Scripted SF model: observation = cell index, psi(s, .) = table[s]."""

    def __init__(self, table: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("table", table)

    @property
    def num_actions(self) -> int:
        return self.table.shape[1]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.table[obs.reshape(-1).long()]

    def state_sf(self, obs: torch.Tensor) -> torch.Tensor:
        return state_sf(self(obs))


def _setup(*, visits=(1e6, 1e6, 1e6, 1.0), mode="train", table=None, **kw):
    model = TableSF(_chain_sf() if table is None else table)
    d = model.table.shape[-1]
    g = LandmarkGraph(capacity=6, obs_shape=(1,), sf_dim=d, obs_dtype=torch.long, delta_edge=1.0)
    cells = torch.tensor(LANDMARK_CELLS).view(-1, 1)
    g.add(cells, model.state_sf(cells))
    # edges 0 <-> 1 <-> 2 <-> 3 (5 transitions each way)
    src = torch.tensor([0, 1, 1, 2, 2, 3]).repeat(5)
    dst = torch.tensor([1, 0, 2, 1, 3, 2]).repeat(5)
    g.record(landmark=dst, localized=torch.ones_like(dst, dtype=torch.bool), transition_from=src)
    g.rebuild()
    g.visits.copy_(torch.tensor([*visits, 0.0, 0.0]))
    loc = LandmarkGraphTransform(g, model, in_key="cell")
    kw.setdefault("epsilon", 0.0)
    policy = FrontierExplorationPolicy(
        loc, num_actions=3, mode=mode, goal_key="goal_cell", generator=torch.Generator().manual_seed(0), **kw
    )
    return policy, g, model


def _step_cell(cell: int, action: int, walls: frozenset = frozenset()) -> int:
    nxt = min(max(cell + (-1, 1, 0)[action], 0), N_CELLS - 1)
    return cell if (min(cell, nxt), max(cell, nxt)) in walls and nxt != cell else nxt


def _run(policy, start: int, steps: int, *, walls=frozenset(), goal=None, hook=None):
    """Drive one env for ``steps`` steps; returns the list of per-step outputs."""
    keys = list(policy.state_spec().keys())
    cell = start
    td = TensorDict({"cell": torch.tensor([[cell]]), "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
    if goal is not None:
        td["goal_cell"] = torch.tensor([[goal]])
    log = []
    for t in range(steps):
        if hook is not None:
            hook(t, policy)
        out = policy(td)
        row = {k: out[k][0].clone() for k in ("action", "exploring", "failed_edge", "landmark", *keys)}
        row["cell"] = cell
        log.append(row)
        cell = _step_cell(cell, int(out["action"][0]), walls)
        nxt = out.select(*keys).clone()
        nxt["cell"] = torch.tensor([[cell]])
        nxt["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        if goal is not None:
            nxt["goal_cell"] = torch.tensor([[goal]])
        td = nxt
    return log


def test_scripted_world_localises_to_the_nearest_landmark():
    policy, g, model = _setup()
    s, idx = g.localize(model.state_sf(torch.arange(N_CELLS)))
    assert idx.tolist() == [0, 0, 1, 1, 1, 2, 2, 2, 3, 3]
    assert g.next_hop[0, 3] == 1 and g.hops[0, 3] == 3


def test_episode_start_plans_to_frontier_then_explores_after_arriving():
    n_explore = 6

    def hook(t, policy):  # after arriving, make landmark 0 the only likely frontier
        if t == 10:
            policy.graph.visits.copy_(torch.tensor([1.0, 1e6, 1e6, 1e6, 0.0, 0.0]))

    policy, g, _ = _setup(n_land=4, n_front=40, n_explore=n_explore)
    log = _run(policy, 0, 30, hook=hook)
    first = log[0]
    # episode start: landmark mode towards the frontier (landmark 3, the least visited),
    # heading for the next hop (landmark 1), budget min(n_land * hops, n_front) = 12
    assert first["sfl_mode"] == LANDMARK and first["sfl_target"] == 3 and first["sfl_waypoint"] == 1
    assert first["sfl_budget"] == 12 - 1  # one budget step spent on this step
    assert not first["exploring"] and first["action"] == RIGHT
    # the greedy SF policy walks straight right; cell 8 already localises to landmark 3
    assert [r["cell"] for r in log[:9]] == list(range(9))
    assert [int(r["landmark"]) for r in log[:9]] == [0, 0, 1, 1, 1, 2, 2, 2, 3]
    assert [int(r["sfl_waypoint"]) for r in log[:8]] == [1, 1, 2, 2, 2, 3, 3, 3]
    assert not any(bool(r["exploring"]) for r in log[:8])
    # arrived at step 8 -> exactly n_explore random steps flagged exploring, then a new plan
    expl = [bool(r["exploring"]) for r in log]
    assert expl[8 : 8 + n_explore] == [True] * n_explore
    assert not expl[8 + n_explore]
    assert log[8]["sfl_mode"] == EXPLORE and log[8]["sfl_explore_left"] == n_explore - 1
    replan = log[8 + n_explore]
    assert replan["sfl_mode"] == LANDMARK and replan["sfl_target"] == 0
    assert all((r["failed_edge"] == -1).all() for r in log)
    # exploring steps act at random (the greedy action here would always be RIGHT or STAY)
    assert len({int(r["action"]) for r in log[8 : 8 + n_explore]}) > 1


@pytest.mark.parametrize("n_land, n_front, budget", [(4, 40, 12), (4, 5, 5), (1, 40, 3), (20, 40, 40)])
def test_budget_is_min_of_n_land_times_hops_and_n_front(n_land, n_front, budget):
    policy, g, _ = _setup(n_land=n_land, n_front=n_front, n_explore=3)
    log = _run(policy, 0, 1)
    assert g.hops[0, 3] == 3 and log[0]["sfl_target"] == 3
    assert log[0]["sfl_budget"] == budget - 1  # after this step's action


def test_time_out_after_budget_steps():
    # n_front = 5 < 8 steps needed: exactly 5 landmark-mode steps, then exploration
    policy, g, _ = _setup(n_land=4, n_front=5, n_explore=3)
    log = _run(policy, 0, 7)
    assert [bool(r["exploring"]) for r in log] == [False] * 5 + [True] * 2
    assert [r["cell"] for r in log[:6]] == list(range(6))
    assert all((r["failed_edge"] == -1).all() for r in log)  # a time-out is not a failed edge


@pytest.mark.parametrize("n_land", [2, 3, 5])
def test_failure_after_n_land_steps_without_progress(n_land):
    # a wall between cells 1 and 2: the agent heads for landmark 1 (cell 3), gets stuck on
    # cell 1 (still localised at landmark 0), and the hop 0 -> 1 fails
    policy, g, _ = _setup(n_land=n_land, n_front=40, n_explore=4)
    walls = frozenset({(1, 2)})
    log = _run(policy, 0, n_land + 3, walls=walls)
    failed = [i for i, r in enumerate(log) if (r["failed_edge"] >= 0).all()]
    # the waypoint is set at step 0; after n_land steps towards it without reaching it
    # (step n_land observes the result of the n_land-th action) the edge fails
    assert failed == [n_land], [r["failed_edge"].tolist() for r in log]
    assert log[n_land]["failed_edge"].tolist() == [0, 1]
    assert [bool(r["exploring"]) for r in log[: n_land + 1]] == [False] * n_land + [True]
    assert [r["cell"] for r in log[: n_land + 1]] == [0] + [1] * n_land
    # the learner records the failure and the rebuilt graph drops the edge
    g.record(
        landmark=torch.tensor([0]),
        localized=torch.tensor([False]),
        failed_edges=torch.stack([r["failed_edge"] for r in log]),
    )
    g.rebuild()
    assert not g.adjacency[0, 1] and g.adjacency[1, 0]
    assert g.next_hop[0, 3] == -1  # 0 is cut off from the rest until the failure decays


def test_progress_resets_the_hop_counter():
    # no wall: each hop takes at most 3 steps, n_land = 3 never fails over a long path
    policy, g, _ = _setup(n_land=3, n_front=40, n_explore=2)
    log = _run(policy, 0, 10)
    assert all((r["failed_edge"] == -1).all() for r in log)
    assert max(int(r["sfl_hop_steps"]) for r in log) <= 2


def test_eval_goes_to_goal_landmark_then_goal_mode():
    goal = 8  # localises to landmark 3 (cell 9)
    policy, g, model = _setup(mode="eval", n_land=8, n_front=40)
    log = _run(policy, 0, 14, goal=goal)
    assert log[0]["sfl_goal_landmark"] == 3
    assert torch.allclose(log[0]["sfl_goal_sf"], model.state_sf(torch.tensor([goal]))[0])
    assert log[0]["sfl_target"] == 3 and log[0]["sfl_mode"] == LANDMARK
    modes = [int(r["sfl_mode"]) for r in log]
    cells = [r["cell"] for r in log]
    # landmark mode until localised at landmark 3 (cell 8 is already nearest to it) ...
    k = modes.index(GOAL)
    assert all(m == LANDMARK for m in modes[:k]) and all(m == GOAL for m in modes[k:])
    assert cells[k] == 8 and int(log[k]["landmark"]) == 3
    assert cells[:k + 1] == list(range(9))
    # ... then the goal's own SF: the agent stays on the goal cell instead of walking on to 9
    assert all(c == goal for c in cells[k:])
    assert all(int(r["action"]) == STAY for r in log[k:])
    # evaluation does not explore and reports no failures on an unobstructed path
    assert not any(bool(r["exploring"]) for r in log)
    assert all((r["failed_edge"] == -1).all() for r in log)


def test_eval_with_unreachable_goal_landmark_heads_for_the_goal_directly():
    policy, g, model = _setup(mode="eval", goal_link="nearest")
    # cut 2 -> 3: landmark 3 is unreachable from the start's landmark 0
    g.counts[2, 3] = 0
    g.rebuild()
    log = _run(policy, 0, 3, goal=9)
    assert log[0]["sfl_goal_landmark"] == 3 and log[0]["sfl_mode"] == GOAL
    assert [int(r["action"]) for r in log] == [RIGHT] * 3


def test_eval_links_the_goal_to_the_most_similar_reachable_landmark():
    policy, g, model = _setup(mode="eval", goal_link="reachable")
    g.counts[2, 3] = 0  # landmark 3, the goal's nearest, is unreachable from landmark 0
    g.rebuild()
    log = _run(policy, 0, 12, goal=9)
    sfs_goal = g.localize(model.state_sf(torch.tensor([9])))[0][0]
    reach = g.reachable(torch.tensor([0]))[0]
    best_reachable = int(sfs_goal.masked_fill(~reach, float("-inf")).argmax())
    assert best_reachable == 2 and int(sfs_goal.argmax()) == 3
    assert log[0]["sfl_goal_landmark"] == 2 and log[0]["sfl_target"] == 2 and log[0]["sfl_mode"] == LANDMARK
    modes = [int(r["sfl_mode"]) for r in log]
    k = modes.index(GOAL)  # goal mode once landmark 2 is reached, then straight on to the goal
    assert int(log[k]["landmark"]) == 2
    assert [r["cell"] for r in log][-1] == 9


def test_goal_link_is_validated():
    with pytest.raises(ValueError, match="goal_link"):
        _setup(mode="eval", goal_link="closest")


def test_greedy_action_is_argmax_of_normalised_sf_against_waypoint():
    g0 = torch.Generator().manual_seed(3)
    d, A, B = 6, 4, 32
    table = torch.randn(N_CELLS, A, d, generator=g0)
    policy, g, model = _setup(table=table, visits=(1.0, 1.0, 1.0, 1.0), n_land=8)
    policy.num_actions = A
    cells = torch.randint(0, N_CELLS, (B, 1), generator=g0)
    td = TensorDict({"cell": cells, "is_init": torch.ones(B, 1, dtype=torch.bool)}, [B])
    out = policy(td)
    wp = out["sfl_waypoint"]
    lm_mode = out["sfl_mode"] == LANDMARK
    assert lm_mode.sum() > B // 2 and (wp[lm_mode] >= 0).all()
    psi = table[cells.squeeze(1)]
    q = (psi / psi.norm(dim=-1, keepdim=True) * g.sf[wp.clamp_min(0)].unsqueeze(1)).sum(-1)
    assert torch.equal(out["action"][lm_mode], q.argmax(dim=1)[lm_mode])
    assert torch.equal(out["exploring"], ~lm_mode)
    # epsilon = 1: uniform random actions regardless of the SFs
    policy.epsilon = 1.0
    acts = torch.cat([policy(td.clone())["action"] for _ in range(20)])
    counts = torch.bincount(acts, minlength=A).float() / acts.numel()
    assert (counts - 1 / A).abs().max() < 0.06


def test_empty_graph_explores_and_state_spec():
    model = TableSF(_chain_sf())
    g = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=N_CELLS, obs_dtype=torch.long)
    policy = FrontierExplorationPolicy(LandmarkGraphTransform(g, model, in_key="cell"), num_actions=3, n_explore=3)
    log = _run(policy, 4, 7)
    assert all(bool(r["exploring"]) for r in log)
    assert all(int(r["sfl_target"]) == -1 for r in log)
    spec = policy.state_spec()
    for k in ("sfl_mode", "sfl_target", "sfl_waypoint", "sfl_hop_steps", "sfl_budget", "sfl_explore_left",
              "landmark_last"):
        assert k in spec.keys()
    assert "sfl_goal_sf" not in spec.keys()
    ev = FrontierExplorationPolicy(LandmarkGraphTransform(g, model, in_key="cell"), num_actions=3, mode="eval")
    assert "sfl_goal_sf" in ev.state_spec().keys() and "sfl_goal_landmark" in ev.state_spec().keys()


def test_validation_errors():
    model = TableSF(_chain_sf())
    g = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=N_CELLS, obs_dtype=torch.long)
    loc = LandmarkGraphTransform(g, model, in_key="cell")
    for kw, match in (
        (dict(mode="test"), "mode"),
        (dict(n_land=0), "n_land"),
        (dict(n_front=0), "n_front"),
        (dict(n_explore=0), "n_explore"),
        (dict(epsilon=1.5), "epsilon"),
    ):
        with pytest.raises(ValueError, match=match):
            FrontierExplorationPolicy(loc, num_actions=3, **kw)
    policy = FrontierExplorationPolicy(loc, num_actions=3)
    with pytest.raises(ValueError, match="one batch dimension"):
        policy(TensorDict({"cell": torch.zeros(2, 2, 1, dtype=torch.long)}, [2, 2]))


def test_localizer_window_median_and_episode_resets():
    # LandmarkGraphTransform with W=3 (the ViZDoom setting, W=8 there), as a policy module:
    # SFs at angle a give SFS cos(a) to landmark 0 and sin(a) to landmark 1
    g = LandmarkGraph(capacity=3, obs_shape=(1,), sf_dim=2, obs_dtype=torch.float32)
    g.add(torch.zeros(2, 1), torch.eye(2))
    t = LandmarkGraphTransform(g, None, in_key="obs", window=3, delta_local=0.5)
    angles = [0.1, 1.4, 1.3, 1.2, 0.2, 1.5, 0.1]
    inits = [True, False, False, False, True, False, False]
    state, rows, episode = {}, [], []
    for a, init in zip(angles, inits):
        sf = torch.tensor([[[np.cos(a), np.sin(a)]]], dtype=torch.float32)
        td = TensorDict({"sf": sf, "is_init": torch.tensor([[init]]), **state}, [1])
        out = t(td)
        state = {k: out[k] for k in t.state_spec().keys()}
        rows.append({k: out[k][0].clone() for k in ("landmark", "landmark_sfs", "localized", "landmark_from")})
        episode = [] if init else episode
        episode.append(torch.tensor([np.cos(a), np.sin(a)], dtype=torch.float32))
        win = torch.stack(episode[-3:])
        med = win.sort(dim=0).values[(win.shape[0] - 1) // 2]  # lower median per landmark
        assert int(out["landmark"][0]) == int(med.argmax())
        assert out["landmark_sfs"][0].item() == pytest.approx(med.max().item(), abs=1e-6)
        assert bool(out["localized"][0]) == (med.max().item() > 0.5)
    # the lower median lags one step behind a change of landmark and resets per episode
    assert [int(r["landmark"]) for r in rows] == [0, 0, 1, 1, 0, 1, 0]
    # landmark_from: the last localised landmark before this step (-1 at an episode start)
    assert int(rows[0]["landmark_from"]) == -1 and int(rows[4]["landmark_from"]) == -1
    assert int(rows[3]["landmark_from"]) == 1 and int(rows[2]["landmark_from"]) == 0
    # step 5 (angles 0.2, 1.5): lower medians (cos 1.5, sin 0.2) ~ (0.07, 0.20): argmax 1,
    # but below delta_local, so not localised and landmark_from stays at landmark 0
    assert not bool(rows[5]["localized"]) and int(rows[6]["landmark_from"]) == 0


def test_waypoint_advances_only_on_arrival_not_on_localisation_flicker():
    # Scripted cells (actions ignored): start at cell 0 (landmark 0), bound for landmark 3;
    # cell 3 is landmark 1 (reached: the waypoint advances to 2); then the localisation
    # flickers back to landmark 0 (cell 1) and to 1 (cell 3) and back. The waypoint stays 2:
    # re-deriving it from the flickering localisation would swing it between 1 and 2.
    n_land = 5
    policy, g, _ = _setup(n_land=n_land, n_front=40, n_explore=3)
    keys = list(policy.state_spec().keys())
    cells = [0, 3, 1, 3, 1, 3, 1, 3]
    td = TensorDict({"cell": torch.tensor([[cells[0]]]), "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
    log = []
    for c in cells:
        td["cell"] = torch.tensor([[c]])
        out = policy(td)
        log.append({k: out[k][0].clone() for k in ("landmark", "failed_edge", *keys)})
        td = out.select(*keys).clone()
        td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
    assert [int(r["landmark"]) for r in log] == [0, 1, 0, 1, 0, 1, 0, 1]
    assert int(log[0]["sfl_target"]) == 3 and int(log[0]["sfl_waypoint"]) == 1
    wps = [int(r["sfl_waypoint"]) for r in log]
    assert wps[1:n_land + 1] == [2] * n_land  # no swing back to 1
    assert [int(r["sfl_hop_from"]) for r in log[1:n_land + 1]] == [1] * n_land
    # the hop 1 -> 2 began at step 1; n_land steps later it has failed and training explores
    failed = [i for i, r in enumerate(log) if (r["failed_edge"] >= 0).all()]
    assert failed == [n_land + 1] and log[n_land + 1]["failed_edge"].tolist() == [1, 2]
    assert int(log[n_land + 1]["sfl_mode"]) == EXPLORE


@pytest.mark.parametrize("goal_steps", [None, 3])
def test_goal_mode_step_limit_unsticks(goal_steps):
    # a wall between cells 8 and 9 keeps the agent from the goal (cell 9); it reaches the
    # goal landmark's area (cell 8 localises to landmark 3) and heads for the goal's SF
    n_land = 4
    policy, g, _ = _setup(mode="eval", n_land=n_land, goal_steps=goal_steps)
    log = _run(policy, 0, 30, walls=frozenset({(8, 9)}), goal=9)
    modes = [int(r["sfl_mode"]) for r in log]
    k = modes.index(GOAL)
    run = modes[k:].index(EXPLORE)  # steps spent in goal mode before unsticking
    assert run == (goal_steps if goal_steps is not None else 2 * n_land + 1), modes
    assert all(r["cell"] == 8 for r in log[k:k + run])


def test_eval_replans_around_a_hop_that_failed_in_this_episode():
    # a shortcut 0 -> 2 (many transitions) is the planned first hop towards landmark 3; a wall
    # between cells 1 and 2 makes it fail. The episode's copy of the graph drops it and the
    # next plan goes 0 -> 1 -> 2 -> 3; the learner's graph keeps the shortcut, and a new
    # episode starts without the ban.
    policy, g, _ = _setup(mode="eval", n_land=3, goal_link="nearest", replan=True, unstick=False)
    g.counts[0, 2] = 50.0
    g.rebuild()
    assert g.next_hop[0, 3] == 2
    log = _run(policy, 0, 6, walls=frozenset({(1, 2)}), goal=9)
    # without unstick the agent keeps planning: right after the failure it heads for 1
    fail_t = next(t for t, r in enumerate(log) if (r["failed_edge"] >= 0).all())
    assert int(log[fail_t + 1]["sfl_waypoint"]) == 1 and int(log[fail_t + 1]["sfl_hop_from"]) == 0
    failed = [r["failed_edge"].tolist() for r in log if (r["failed_edge"] >= 0).all()]
    assert failed[0] == [0, 2]
    ep = policy._episode
    assert ep["banned"][0, 0, 2] and int(ep["banned"][0].sum()) == 1
    assert ep["next_hop"][0, 0, 3] == 1 and ep["hops"][0, 0, 3] == 3
    assert g.next_hop[0, 3] == 2 and g.adjacency[0, 2]  # the learner's graph is untouched
    # a new episode (is_init) plans with the full graph again
    log2 = _run(policy, 0, 1, goal=9)
    assert not ep["banned"].any() and int(log2[0]["sfl_waypoint"]) == 2
    # replan=False (the default) keeps following the graph's own tables: the shortcut again
    policy2, g2, _ = _setup(mode="eval", n_land=3, goal_link="nearest", unstick=False)
    g2.counts[0, 2] = 50.0
    g2.rebuild()
    log3 = _run(policy2, 0, 6, walls=frozenset({(1, 2)}), goal=9)
    assert policy2._episode is None
    assert int(log3[fail_t + 1]["sfl_waypoint"]) == 2


def test_held_waypoint_is_rederived_when_the_graph_changes():
    # training: heading 0 -> 1 (bound for 3); the learner then cuts 0 -> 1 and adds a
    # shortcut 0 -> 2. The held waypoint 1 is no longer the next hop of the hop's start, so
    # the policy re-derives it from the new tables instead of chasing a removed edge.
    policy, g, _ = _setup(n_land=8, n_front=40)
    keys = list(policy.state_spec().keys())
    td = TensorDict({"cell": torch.tensor([[0]]), "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
    out = policy(td)
    assert int(out["sfl_waypoint"][0]) == 1 and int(out["sfl_target"][0]) == 3
    g.counts[0, 1] = 0.0
    g.counts[0, 2] = 50.0
    g.rebuild()
    assert g.next_hop[0, 3] == 2
    td = out.select(*keys).clone()
    td["cell"] = torch.tensor([[1]])  # still localised at landmark 0
    td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
    out = policy(td)
    assert int(out["sfl_waypoint"][0]) == 2 and not (out["failed_edge"] >= 0).all()


def test_avoid_loops_masks_an_action_already_taken_from_the_same_observation():
    # a wall between cells 8 and 9 and the goal at 9: in goal mode at cell 8 the greedy action
    # is RIGHT, into the wall, so the observation does not change. Without avoid_loops the
    # policy repeats it for ever; with it, each return to cell 8 (same observation, same
    # goal) masks the actions already taken there, so it tries STAY, then LEFT, and once all
    # three are masked none is
    walls = frozenset({(8, 9)})
    plain, _, _ = _setup(mode="eval", n_land=50)
    log = _run(plain, 0, 16, walls=walls, goal=9)
    k = [int(r["sfl_mode"]) for r in log].index(GOAL)
    assert all(r["cell"] == 8 and int(r["action"]) == RIGHT for r in log[k:])

    policy, _, _ = _setup(mode="eval", n_land=50, avoid_loops=16)
    spec = policy.state_spec()
    assert spec["sfl_loop_keys"].shape == (16,) and spec["sfl_loop_actions"].shape == (16,)
    log = _run(policy, 0, 16, walls=walls, goal=9)
    assert [r["cell"] for r in log[:9]] == list(range(9))  # the way there is unchanged
    at8 = [(int(r["action"]), r["cell"]) for r in log if int(r["sfl_mode"]) == GOAL]
    acts = [a for a, c in at8 if c == 8]
    assert acts[:3] == [RIGHT, STAY, LEFT], at8  # each action once, best first
    # LEFT led to cell 7, from where RIGHT returns to 8: all three are masked there, so
    # none is and the greedy RIGHT is taken again
    assert (LEFT, 8) in at8 and any(c == 7 for _, c in at8)
    assert acts[3] == RIGHT
    # a new episode forgets: its first goal-mode action at cell 8 is RIGHT again
    log2 = _run(policy, 8, 2, walls=walls, goal=9)
    assert int(log2[0]["action"]) == RIGHT and int(log2[1]["action"]) == STAY

    with pytest.raises(ValueError, match="avoid_loops"):
        _setup(mode="eval", avoid_loops=-1)


def test_avoid_loops_in_training_reaches_a_frontier_behind_a_no_op():
    # training policy, frontier = landmark 3 (cells 8-9) behind a wall between 7 and 8: at
    # cell 7 (landmark 2) landmark mode keeps pressing RIGHT without avoid_loops; with it,
    # the no-op is masked and the other actions are tried
    walls = frozenset({(7, 8)})
    for k in (0, 8):
        policy, _, _ = _setup(mode="train", n_land=50, n_front=200, avoid_loops=k)
        log = _run(policy, 0, 14, walls=walls)
        at7 = [int(r["action"]) for r in log if r["cell"] == 7 and int(r["sfl_mode"]) == LANDMARK]
        assert len(at7) >= 3, at7
        if k == 0:
            assert at7 == [RIGHT] * len(at7)
        else:
            assert at7[:3] == [RIGHT, STAY, LEFT], at7


# ------------------------------------------------------------------------------ the phases
# Each phase of FrontierExplorationPolicy.forward on hand-made states of the chain world
# (landmarks 0 - 1 - 2 - 3 on cells 0, 3, 6, 9; the path 0 -> 3 is 0, 1, 2, 3).


def _long(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.long)


def _state(batch: int, **fields) -> _EnvState:
    """A state of ``batch`` envs; each field is a scalar (all envs) or a list (per env)."""
    values = dict(mode=LANDMARK, target=3, waypoint=-1, hop_from=-1, hop_steps=0, budget=10, explore_left=0)
    values.update(fields)
    out = {}
    for name, value in values.items():
        if name == "goal_sf":
            out[name] = value
        elif value is not None:
            out[name] = _long(value) if isinstance(value, (list, tuple)) else torch.full((batch,), value)
    return _EnvState(**out)


def _where(landmark, localized=None, previous=None) -> _Location:
    landmark = _long(landmark)
    localized = torch.ones_like(landmark, dtype=torch.bool) if localized is None else torch.tensor(localized)
    return _Location(landmark=landmark, localized=localized,
                     previous=landmark.clone() if previous is None else _long(previous))


def _hop(next_waypoint, *, arrived=None, advanced=None, stuck=None) -> _HopUpdate:
    next_waypoint = _long(next_waypoint)
    no = torch.zeros_like(next_waypoint, dtype=torch.bool)
    flags = {k: no if v is None else torch.tensor(v) for k, v in
             dict(arrived=arrived, advanced=advanced, stuck=stuck).items()}
    return _HopUpdate(next_waypoint=next_waypoint, **flags)


def test_localise_reads_the_transform_outputs():
    policy, _, _ = _setup()
    td = TensorDict({"cell": torch.tensor([[0], [5], [8]]), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    where = policy._localise(td)
    assert where.landmark.tolist() == [0, 2, 3] and where.localized.tolist() == [True] * 3
    assert where.previous.tolist() == [-1, -1, -1]  # an episode start: no landmark before
    assert "sf" in td.keys()  # the SFs the navigation policy reads


def test_advance_waypoint_at_the_waypoint_or_a_landmark_closer_to_the_target():
    policy, g, _ = _setup()
    assert g.hops[1, 3] == 2 and g.hops[2, 3] == 1
    # env: 0 at its waypoint 1; 1 skipped ahead to 2 (closer to 3 than the waypoint 1);
    # 2 flickered back to 0 while heading 1 -> 2; 3 at landmark 1 but not localised;
    # 4 at the target; 5 a fresh plan (no waypoint yet); 6 exploring
    state = _state(7, mode=[LANDMARK] * 6 + [EXPLORE], waypoint=[1, 1, 2, 1, 2, -1, -1],
                   hop_from=[0, 0, 1, 0, 1, -1, -1])
    where = _where([1, 2, 0, 1, 3, 0, 0], localized=[True, True, True, False, True, True, True])
    hop = policy._advance_waypoint(state, where, _PlanningTables(g, None, 7))
    assert hop.advanced.tolist() == [True, True, False, False, True, True, False]
    assert hop.next_waypoint[:4].tolist() == [2, 3, 2, 1] and int(hop.next_waypoint[5]) == 1
    assert state.hop_from.tolist() == [1, 2, 1, 0, 3, 0, -1]
    assert hop.arrived.tolist() == [False] * 4 + [True, False, False]
    assert not hop.stuck.any()
    assert int(hop.next_waypoint[6]) == -1  # explore mode keeps no waypoint


def test_advance_waypoint_rederives_a_stale_waypoint_and_reports_no_path_as_stuck():
    policy, g, _ = _setup()
    g.counts[0, 1] = 0.0  # the learner cut the hop 0 -> 1 and found a shortcut 0 -> 2
    g.counts[0, 2] = 50.0
    g.rebuild()
    state = _state(1, waypoint=[1], hop_from=[0])
    hop = policy._advance_waypoint(state, _where([0]), _PlanningTables(g, None, 1))
    assert hop.advanced.tolist() == [True] and hop.next_waypoint.tolist() == [2]
    g.counts[2, 3] = 0.0  # now the target is out of reach
    g.rebuild()
    state = _state(1)
    hop = policy._advance_waypoint(state, _where([0]), _PlanningTables(g, None, 1))
    assert hop.stuck.tolist() == [True] and hop.next_waypoint.tolist() == [-1]


def test_count_hop_steps_reports_a_failure_after_n_land_steps_without_progress():
    n_land = 3
    policy, _, _ = _setup(n_land=n_land)
    # landmark mode: 0 on its n_land-th step, 1 one step short, 2 advanced, 3 arrived;
    # goal mode: 4 at the same landmark (no progress), 5 at a new one; 6 exploring
    state = _state(7, mode=[LANDMARK] * 4 + [GOAL, GOAL, EXPLORE], hop_from=[0] * 7,
                   hop_steps=[n_land - 1, n_land - 2, n_land - 1, n_land - 1, 4, 4, 2])
    where = _where([0, 0, 0, 3, 2, 3, 1], previous=[0, 0, 0, 2, 2, 2, 1])
    hop = _hop([1] * 7, advanced=[False, False, True, False, False, False, False],
               arrived=[False, False, False, True, False, False, False])
    failed, failed_edge = policy._count_hop_steps(state, where, hop)
    assert failed.tolist() == [True] + [False] * 6
    assert failed_edge.tolist() == [[0, 1]] + [[-1, -1]] * 6
    assert state.hop_steps.tolist() == [n_land, n_land - 1, 0, n_land, 5, 0, 0]
    assert state.budget.tolist() == [9] * 4 + [10] * 3  # landmark mode spends its budget


def test_transition_modes_in_training_end_landmark_mode_in_exploration():
    n_explore = 6
    policy, _, _ = _setup(n_explore=n_explore)
    # 0 arrived, 1 stuck, 2 failed, 3 out of budget, 4 on its way, 5 exploring
    state = _state(6, mode=[LANDMARK] * 5 + [EXPLORE], budget=[3, 3, 3, -1, 3, 3], hop_steps=[2, 2, 0, 2, 2, 0],
                   explore_left=[0, 0, 0, 0, 0, 4])
    hop = _hop([3, -1, 1, 2, 2, -1], arrived=[True] + [False] * 5, stuck=[False, True] + [False] * 4)
    failed = torch.tensor([False, False, True, False, False, False])
    policy._transition_modes(state, hop, failed)
    assert state.mode.tolist() == [EXPLORE] * 4 + [LANDMARK, EXPLORE]
    assert state.explore_left.tolist() == [n_explore] * 4 + [0, 4]
    assert state.waypoint.tolist() == [-1] * 4 + [2, -1]
    assert state.hop_steps.tolist() == [0] * 4 + [2, 0]


@pytest.mark.parametrize("unstick", [True, False])
def test_transition_modes_in_evaluation_go_to_goal_mode_or_unstick(unstick):
    n_land = 3
    policy, _, model = _setup(mode="eval", n_land=n_land, unstick=unstick)
    # 0 arrived, 1 stuck (no path), 2 failed, 3 out of budget (ignored in evaluation),
    # 4 goal mode past 2 n_land steps without progress, 5 goal mode at 2 n_land
    state = _state(6, mode=[LANDMARK] * 4 + [GOAL, GOAL], budget=[3, 3, 3, -1, 3, 3],
                   hop_steps=[1, 1, 0, 1, 2 * n_land + 1, 2 * n_land], goal_steps=[0, 0, 0, 0, 5, 5],
                   goal_sf=torch.zeros(6, N_CELLS), goal_landmark=3)
    hop = _hop([3, -1, 1, 2, -1, -1], arrived=[True] + [False] * 5, stuck=[False, True] + [False] * 4)
    failed = torch.tensor([False, False, True, False, False, False])
    policy._transition_modes(state, hop, failed)
    assert state.goal_steps.tolist() == [0, 0, 0, 0, 6, 6]  # goal-mode steps in a row
    if unstick:
        assert state.mode.tolist() == [GOAL, GOAL, EXPLORE, LANDMARK, EXPLORE, GOAL]
        assert state.explore_left.tolist() == [0, 0, n_land, 0, n_land, 0]
        assert state.hop_steps.tolist() == [1, 1, 0, 1, 0, 2 * n_land]
    else:  # a failed hop is retried, goal mode goes on
        assert state.mode.tolist() == [GOAL, GOAL, LANDMARK, LANDMARK, GOAL, GOAL]
        assert state.explore_left.tolist() == [0] * 6
    assert state.waypoint.tolist()[:2] == [-1, -1] and int(state.waypoint[3]) == 2


def test_transition_modes_goal_steps_limit():
    policy, _, _ = _setup(mode="eval", n_land=3, goal_steps=3)
    state = _state(2, mode=[GOAL, GOAL], goal_steps=[2, 1], goal_sf=torch.zeros(2, N_CELLS), goal_landmark=3)
    policy._transition_modes(state, _hop([-1, -1]), torch.zeros(2, dtype=torch.bool))
    assert state.goal_steps.tolist() == [3, 2] and state.mode.tolist() == [EXPLORE, GOAL]


def test_plan_turns_a_finished_exploration_into_landmark_mode():
    n_land, n_front = 4, 40
    policy, g, _ = _setup(n_land=n_land, n_front=n_front)
    # 0 explored its last step, 1 still exploring, 2 starts an episode
    state = _state(3, mode=[EXPLORE, EXPLORE, LANDMARK], target=[-1, -1, 2], waypoint=[-1, -1, 2],
                   hop_steps=[0, 0, 3], budget=[0, 0, 1], explore_left=[0, 2, 0])
    init = torch.tensor([False, False, True])
    planning = policy._plan(state, _long([0, 0, 0]), init, _PlanningTables(g, None, 3))
    assert planning.tolist() == [True, False, True]
    assert state.mode.tolist() == [LANDMARK, EXPLORE, LANDMARK]
    assert state.target.tolist() == [3, -1, 3]  # the least visited landmark, the frontier
    assert state.budget.tolist() == [n_land * 3, 0, n_land * 3]  # min(n_land * hops, n_front)
    assert state.waypoint.tolist() == [-1, -1, -1] and state.hop_steps.tolist() == [0, 0, 0]


@pytest.mark.parametrize("goal_link, goal_landmark", [("nearest", 3), ("reachable", 2)])
def test_plan_links_the_goal_in_evaluation(goal_link, goal_landmark):
    policy, g, model = _setup(mode="eval", goal_link=goal_link, n_land=2, n_front=40)
    g.counts[2, 3] = 0.0  # the goal's nearest landmark 3 is out of reach from 0
    g.rebuild()
    goal_sf = model.state_sf(torch.tensor([9]))
    state = _state(1, target=[-1], goal_sf=goal_sf, goal_landmark=[-1])
    policy._plan(state, _long([0]), torch.tensor([True]), _PlanningTables(g, None, 1))
    assert state.goal_landmark.tolist() == [goal_landmark] and state.target.tolist() == [goal_landmark]
    hops = int(g.hops[0, goal_landmark])
    assert state.budget.tolist() == [2 * max(hops, 1)]


def test_act_heads_for_the_waypoint_or_the_goal_and_explores_at_random():
    policy, g, model = _setup(mode="eval")
    cells = torch.tensor([[5], [5], [5], [5]])
    td = TensorDict({"cell": cells, "sf": model(cells)}, [4])
    goal_sf = model.state_sf(torch.tensor([9])).expand(4, -1)
    state = _state(4, mode=[GOAL, LANDMARK, LANDMARK, EXPLORE], waypoint=[-1, 0, 3, -1],
                   explore_left=[0, 0, 0, 5], goal_sf=goal_sf, goal_landmark=3, goal_steps=0)
    replica = torch.Generator().manual_seed(0)  # the policy's generator, as _setup seeds it
    action, exploring, memory = policy._act(td, state, torch.zeros(4, dtype=torch.bool))
    random_action = torch.randint(0, 3, (4,), generator=replica)
    assert action[:3].tolist() == [RIGHT, LEFT, RIGHT]  # to the goal (cell 9), landmark 0, landmark 3
    assert int(action[3]) == int(random_action[3])  # explore mode: this step's random action
    assert exploring.tolist() == [False, False, False, True]
    assert state.explore_left.tolist() == [0, 0, 0, 4]
    assert memory == {}  # no avoid_loops


def test_each_step_draws_b_actions_and_b_coins_and_frontier_samples_only_when_planning():
    # evaluation never samples a frontier: the generator advances by randint(B) and rand(B)
    # per step, so a run is reproducible from the generator's seed
    B, steps = 3, 12
    policy, _, _ = _setup(mode="eval", epsilon=0.5, n_land=3)
    policy.generator = torch.Generator().manual_seed(5)
    keys = list(policy.state_spec().keys())
    td = TensorDict({"cell": _long([[0], [4], [8]]), "goal_cell": _long([[9], [0], [5]]),
                     "is_init": torch.ones(B, 1, dtype=torch.bool)}, [B])
    replica = torch.Generator().manual_seed(5)
    for _ in range(steps):
        out = policy(td)
        random_action = torch.randint(0, 3, (B,), generator=replica)
        coin = torch.rand(B, generator=replica) < 0.5
        chosen = coin | out["exploring"]
        assert torch.equal(out["action"][chosen], random_action[chosen])
        td = out.select(*keys).clone()
        td["cell"] = out["cell"]
        td["goal_cell"] = out["goal_cell"]
        td["is_init"] = torch.zeros(B, 1, dtype=torch.bool)
    assert torch.equal(policy.generator.get_state(), replica.get_state())


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_an_unbatched_step_is_a_batch_of_one(mode):
    logs = []
    for unbatched in (False, True):
        policy, _, _ = _setup(mode=mode, epsilon=0.2, n_land=3, avoid_loops=4, replan=(mode == "eval"))
        keys = list(policy.state_spec().keys())
        td = TensorDict({"cell": _long([[0]]), "goal_cell": _long([[9]]),
                         "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
        log = []
        for t in range(40):
            out = policy(td[0]).unsqueeze(0) if unbatched else policy(td)
            log.append(out.select("action", "failed_edge", *keys).clone())
            td = out.select(*keys).clone()
            td["cell"] = _long([[_step_cell(int(out["cell"][0]), int(out["action"][0]), frozenset({(1, 2)}))]])
            td["goal_cell"] = _long([[9]])
            td["is_init"] = torch.tensor([[t % 15 == 14]])
        logs.append(log)
    for a, b in zip(*logs):
        assert (a == b).all()


def test_goal_key_is_a_constructor_argument():
    policy, _, _ = _setup(mode="eval")
    assert policy.goal_key == "goal_cell" and "goal_cell" in policy.in_keys
    model = TableSF(_chain_sf())
    g = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=N_CELLS, obs_dtype=torch.long)
    default = FrontierExplorationPolicy(LandmarkGraphTransform(g, model, in_key="cell"), num_actions=3, mode="eval")
    assert default.goal_key == "goal_pixels" and "goal_pixels" in default.in_keys


def test_advance_waypoint_keeps_it_at_a_landmark_as_far_from_the_target():
    # a side landmark 4 with 0 -> 4 -> 2: as many hops from the target 3 as the waypoint 1.
    # Localised there, the agent has not come closer: the waypoint stays
    policy, g, model = _setup()
    g.add(torch.tensor([[4]]), model.state_sf(torch.tensor([4])))
    src, dst = torch.tensor([0, 4]).repeat(2), torch.tensor([4, 2]).repeat(2)
    g.record(landmark=dst, localized=torch.ones_like(dst, dtype=torch.bool), transition_from=src)
    g.rebuild()
    assert g.next_hop[0, 3] == 1 and g.hops[4, 3] == g.hops[1, 3] == 2
    state = _state(2, waypoint=[1, 1], hop_from=[0, 0])
    hop = policy._advance_waypoint(state, _where([4, 2]), _PlanningTables(g, None, 2))
    assert hop.advanced.tolist() == [False, True] and hop.next_waypoint.tolist() == [1, 3]
