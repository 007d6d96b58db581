"""Tests of MiniGridGoalEnv: bit-identity with minigrid's FullyObsWrapper, control, specs."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import torch
from minigrid.core.world_object import Door, Goal
from minigrid.envs.multiroom import MultiRoomEnv
from minigrid.wrappers import FullyObsWrapper
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import InitTracker
from torchrl.envs.utils import check_env_specs

from torchrl_sfl.envs import MiniGridGoalEnv

MINIGRID_ACTIONS = (0, 1, 2, 5)


def _lockstep(env: MiniGridGoalEnv, ref, n_steps: int, seed: int, reset_every: int = 700):
    """Steps ``env`` and the FullyObsWrapper reference on the same random actions.

    Every ``reset_every`` steps both are reset to a random free start pose. Returns the number
    of door state changes seen in the reference (to prove the doors were exercised).
    """
    rng = np.random.default_rng(seed)
    base = ref.unwrapped
    base.max_steps = 10**9
    free = env.free_cells()
    door_flips = 0
    td = None
    for t in range(n_steps):
        if t % reset_every == 0:
            while True:
                x, y = free[rng.integers(len(free))]
                if (x, y) != env.default_goal_pos:
                    break
            d = int(rng.integers(4))
            ref.reset(seed=0)
            base.agent_pos, base.agent_dir = (x, y), d
            obs = ref.observation({})
            td = env.reset(env.reset_tensordict(start=[x, y, d]))
            assert np.array_equal(obs["image"], td["pixels"].numpy())
        a = int(rng.integers(4))
        before = [base.grid.get(*p).is_open for p in env.door_positions]
        obs, *_ = ref.step(MINIGRID_ACTIONS[a])
        after = [base.grid.get(*p).is_open for p in env.door_positions]
        door_flips += sum(b != c for b, c in zip(before, after))
        td["action"] = torch.tensor(a)
        td = env.step(td)["next"]
        assert np.array_equal(obs["image"], td["pixels"].numpy()), f"step {t}: encodings differ"
        assert td["agent_pos"].tolist() == [int(v) for v in base.agent_pos]
        assert int(td["agent_dir"]) == int(base.agent_dir)
    return door_flips


def test_fourroom_layout_matches_paper():
    env = MiniGridGoalEnv(layout="fourroom")
    assert env.grid_shape == (9, 9)
    walls = env.wall_mask
    assert walls[0].all() and walls[8].all() and walls[:, 0].all() and walls[:, 8].all()
    for door in [(4, 3), (2, 4), (6, 5), (4, 7)]:
        assert not walls[door]
    # wall segments between the rooms
    assert all(walls[4, y] for y in (1, 2, 4, 5, 6))
    assert walls[1, 4] and walls[3, 4] and walls[5, 5] and walls[7, 5]
    assert len(env.free_cells()) == 49 - 9
    assert env.default_start_pose == (1, 1, 0) and env.default_goal_pos == (6, 7)
    assert env.door_positions == () and env.max_steps == 100
    td = env.reset()
    assert td["pixels"].shape == (9, 9, 3) and td["pixels"].dtype == torch.uint8
    assert td["agent_pos"].tolist() == [1, 1] and int(td["agent_dir"]) == 0


@pytest.mark.parametrize("layout", ["fourroom", "fourroom13"])
def test_fourroom_bit_identical_to_fullyobs(layout):
    env = MiniGridGoalEnv(layout=layout, max_steps=10**9)
    ref = FullyObsWrapper(env.make_minigrid_env())
    _lockstep(env, ref, n_steps=3000, seed=1)


@pytest.mark.parametrize("num_rooms,layout_seed", [(2, 3), (4, 1)])
def test_multiroom_bit_identical_to_fullyobs(num_rooms, layout_seed):
    env = MiniGridGoalEnv(layout="multiroom", num_rooms=num_rooms, layout_seed=layout_seed, max_steps=10**9)
    # Independent reference: minigrid's own MultiRoom generator (-v1 semantics) with the
    # same seed; the goal object is removed because the env does not draw the goal.
    raw = MultiRoomEnv(minNumRooms=num_rooms, maxNumRooms=num_rooms, maxRoomSize=5)
    ref = FullyObsWrapper(raw)
    ref.reset(seed=layout_seed)
    assert len(raw.rooms) == num_rooms
    assert env.default_goal_pos == tuple(int(v) for v in raw.goal_pos)
    assert env.default_start_pose == (int(raw.agent_pos[0]), int(raw.agent_pos[1]), int(raw.agent_dir))
    assert isinstance(raw.grid.get(*raw.goal_pos), Goal)
    raw.grid.set(*raw.goal_pos, None)
    doors = sorted((x, y) for x in range(25) for y in range(25) if isinstance(raw.grid.get(x, y), Door))
    assert sorted(env.door_positions) == doors and len(doors) == num_rooms - 1
    td = env.reset()
    assert np.array_equal(ref.observation({})["image"], td["pixels"].numpy())

    # ``reset(seed=...)`` regenerates the same layout, so the lockstep can reset the
    # reference by re-seeding it (and removing the goal again).
    class _Reseeded(FullyObsWrapper):
        def reset(self, **kwargs):
            out = super().reset(seed=layout_seed)
            self.unwrapped.grid.set(*self.unwrapped.goal_pos, None)
            return out

    flips = _lockstep(env, _Reseeded(raw), n_steps=3000, seed=2, reset_every=300)
    assert flips > 10, "random actions never toggled a door: the test did not exercise doors"


def test_goal_pixels_is_agent_on_goal_with_doors_open():
    env = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=5, goal_dir=2)
    ref = FullyObsWrapper(env.make_minigrid_env())
    ref.reset(seed=0)
    base = ref.unwrapped
    for x, y in env.door_positions:
        base.grid.get(x, y).is_open = True
    base.agent_pos, base.agent_dir = env.default_goal_pos, 2
    expected = ref.observation({})["image"]
    td = env.reset()
    assert np.array_equal(td["goal_pixels"].numpy(), expected)
    assert np.array_equal(env.goal_image(env.default_goal_pos).numpy(), expected)
    # doors are closed in the start observation but open in the goal image
    for x, y in env.door_positions:
        assert td["pixels"][x, y, 2] == 1 and td["goal_pixels"][x, y, 2] == 0


def test_start_and_goal_control():
    env = MiniGridGoalEnv(layout="fourroom")
    td = env.reset(TensorDict({"start_pose": torch.tensor([2, 6, 3]), "goal_pos": torch.tensor([7, 1])}, []))
    assert td["agent_pos"].tolist() == [2, 6] and int(td["agent_dir"]) == 3
    assert env.goal_pos == (7, 1)
    assert td["goal_pixels"][7, 1].tolist() == [10, 0, 0]
    assert td["goal_pixels"][6, 7].tolist() == [1, 0, 0]
    # keyword arguments work too
    td = env.reset(start_pose=[3, 3, 1], goal_pos=[1, 7])
    assert td["agent_pos"].tolist() == [3, 3] and int(td["agent_dir"]) == 1 and env.goal_pos == (1, 7)
    # requests are one-shot: the output carries -1 and a plain reset goes back to defaults
    assert td["start_pose"].tolist() == [-1, -1, -1] and td["goal_pos"].tolist() == [-1, -1]
    td = env.reset(td)
    assert td["agent_pos"].tolist() == [1, 1] and env.goal_pos == (6, 7)
    # constructor defaults
    env2 = MiniGridGoalEnv(layout="fourroom", start_pose=(5, 1, 2), goal_pos=(2, 2))
    td = env2.reset()
    assert td["agent_pos"].tolist() == [5, 1] and env2.goal_pos == (2, 2)
    assert MiniGridGoalEnv.start_key == "start_pose" and MiniGridGoalEnv.goal_key == "goal_pos"


def test_reset_keys_pass_through_transformed_env():
    env = TransformedEnv(MiniGridGoalEnv(layout="fourroom"), InitTracker())
    td = env.reset(TensorDict({"start_pose": torch.tensor([5, 7, 0]), "goal_pos": torch.tensor([6, 7])}, []))
    assert td["agent_pos"].tolist() == [5, 7] and bool(td["is_init"])


def test_termination_exactly_on_goal():
    env = MiniGridGoalEnv(layout="fourroom")
    td = env.reset(start_pose=[4, 7, 0], goal_pos=[6, 7])
    td["action"] = torch.tensor(2)
    nxt = env.step(td)["next"]
    assert nxt["agent_pos"].tolist() == [5, 7]
    assert not nxt["terminated"].item() and not nxt["success"].item() and not nxt["done"].item()
    assert nxt["reward"].item() == 0.0
    nxt["action"] = torch.tensor(2)
    nxt = env.step(nxt)["next"]
    assert nxt["agent_pos"].tolist() == [6, 7]
    assert nxt["terminated"].item() and nxt["success"].item() and nxt["done"].item()
    assert not nxt["truncated"].item() and nxt["reward"].item() == 1.0
    assert nxt["success"].shape == (1,) and nxt["success"].dtype == torch.bool

    # random rollouts: terminated <=> the agent stands on the goal cell
    torch.manual_seed(0)
    env = MiniGridGoalEnv(layout="fourroom", random_start=True)
    env.set_seed(0)
    roll = env.rollout(3000, break_when_any_done=False)
    on_goal = (roll["next", "agent_pos"] == torch.tensor([6, 7])).all(-1)
    assert torch.equal(roll["next", "terminated"].squeeze(-1), on_goal)
    assert torch.equal(roll["next", "success"].squeeze(-1), on_goal)
    assert on_goal.sum() >= 5  # random starts reach the goal now and then


@pytest.mark.parametrize("kwargs,limit",
                         [({"layout": "fourroom"}, 100), ({"layout": "multiroom", "num_rooms": 3}, 120)])
def test_truncation_at_limit(kwargs, limit):
    env = MiniGridGoalEnv(**kwargs)
    assert env.max_steps == limit

    def turn_left(td):
        td["action"] = torch.tensor(0)
        return td

    roll = env.rollout(limit + 50, policy=turn_left, break_when_any_done=True)
    assert roll.shape == (limit,)
    trunc = roll["next", "truncated"].squeeze(-1)
    assert trunc[-1] and not trunc[:-1].any()
    assert not roll["next", "terminated"].any()
    assert roll["next", "done"].squeeze(-1).tolist() == trunc.tolist()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"layout": "fourroom"},
        {"layout": "fourroom13"},
        {"layout": "multiroom", "num_rooms": 4, "layout_seed": 1},
        {"layout": "fourroom", "random_start": True},
    ],
)
def test_check_env_specs(kwargs):
    check_env_specs(MiniGridGoalEnv(**kwargs), seed=0)
    check_env_specs(TransformedEnv(MiniGridGoalEnv(**kwargs), InitTracker()), seed=0)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"num_rooms=1 .*\[2, 8\]"):
        MiniGridGoalEnv(layout="multiroom", num_rooms=1)
    with pytest.raises(ValueError, match=r"num_rooms=9 .*\[2, 8\]"):
        MiniGridGoalEnv(layout="multiroom", num_rooms=9)
    with pytest.raises(ValueError, match=r"num_rooms=None .*required"):
        MiniGridGoalEnv(layout="multiroom")
    with pytest.raises(ValueError, match="only applies to layout='multiroom'"):
        MiniGridGoalEnv(layout="fourroom", num_rooms=3)
    with pytest.raises(ValueError, match=r"unknown layout='maze'.*fourroom"):
        MiniGridGoalEnv(layout="maze")
    with pytest.raises(ValueError, match=r"start_pose=\[4, 1, 0\].*wall"):
        MiniGridGoalEnv(layout="fourroom", start_pose=(4, 1, 0))
    with pytest.raises(ValueError, match=r"goal_pos=\[9, 3\] is out of the grid.*x in \[0, 8\]"):
        MiniGridGoalEnv(layout="fourroom", goal_pos=(9, 3))
    with pytest.raises(ValueError, match=r"direction 4 is out of range"):
        MiniGridGoalEnv(layout="fourroom", start_pose=(1, 1, 4))
    with pytest.raises(ValueError, match="lies on"):
        MiniGridGoalEnv(layout="fourroom", start_pose=(6, 7, 0))
    env = MiniGridGoalEnv(layout="fourroom")
    with pytest.raises(ValueError, match=r"goal_pos=\[0, 0\].*wall"):
        env.reset(goal_pos=[0, 0])
    with pytest.raises(ValueError, match=r"must hold 3 integers"):
        env.reset(start_pose=[1, 1])
    multi = MiniGridGoalEnv(layout="multiroom", num_rooms=2, layout_seed=0)
    with pytest.raises(ValueError, match="is a door"):
        multi.reset(goal_pos=list(multi.door_positions[0]))
    with pytest.raises(ValueError, match="not reachable"):
        multi.reset(goal_pos=[1, 1])


def test_num_rooms_exact_for_every_n():
    for n in range(2, 9):
        env = MiniGridGoalEnv(layout="multiroom", num_rooms=n, layout_seed=n)
        assert len(env.door_positions) == n - 1
        assert env.max_steps == 40 * n and env.grid_shape == (25, 25)
        # the goal is reachable through the doors from the start
        assert env.default_goal_pos in set(env.free_cells())


def test_layout_seed_fixes_layout():
    a = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=7)
    b = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=7)
    c = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=8)
    assert torch.equal(a.reset()["pixels"], b.reset()["pixels"])
    assert not torch.equal(a.static_encoding(), c.static_encoding())


def test_seeding_reproducible():
    def run(seed):
        env = MiniGridGoalEnv(layout="fourroom", random_start=True)
        env.set_seed(seed)
        torch.manual_seed(seed)
        return env.rollout(300, break_when_any_done=False)

    r1, r2, r3 = run(3), run(3), run(4)
    assert torch.equal(r1["next", "pixels"], r2["next", "pixels"])
    assert not torch.equal(r1["next", "pixels"], r3["next", "pixels"])


def test_serial_env_batched_with_per_env_starts():
    env = SerialEnv(3, partial(MiniGridGoalEnv, layout="fourroom"))
    check_env_specs(env, seed=0)
    starts = torch.tensor([[1, 1, 0], [5, 7, 0], [2, 6, 1]])
    td = env.reset(TensorDict({"start_pose": starts, "goal_pos": torch.tensor([[6, 7]] * 3)}, [3]))
    assert td["agent_pos"].tolist() == starts[:, :2].tolist()
    roll = env.rollout(120, auto_reset=False, tensordict=td, break_when_any_done=False)
    assert roll.shape == (3, 120)
    assert roll["next", "done"].any()  # truncation at 100 at the latest
    env.close()


def test_parallel_env_runs_and_forwards_reset_keys():
    env = ParallelEnv(2, partial(MiniGridGoalEnv, layout="multiroom", num_rooms=2, layout_seed=0))
    try:
        free = MiniGridGoalEnv(layout="multiroom", num_rooms=2, layout_seed=0).free_cells()
        starts = torch.tensor([[*free[0], 0], [*free[3], 2]])
        td = env.reset(TensorDict({"start_pose": starts}, [2]))
        assert td["agent_pos"].tolist() == starts[:, :2].tolist()
        roll = env.rollout(20, auto_reset=False, tensordict=td, break_when_any_done=False)
        assert roll.shape == (2, 20) and roll["next", "pixels"].shape == (2, 20, 25, 25, 3)
    finally:
        env.close()


def test_helpers():
    env = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=2)
    free = env.free_cells()
    assert len(free) == len(set(free)) and all(not env.wall_mask[c] for c in free)
    assert not set(env.door_positions) & set(free)
    enc_open = env.static_encoding(doors_open=True)
    for x, y in env.door_positions:
        assert enc_open[x, y, 0] == 4 and enc_open[x, y, 2] == 0
    assert (env.static_encoding()[..., 0] != 10).all()  # no agent in the static grid


def test_terminate_on_goal_false_runs_on_over_the_goal():
    # FourRoom: start (5, 7) facing +x, goal (6, 7): forward reaches it, a turn and forward leave it
    for terminate in (True, False):
        env = MiniGridGoalEnv(layout="fourroom", terminate_on_goal=terminate, max_steps=4)
        td = env.reset(env.reset_tensordict(start=[5, 7, 0], goal=[6, 7]))
        td["action"] = torch.tensor(2)
        out = env.step(td)["next"]
        assert bool(out["success"]) and float(out["reward"]) == 1.0
        assert bool(out["terminated"]) is terminate and bool(out["done"]) is terminate
        if terminate:
            continue
        assert out["agent_pos"].tolist() == [6, 7] and bool(out["pixels"].eq(td["goal_pixels"]).all())
        dones, pos = [], []
        for a in (1, 1, 2):  # turn twice (face -x), step back off the goal; the 4th step truncates
            td = out.clone()
            td["action"] = torch.tensor(a)
            out = env.step(td)["next"]
            dones.append((bool(out["terminated"]), bool(out["truncated"])))
            pos.append(out["agent_pos"].tolist())
        assert pos == [[6, 7], [6, 7], [5, 7]] and dones == [(False, False), (False, False), (False, True)]
    with pytest.raises(ValueError, match="terminate_on_goal"):
        MiniGridGoalEnv(layout="fourroom", terminate_on_goal="no")
