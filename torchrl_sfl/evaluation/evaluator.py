"""Success-rate evaluation of goal-conditioned policies over start-goal tasks.

The papers report, per difficulty level, the fraction of episodes in which the agent reaches
the goal within a step budget, averaged over training seeds (SFL: Tables 1-2, MiniGrid
curves; mean and standard error over 5 or 15 seeds). :class:`Evaluator` runs one seed's
evaluation of a policy; :func:`aggregate` combines several seeds into an :class:`EvalTable`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, TensorSpec
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type

__all__ = ["Task", "EvalResult", "EvalTable", "Evaluator", "aggregate", "mean_se", "format_mean_se",
           "episode_seed", "random_action_sequences"]

#: ``pack="auto"`` with random actions packs the rest only if a packed step measured below this
#: fraction of a single-episode step.
_PACK_MARGIN = 0.8


@dataclass(frozen=True)
class Task:
    """One start-goal pair with a step budget.

    Args:
        start: start pose in the env's format (MiniGrid ``[x, y, dir]``; ViZDoom its pose).
        goal: goal in the env's format (MiniGrid ``[x, y]``).
        budget: maximum number of agent steps for an episode (>= 1).
        difficulty: label used to group tasks in tables (e.g. ``"easy"``).
        name: optional label of the task (defaults to ``"<difficulty>/<index>"`` in tables).

    Example:
        >>> Task(start=[1, 1, 0], goal=[6, 7], budget=100, difficulty="fourroom").budget
        100
    """

    start: Sequence[float]
    goal: Sequence[float]
    budget: int
    difficulty: str = "default"
    name: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.budget, bool) or not isinstance(self.budget, int) or self.budget < 1:
            raise ValueError(f"budget={self.budget!r} must be an int >= 1")
        object.__setattr__(self, "start", tuple(self.start))
        object.__setattr__(self, "goal", tuple(self.goal))


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std with ddof=1 over sqrt(n)); SE is NaN for n == 1.

    Example:
        >>> m, se = mean_se([0.25, 0.5, 0.75])
        >>> round(m, 6), round(se, 6)
        (0.5, 0.144338)
    """
    n = len(values)
    if n == 0:
        raise ValueError("mean_se needs at least one value")
    mean = math.fsum(values) / n
    if n == 1:
        return mean, float("nan")
    var = math.fsum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def format_mean_se(mean: float, se: float, *, percent: bool = True, digits: int = 1) -> str:
    """``"58.0 ± 3.1"`` (percent by default); a NaN SE prints as the mean alone."""
    scale = 100.0 if percent else 1.0
    if math.isnan(mean):
        return "n/a"
    if math.isnan(se):
        return f"{mean * scale:.{digits}f}"
    return f"{mean * scale:.{digits}f} ± {se * scale:.{digits}f}"


