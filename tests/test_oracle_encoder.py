"""The oracle encoder: fixed features of the true ViZDoom pose (a privileged diagnostic)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_sfl.envs.mazes import generate_maze
from torchrl_sfl.modules import ORACLE_ENCODER, OraclePoseEncoder, oracle_centers

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def geometry():
    return generate_maze(rows=3, cols=3, seed=1).geometry


def _cos(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.cosine_similarity(a, b, dim=-1))


def test_oracle_features_are_fixed_deterministic_and_shaped(geometry):
    enc = OraclePoseEncoder.from_geometry(geometry)
    assert enc.obs_shape == (3,) and enc.feature_dim == enc.centers.shape[0] + 8
    assert list(enc.parameters()) == []  # nothing to train
    poses = torch.tensor([[48.0, 48.0, 0.0], [144.5, 60.0, 90.0], [240.0, 240.0, 359.0]])
    f = enc(poses)
    assert f.shape == (3, enc.feature_dim) and f.dtype == torch.float32
    torch.testing.assert_close(f.norm(dim=-1), torch.full((3,), 10.0))
    assert torch.equal(enc(poses), f)  # deterministic
    assert torch.equal(OraclePoseEncoder.from_geometry(geometry)(poses), f)  # and a function of the map
    assert enc(poses.reshape(3, 1, 3)).shape == (3, 1, enc.feature_dim)  # batch dims kept
    assert torch.equal(enc(poses.double()), f)
    # a checkpointed model carries the centres
    assert set(enc.state_dict()) == {"centers", "headings"}


def test_oracle_features_are_local_in_position_and_heading(geometry):
    enc = OraclePoseEncoder.from_geometry(geometry)
    p = torch.tensor([48.0, 48.0, 0.0])
    assert torch.equal(enc(p), enc(p.clone()))  # 0 units apart: identical features
    # similarity falls with distance along a corridor
    sims = [_cos(enc(p), enc(p + torch.tensor([d, 0.0, 0.0]))) for d in (0.0, 20.0, 40.0, 96.0)]
    assert sims[0] == pytest.approx(1.0) and sims[0] > sims[1] > sims[2] > sims[3]
    # far apart: the position parts are orthogonal; what is left is the shared heading part
    far = torch.tensor([240.0, 240.0, 0.0])
    assert _cos(enc(p), enc(far)) == pytest.approx(enc.heading_weight, abs=1e-4)
    assert _cos(enc(p), enc(far + torch.tensor([0.0, 0.0, 180.0]))) < 1e-3  # and opposite headings
    # heading only: a turn changes the features a little, angles wrap around 360
    assert 0.85 < _cos(enc(p), enc(p + torch.tensor([0.0, 0.0, 180.0]))) < 1.0
    torch.testing.assert_close(enc(torch.tensor([48.0, 48.0, 360.0])), enc(p), atol=1e-5, rtol=0)
    # no goal (NaN goal pose) gives NaN features, never a silent pose
    assert torch.isnan(enc(torch.full((3,), float("nan")))).all()


def test_oracle_gaze_block_is_the_position_code_of_the_point_ahead(geometry):
    enc = OraclePoseEncoder.from_geometry(geometry, spacing=40.0, gaze=48.0)
    k = enc.centers.shape[0]
    assert enc.feature_dim == 2 * k + 8
    p = torch.tensor([[48.0, 48.0, 0.0], [48.0, 48.0, 90.0]])
    f = enc(p)
    torch.testing.assert_close(f.norm(dim=-1), torch.full((2,), 10.0))
    ahead = enc(torch.tensor([[96.0, 48.0, 0.0], [48.0, 96.0, 90.0]]))  # 48 units forward
    # the gaze block of a pose is the position block of the pose `gaze` units ahead
    torch.testing.assert_close(f[:, k:2 * k], ahead[:, :k], atol=1e-5, rtol=0)
    # the two blocks share the position weight equally: each has squared norm (1 - w) / 2 of 100
    w = enc.heading_weight
    torch.testing.assert_close(f[:, :k].norm(dim=-1) ** 2, torch.full((2,), 50.0 * (1 - w)))
    # turning in place now changes the position part too (what the agent faces)
    assert _cos(f[0], f[1]) < _cos(OraclePoseEncoder.from_geometry(geometry, spacing=40.0)(p[0]),
                                   OraclePoseEncoder.from_geometry(geometry, spacing=40.0)(p[1]))
    with pytest.raises(ValueError, match="gaze"):
        OraclePoseEncoder(torch.zeros(2, 2), gaze=-1.0)


def test_geodesic_oracle_features_tell_the_two_sides_of_a_wall_apart(geometry):
    # (48, 144) and (48, 240) are 96 units apart through a wall, 534 around it;
    # (48, 48) and (48, 144) are 96 units apart in the open
    geo_enc = OraclePoseEncoder.from_geometry(geometry, spacing=80.0, geodesic=True)
    flat = OraclePoseEncoder.from_geometry(geometry, spacing=80.0)
    assert geo_enc.feature_dim == flat.feature_dim and "table" not in geo_enc.state_dict()

    def pos_cos(enc, a, b):  # the position part only (same heading)
        return _cos(enc(torch.tensor([*a, 0.0])), enc(torch.tensor([*b, 0.0])))

    wall, open_ = ((48.0, 144.0), (48.0, 240.0)), ((48.0, 48.0), (48.0, 144.0))
    assert pos_cos(flat, *wall) > 0.2 and pos_cos(flat, *open_) > 0.2  # straight-line RBFs: walls unseen
    assert pos_cos(geo_enc, *wall) < geo_enc.heading_weight + 0.01 < 0.2 < pos_cos(geo_enc, *open_)
    torch.testing.assert_close(geo_enc(torch.tensor([48.0, 48.0, 0.0])).norm(), torch.tensor(10.0))
    assert torch.isnan(geo_enc(torch.full((3,), float("nan")))).all()
    # the gaze point stops at the first wall: facing the wall from (48, 144) (heading +y), a gaze
    # of 96 units sees the point before the wall, not the cell behind it
    g = OraclePoseEncoder.from_geometry(geometry, spacing=40.0, gaze=96.0, geodesic=True)
    pt = g._gaze_point(torch.tensor([[48.0, 144.0]]), torch.tensor([[math.pi / 2]]))[0]
    assert 144.0 < float(pt[1]) < 192.0 and geometry.is_free(float(pt[0]), float(pt[1]), 0.0)
    pt_open = g._gaze_point(torch.tensor([[48.0, 48.0]]), torch.tensor([[math.pi / 2]]))[0]
    torch.testing.assert_close(pt_open, torch.tensor([48.0, 144.0]), atol=1e-4, rtol=0)


def test_oracle_centres_cover_every_free_position(geometry):
    centers = oracle_centers(geometry, 40.0).numpy()
    grid = geometry.occupancy(8.0, 16.0)
    free = np.stack([grid.cell_to_world(c) for c in np.argwhere(grid.free)])
    nearest = np.sqrt(((free[:, None] - centers[None]) ** 2).sum(-1)).min(1)
    assert nearest.max() <= 40.0 * math.sqrt(0.5) + 1e-3  # inside a cell around a centre


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(centers=torch.zeros(3)), "centers"),
        (dict(sigma=0.0), "sigma"),
        (dict(heading_bins=0), "heading_bins"),
        (dict(heading_weight=1.0), "heading_weight"),
        (dict(out_norm=0.0), "out_norm"),
    ],
)
def test_oracle_encoder_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OraclePoseEncoder(**{"centers": torch.zeros(2, 2), **kwargs})
    with pytest.raises(ValueError, match="last dim 3"):
        OraclePoseEncoder(torch.zeros(2, 2))(torch.zeros(4, 2))


def test_oracle_choice_reads_the_pose_and_trains_no_features(geometry, tmp_path):
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings
    from torchrl_sfl.evaluation.pose_diagnostics import build_vizdoom_agent, vizdoom_encoder

    env_kwargs, _, preset, encoder = vizdoom_env_settings(maze="3x3", maze_seed=1, encoder=ORACLE_ENCODER)
    assert (encoder, preset) == ("oracle", "vizdoom-cpu-fixed")
    assert (env_kwargs["grayscale"], env_kwargs["downsample"]) == (True, 2)  # the cheapest frames
    with pytest.raises(ValueError, match="geometry"):
        vizdoom_encoder(ORACLE_ENCODER)
    kw = dict(preset=preset, encoder_preset=encoder, env_kwargs=env_kwargs, seed=0, out_dir=tmp_path,
              num_envs=2, progress=False, geometry=geometry)
    trainer, eval_policy = build_vizdoom_agent(**kw)
    c = trainer.config
    assert c.feature_train_frames == 0 and trainer.tcl_loss is None and trainer.feature_optim is None
    assert c.feature_dim == trainer.sf_model.encoder.feature_dim
    assert trainer.obs_key == "pose" and eval_policy.goal_key == "goal_pose"
    assert eval_policy.localizer.in_key == "pose" and trainer.graph.obs.dtype == torch.float32
    assert trainer.env_fn.keywords["frame_stack"] == 1
    with pytest.raises(ValueError, match="feature_train_frames must be 0"):
        build_vizdoom_agent(overrides={"feature_train_frames": 1000}, **kw)


def test_oracle_agent_trains_and_evaluates_on_tiny_maze(geometry, tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)  # the engine writes _vizdoom.ini to the working directory
    torch.set_num_threads(1)
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings
    from torchrl_sfl.evaluation import Evaluator, Task
    from torchrl_sfl.evaluation.pose_diagnostics import build_vizdoom_agent, make_vizdoom_eval_env

    env_kwargs = {**vizdoom_env_settings(maze="3x3", maze_seed=1, encoder=ORACLE_ENCODER)[0],
                  "max_steps": 100, "default_start": (48.0, 48.0, 0.0)}
    overrides = dict(init_random_frames=96, n_add=64, n_update=64, n_form_edges=64, n_explore=20, n_front=40,
                     frames_per_update=32, replay_size=512)
    trainer, eval_policy = build_vizdoom_agent(
        preset="vizdoom-cpu-fixed", encoder_preset=ORACLE_ENCODER, env_kwargs=env_kwargs, seed=0,
        out_dir=tmp_path / "seed0", num_envs=2, total_frames=384, overrides=overrides, progress=False,
        geometry=geometry)
    history = trainer.train()
    assert trainer.frames == 384 and trainer.updates > 0 and "loss_sf" in history[-1]
    assert "loss_tcl" not in history[-1]
    graph = trainer.graph
    assert int(graph.num_landmarks) >= 1
    # a landmark's stored observation is its true pose, which the diagnostics recorded too
    valid = graph.valid.nonzero().squeeze(1)
    torch.testing.assert_close(graph.obs[valid, :2].trunc(), trainer.landmark_pose[valid].trunc())
    goal = (144.0, 48.0, 0.0)
    eval_env = make_vizdoom_eval_env(env_kwargs=env_kwargs, seed=0, eval_policy=eval_policy, num_envs=1,
                                     frame_stack=1)
    seen = []
    res = Evaluator(eval_env, [Task(start=(48.0, 48.0, 0.0), goal=goal, budget=50)],
                    start_key=ViZDoomGoalEnv.start_key, goal_key=ViZDoomGoalEnv.goal_key).run(
        eval_policy, seed=0, callback=lambda tasks, rollout, mask: seen.append(rollout))
    eval_env.close()
    assert len(res.success[0]) == 1 and isinstance(res.success[0][0], bool)
    # the goal observation is the goal pose, and the policy's goal SF is that pose's SF
    first = seen[0][0, 0]
    assert first["goal_pose"].tolist() == list(goal)
    torch.testing.assert_close(first["sfl_goal_sf"], trainer.sf_model.state_sf(first["goal_pose"][None])[0])


def test_example_runs_the_oracle_and_labels_its_rows(tmp_path):
    pytest.importorskip("vizdoom")
    out = tmp_path / "run"
    argv = ["--encoder", "oracle", "--maze", "3x3", "--maze-seed", "1", "--frames", "256", "--pairs", "1",
            "--num-envs", "2", "--eval-envs", "2", "--out", str(out), "--no-progress",
            "--set", "init_random_frames=64", "--set", "n_add=64", "--set", "n_update=64",
            "--set", "n_form_edges=64", "--set", "frames_per_update=32", "--set", "replay_size=512"]
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), *argv],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["encoder"] == "oracle" and summary["features"].startswith("oracle features")
    assert "not SFL" in summary["features"] and "oracle features" in proc.stdout
    run = summary["runs"][0]
    assert run["env_steps"] == 256 and run["features"] == summary["features"]
    assert set(run["success"]) == {"easy", "medium", "hard"} and run["landmarks"] >= 1


def test_fixed_feature_runs_get_the_fixed_feature_agent_settings_and_overrides_win():
    """``vizdoom_config(oracle=True)`` and ``vizdoom_config(fixed_encoder=True)`` (the frozen
    pretrained encoder) apply ``FIXED_FEATURE_AGENT_SETTINGS``; ``--set`` values win; a
    learned-encoder run keeps the preset's values."""
    from torchrl_sfl.agents import SFLConfig
    from torchrl_sfl.agents.config import FIXED_FEATURE_AGENT_SETTINGS
    from torchrl_sfl.evaluation.pose_diagnostics import vizdoom_config
    from torchrl_sfl.modules.oracle import ORACLE_AGENT_SETTINGS

    assert ORACLE_AGENT_SETTINGS is FIXED_FEATURE_AGENT_SETTINGS
    oracle = vizdoom_config("vizdoom-cpu-fixed", seed=0, oracle=True, feature_dim=16)
    frozen = vizdoom_config("vizdoom-cpu-fixed", seed=0, fixed_encoder=True, feature_dim=16)
    for name, value in ORACLE_AGENT_SETTINGS.items():
        assert getattr(oracle, name) == value and getattr(frozen, name) == value
    assert oracle.feature_train_frames == 0 and frozen.feature_train_frames == 0
    assert vizdoom_config("vizdoom-cpu-fixed", seed=0, fixed_encoder=True, feature_dim=16,
                          overrides={"frames_per_update": 128}).frames_per_update == 128
    assert vizdoom_config("vizdoom-cpu-fixed", seed=0, oracle=True, feature_dim=16,
                          overrides={"delta_add": 0.8}).delta_add == 0.8
    learned = vizdoom_config("vizdoom-cpu-fixed", seed=0)
    preset = SFLConfig.preset("vizdoom-cpu-fixed")
    for name in ORACLE_AGENT_SETTINGS:
        assert getattr(learned, name) == getattr(preset, name)
