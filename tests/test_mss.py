"""Tests of the MSS baseline: FPS, planner, UVFA, policy, presets and a tiny training run."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from torchrl_sfl.agents.mss import MSS_PRESETS, MSSConfig, MSSTrainer, evaluate_mss
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.landmarks.fps import farthest_point_sampling
from torchrl_sfl.modules.uvfa import UVFANetwork
from torchrl_sfl.policies.mss import MSSPlanner, MSSPolicy, mss_edge_weights

INF = float("inf")


# ----------------------------------------------------------------------------- FPS
def test_fps_picks_known_farthest_points():
    # corners of a square plus points near the centre: from the centre, FPS takes the
    # four corners (farthest first, ties to the lowest index), then the nearest-centre points
    pts = torch.tensor(
        [[0.0, 0.0], [0.1, 0.0], [-5.0, -5.0], [5.0, 5.0], [5.0, -5.0], [-5.0, 5.0], [0.0, 0.2]]
    )
    idx = farthest_point_sampling(pts, 5, start_index=0)
    assert idx[0] == 0
    assert set(idx[1:5].tolist()) == {2, 3, 4, 5}
    # after (0, then corner 2), the farthest from {0, 2} is the opposite corner 3
    assert idx[:3].tolist() == [0, 2, 3]
    # on a line the order is fully determined
    line = torch.tensor([[0.0], [1.0], [10.0], [5.0], [7.0]])
    assert farthest_point_sampling(line, 4).tolist() == [0, 2, 3, 4]


def test_fps_with_distance_matrix_and_bounds():
    d = torch.tensor([[0.0, 1.0, 4.0], [1.0, 0.0, 2.0], [4.0, 2.0, 0.0]])
    assert farthest_point_sampling(None, 2, distances=d, start_index=1).tolist() == [1, 2]
    assert farthest_point_sampling(None, 10, distances=d).tolist() == [0, 2, 1]  # capped at N
    with pytest.raises(ValueError, match="num_samples"):
        farthest_point_sampling(torch.zeros(3, 2), 0)
    with pytest.raises(ValueError, match="start_index"):
        farthest_point_sampling(torch.zeros(3, 2), 2, start_index=3)


# ------------------------------------------------------------------------ planner
def _chain_distances():
    # 5 landmarks on a corridor 0-1-2-3-4, 2 steps apart, plus a tempting long shortcut 0->4
    # whose distance (6) is beyond the clip threshold (clip -3 keeps distances <= 3)
    d = torch.full((5, 5), 50.0)
    for i in range(5):
        d[i, i] = 0.0
    for i in range(4):
        d[i, i + 1] = d[i + 1, i] = 2.0
    d[0, 4] = 6.0
    d[1, 3] = 2.5  # a valid shortcut: 0 -> 1 -> 3 -> 4 beats 0 -> 1 -> 2 -> 3 -> 4
    return d


def test_edge_weights_clip():
    w = mss_edge_weights(_chain_distances(), clip=-3)
    assert w[0, 1] == 2.0 and w[1, 3] == 2.5
    assert torch.isinf(w[0, 4]) and torch.isinf(w[0, 0]) and torch.isinf(w[3, 1])
    with pytest.raises(ValueError, match="clip"):
        mss_edge_weights(_chain_distances(), clip=3)


def test_planner_finds_known_path():
    p = MSSPlanner(8, (1,), clip=-3)
    p.set_graph(torch.arange(5.0).unsqueeze(-1), _chain_distances())
    assert p.n == 5
    assert p.plan_path(0, 4) == [0, 1, 3, 4]
    assert p.plan_path(4, 0) == [4, 3, 2, 1, 0]  # 3 -> 1 has no clipped edge backwards
    assert p.plan_path(2, 2) == [2]
    assert torch.isclose(p.path_dist[0, 4], torch.tensor(6.5))


def test_planner_waypoint_choice():
    p = MSSPlanner(8, (1,), clip=-3)
    p.set_graph(torch.arange(5.0).unsqueeze(-1), _chain_distances())
    big = 50.0
    # state next to landmark 0 (1 step), goal next to landmark 4; goal far from the state
    d_sl = torch.tensor([[1.5, 4.0, big, big, big]])  # landmark 1 beyond the clip
    d_lg = torch.tensor([[big, big, big, 3.0, 1.0]])
    assert p.choose(torch.tensor([big]), d_sl, d_lg).tolist() == [0]
    # at landmark 0 already (distance < reach_distance): continue with the next hop (1)
    d_sl_at = torch.tensor([[0.2, 4.0, big, big, big]])
    assert p.choose(torch.tensor([big]), d_sl_at, d_lg).tolist() == [1]
    # goal within the clip threshold and no longer than any path: head for the goal (-1)
    assert p.choose(torch.tensor([2.0]), d_sl, d_lg).tolist() == [-1]
    # no path at all: fall back to the goal
    assert p.choose(torch.tensor([big]), torch.full((1, 5), big), d_lg).tolist() == [-1]


# --------------------------------------------------------------------------- UVFA
def test_uvfa_shapes_and_distance():
    torch.manual_seed(0)
    q = UVFANetwork(9)
    s = torch.randint(0, 11, (4, 9, 9, 3), dtype=torch.uint8)
    g = torch.randint(0, 11, (4, 9, 9, 3), dtype=torch.uint8)
    assert q(s, g).shape == (4, 4)
    assert torch.allclose(q.distance(s, g), -q(s, g).max(-1).values)
    # state and goal enter asymmetrically (concatenation, not a symmetric function)
    assert not torch.allclose(q(s, g), q(g, s))
    assert sum(p.numel() for p in q.head.parameters()) == (128 * 512 + 512) + (512 * 4 + 4)


# -------------------------------------------------------------------------- presets
def test_presets_match_table8():
    fr, mr = MSS_PRESETS["fourroom"], MSS_PRESETS["multiroom"]
    assert (fr.lr, fr.batch_size, fr.gamma, fr.target_update_interval) == (1e-4, 256, 0.99, 50)
    assert (fr.clip_threshold, fr.max_landmarks, fr.her_future_limit) == (-3, 10, 10)
    assert (fr.eps_plan, fr.eps_explore, fr.eps_eval) == (0.75, 0.1, 0.1)
    assert (mr.lr, mr.batch_size, mr.gamma, mr.target_update_interval) == (1e-4, 128, 0.99, 50)
    assert (mr.clip_threshold, mr.max_landmarks, mr.her_future_limit) == (-5, 30, 20)
    assert (mr.eps_plan, mr.eps_explore, mr.eps_eval) == (0.75, 0.1, 0.05)
    assert fr.buffer_size == mr.buffer_size == 100_000
    with pytest.raises(ValueError, match="clip_threshold"):
        MSSConfig.fourroom(clip_threshold=3.0)
    with pytest.raises(ValueError, match="eps_plan"):
        MSSConfig.multiroom(eps_plan=1.5)


# --------------------------------------------------------------------------- policy
def test_policy_training_goals_persist_within_episode_and_eval_mode():
    torch.manual_seed(0)
    from torchrl_sfl.agents.mss import make_mss_env

    base = MiniGridGoalEnv(layout="fourroom")
    env = make_mss_env(base)
    net = UVFANetwork(9)
    planner = MSSPlanner(10, (9, 9, 3), clip=-3)
    pol = MSSPolicy(net, planner)
    r = env.rollout(6, pol)  # no landmarks yet: random warm-up actions, zero goals
    assert not r["mss_planned"].any() and (r["mss_goal"] == 0).all()
    planner.build(r["next", "pixels"][:5], net)
    pol.set_goal_pool(r["next", "pixels"])
    r = env.rollout(20, pol)
    # the per-episode planner goal is a landmark and stays fixed along the episode
    pg = r["mss_plan_goal"]
    assert (pg == pg[0]).all()
    assert (planner.landmarks[:5] == pg[0]).flatten(1).all(1).any()
    # roughly eps_plan of the steps are planner steps
    assert 0.3 < r["mss_planned"].float().mean() < 1.0
    pol.eval()
    r = base.rollout(5, pol)
    assert r["mss_planned"].all() and r["action"].shape == (5,)
    # batched input (3 envs): per-env goals, reset only where is_init is set
    pol.train()
    obs = r["pixels"][:3].clone()
    td = TensorDict(
        pixels=obs, goal_pixels=r["goal_pixels"][:3],
        mss_plan_goal=torch.zeros_like(obs), mss_explore_goal=torch.zeros_like(obs),
        is_init=torch.tensor([[True], [False], [True]]), batch_size=[3],
    )
    out = pol(td)
    assert out["action"].shape == (3,) and out["mss_goal"].shape == obs.shape
    assert (out["mss_plan_goal"][1] == 0).all()  # env 1 not re-initialised
    assert not (out["mss_plan_goal"][0] == 0).all() and not (out["mss_plan_goal"][2] == 0).all()


# --------------------------------------------------------------------------- training
def test_tiny_mss_training_step_runs_and_learns_something():
    cfg = dataclasses.replace(
        MSSConfig.fourroom(), warmup_steps=64, batch_size=32, landmark_interval=64,
        landmark_pool_size=64, updates_per_step=0.5, frames_per_batch=16,
    )
    tr = MSSTrainer(lambda: MiniGridGoalEnv(layout="fourroom"), cfg, seed=0)
    before = [p.detach().clone() for p in tr.uvfa.parameters()]
    log = tr.train(192, progress=False)
    assert log["env_steps"] == 192 and log["updates"] == 64
    assert tr.planner.n == cfg.max_landmarks
    assert torch.isfinite(torch.tensor(log["loss"]))
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.uvfa.parameters()))
    # HER rows in the buffer sample: goals from the same trajectory, 0/-1 rewards
    b = tr.rb.sample()
    assert set(b["next", "reward"].unique().tolist()) <= {0.0, -1.0}
    assert (b["next", "reward"] == 0).any()
    # a second train() call keeps trajectory ids unique (offset) and continues counting
    log2 = tr.train(32, progress=False)
    assert log2["env_steps"] == 224
    ids = tr.rb.storage[:].get(("collector", "traj_ids"))
    assert ids.max() > 0
    succ = evaluate_mss(tr.policy, MiniGridGoalEnv(layout="fourroom"), episodes=2, max_steps=10)
    assert succ.shape == (2,) and succ.dtype == torch.bool


def test_trainer_rejects_bad_config():
    with pytest.raises(ValueError, match="MSSConfig"):
        MSSTrainer(lambda: MiniGridGoalEnv(layout="fourroom"), {"lr": 1e-4})


# ---------------------------------------------------------------- planner feature cache
class _MetricUVFA(UVFANetwork):
    # Q = -(feature distance) + a small per-action term: a metric, so that with a clip below
    # the typical distance the planner does route through landmarks (a random UVFA does not)
    def q_from_features(self, fs, fg):
        fs, fg = torch.broadcast_tensors(fs, fg)
        d = (fs - fg).norm(dim=-1, keepdim=True)
        return -d + 0.01 * super().q_from_features(fs, fg)


def _metric_setup(seed, n_landmarks):
    torch.manual_seed(seed)
    env = MiniGridGoalEnv(layout="fourroom")
    r = env.rollout(60, lambda td: td.set("action", torch.randint(4, ())))
    states = r["next", "pixels"]
    net = _MetricUVFA(9, hidden=32)
    obs, goal = states[:20], states.flip(0)[:20]
    clip = -float(net.distance(obs, goal).quantile(0.7))
    planner = MSSPlanner(n_landmarks, (9, 9, 3), clip=clip, reach_distance=0.05)
    planner.build(states[::7][:n_landmarks], net)
    return states, net, planner, obs, goal


def _reference_subgoal(planner, obs, goal, net):
    # the per-step computation before landmark features were cached: encode everything afresh
    n = planner.n
    fs, fg, fl = net.encode(obs), net.encode(goal), net.encode(planner.landmarks[:n])
    d_sg = -net.q_from_features(fs, fg).max(-1).values
    d_sl = -net.q_from_features(fs.unsqueeze(1), fl.unsqueeze(0)).max(-1).values
    d_lg = -net.q_from_features(fl.unsqueeze(0), fg.unsqueeze(1)).max(-1).values
    idx = planner.choose(d_sg, d_sl, d_lg)
    sub = goal.clone()
    sub[idx >= 0] = planner.landmarks[idx[idx >= 0]]
    return sub, idx


@torch.no_grad()
def test_planner_landmark_feature_cache_follows_weights_and_landmarks():
    states, net, planner, obs, goal = _metric_setup(0, 6)

    def check():
        sub, idx = planner.subgoal(obs, goal, net)
        ref_sub, ref_idx = _reference_subgoal(planner, obs, goal, net)
        assert torch.equal(idx, ref_idx) and torch.equal(sub, ref_sub)
        return idx
        assert torch.allclose(planner.landmark_features(net), net.encode(planner.landmarks[: planner.n]))

    assert (check() >= 0).any()  # some waypoints are landmarks
    f0 = planner.landmark_features(net)
    assert planner.landmark_features(net) is f0  # cached while nothing changed
    with torch.enable_grad():  # an optimizer step (in-place) invalidates the cache
        opt = torch.optim.SGD(net.parameters(), lr=0.5)
        net(obs, goal).sum().backward()
        opt.step()
    assert planner.landmark_features(net) is not f0
    check()
    planner.build(states[1::5][:4], net)  # new landmarks invalidate it too
    assert planner.landmark_features(net).shape[0] == 4
    check()
    net.load_state_dict(_MetricUVFA(9, hidden=32).state_dict())  # so does loading weights
    check()


@torch.no_grad()
def test_policy_action_matches_plan_then_act_on_subgoal():
    # the policy acts on Q(s, subgoal) from the features computed for the plan; it must pick
    # what encoding the subgoal observation afresh picks
    states, net, planner, obs, goal = _metric_setup(0, 6)
    pol = MSSPolicy(net, planner, eps_eval=0.0).eval()
    out = pol(TensorDict(pixels=obs, goal_pixels=goal, batch_size=[20]))
    sub, idx = _reference_subgoal(planner, obs, goal, net)
    assert (idx >= 0).any() and (idx < 0).any()
    assert torch.equal(out["mss_goal"], sub)
    assert torch.equal(out["action"], net(obs, sub).argmax(-1))


# ----------------------------------------------------------------------------- benchmark resume
def test_mss_benchmark_resume_refuses_runs_of_other_settings(tmp_path):
    import benchmarks.mss_minigrid as bench

    out = tmp_path / "runs.json"
    runs = [{"env": "fourroom", "seed": 0, "episodes": 100, "max_steps": 120000,
             "time_budget_s": 1e9}]
    bench.atomic_write_text(__import__("json").dumps(runs), out)
    assert not (tmp_path / "runs.json.tmp").exists()
    loaded = __import__("json").loads(out.read_text())
    assert loaded == runs
    # the same settings resume; an older record without the settings is checked on episodes only
    bench.check_resume(loaded, out, steps=120000, time_budget=1e9, episodes=100)
    bench.check_resume([{"env": "fourroom", "seed": 1, "episodes": 100}], out,
                       steps=30000, time_budget=240.0, episodes=100)
    with pytest.raises(SystemExit, match="--steps 120000.*asks --steps 60000"):
        bench.check_resume(loaded, out, steps=60000, time_budget=1e9, episodes=100)
    with pytest.raises(SystemExit, match="--time-budget"):
        bench.check_resume(loaded, out, steps=120000, time_budget=240.0, episodes=100)
    with pytest.raises(SystemExit, match="--eval-episodes"):
        bench.check_resume(loaded, out, steps=120000, time_budget=1e9, episodes=10)


# ------------------------------------------------------------ the MSS authors' rules
def test_reserve_clip_keeps_each_landmarks_nearest_incoming_edge():
    from torchrl_sfl.policies.mss import CLIP_PENALTY, reserve_clip_mask

    d = _chain_distances()
    d[3, 4] = d[4, 3] = 7.0  # landmark 4 is now beyond the clip from every landmark (0 -> 4 is 6)
    keep = reserve_clip_mask(d, -3)
    assert keep[0, 4] and not keep[3, 4] and not keep[1, 4]  # its nearest source (0, at 6) is kept
    assert keep[0, 1] and keep[1, 3] and not keep[0, 2]  # columns with an edge within the clip: the hard clip
    w = mss_edge_weights(d, clip=-3, reserve=True)
    assert w[0, 4] == 6.0 and torch.isinf(w[3, 4]) and torch.isinf(w[0, 0])
    wp = mss_edge_weights(d, clip=-3, reserve=True, penalty=CLIP_PENALTY)
    assert wp[3, 4] == 7.0 + CLIP_PENALTY and wp[0, 1] == 2.0 and torch.isinf(wp[2, 2])
    p = MSSPlanner(8, (1,), clip=-3)
    p.set_graph(torch.arange(5.0).unsqueeze(-1), d)
    assert p.plan_path(0, 4) == []  # the hard clip cuts landmark 4 off
    pm = MSSPlanner(8, (1,), clip=-3, rule="map_planner")
    pm.set_graph(torch.arange(5.0).unsqueeze(-1), d)
    assert pm.plan_path(0, 4) == [0, 4] and torch.isclose(pm.path_dist[0, 4], torch.tensor(6.0))
    assert pm.trusted_edges() == p.trusted_edges() + 1  # the reserved edge 0 -> 4
    with pytest.raises(ValueError, match="rule"):
        MSSPlanner(8, (1,), clip=-3, rule="soft")


def test_map_planner_waypoint_trusted_goal_sampled_landmark_and_fallback():
    pm = MSSPlanner(8, (1,), clip=-3, rule="map_planner", heat=0.9)
    d = torch.full((2, 2), 50.0)
    d.fill_diagonal_(0.0)
    pm.set_graph(torch.zeros(2, 1), d)  # two landmarks, no trusted edge between them
    B = 4000
    big = torch.full((B,), 50.0)
    # goal within the clip: head for it
    assert (pm.choose(torch.full((B,), 2.5), torch.full((B, 2), 50.0), torch.full((B, 2), 1.0)) == -1).all()
    # goal beyond it: landmark 0 costs 1 + 2, landmark 1 costs 2 + 2.5, the goal 50 + penalty
    torch.manual_seed(0)
    d_sl = torch.tensor([1.0, 2.0]).expand(B, 2)
    d_lg = torch.tensor([2.0, 2.5]).expand(B, 2)
    pick = pm.choose(big, d_sl, d_lg)
    p0 = 1.0 / (1.0 + torch.exp(torch.tensor(-0.9 * 1.5)))
    assert set(pick.unique().tolist()) <= {0, 1}
    assert abs(float((pick == 0).float().mean()) - float(p0)) < 0.03
    # every landmark beyond the clip from the state (and the goal too): still ranked by their
    # unclipped cost, the authors' fallback for a goal in an untrusted region
    pm.heat = 50.0
    pick = pm.choose(big, torch.tensor([9.0, 4.0]).expand(B, 2), torch.tensor([20.0, 30.0]).expand(B, 2))
    # landmark 0: 9 + 20; landmark 1: 4 + 70 (through landmark 0: its own goal edge, 30, is beyond
    # the goal's reserve); the goal: 50; each plus one penalty
    assert (pick == 0).all()
    # the goal itself can win the draw when it is nearer than any landmark path
    pick = pm.choose(torch.full((B,), 5.0), torch.tensor([9.0, 9.0]).expand(B, 2), torch.full((B, 2), 9.0))
    assert (pick == -1).all()


def test_goal_dqn_loss_clamps_the_target_and_adds_the_forward_term():
    from torchrl_sfl.modules.uvfa import make_uvfa_actor
    from torchrl_sfl.objectives import GoalDQNLoss

    net = UVFANetwork(9, hidden=8)
    last = net.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(50.0)  # Q = 50 everywhere: a distance of -50
    actor = make_uvfa_actor(net, goal_key="mss_goal")
    obs = torch.randint(0, 11, (6, 9, 9, 3), dtype=torch.uint8)
    f = torch.zeros(6, 1, dtype=torch.bool)
    td = TensorDict(pixels=obs, mss_goal=obs, action=torch.randint(4, (6,)),
                    next=TensorDict(pixels=obs.flip(0), mss_goal=obs, reward=-torch.ones(6, 1), done=f,
                                    terminated=f, batch_size=[6]), batch_size=[6])
    plain = GoalDQNLoss(actor, gamma=0.99, target_clamp=False, goal_key="mss_goal")
    assert plain(td.clone())["loss"].item() == pytest.approx((50 - (-1 + 0.99 * 50)) ** 2)
    assert "loss_forward" not in plain(td.clone()).keys()
    clamped = GoalDQNLoss(actor, gamma=0.99, target_clamp=True, forward_coef=0.5, goal_key="mss_goal")
    out = clamped(td.clone())
    assert out["loss"].item() == pytest.approx(50.0 ** 2)  # the target -1 + 49.5 is clamped to 0
    assert out["loss_forward"].item() == pytest.approx(0.5 * 50.0 ** 2)
    with torch.no_grad():
        last.bias.fill_(-500.0)  # below -1/(1-gamma) = -100: the target is clamped to -100
    clamped = GoalDQNLoss(actor, gamma=0.99, target_clamp=True, goal_key="mss_goal")  # its target copies -500
    assert clamped(td.clone())["loss"].item() == pytest.approx((-500.0 + 100.0) ** 2, rel=1e-5)
    with pytest.raises(ValueError, match="forward_coef"):
        GoalDQNLoss(actor, gamma=0.99, forward_coef=-1.0)


def test_presets_follow_the_authors_code_and_keep_legacy_twins():
    from torchrl_sfl.agents.mss import FPS_SPACES

    for name in ("fourroom", "multiroom"):
        c = MSS_PRESETS[name]
        assert (c.eps_plan_act, c.target_clamp, c.forward_coef) == (0.2, True, 0.5)
        assert (c.planner_rule, c.planner_heat, c.fps_space, c.train_terminate_on_goal) == ("map_planner", 0.9,
                                                                                             "raw", False)
        legacy = MSS_PRESETS[f"{name}-legacy"]
        assert (legacy.eps_plan_act, legacy.target_clamp, legacy.forward_coef) == (0.0, False, 0.0)
        assert (legacy.planner_rule, legacy.fps_space, legacy.train_terminate_on_goal) == ("ours", "features", True)
        # table 8's fields are the same in both
        same = ("lr", "batch_size", "gamma", "target_update_interval", "clip_threshold", "max_landmarks",
                "her_future_limit", "eps_plan", "eps_explore", "eps_eval")
        assert all(getattr(c, k) == getattr(legacy, k) for k in same)
    assert MSSConfig.preset("multiroom", max_landmarks=5).max_landmarks == 5
    assert set(FPS_SPACES) == {"raw", "features"}
    with pytest.raises(ValueError, match="unknown MSS preset"):
        MSSConfig.preset("fourroom-v2")
    with pytest.raises(ValueError, match="unknown MSSConfig fields"):
        MSSConfig.preset("fourroom", clip=-3)


def test_raw_fps_picks_distinct_cells_and_training_runs_past_the_goal():
    from torchrl_sfl.agents.mss import mss_train_env, select_mss_landmarks
    from torchrl_sfl.evaluation.mss_diagnostics import agent_cells, pose_observation

    env = MiniGridGoalEnv(layout="fourroom")
    # a pool with many copies of two states and one of each other cell: raw FPS takes distinct cells
    cells = env.free_cells()[:12]
    pool = torch.stack([pose_observation(env, *cells[0], 0)] * 20 + [pose_observation(env, *cells[1], 1)] * 20
                       + [pose_observation(env, x, y, 0) for x, y in cells[2:]])
    idx = select_mss_landmarks(pool, UVFANetwork(9), MSSConfig.fourroom(), start_index=0)
    assert torch.unique(agent_cells(pool[idx]), dim=0).shape[0] == 10
    # the training env does not end on the evaluation goal unless the config says so
    tr_env = mss_train_env(lambda: MiniGridGoalEnv(layout="fourroom"), MSSConfig.fourroom())
    td = tr_env.reset(tr_env.reset_tensordict(start=[5, 7, 0]))
    td["action"] = torch.tensor(2)
    out = tr_env.step(td)["next"]
    assert bool(out["success"]) and not bool(out["done"])
    assert mss_train_env(lambda: MiniGridGoalEnv(layout="fourroom"), MSS_PRESETS["fourroom-legacy"]).terminate_on_goal

    class _NoFlag:
        pass

    with pytest.raises(ValueError, match="train_terminate_on_goal"):
        mss_train_env(_NoFlag, MSSConfig.fourroom())
    assert isinstance(mss_train_env(_NoFlag, MSS_PRESETS["fourroom-legacy"]), _NoFlag)


def test_planner_steps_act_eps_greedily():
    torch.manual_seed(0)
    net = _MetricUVFA(9, hidden=32)
    planner = MSSPlanner(4, (9, 9, 3), clip=-1e-3)
    env = MiniGridGoalEnv(layout="fourroom")
    r = env.rollout(30, lambda td: td.set("action", torch.randint(4, ())))
    planner.build(r["next", "pixels"][:4], net)
    B = 2000
    obs = r["pixels"][:1].expand(B, 9, 9, 3).clone()
    td = lambda: TensorDict(pixels=obs, goal_pixels=obs, mss_plan_goal=torch.zeros_like(obs),  # noqa: E731
                            mss_explore_goal=torch.zeros_like(obs), is_init=torch.ones(B, 1, dtype=torch.bool),
                            batch_size=[B])
    greedy = MSSPolicy(net, planner, eps_plan=1.0, eps_plan_act=0.0)
    greedy.set_goal_pool(r["next", "pixels"])
    a0 = greedy(td())["action"]
    noisy = MSSPolicy(net, planner, eps_plan=1.0, eps_plan_act=0.4)
    noisy.set_goal_pool(r["next", "pixels"])
    out = noisy(td())
    assert out["mss_planned"].all()
    q = net(obs, out["mss_goal"])
    frac = float((out["action"] != q.argmax(-1)).float().mean())
    assert abs(frac - 0.4 * 3 / 4) < 0.05  # a random action differs from the greedy one 3 times in 4
    assert a0.shape == (B,)


def test_recipe_takes_the_preset_and_the_new_fields_as_options(tmp_path, capsys):
    import dataclasses

    import torchrl_sfl.recipes.mss_minigrid as recipe

    out = ["--log-dir", str(tmp_path)]
    a = recipe.parse_args(out)
    assert recipe.make_config(a) == MSS_PRESETS["fourroom"] and recipe.run_args(a)["--preset"] == "fourroom"
    legacy = recipe.parse_args(out + ["--preset", "fourroom-legacy"])
    assert recipe.make_config(legacy) == MSS_PRESETS["fourroom-legacy"]
    assert recipe.run_args(legacy)["--preset"] == "fourroom-legacy"
    m = recipe.parse_args(out + ["--layout", "multiroom", "--num-rooms", "3"])
    assert recipe.make_config(m) == MSS_PRESETS["multiroom"]
    # each new field is an option, typed by its rule; --set wins over the option
    opt = recipe.parse_args(out + ["--planner-rule", "ours", "--eps-plan-act", "0.05", "--target-clamp", "false",
                                   "--fps-space", "features", "--train-terminate-on-goal", "true",
                                   "--forward-coef", "0", "--set", "eps_plan_act=0.1"])
    assert recipe.make_config(opt) == dataclasses.replace(
        MSS_PRESETS["fourroom"], planner_rule="ours", eps_plan_act=0.1, target_clamp=False, fps_space="features",
        train_terminate_on_goal=True, forward_coef=0.0)
    for bad, match in ((["--preset", "multiroom"], "is not a preset of --layout fourroom"),
                       (["--planner-rule", "soft"], "planner_rule='soft' is invalid"),
                       (["--fps-space", "pixels"], "fps_space='pixels' is invalid")):
        with pytest.raises(SystemExit):
            recipe.parse_args(out + bad)
        assert match in capsys.readouterr().err
    # the help's defaults are the chosen preset's
    with pytest.raises(SystemExit):
        recipe.parse_args(out + ["--preset", "fourroom-legacy", "--help"])
    text = capsys.readouterr().out
    assert "--eps-plan-act" in text and "--planner-rule" in text and "default 'ours'" in text
