"""Tests of torchrl_sfl.envs.vizdoom: poses, success radius, goal frames, specs, bad input.

The engine runs from a temp working directory (it writes ``_vizdoom.ini`` to its cwd).
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("vizdoom")

from torchrl.envs import SerialEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_sfl.envs.vizdoom import ACTION_NAMES, ViZDoomGoalEnv, make_vizdoom_env  # noqa: E402

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"
TRAIN = SPTM / "D3_battle_navigation_split.wad"
needs_sptm = pytest.mark.skipif(not TRAIN.is_file(), reason=f"SPTM maps not found at {SPTM}")
SMALL = dict(rows=3, cols=3, seed=1)  # cells 96 units, centres (48 + 96 c, 48 + 96 r)


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    yield
    # the env runs the engine in its own private dir: nothing lands in the cwd
    assert not (tmp_path / "_vizdoom.ini").exists()


@pytest.fixture(scope="module")
def train_env(tmp_path_factory):
    if not TRAIN.is_file():
        pytest.skip(f"SPTM maps not found at {SPTM}")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("vizdoom_cwd"))
        env = ViZDoomGoalEnv(wad=TRAIN, seed=0)
        yield env
        env.close()


def _reset(env, start=None, goal=None):
    d = {}
    if start is not None:
        d["start_pose"] = torch.tensor(start, dtype=torch.float32)
    if goal is not None:
        d["goal_pose"] = torch.tensor(goal, dtype=torch.float32)
    return env.reset(TensorDict(d, batch_size=[]))


def _step(env, td, action=0):
    td = td.clone()
    td["action"] = torch.tensor(action)
    return env.step(td)["next"]


def _angle_err(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


@needs_sptm
@pytest.mark.parametrize("pose", [(500, 500, 0.0), (300, 900, 37.5), (1000, 1000, 359.9), (1000, 1000, -90.0),
                                  (928, 928, 180.25)])
def test_exact_pose_setting(train_env, pose):
    td = _reset(train_env, start=pose)
    x, y, a = td["pose"].tolist()
    assert (x, y) == (pose[0], pose[1])
    assert _angle_err(a, pose[2]) < 0.01
    # no momentum: a no-op step keeps the pose
    nxt = _step(train_env, td, ACTION_NAMES.index("noop"))
    assert nxt["pose"].tolist()[:2] == [pose[0], pose[1]]
    assert _angle_err(nxt["pose"][2].item(), pose[2]) < 0.01


@needs_sptm
def test_position_truncated_like_warp(train_env):
    td = _reset(train_env, start=(500.9, 700.6, 10.0))
    assert td["pose"][:2].tolist() == [500.0, 700.0]
    assert td["start_pose"][:2].tolist() == [500.0, 700.0]


@needs_sptm
@pytest.mark.parametrize("dist,expected", [(60.0, True), (62.0, True), (64.0, False), (66.0, False)])
def test_success_at_63_unit_boundary(train_env, dist, expected):
    start = (500.0, 500.0, 90.0)
    goal = (500.0 + dist, 500.0, 0.0)
    td = _reset(train_env, start=start, goal=goal)
    assert not td["success"].item() and not td["done"].item()
    nxt = _step(train_env, td, ACTION_NAMES.index("noop"))
    assert nxt["success"].item() is expected
    assert nxt["terminated"].item() is expected
    assert nxt["done"].item() is expected
    assert nxt["reward"].item() == (1.0 if expected else 0.0)
    assert not nxt["truncated"].item()


@needs_sptm
def test_warped_frame_is_rendered_at_standing_view_height(train_env):
    """A frame rendered right after a warp (the reset frame, every goal frame) is the frame the
    agent sees standing there: the same as after a no-op step. Before the view height was
    restored it looked from the floor (mean absolute difference ~24 of 255)."""
    for pose in [(700.0, 700.0, 45.0), (500.0, 500.0, 0.0), (300.0, 900.0, 37.5)]:
        td = _reset(train_env, start=pose, goal=pose)
        nxt = _step(train_env, td, ACTION_NAMES.index("noop"))
        assert nxt["pose"].tolist()[:2] == [pose[0], pose[1]]
        assert torch.equal(td["pixels"], nxt["pixels"]) and torch.equal(td["goal_pixels"], nxt["pixels"])


@needs_sptm
def test_goal_frame_is_the_frame_at_the_goal_pose(train_env):
    pose = (700.0, 700.0, 45.0)
    td = _reset(train_env, start=pose, goal=pose)
    assert torch.equal(td["goal_pixels"], td["pixels"])
    td2 = _reset(train_env, start=(1200.0, 400.0, 200.0), goal=pose)
    assert torch.equal(td2["goal_pixels"], td["goal_pixels"])
    assert not torch.equal(td2["pixels"], td2["goal_pixels"])
    assert td2["pose"][:2].tolist() == [1200.0, 400.0]
    assert td2["goal_pose"].tolist() == [700.0, 700.0, 45.0]


@needs_sptm
def test_no_goal_never_succeeds(train_env):
    td = _reset(train_env, start=(928.0, 928.0, 0.0))
    assert torch.isnan(td["goal_pose"]).all()
    assert int(td["goal_pixels"].sum()) == 0
    torch.manual_seed(0)
    roll = train_env.rollout(40, auto_reset=False, tensordict=td, break_when_any_done=False)
    assert not roll["next", "success"].any()
    assert not roll["next", "done"].any()
    assert (roll["next", "pose"][:, :2] - torch.tensor([928.0, 928.0])).abs().max() > 16  # it moved


@needs_sptm
def test_objects_removed_at_reset(train_env, tmp_path):
    _reset(train_env, start=(928.0, 928.0, 0.0))
    for _ in range(20):
        train_env._game.make_action([0.0] * 7, 4)
    names = [o.name for o in train_env._game.get_state().objects]
    assert names == ["DoomPlayer"]
    env = ViZDoomGoalEnv(wad=TRAIN, remove_objects=False)
    try:
        env.reset()
        names = [o.name for o in env._game.get_state().objects]
        assert len(names) == 5 and "DoomPlayer" in names  # four goal objects of the ACS script
    finally:
        env.close()


@needs_sptm
def test_action_repeat_and_running_speed(train_env):
    # forward from rest, 4 tics per step, always-run: about 14 units then about 31 units
    td = _reset(train_env, start=(928.0, 928.0, 0.0))
    t0 = train_env._game.get_episode_time()
    n1 = _step(train_env, td, ACTION_NAMES.index("forward"))
    assert train_env._game.get_episode_time() - t0 == 4
    n2 = _step(train_env, n1, ACTION_NAMES.index("forward"))
    d1 = n1["pose"][0].item() - 928.0
    d2 = n2["pose"][0].item() - n1["pose"][0].item()
    assert 10 < d1 < 20 and 25 < d2 < 40, (d1, d2)
    turn = _step(train_env, n2, ACTION_NAMES.index("turn_left"))
    assert turn["pose"][2].item() > 1.0 and turn["pose"][0].item() > n2["pose"][0].item()


@needs_sptm
def test_pose_outside_free_space_raises(train_env):
    with pytest.raises(ValueError, match=r"start_pose=\[-500.0, 500.0"):
        _reset(train_env, start=(-500.0, 500.0, 0.0))
    with pytest.raises(ValueError, match="goal_pose"):
        _reset(train_env, start=(500.0, 500.0, 0.0), goal=(5.0, 5.0, 0.0))  # touching the outer wall
    with pytest.raises(ValueError, match="three finite floats"):
        train_env.reset(TensorDict({"start_pose": torch.tensor([1.0, 2.0])}, batch_size=[]))


@pytest.mark.skipif(not (SPTM / "office1.wad_manymaps_test.wad").is_file(), reason="SPTM maps not found")
def test_a_start_pose_inside_a_pillar_is_refused():
    # office1 (Test-4): a sector closed by impassable two-sided lines; the ray test alone said "free"
    env = ViZDoomGoalEnv(wad=SPTM / "office1.wad_manymaps_test.wad", map="MAP05", seed=0)
    try:
        with pytest.raises(ValueError, match=r"start_pose=\[1172.0, -508.0.*not in free space"):
            _reset(env, start=(1172.0, -508.0, 0.0))
    finally:
        env.close()


def test_bad_construction_arguments(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ViZDoomGoalEnv(wad=tmp_path / "missing.wad")
    with pytest.raises(ValueError, match="frame_skip"):
        ViZDoomGoalEnv(frame_skip=0)
    with pytest.raises(ValueError, match="downsample"):
        ViZDoomGoalEnv(downsample=3)
    with pytest.raises(ValueError, match="success_radius"):
        ViZDoomGoalEnv(success_radius=0)


@needs_sptm
def test_unknown_map_name_raises():
    with pytest.raises(ValueError, match=r"map='MAP07'.*MAP01"):
        ViZDoomGoalEnv(wad=SPTM / "office2.wad_manymaps_test.wad", map="MAP07")


@needs_sptm
def test_map_name_case_insensitive():
    env = ViZDoomGoalEnv(wad=SPTM / "office2.wad_manymaps_test.wad", map="map05")
    try:
        assert env.map_name == "MAP05"
        td = _reset(env, start=(0.0, 0.0, 0.0))
        assert td["pose"][:2].tolist() == [0.0, 0.0]
    finally:
        env.close()


def test_default_generated_maze_specs_and_cleanup():
    env = ViZDoomGoalEnv()
    tmp = env._tmpdir
    try:
        assert env.maze is not None and env.map_name == "MAP01"
        assert Path(tmp, "maze.wad").is_file()
        check_env_specs(env, seed=0)
        td = env.reset()
        assert td["pixels"].shape == (3, 120, 160) and td["pixels"].dtype == torch.uint8
        assert env.action_spec.n == 7
    finally:
        env.close()
    assert env._game is None and not os.path.exists(tmp)
    env.close()  # idempotent


def test_frame_stack_shapes_and_specs():
    env = make_vizdoom_env(maze_kwargs=SMALL, seed=0)
    try:
        check_env_specs(env, seed=0)
        td = _reset(env, start=(48.0, 48.0, 0.0), goal=(144.0, 48.0, 90.0))
        assert td["pixels"].shape == (12, 120, 160)
        assert td["goal_pixels"].shape == (12, 120, 160)
        g = td["goal_pixels"]
        assert all(torch.equal(g[0:3], g[3 * i:3 * i + 3]) for i in range(4))
        assert td["is_init"].item()
        # padding at reset repeats the first frame; after a step the newest frame is last
        nxt = _step(env, td, ACTION_NAMES.index("turn_left"))
        assert torch.equal(nxt["pixels"][:9], td["pixels"][3:])
        assert not torch.equal(nxt["pixels"][9:], td["pixels"][9:])
    finally:
        env.close()
    env = make_vizdoom_env(frame_stack=2, maze_kwargs=SMALL, grayscale=True, downsample=2)
    try:
        td = env.reset()
        assert td["pixels"].shape == (2, 60, 80) and td["goal_pixels"].shape == (2, 60, 80)
        check_env_specs(env, seed=0)
    finally:
        env.close()


def test_truncation_after_max_steps():
    env = ViZDoomGoalEnv(maze_kwargs=SMALL, max_steps=5)
    try:
        td = _reset(env, start=(48.0, 48.0, 0.0), goal=(240.0, 240.0, 0.0))
        roll = env.rollout(10, auto_reset=False, tensordict=td, break_when_any_done=True)
        assert roll.shape == (5,)
        assert roll["next", "truncated"][-1].item() and not roll["next", "terminated"].any()
        assert not roll["next", "done"][:-1].any()
    finally:
        env.close()


def test_random_start_and_goal_are_free():
    env = ViZDoomGoalEnv(maze_kwargs=SMALL, random_start=True, random_goal=True, seed=3)
    try:
        geo = env.geometry
        for _ in range(3):
            td = env.reset()
            for key in ("start_pose", "goal_pose"):
                x, y, a = td[key].tolist()
                assert geo.is_free(x, y) and 0 <= a < 360
            assert td["pose"][:2].tolist() == td["start_pose"][:2].tolist()
            assert int(td["goal_pixels"].sum()) > 0
    finally:
        env.close()


def test_serial_env_per_env_start_poses():
    env = SerialEnv(2, partial(ViZDoomGoalEnv, maze_kwargs=SMALL))
    try:
        starts = torch.tensor([[48.0, 48.0, 0.0], [144.0, 144.0, 90.0]])
        goals = torch.tensor([[100.0, 48.0, 0.0], [240.0, 240.0, 0.0]])
        td = env.reset(TensorDict({"start_pose": starts, "goal_pose": goals}, batch_size=[2]))
        assert td["pose"][:, :2].tolist() == starts[:, :2].tolist()
        td["action"] = torch.zeros(2, dtype=torch.long)
        nxt = env.step(td)["next"]
        assert nxt["success"].squeeze(-1).tolist() == [True, False]  # 52 units vs 135 units away
    finally:
        env.close()


def test_evaluator_counts_success():
    from torchrl_sfl.evaluation import Evaluator, Task

    env = ViZDoomGoalEnv(maze_kwargs=SMALL)
    try:
        tasks = [Task(start=(48, 48, 0), goal=(90, 48, 0), budget=3, difficulty="near"),
                 Task(start=(48, 48, 0), goal=(240, 240, 0), budget=3, difficulty="far")]
        res = Evaluator(env, tasks).run(None, seed=0)
        assert res.difficulty_success_rates() == {"near": 1.0, "far": 0.0}
    finally:
        env.close()


def test_failed_init_cleans_up(tmp_path, monkeypatch):
    import tempfile

    tdir = tmp_path / "tmp"
    tdir.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tdir))
    bad = tmp_path / "bad.wad"
    bad.write_bytes(b"PWAD" + (0).to_bytes(4, "little") + (12).to_bytes(4, "little"))  # no lumps
    with pytest.raises(ValueError, match="no map"):
        ViZDoomGoalEnv(wad=bad)
    assert list(tdir.iterdir()) == []  # the private dir was removed


def test_parallel_env_forwards_reset_poses():
    from torchrl.envs import ParallelEnv

    env = ParallelEnv(2, partial(ViZDoomGoalEnv, maze_kwargs=SMALL))
    try:
        starts = torch.tensor([[48.0, 48.0, 0.0], [144.0, 144.0, 90.0]])
        goals = torch.tensor([[100.0, 48.0, 0.0], [240.0, 240.0, 0.0]])
        td = env.reset(TensorDict({"start_pose": starts, "goal_pose": goals}, batch_size=[2]))
        assert td["pose"][:, :2].tolist() == starts[:, :2].tolist()
        assert td["goal_pose"].tolist() == goals.tolist()
        td["action"] = torch.zeros(2, dtype=torch.long)
        assert env.step(td)["next", "success"].squeeze(-1).tolist() == [True, False]
    finally:
        env.close()


def _engine_children() -> list[str]:
    import shutil
    import subprocess

    if shutil.which("ps") is None:
        pytest.skip("ps not available to list child processes")
    out = subprocess.run(["ps", "-o", "pid=,stat=,comm=", "--ppid", str(os.getpid())],
                         capture_output=True, text=True).stdout.splitlines()
    return [line for line in out if "vizdoom" in line and " Z" not in line]


def test_close_and_del_stop_the_engine_process():
    import gc

    before = _engine_children()
    env = ViZDoomGoalEnv(maze_kwargs=SMALL)
    assert len(_engine_children()) == len(before) + 1
    env.close()
    assert _engine_children() == before
    env = ViZDoomGoalEnv(maze_kwargs=SMALL)
    del env
    gc.collect()
    assert _engine_children() == before


def test_goal_frame_stack_repeats_and_tracks_changes():
    from torchrl_sfl.transforms.frames import GoalFrameStack

    t = GoalFrameStack(4)
    g = torch.arange(12, dtype=torch.uint8).reshape(3, 2, 2)
    a = t(TensorDict({"goal_pixels": g}))["goal_pixels"]
    assert a.shape == (12, 2, 2) and all(torch.equal(a[3 * i:3 * i + 3], g) for i in range(4))
    assert t(TensorDict({"goal_pixels": g}))["goal_pixels"] is a  # reused while unchanged
    g[0] = 7  # in-place change of the goal -> recomputed
    b = t(TensorDict({"goal_pixels": g}))["goal_pixels"]
    assert b is not a and b[9, 0, 0].item() == 7
    b[0] = 1  # in-place change of the output -> not handed out again
    c = t(TensorDict({"goal_pixels": g}))["goal_pixels"]
    assert c is not b and c[0, 0, 0].item() == 7
    with pytest.raises(ValueError, match="N=0"):
        GoalFrameStack(0)


def test_default_start_pose():
    env = ViZDoomGoalEnv(maze_kwargs=SMALL, default_start=(144.0, 48.0, 180.0))
    try:
        td = env.reset()
        assert td["pose"].tolist()[:2] == [144.0, 48.0] and _angle_err(td["pose"][2].item(), 180.0) < 0.01
        td = _reset(env, start=(48.0, 48.0, 0.0))  # an explicit start wins
        assert td["pose"].tolist()[:2] == [48.0, 48.0]
    finally:
        env.close()
    with pytest.raises(ValueError, match="not both"):
        ViZDoomGoalEnv(maze_kwargs=SMALL, default_start=(48.0, 48.0, 0.0), random_start=True)
    env = ViZDoomGoalEnv(maze_kwargs=SMALL, default_start=(0.0, 0.0, 0.0))
    try:
        with pytest.raises(ValueError, match="default_start"):
            env.reset()
    finally:
        env.close()


def test_unknown_map_name_in_generated_wad_raises(tmp_path):
    from torchrl_sfl.envs.mazes import generate_maze

    wad = generate_maze(3, 3, seed=0, texture_variants=2).write_wad(tmp_path / "maze.wad")
    with pytest.raises(ValueError, match=r"map='MAP09'.*\['MAP01', 'MAP02'\]"):
        ViZDoomGoalEnv(wad=wad, map="MAP09")
    env = ViZDoomGoalEnv(wad=wad, map="map02")
    try:
        assert env.map_name == "MAP02" and env.reset()["pixels"].shape == (3, 120, 160)
    finally:
        env.close()
