"""Tests of the Evaluator, per-seed results and aggregation over seeds."""

from __future__ import annotations

import math
from functools import partial

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.transforms import InitTracker
from torchrl.envs.utils import RandomPolicy

from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation import EvalResult, Evaluator, Task, aggregate, format_mean_se, mean_se


def _constant_policy(action: int):
    def policy(td: TensorDictBase) -> TensorDictBase:
        td.set("action", torch.full(td.batch_size, action, dtype=torch.int64))
        return td

    return policy


EASY = Task(start=[1, 1, 0], goal=[6, 7], budget=10, difficulty="easy", name="e0")
EASY2 = Task(start=[1, 2, 0], goal=[6, 7], budget=10, difficulty="easy", name="e1")
HARD = Task(start=[1, 3, 0], goal=[6, 7], budget=10, difficulty="hard", name="h0")


def test_aggregate_hand_made_mean_and_se_exact():
    # seed 0: easy 4/4 (tasks 2/2, 2/2), hard 0/2; seed 1: easy 2/4, hard 1/2; seed 2: easy 0/4, hard 2/2
    results = [
        EvalResult(0, [EASY, EASY2, HARD], [[True, True], [True, True], [False, False]],
                   [[3, 5], [4, 4], [None, None]]),
        EvalResult(1, [EASY, EASY2, HARD], [[True, False], [False, True], [True, False]],
                   [[2, None], [None, 6], [9, None]]),
        EvalResult(2, [EASY, EASY2, HARD], [[False, False], [False, False], [True, True]]),
    ]
    assert results[1].difficulty_success_rates() == {"easy": 0.5, "hard": 0.5}
    assert results[1].task_success_rates() == [0.5, 0.5, 0.5]
    table = aggregate(results)
    assert table.difficulties == ["easy", "hard"]
    assert table.per_seed == {"easy": [1.0, 0.5, 0.0], "hard": [0.0, 0.5, 1.0]}
    assert table.mean["easy"] == pytest.approx(0.5) and table.mean["hard"] == pytest.approx(0.5)
    # std([1, .5, 0], ddof=1) = 0.5, SE = 0.5 / sqrt(3)
    assert table.se["easy"] == pytest.approx(0.5 / math.sqrt(3), abs=1e-12)
    assert table.task_mean == pytest.approx([0.5, 0.5, 0.5])
    assert table.task_se[0] == pytest.approx(0.5 / math.sqrt(3))
    # steps-to-success pooled over successful episodes: easy 3,5,4,4,2,6 ; hard 9 (seed 2 has none)
    assert table.steps_mean["easy"] == pytest.approx(24 / 6)
    assert table.steps_mean["hard"] == pytest.approx(9.0)
    assert table.episodes == {"easy": 4, "hard": 2}
    md = table.to_markdown()
    assert "| easy | 2 | 4 | 3 | 50.0 ± 28.9 | 4.0 |" in md
    assert str(table) == md
    assert "| h0 | hard | 10 | 50.0 ± 28.9 | 3 |" in table.to_markdown(per_task=True)
    assert table.cell("hard") == "50.0 ± 28.9"


def test_mean_se_and_format():
    assert mean_se([0.2, 0.4]) == (pytest.approx(0.3), pytest.approx(0.1))
    m, s = mean_se([0.7])
    assert m == 0.7 and math.isnan(s)
    assert format_mean_se(0.7, s) == "70.0"
    assert format_mean_se(0.123, 0.0456) == "12.3 ± 4.6"
    with pytest.raises(ValueError):
        mean_se([])


def test_aggregate_rejects_mismatched_tasks_and_bad_inputs():
    r0 = EvalResult(0, [EASY], [[True]])
    r1 = EvalResult(1, [HARD], [[True]])
    with pytest.raises(ValueError, match="different tasks"):
        aggregate([r0, r1])
    with pytest.raises(ValueError, match="at least one"):
        aggregate([])
    with pytest.raises(ValueError, match="budget=0"):
        Task(start=[1, 1, 0], goal=[6, 7], budget=0)
    env = MiniGridGoalEnv(layout="fourroom")
    with pytest.raises(ValueError, match="episodes_per_task=0"):
        Evaluator(env, [EASY], episodes_per_task=0)
    with pytest.raises(ValueError, match="tasks is empty"):
        Evaluator(env, [])
    with pytest.raises(ValueError, match="success_key='reached' is not an output"):
        Evaluator(env, [EASY], success_key="reached")