@dataclass
class EvalResult:
    """One seed's evaluation: success and steps-to-success of every episode of every task.

    Attributes:
        seed: the seed passed to :meth:`Evaluator.run`.
        tasks: the evaluated tasks, in order.
        success: ``success[i][k]`` is whether episode ``k`` of task ``i`` reached the goal.
        steps: ``steps[i][k]`` is the number of agent steps until success, ``None`` on failure.
    """

    seed: int
    tasks: tuple[Task, ...]
    success: list[list[bool]]
    steps: list[list[int | None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.tasks = tuple(self.tasks)
        if len(self.success) != len(self.tasks):
            raise ValueError(
                f"success has {len(self.success)} rows for {len(self.tasks)} tasks; need one per task"
            )
        if not self.steps:
            self.steps = [[None] * len(row) for row in self.success]

    def task_success_rates(self) -> list[float]:
        """Success rate of each task (fraction of its episodes)."""
        return [sum(row) / len(row) if row else float("nan") for row in self.success]

    def difficulties(self) -> list[str]:
        """Difficulty labels in order of first appearance."""
        return list(dict.fromkeys(t.difficulty for t in self.tasks))

    def difficulty_success_rates(self) -> dict[str, float]:
        """Success rate per difficulty: fraction of all its episodes that succeeded."""
        out = {}
        for diff in self.difficulties():
            eps = [s for t, row in zip(self.tasks, self.success) if t.difficulty == diff for s in row]
            out[diff] = sum(eps) / len(eps) if eps else float("nan")
        return out

    @property
    def success_rate(self) -> float:
        """Fraction of all episodes that succeeded."""
        eps = [s for row in self.success for s in row]
        return sum(eps) / len(eps) if eps else float("nan")


@dataclass
class EvalTable:
    """Success rates aggregated over seeds (see :func:`aggregate`).

    Attributes:
        difficulties: difficulty labels, in order.
        tasks: the tasks (identical in every seed).
        seeds: the seeds aggregated.
        per_seed: ``per_seed[diff]`` lists the success rate of each seed.
        mean, se: per difficulty, mean and standard error of the per-seed success rates.
        task_mean, task_se: the same per task.
        steps_mean: per difficulty, mean steps-to-success over all successful episodes of all
            seeds (NaN when none succeeded).
        episodes: per difficulty, episodes per seed.
    """

    difficulties: list[str]
    tasks: tuple[Task, ...]
    seeds: list[int]
    per_seed: dict[str, list[float]]
    mean: dict[str, float]
    se: dict[str, float]
    task_mean: list[float]
    task_se: list[float]
    steps_mean: dict[str, float]
    episodes: dict[str, int]

    def cell(self, difficulty: str, *, percent: bool = True, digits: int = 1) -> str:
        """``"mean ± SE"`` of one difficulty, as in the paper's tables."""
        if difficulty not in self.mean:
            raise ValueError(f"difficulty={difficulty!r} is unknown; choose one of {self.difficulties}")
        return format_mean_se(self.mean[difficulty], self.se[difficulty], percent=percent, digits=digits)

    def to_markdown(self, *, per_task: bool = False, digits: int = 1) -> str:
        """A markdown table: per difficulty (or per task with ``per_task=True``)."""
        n = len(self.seeds)
        if per_task:
            lines = [
                "| task | difficulty | budget | success % (mean ± SE) | seeds |",
                "|---|---|---|---|---|",
            ]
            for i, t in enumerate(self.tasks):
                name = t.name or f"{t.difficulty}/{i}"
                cell = format_mean_se(self.task_mean[i], self.task_se[i], digits=digits)
                lines.append(f"| {name} | {t.difficulty} | {t.budget} | {cell} | {n} |")
            return "\n".join(lines)
        lines = [
            "| difficulty | tasks | episodes/seed | seeds | success % (mean ± SE) | steps to success |",
            "|---|---|---|---|---|---|",
        ]
        for diff in self.difficulties:
            n_tasks = sum(t.difficulty == diff for t in self.tasks)
            steps = self.steps_mean[diff]
            steps_s = "n/a" if math.isnan(steps) else f"{steps:.1f}"
            lines.append(
                f"| {diff} | {n_tasks} | {self.episodes[diff]} | {n} | {self.cell(diff, digits=digits)} | {steps_s} |"
            )
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.to_markdown()


def aggregate(results: Sequence[EvalResult], *, match_tasks: bool = True) -> EvalTable:
    """Combine per-seed results into mean and standard error over seeds.

    Each seed contributes one success rate per difficulty (and per task); the table reports
    their mean and standard error (``std(ddof=1) / sqrt(n_seeds)``; NaN for a single seed).

    Args:
        results: one :class:`EvalResult` per seed.
        match_tasks: require identical task lists in every seed (default). ``False`` only
            requires the same number of tasks with the same difficulties, for protocols whose
            tasks change with the seed (e.g. one MultiRoom layout per seed); the table then
            lists the first seed's tasks.

    Example:
        >>> t = Task(start=[1, 1, 0], goal=[6, 7], budget=10)
        >>> r1 = EvalResult(seed=0, tasks=[t], success=[[True, False]])
        >>> r2 = EvalResult(seed=1, tasks=[t], success=[[True, True]])
        >>> table = aggregate([r1, r2])
        >>> table.mean["default"], table.se["default"]
        (0.75, 0.25)
    """
    results = list(results)
    if not results:
        raise ValueError("aggregate needs at least one EvalResult")
    tasks = results[0].tasks
    for r in results[1:]:
        if not match_tasks:
            if [t.difficulty for t in r.tasks] != [t.difficulty for t in tasks]:
                raise ValueError(
                    f"results of seeds {results[0].seed} and {r.seed} have different task "
                    "difficulties; even with match_tasks=False they must line up"
                )
            continue
        if r.tasks != tasks:
            raise ValueError(
                f"results of seeds {results[0].seed} and {r.seed} evaluate different tasks; "
                "aggregate only runs of the same task list"
            )
    difficulties = results[0].difficulties()
    per_seed = {d: [r.difficulty_success_rates()[d] for r in results] for d in difficulties}
    mean, se = {}, {}
    for d, vals in per_seed.items():
        mean[d], se[d] = mean_se(vals)
    task_rates = [r.task_success_rates() for r in results]
    task_mean, task_se = [], []
    for i in range(len(tasks)):
        m, s = mean_se([rates[i] for rates in task_rates])
        task_mean.append(m)
        task_se.append(s)
    steps_mean, episodes = {}, {}
    for d in difficulties:
        idx = [i for i, t in enumerate(tasks) if t.difficulty == d]
        steps = [
            s for r in results for i in idx for s, ok in zip(r.steps[i], r.success[i]) if ok and s is not None
        ]
        steps_mean[d] = sum(steps) / len(steps) if steps else float("nan")
        episodes[d] = sum(len(results[0].success[i]) for i in idx)
    return EvalTable(
        difficulties=difficulties,
        tasks=tasks,
        seeds=[r.seed for r in results],
        per_seed=per_seed,
        mean=mean,
        se=se,
        task_mean=task_mean,
        task_se=task_se,
        steps_mean=steps_mean,
        episodes=episodes,
    )


def _class_attr(env: EnvBase, name: str):
    """Find a class attribute (``start_key``) through TransformedEnv and batched-env wrappers."""
    e = env
    for _ in range(16):
        value = getattr(type(e), name, None)
        if isinstance(value, str):
            return value
        if isinstance(e, TransformedEnv):
            e = e.base_env
            continue
        if isinstance(e, BatchedEnvBase):
            fn = e.create_env_fn[0]
            while isinstance(fn, partial):
                fn = fn.func
            value = getattr(fn, name, None)
            return value if isinstance(value, str) else None
        return None
    return None


EpisodeId = tuple[int, int]  # (task index, episode index within the task)


def episode_seed(seed: int, task: int, episode: int) -> int:
    """The seed of one evaluation episode's random actions, whatever episodes run beside it.

    Args:
        seed: the evaluation seed (:meth:`Evaluator.run`).
        task: the task's index in the evaluator's task list.
        episode: the episode's index among that task's episodes.

    Example:
        >>> episode_seed(0, 1, 2) == episode_seed(0, 1, 2) != episode_seed(0, 2, 1)
        True
    """
    for name, value, low in (("seed", seed, None), ("task", task, 0), ("episode", episode, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
            raise ValueError(f"{name}={value!r} must be an int" + ("" if low is None else f" >= {low}"))
    entropy = [seed % 2**64, task, episode]  # SeedSequence takes non-negative integers
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint64)[0] >> 1)


def random_action_sequences(spec: TensorSpec, *, seed: int, episodes: Sequence[EpisodeId],
                            steps: int) -> TensorDictBase:
    """Uniform random actions for whole episodes, each drawn from its own :func:`episode_seed`.

    Args:
        spec: one env's (unbatched) full action spec, a ``Composite``.
        seed: the evaluation seed.
        episodes: ``(task, episode)`` indices.
        steps: actions per episode (the budget).

    Returns:
        a ``(len(episodes), steps)`` TensorDict of the spec's action entries. The torch RNG
        is left as it was.

    Example:
        >>> from torchrl.data import Categorical, Composite
        >>> spec = Composite(action=Categorical(4))
        >>> a = random_action_sequences(spec, seed=0, episodes=[(0, 0), (0, 1), (0, 0)], steps=5)
        >>> a["action"].shape, torch.equal(a["action"][0], a["action"][2])
        (torch.Size([3, 5]), True)
    """
    if not isinstance(spec, Composite):
        raise ValueError(f"spec must be the env's full action spec (a Composite); got {type(spec).__name__}")
    if not episodes or steps < 1:
        raise ValueError(f"need at least one episode and steps >= 1; got {len(episodes)} episodes, steps={steps}")
    drawn = []
    for task, episode in episodes:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(episode_seed(seed, task, episode))
            drawn.append(spec.rand(torch.Size([steps])))
    return torch.stack(drawn)


class _ReplayActions:
    """A policy that plays pre-drawn actions (row ``j`` in env ``j``), one step per call."""

    def __init__(self, actions: TensorDictBase, *, batched: bool) -> None:
        self._leaves = list(actions.items(True, True))
        self._batched = batched
        self._t = 0

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        t, self._t = self._t, self._t + 1
        for key, value in self._leaves:
            td.set(key, value[:, t] if self._batched else value[0, t])
        return td


def _is_random(policy) -> bool:
    """Random actions: ``None`` or torchrl's ``RandomPolicy`` (run as per-episode draws)."""
    return policy is None or isinstance(policy, RandomPolicy)


def _check_output(env: EnvBase, success_key: str) -> None:
    """A ``ValueError`` unless ``success_key`` is an output of ``env``."""
    out_keys = set(env.full_observation_spec.keys(True, True)) | set(env.full_done_spec.keys(True, True))
    if success_key not in out_keys:
        raise ValueError(
            f"success_key={success_key!r} is not an output of the env; its outputs are {sorted(map(str, out_keys))}"
        )


def _check_pack(pack, env: EnvBase, single_env: EnvBase | None) -> None:
    """A ``ValueError`` for a ``pack`` / ``single_env`` pair that cannot run (see :class:`Evaluator`)."""
    batched = len(env.batch_size) > 0
    if not isinstance(pack, (bool, str)) or pack not in (True, False, "auto"):
        raise ValueError(f"pack={pack!r}: use True, False or 'auto'")
    if single_env is not None and (not batched or len(single_env.batch_size)):
        raise ValueError(
            f"single_env (batch_size={tuple(single_env.batch_size)}) must be an unbatched env beside a "
            f"batched env (env.batch_size={tuple(env.batch_size)})"
        )
    if pack is True and not batched:
        raise ValueError("pack=True needs a batched env (SerialEnv/ParallelEnv); this env is unbatched")
    if pack is False and batched and single_env is None:
        raise ValueError("pack=False with a batched env needs single_env=... (an unbatched env) to run on")


class Evaluator:
    """Runs a goal-conditioned policy on a list of tasks and measures success.

    For each task and episode the evaluator builds a reset tensordict holding the task's
    start under the env's ``start_key`` and its goal under ``goal_key`` (class attributes of
    the env, e.g. ``MiniGridGoalEnv.start_key == "start_pose"``), calls ``env.reset(td)`` and
    then ``env.rollout(max_steps=task.budget, policy=policy, auto_reset=False,
    tensordict=td, break_when_any_done=True)``. An episode succeeds if ``success_key`` is
    true at any step; steps-to-success is the index of the first such step plus one.

    Stateful policies (recurrent state, landmark paths) must be reset per episode from the
    ``"is_init"`` key written by torchrl's :class:`~torchrl.envs.InitTracker`: give the
    evaluator an env wrapped with it. Stateless policies work on any env.

    A batched env (``SerialEnv``, or a ``ParallelEnv`` whose specs list the start and goal
    keys) runs ``batch_size`` episodes of a task at once (packed); each env's episode counts
    until its first done. ``ParallelEnv`` only forwards reset keys present in its specs, so it is
    refused otherwise (a silent fallback to the default start/goal would corrupt the table).
    With ``pack_tasks=True`` the batch holds episodes of *different* tasks of one budget
    (each env its own start and goal), so protocols with one episode per task (ViZDoom's
    50 pairs per level) also fill the batch; the policy must keep its goal per env.

    Random actions (``policy=None`` or a ``RandomPolicy``) are drawn per episode from
    :func:`episode_seed` (:func:`random_action_sequences`), so an episode is the same whether it
    runs alone or packed, beside whichever others. Packing amortises a policy's forward pass
    over the batch but costs the batched env's per-step bookkeeping, so for random actions it
    does not always pay: with ``pack="auto"`` and an unbatched ``single_env`` the evaluator
    times the first packed batch and as many single episodes, and runs the rest packed only
    if a packed step cost under 0.8 of a single-episode step, one at a time otherwise; other
    policies are packed. The timing cannot change the results
    of random actions, nor of a deterministic policy.

    Args:
        env: a TorchRL env with the reset keys and a boolean ``success`` output.
        tasks: the tasks to evaluate.
        episodes_per_task: episodes per task and seed (the paper's MiniGrid protocol runs
            100 episodes of one fixed task).
        start_key, goal_key: override the reset keys found on the env class.
        success_key: the output key marking success (default ``"success"``).
        pack_tasks: batch episodes of different tasks that share a budget (batched envs
            only; tasks are grouped by budget in their listed order, the last batch of a
            group is padded with repeats whose episodes are discarded).
        pack: with a batched ``env``: ``True`` runs its batch side by side, ``False`` one
            episode at a time on ``single_env``, ``"auto"`` (default) as described above.
        single_env: an unbatched env like one of ``env``'s (same transforms, unbatched), for the
            episodes that run one at a time; without it a batched env always packs. The
            evaluator seeds it but does not close it.

    Attributes:
        last_schedule: how the last :meth:`run` ran its episodes: ``"mode"`` (``"single"``,
            ``"packed"`` or ``"measured"``), and for ``"measured"`` the seconds per episode
            step of each way (``"packed_s_per_step"``, ``"single_s_per_step"``) and the way
            chosen for the rest (``"chosen"``).

    Example:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> tasks = [Task(start=[5, 7, 0], goal=[6, 7], budget=5, difficulty="near")]
        >>> ev = Evaluator(env, tasks, episodes_per_task=4)
        >>> res = ev.run(RandomPolicy(env.action_spec), seed=0)
        >>> len(res.success[0])
        4
    """

    def __init__(
        self,
        env: EnvBase,
        tasks: Sequence[Task],
        *,
        episodes_per_task: int = 1,
        start_key: str | None = None,
        goal_key: str | None = None,
        success_key: str = "success",
        pack_tasks: bool = False,
        pack: bool | str = "auto",
        single_env: EnvBase | None = None,
    ) -> None:
        tasks = tuple(tasks)
        if not tasks:
            raise ValueError("tasks is empty; pass at least one Task")
        for t in tasks:
            if not isinstance(t, Task):
                raise ValueError(f"tasks must hold Task objects, got {type(t).__name__}")
        if isinstance(episodes_per_task, bool) or not isinstance(episodes_per_task, int) or episodes_per_task < 1:
            raise ValueError(f"episodes_per_task={episodes_per_task!r} must be an int >= 1")
        start_key = start_key or _class_attr(env, "start_key")
        goal_key = goal_key or _class_attr(env, "goal_key")
        if start_key is None or goal_key is None:
            raise ValueError(
                f"cannot find the env's reset keys (start_key={start_key!r}, goal_key={goal_key!r}); "
                "pass start_key=... and goal_key=... explicitly"
            )
        if len(env.batch_size) > 1:
            raise ValueError(f"env.batch_size={tuple(env.batch_size)}: only unbatched or 1-D batched envs")
        if isinstance(env, ParallelEnv):
            state_keys = set(env.full_state_spec.keys(True, True))
            missing = [k for k in (start_key, goal_key) if k not in state_keys]
            if missing:
                raise ValueError(
                    f"ParallelEnv does not forward reset keys {missing} that are absent from its "
                    "state spec; evaluate with SerialEnv or a single env"
                )
        for e in (env, single_env):
            if e is not None:
                _check_output(e, success_key)
        self.env = env
        self.tasks = tasks
        self.episodes_per_task = episodes_per_task
        self.start_key = start_key
        self.goal_key = goal_key
        self.success_key = success_key
        batched = len(env.batch_size) > 0
        if pack_tasks and not batched:
            raise ValueError("pack_tasks=True needs a batched env (SerialEnv/ParallelEnv); this env is unbatched")
        self.pack_tasks = bool(pack_tasks)
        _check_pack(pack, env, single_env)
        self.pack = pack
        self.single_env = single_env
        self.last_schedule: dict = {}

    @property
    def num_envs(self) -> int:
        """Episodes run at once (1 for an unbatched env)."""
        return int(self.env.batch_size[0]) if len(self.env.batch_size) else 1

    def _reset_td(self, env: EnvBase, tasks: Sequence[Task]) -> TensorDictBase:
        """The reset tensordict of ``env`` for one task per env (one task if unbatched)."""
        bs = env.batch_size
        start = torch.stack([torch.as_tensor(t.start) for t in tasks])
        goal = torch.stack([torch.as_tensor(t.goal) for t in tasks])
        if not len(bs):
            start, goal = start[0], goal[0]
        return TensorDict({self.start_key: start, self.goal_key: goal}, batch_size=bs, device=env.device)

    def _episodes(
        self, env: EnvBase, tasks: Sequence[Task], policy, callback=None, shown: list | None = None
    ) -> tuple[list[bool], list[int | None], list[int]]:
        """One rollout of ``env``: success, steps-to-success and episode length per env."""
        td = env.reset(self._reset_td(env, tasks))
        batched = len(env.batch_size) > 0
        rollout = env.rollout(
            max_steps=tasks[0].budget,
            policy=policy,
            auto_reset=False,
            tensordict=td,
            break_when_any_done=not batched,
            break_when_all_done=True if batched else None,
        )
        succ = rollout.get(("next", self.success_key)).reshape(*rollout.shape, -1).any(-1)
        done = rollout.get(("next", "done")).reshape(*rollout.shape, -1).any(-1)
        if not batched:
            succ, done = succ.unsqueeze(0), done.unsqueeze(0)
        # steps after an env's first done do not belong to its episode
        after_done = torch.cumsum(done.int(), dim=-1) - done.int() > 0
        succ = succ & ~after_done
        ok = succ.any(-1)
        first = torch.argmax(succ.int(), dim=-1) + 1
        if callback is not None:
            callback(list(tasks) if shown is None else shown, rollout if batched else rollout.unsqueeze(0), ~after_done)
        lengths = (~after_done).sum(-1).tolist()
        return ok.tolist(), [int(f) if o else None for o, f in zip(ok.tolist(), first.tolist())], lengths

    def _policy_for(self, policy, env: EnvBase, seed: int, episodes: Sequence[EpisodeId], steps: int):
        """The policy of one rollout: per-episode random actions in place of ``None`` / ``RandomPolicy``."""
        if not _is_random(policy):
            return policy
        spec = env.full_action_spec_unbatched if len(env.batch_size) else env.full_action_spec
        actions = random_action_sequences(spec, seed=seed, episodes=episodes, steps=steps)
        return _ReplayActions(actions, batched=len(env.batch_size) > 0)

    def _batches(self, episodes: Sequence[EpisodeId]) -> list[list[tuple[EpisodeId, Task | None, bool]]]:
        """The packed batches of ``episodes``: per env, the episode it runs, the task the callback
        is told and whether its result is kept.

        Batches hold one task's episodes (``pack_tasks=False``; the last is filled with further
        episodes of the task, run and shown but not kept) or episodes of one budget
        (``pack_tasks=True``; filled with repeats of its last episode, shown as ``None``).
        """
        n = self.num_envs
        groups: dict = {}
        for e in episodes:
            groups.setdefault(self.tasks[e[0]].budget if self.pack_tasks else e[0], []).append(e)
        batches = []
        for group in groups.values():
            for b in range(0, len(group), n):
                chunk = [(e, self.tasks[e[0]], True) for e in group[b : b + n]]
                last = chunk[-1][0]
                for j in range(n - len(chunk)):
                    if self.pack_tasks:
                        chunk.append((last, None, False))
                    else:
                        chunk.append(((last[0], self.episodes_per_task + j), self.tasks[last[0]], False))
                batches.append(chunk)
        return batches

    def _run_batch(self, batch, policy, seed: int, callback, results: dict) -> int:
        """Run one packed batch; record its kept episodes. Returns their total steps."""
        episodes = [e for e, _, _ in batch]
        tasks = [self.tasks[i] for i, _ in episodes]
        rollout_policy = self._policy_for(policy, self.env, seed, episodes, tasks[0].budget)
        ok, st, lengths = self._episodes(self.env, tasks, rollout_policy, callback, shown=[s for _, s, _ in batch])
        steps = 0
        for (e, _, keep), o, s_, n in zip(batch, ok, st, lengths):
            if keep:
                results[e] = (o, s_)
                steps += n
        return steps

    def _run_single(self, episode: EpisodeId, policy, seed: int, callback, results: dict) -> int:
        """Run one episode alone (on ``single_env`` beside a batched env); returns its steps."""
        env = self.single_env if self.single_env is not None else self.env
        task = self.tasks[episode[0]]
        rollout_policy = self._policy_for(policy, env, seed, [episode], task.budget)
        (o,), (s_,), (n,) = self._episodes(env, [task], rollout_policy, callback)
        results[episode] = (o, s_)
        return n

    def _schedule(self, policy) -> str:
        """``"single"``, ``"packed"`` or ``"measured"`` (see the class docstring)."""
        if not len(self.env.batch_size) or self.pack is False:
            return "single"
        if self.pack is True or self.single_env is None or not _is_random(policy):
            return "packed"
        return "measured"

    def _run_all(self, policy, seed: int, callback) -> dict:
        """Every episode's ``(success, steps)``, keyed by :data:`EpisodeId`."""
        episodes = [(i, k) for i in range(len(self.tasks)) for k in range(self.episodes_per_task)]
        results: dict = {}
        mode = self._schedule(policy)
        self.last_schedule = {"mode": mode}
        if mode == "measured":  # time one packed batch and as many single episodes, then the cheaper way
            first = self._batches(episodes)[0]
            t0 = time.perf_counter()
            packed_steps = self._run_batch(first, policy, seed, callback, results)
            packed = (time.perf_counter() - t0) / max(packed_steps, 1)
            alone = [e for e in episodes if e not in results][: self.num_envs]
            t0 = time.perf_counter()
            single_steps = sum(self._run_single(e, policy, seed, callback, results) for e in alone)
            single = (time.perf_counter() - t0) / max(single_steps, 1) if alone else None
            # packed only when clearly cheaper: one batch's timing is noisy, and a wrong "packed"
            # costs the whole evaluation while random actions gain little from batching
            mode = "packed" if single is None or packed < _PACK_MARGIN * single else "single"
            left = any(e not in results for e in episodes)
            self.last_schedule.update(packed_s_per_step=packed, single_s_per_step=single, chosen=mode if left else None)
        todo = [e for e in episodes if e not in results]
        if mode == "single":
            for e in todo:
                self._run_single(e, policy, seed, callback, results)
        else:
            for batch in self._batches(todo) if todo else []:
                self._run_batch(batch, policy, seed, callback, results)
        return results

    def run(
        self,
        policy: Callable[[TensorDictBase], TensorDictBase] | None,
        *,
        seed: int,
        exploration_type: ExplorationType | None = None,
        callback: Callable[[list[Task], TensorDictBase, torch.Tensor], None] | None = None,
    ) -> EvalResult:
        """Evaluate ``policy`` on every task; ``episodes_per_task`` episodes each.

        The torch RNG is seeded with ``seed`` inside a forked RNG state (the caller's RNG
        is left untouched) and the envs with ``set_seed(seed)``.

        Args:
            policy: maps a tensordict to one with ``"action"``; ``None`` (or a ``RandomPolicy``)
                plays uniform random actions from the env's action spec, drawn per episode
                (:func:`random_action_sequences`).
            seed: evaluation seed.
            exploration_type: if given, the rollout runs under ``set_exploration_type``.
            callback: called after every rollout with its tasks (one per env; ``None``
                for a padding env of ``pack_tasks``), the rollout ``[n_envs, T]`` and a mask
                ``[n_envs, T]`` of the steps that belong to each env's episode (diagnostics,
                e.g. true poses).

        Returns:
            the per-episode successes and steps-to-success.
        """
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"seed={seed!r} must be an int")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for env in (self.env, self.single_env):
                if env is not None:
                    env.set_seed(seed)
            ctx = set_exploration_type(exploration_type) if exploration_type is not None else _null()
            with ctx, torch.no_grad():
                results = self._run_all(policy, seed, callback)
        k = range(self.episodes_per_task)
        success = [[results[i, e][0] for e in k] for i in range(len(self.tasks))]
        steps = [[results[i, e][1] for e in k] for i in range(len(self.tasks))]
        return EvalResult(seed=seed, tasks=self.tasks, success=success, steps=steps)


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
