"""Tests of the MSS ground-truth diagnostics: exact pose distances, no-op shares, goal
coverage, the UVFA distance report and the diagnostics script on an example checkpoint."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation.mss_diagnostics import (
    _pose_graph,
    agent_cells,
    cell_distances_from,
    distance_correlation,
    goal_coverage,
    mss_diagnostics,
    noop_share,
    pose_distance_table,
    pose_observation,
    uvfa_distance_report,
)
from torchrl_sfl.policies.mss import MSSPlanner

ROOT = Path(__file__).resolve().parents[1]


class _Corridor:
    """A 5x3 grid whose only free cells are the corridor (1, 1), (2, 1), (3, 1)."""

    def __init__(self):
        wall = torch.ones(5, 3, dtype=torch.bool)
        wall[1:4, 1] = False
        self.wall_mask = wall

    def free_cells(self):
        return [(1, 1), (2, 1), (3, 1)]


def test_pose_distances_on_a_corridor_are_exact():
    poses, d = pose_distance_table(_Corridor())
    assert len(poses) == 12 and d.shape == (12, 12)
    at = {p: i for i, p in enumerate(poses)}

    def dist(a, b):
        return int(d[at[a], at[b]])

    assert (np.diag(d) == 0).all()
    assert dist((1, 1, 0), (3, 1, 0)) == 2  # forward, forward
    assert dist((1, 1, 0), (3, 1, 2)) == 4  # and two turns
    assert dist((3, 1, 0), (1, 1, 0)) == 6  # turn, turn, forward, forward, turn, turn
    assert dist((1, 1, 1), (1, 1, 3)) == 2  # two turns; forward into the wall does nothing
    assert dist((1, 1, 1), (2, 1, 0)) == 2  # turn left (down -> right), forward
    # every pose is one turn from its neighbours in heading, and the table is a metric on turns
    assert dist((2, 1, 0), (2, 1, 1)) == 1 and dist((2, 1, 0), (2, 1, 3)) == 1
    assert (d >= 0).all()


def test_pose_distances_on_fourroom():
    env = MiniGridGoalEnv(layout="fourroom")
    poses, d = pose_distance_table(env)
    assert len(poses) == 4 * len(env.free_cells())
    s = poses.index((1, 1, 0))
    # start (1, 1) facing +x to the goal cell (6, 7): forward, right, 6 x forward, left,
    # 4 x forward through the doorways (2, 4) and (4, 7), arriving facing +x (the goal pose)
    assert d[s, poses.index((6, 7, 0))] == 13
    assert min(d[s, poses.index((6, 7, k))] for k in range(4)) == 13
    # triangle inequality on a sample of triples
    rng = np.random.default_rng(0)
    i, j, k = rng.integers(len(poses), size=(3, 500))
    assert (d[i, k] <= d[i, j] + d[j, k]).all()
    cells = cell_distances_from(env, (1, 1))
    assert cells[6, 7] == 11 and cells[4, 3] == 5 and cells[0, 0] == -1


def test_pose_observation_matches_the_env():
    env = MiniGridGoalEnv(layout="fourroom")
    td = env.reset(env.reset_tensordict(start=[5, 2, 3], goal=[6, 7]))
    assert torch.equal(pose_observation(env, 5, 2, 3), td["pixels"])
    assert torch.equal(pose_observation(env, 6, 7, env.goal_dir), env.goal_image([6, 7]))
    assert agent_cells(torch.stack([td["pixels"], env.goal_image([6, 7])])).tolist() == [[5, 2], [6, 7]]
    with pytest.raises(ValueError, match="passable"):
        pose_observation(env, 0, 0, 0)
    # MultiRoom: the observation has every door open, as the goal observation does
    mr = MiniGridGoalEnv(layout="multiroom", num_rooms=2, layout_seed=0)
    gx, gy = mr.default_goal_pos
    assert torch.equal(pose_observation(mr, gx, gy, mr.goal_dir), mr.goal_image([gx, gy]))


def test_noop_share_of_a_hand_made_rollout():
    env = MiniGridGoalEnv(layout="fourroom")
    td = env.reset()  # (1, 1) facing +x
    pix, nxt = [], []
    # toggle (no door: nothing), left (faces up), forward into the wall, right, forward to (2, 1)
    for a in (3, 0, 2, 1, 2):
        td["action"] = torch.tensor(a)
        out = env.step(td)
        pix.append(td["pixels"])
        nxt.append(out["next", "pixels"])
        td = out["next"].clone()
    r = noop_share(torch.stack(pix), torch.stack(nxt), torch.tensor([3, 0, 2, 1, 2]), 4)
    assert r["noop_share"] == pytest.approx(2 / 5) and r["transitions"] == 5
    assert r["noop_share_by_action"] == [0.0, 0.0, 0.5, 1.0]
    assert r["action_share"] == pytest.approx([0.2, 0.2, 0.4, 0.2])
    with pytest.raises(ValueError, match="same non-empty shape"):
        noop_share(torch.zeros(2, 3), torch.zeros(3, 3))


def test_goal_coverage_counts_exactly():
    env = MiniGridGoalEnv(layout="fourroom")
    states = torch.stack([
        env.goal_image([6, 7]),  # the goal observation
        pose_observation(env, 6, 7, 2),  # on the goal cell, another heading
        pose_observation(env, 6, 6, 0),  # one move away
        pose_observation(env, 4, 7, 0),  # two moves away, through the doorway
        pose_observation(env, 1, 1, 0),  # far
        pose_observation(env, 1, 1, 1),
    ])
    r = goal_coverage(states, env, radius=2)
    assert (r["states"], r["exact_goal_obs"], r["at_goal_cell"], r["near_goal"]) == (6, 1, 2, 4)
    assert r["cells_visited"] == 4 and r["near_goal_share"] == pytest.approx(4 / 6)
    assert goal_coverage(states, env, radius=0)["near_goal"] == 2


def test_distance_correlation_exact_values():
    r = distance_correlation([2.0, 4.0, 6.0], [1, 2, 3])
    assert r["pearson"] == pytest.approx(1.0) and r["spearman"] == pytest.approx(1.0)
    assert r["mean_abs_error"] == pytest.approx(2.0) and r["negative_share"] == 0.0
    r = distance_correlation([0.0, 3.0, -1.0, 1.0], [1, 2, 3, 4])  # ranks 2, 4, 1, 3
    assert r["negative_share"] == 0.25 and r["spearman"] == pytest.approx(0.0)
    assert np.isnan(distance_correlation([1.0, 1.0], [1, 2])["pearson"])


class _OracleUVFA(torch.nn.Module):
    """Q(s, g, a) = -(1 + exact steps from a's successor of s to g): a perfect Q (goal g != s)."""

    num_actions = 4

    def __init__(self, env):
        super().__init__()
        self.poses, self.table = pose_distance_table(env)
        self.index = {p: i for i, p in enumerate(self.poses)}
        all_poses, succ, _ = _pose_graph(env)  # FourRoom: every passable cell is a free cell
        self.succ = torch.tensor([[self.index[all_poses[k]] for k in succ[all_poses.index(p)]] for p in self.poses])

    def encode(self, obs):
        cells = agent_cells(obs)
        dirs = obs[torch.arange(obs.shape[0]), cells[:, 0], cells[:, 1], 2]
        return torch.tensor([[float(self.index[(x, y, int(d))])] for (x, y), d in zip(cells.tolist(), dirs)])

    def q_from_features(self, fs, fg):
        fs, fg = torch.broadcast_tensors(fs, fg)
        s, g = fs[..., 0].long(), fg[..., 0].long()
        nxt = self.succ[s]  # (..., 4)
        return -(1.0 + torch.as_tensor(self.table)[nxt, g.unsqueeze(-1)].float())

    def forward(self, obs, goal):
        return self.q_from_features(self.encode(obs), self.encode(goal))


def test_uvfa_distance_report_of_a_perfect_distance():
    env = MiniGridGoalEnv(layout="fourroom")
    net = _OracleUVFA(env)
    r = uvfa_distance_report(net, env)
    P = len(net.poses)
    assert r["pairs"] == P * (P - 1)
    assert r["pearson"] == pytest.approx(1.0) and r["spearman"] == pytest.approx(1.0)
    assert r["mean_abs_error"] == pytest.approx(0.0) and r["negative_share"] == 0.0
    assert all(k == pytest.approx(v) for k, v in r["by_true_distance"].items())
    assert r["start_goal_uvfa"] == pytest.approx(13.0) and r["start_goal_true"] == 13
    # its greedy action always starts a shortest path and never stays put; a random one does less
    assert r["greedy_optimal_share"] == 1.0 and r["greedy_noop_share"] == 0.0
    assert 0.25 < r["greedy_random_optimal_share"] < 0.5
    assert 0.0 < r["greedy_random_noop_share"] < 0.5
    sub = uvfa_distance_report(net, env, max_pairs=300, seed=1)
    assert sub["pairs"] == 300 and sub["pearson"] == pytest.approx(1.0)


def test_mss_diagnostics_of_a_tiny_replay():
    env = MiniGridGoalEnv(layout="fourroom")
    net = _OracleUVFA(env)
    states = torch.stack([pose_observation(env, 1, 1, 0), pose_observation(env, 2, 1, 0), env.goal_image([6, 7])])
    replay = {"pixels": states[[0, 0, 1]], ("next", "pixels"): states[[0, 1, 2]], "action": torch.tensor([3, 2, 2])}

    planner = MSSPlanner(4, (9, 9, 3), clip=-3, rule="map_planner")
    planner.set_graph(states, torch.tensor([[0.0, 1.0, 12.0], [5.0, 0.0, 11.0], [13.0, 12.0, 0.0]]))
    out = mss_diagnostics(net, planner, replay, env)
    assert out["noop_share"] == pytest.approx(1 / 3)
    assert out["goal_exact_goal_obs"] == 1 and out["goal_at_goal_cell"] == 1
    assert out["uvfa_pearson"] == pytest.approx(1.0)
    assert out["landmark_distinct_cells"] == 3 and out["landmark_nearest_landmark_to_goal"] == 0
    # within the clip: 0 -> 1 (1); reserved: 1 -> 0 (5, landmark 0's nearest source) and 1 -> 2 (11,
    # landmark 2's nearest source)
    assert out["trusted_edges"] == 3 and out["possible_edges"] == 6


def test_diagnostics_script_reads_an_example_checkpoint(tmp_path):
    run = [sys.executable, str(ROOT / "examples" / "mss_minigrid.py"), "--layout", "fourroom", "--total-steps", "600",
           "--eval-episodes", "1", "--log-dir", str(tmp_path), "--no-progress", "--set", "warmup_steps=256",
           "--set", "landmark_interval=128", "--set", "batch_size=32", "--set", "landmark_pool_size=64"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RL_WARNINGS": "False"}
    subprocess.run(run, check=True, capture_output=True, env=env, cwd=tmp_path, timeout=600)
    run_dir = tmp_path / "mss_fourroom_seed0"
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "mss_minigrid_diagnostics.py"), str(run_dir),
                          "--json", str(tmp_path / "d.json"), "--max-pairs", "500"],
                         check=True, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert "UVFA distance vs exact steps over 500 pose pairs" in out.stdout
    d = json.loads((tmp_path / "d.json").read_text())
    assert d["goal_states"] == 608 and 0.0 <= d["noop_share"] <= 1.0 and d["landmarks"] == 10
    assert d["run_args"]["--preset"] == "fourroom" and "warmup_steps=256" in d["run_args"]["--set"]
    with pytest.raises(subprocess.CalledProcessError):
        subprocess.run([sys.executable, str(ROOT / "benchmarks" / "mss_minigrid_diagnostics.py"), str(tmp_path)],
                       check=True, capture_output=True, env=env, cwd=tmp_path, timeout=120)