def test_evaluator_deterministic_policy_exact():
    env = MiniGridGoalEnv(layout="fourroom")
    # from (3, 7) facing +x, three forwards pass the doorway (4, 7) and reach (6, 7)
    tasks = [
        Task(start=[3, 7, 0], goal=[6, 7], budget=3, difficulty="reach"),
        Task(start=[3, 7, 0], goal=[6, 7], budget=2, difficulty="short"),
        Task(start=[3, 7, 2], goal=[6, 7], budget=20, difficulty="wrong_way"),
    ]
    res = Evaluator(env, tasks, episodes_per_task=3).run(_constant_policy(2), seed=0)
    assert res.success == [[True] * 3, [False] * 3, [False] * 3]
    assert res.steps == [[3] * 3, [None] * 3, [None] * 3]
    assert res.difficulty_success_rates() == {"reach": 1.0, "short": 0.0, "wrong_way": 0.0}
    assert res.success_rate == pytest.approx(1 / 3)


def test_evaluator_batched_serial_env_matches_single_env():
    tasks = [
        Task(start=[3, 7, 0], goal=[6, 7], budget=3, difficulty="reach"),
        Task(start=[3, 7, 0], goal=[6, 7], budget=2, difficulty="short"),
    ]
    single = Evaluator(MiniGridGoalEnv(layout="fourroom"), tasks, episodes_per_task=5).run(
        _constant_policy(2), seed=0
    )
    benv = SerialEnv(2, partial(MiniGridGoalEnv, layout="fourroom"))
    ev = Evaluator(benv, tasks, episodes_per_task=5)
    assert ev.num_envs == 2
    batched = ev.run(_constant_policy(2), seed=0)
    assert batched.success == single.success and batched.steps == single.steps
    benv.close()


def test_evaluator_pack_tasks_runs_different_tasks_per_env_exactly():
    # three budget-3 tasks with different starts and outcomes, one budget-2 task: packed into
    # batches of 2 envs (the budget-3 group needs a padded second batch), the result must equal
    # the one-env evaluator task by task, and the pad episode must not be counted.
    tasks = [
        Task(start=[3, 7, 0], goal=[6, 7], budget=3, difficulty="reach"),  # 3 forwards: success
        Task(start=[3, 7, 2], goal=[6, 7], budget=3, difficulty="wrong_way"),
        Task(start=[3, 7, 0], goal=[6, 7], budget=2, difficulty="short"),
        Task(start=[4, 7, 0], goal=[6, 7], budget=3, difficulty="near"),  # 2 forwards
    ]
    single = Evaluator(MiniGridGoalEnv(layout="fourroom"), tasks, episodes_per_task=1).run(
        _constant_policy(2), seed=0
    )
    assert single.success == [[True], [False], [False], [True]]
    benv = SerialEnv(2, partial(MiniGridGoalEnv, layout="fourroom"))
    packed = Evaluator(benv, tasks, episodes_per_task=1, pack_tasks=True).run(_constant_policy(2), seed=0)
    assert packed.success == single.success
    assert packed.steps == [[3], [None], [None], [2]]
    # the callback sees each batch's tasks, its rollout and the mask of in-episode steps
    seen = []
    Evaluator(benv, tasks, pack_tasks=True).run(
        _constant_policy(2), seed=0,
        callback=lambda ts, ro, m: seen.append(([t and t.difficulty for t in ts], ro.shape, m.sum(1).tolist())),
    )
    assert [x[0] for x in seen] == [["reach", "wrong_way"], ["near", None], ["short", None]]
    assert seen[0][1][0] == 2 and seen[0][2] == [3, 3] and seen[1][2] == [2, 2]  # 'near' ends at step 2
    # episodes_per_task > 1 fills each task's row with its own episodes only
    twice = Evaluator(benv, tasks, episodes_per_task=2, pack_tasks=True).run(_constant_policy(2), seed=0)
    assert twice.success == [[True] * 2, [False] * 2, [False] * 2, [True] * 2]
    benv.close()
    with pytest.raises(ValueError, match="pack_tasks=True needs a batched env"):
        Evaluator(MiniGridGoalEnv(layout="fourroom"), tasks, pack_tasks=True)


def test_evaluator_batched_counts_only_first_episode_per_env():
    # goal two forwards away; the env is not auto-reset, so after success the agent keeps
    # walking; the evaluator must stop counting at the first done of each env.
    benv = SerialEnv(2, partial(MiniGridGoalEnv, layout="fourroom"))
    tasks = [Task(start=[4, 7, 0], goal=[6, 7], budget=10)]
    res = Evaluator(benv, tasks, episodes_per_task=3).run(_constant_policy(2), seed=0)
    assert res.success == [[True] * 3] and res.steps == [[2] * 3]
    benv.close()


def test_stateful_policy_sees_is_init_each_episode():
    env = TransformedEnv(MiniGridGoalEnv(layout="fourroom"), InitTracker())
    seen = []

    def policy(td):
        seen.append(bool(td["is_init"]))
        td["action"] = torch.tensor(0)
        return td

    tasks = [Task(start=[1, 1, 0], goal=[6, 7], budget=4), Task(start=[2, 2, 0], goal=[6, 7], budget=3)]
    ev = Evaluator(env, tasks, episodes_per_task=2)
    assert ev.start_key == "start_pose" and ev.goal_key == "goal_pos"
    ev.run(policy, seed=0)
    assert seen == [True, False, False, False] * 2 + [True, False, False] * 2


def test_random_policy_reproducible_and_caller_rng_untouched():
    env = MiniGridGoalEnv(layout="fourroom")
    tasks = [Task(start=[5, 7, 0], goal=[6, 7], budget=6, difficulty="near")]
    ev = Evaluator(env, tasks, episodes_per_task=30)
    policy = RandomPolicy(env.action_spec)
    torch.manual_seed(123)
    state = torch.get_rng_state()
    a, b, c = ev.run(policy, seed=1), ev.run(policy, seed=1), ev.run(policy, seed=2)
    assert torch.equal(torch.get_rng_state(), state)
    assert a.success == b.success and a.steps == b.steps
    assert a.success != c.success
    assert 0 < a.success_rate < 1  # random actions sometimes reach an adjacent goal


def test_explicit_keys_and_missing_keys_error():
    env = MiniGridGoalEnv(layout="fourroom")
    ev = Evaluator(env, [EASY], start_key="start_pose", goal_key="goal_pos")
    assert ev.start_key == "start_pose"
    from torchrl.envs import GymEnv

    plain = GymEnv("CartPole-v1")  # a torchrl env with no start/goal reset keys
    with pytest.raises(ValueError, match="cannot find the env's reset keys"):
        Evaluator(plain, [EASY])


NEAR = [
    Task(start=[5, 7, 0], goal=[6, 7], budget=6, difficulty="adjacent"),
    Task(start=[4, 7, 0], goal=[6, 7], budget=6, difficulty="two"),
    Task(start=[3, 7, 0], goal=[6, 7], budget=8, difficulty="three"),
]


def _fourroom(n: int | None = None):
    make = partial(MiniGridGoalEnv, layout="fourroom")
    return make() if n is None else SerialEnv(n, make)


def test_random_actions_give_the_same_episodes_packed_or_one_at_a_time():
    # random actions are drawn per episode: one env, a packed batch (of one task's episodes or of
    # several tasks), one at a time beside a batched env, and the measured choice all play the same
    # episodes, including the episodes of padded batches
    want = Evaluator(_fourroom(), NEAR, episodes_per_task=5).run(None, seed=3)
    assert 0 < want.success_rate < 1
    benv, single = _fourroom(3), _fourroom()
    runs = {
        "RandomPolicy": Evaluator(single, NEAR, episodes_per_task=5).run(RandomPolicy(single.action_spec), seed=3),
        "packed": Evaluator(benv, NEAR, episodes_per_task=5, pack=True).run(None, seed=3),
        "packed tasks": Evaluator(benv, NEAR, episodes_per_task=5, pack=True, pack_tasks=True).run(None, seed=3),
        "one at a time": Evaluator(benv, NEAR, episodes_per_task=5, pack=False, single_env=single).run(None, seed=3),
    }
    measured = Evaluator(benv, NEAR, episodes_per_task=5, pack_tasks=True, single_env=single)
    runs["measured"] = measured.run(None, seed=3)
    benv.close()
    for name, got in runs.items():
        assert got.success == want.success and got.steps == want.steps, name
    schedule = measured.last_schedule
    assert schedule["mode"] == "measured" and schedule["chosen"] in ("single", "packed")
    assert 0 < schedule["packed_s_per_step"] < math.inf and 0 < schedule["single_s_per_step"] < math.inf
    other = Evaluator(_fourroom(), NEAR, episodes_per_task=5).run(None, seed=4)
    assert other.success != want.success


def test_auto_packs_other_policies_and_pack_false_runs_them_one_at_a_time():
    seen = []

    def policy(td):
        seen.append(tuple(td.batch_size))
        return _constant_policy(2)(td)

    benv, single = _fourroom(2), _fourroom()
    tasks = NEAR[1:]
    auto = Evaluator(benv, tasks, episodes_per_task=2, single_env=single).run(policy, seed=0)
    assert set(seen) == {(2,)}
    seen.clear()
    alone = Evaluator(benv, tasks, episodes_per_task=2, pack=False, single_env=single).run(policy, seed=0)
    assert set(seen) == {()}
    assert alone.success == auto.success == [[True] * 2] * 2
    assert alone.steps == auto.steps == [[2, 2], [3, 3]]
    benv.close()


def test_pack_arguments_are_checked():
    benv, single = _fourroom(2), _fourroom()
    with pytest.raises(ValueError, match="pack='yes'"):
        Evaluator(benv, NEAR, pack="yes")
    with pytest.raises(ValueError, match="pack=True needs a batched env"):
        Evaluator(single, NEAR, pack=True)
    with pytest.raises(ValueError, match="needs single_env"):
        Evaluator(benv, NEAR, pack=False)
    with pytest.raises(ValueError, match="must be an unbatched env beside a batched env"):
        Evaluator(benv, NEAR, single_env=benv)
    with pytest.raises(ValueError, match="must be an unbatched env beside a batched env"):
        Evaluator(single, NEAR, single_env=_fourroom())
    assert Evaluator(single, NEAR, pack=False).run(None, seed=0).success  # an unbatched env runs alone anyway
    benv.close(raise_if_closed=False)


def test_episode_random_actions_depend_only_on_the_episode():
    from torchrl_sfl.evaluation.evaluator import episode_seed, random_action_sequences

    spec = _fourroom().full_action_spec
    torch.manual_seed(5)
    state = torch.get_rng_state()
    a = random_action_sequences(spec, seed=1, episodes=[(0, 0), (2, 1)], steps=7)
    b = random_action_sequences(spec, seed=1, episodes=[(2, 1)], steps=7)
    assert torch.equal(torch.get_rng_state(), state)
    assert a.batch_size == (2, 7) and torch.equal(a["action"][1], b["action"][0])
    assert not torch.equal(a["action"][0], a["action"][1])
    assert episode_seed(1, 2, 1) != episode_seed(2, 2, 1)
    with pytest.raises(ValueError, match="episode=-1"):
        episode_seed(0, 0, -1)
    with pytest.raises(ValueError, match="Composite"):
        random_action_sequences(spec["action"], seed=0, episodes=[(0, 0)], steps=3)
