"""Success-rate evaluation of goal-conditioned policies over start-goal tasks.

The papers report, per difficulty level, the fraction of episodes in which the agent reaches
the goal within a step budget, averaged over training seeds (SFL: Tables 1-2, MiniGrid
curves; mean and standard error over 5 or 15 seeds). :class:`Evaluator` runs one seed's
evaluation of a policy; :func:`aggregate` combines several seeds into an :class:`EvalTable`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["Task", "EvalResult", "EvalTable", "Evaluator", "aggregate", "mean_se", "format_mean_se"]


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
    keys) runs ``batch_size`` episodes of a task at once; each env's episode counts until
    its first done. ``ParallelEnv`` only forwards reset keys present in its specs, so it is
    refused otherwise (a silent fallback to the default start/goal would corrupt the table).
    With ``pack_tasks=True`` the batch holds episodes of *different* tasks of one budget
    (each env its own start and goal), so protocols with one episode per task (ViZDoom's
    50 pairs per level) also fill the batch; the policy must keep its goal per env.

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
        out_keys = set(env.full_observation_spec.keys(True, True)) | set(env.full_done_spec.keys(True, True))
        if success_key not in out_keys:
            raise ValueError(
                f"success_key={success_key!r} is not an output of the env; its outputs are {sorted(map(str, out_keys))}"
            )
        self.env = env
        self.tasks = tasks
        self.episodes_per_task = episodes_per_task
        self.start_key = start_key
        self.goal_key = goal_key
        self.success_key = success_key
        if pack_tasks and not len(env.batch_size):
            raise ValueError("pack_tasks=True needs a batched env (SerialEnv/ParallelEnv); this env is unbatched")
        self.pack_tasks = bool(pack_tasks)

    @property
    def num_envs(self) -> int:
        """Episodes run at once (1 for an unbatched env)."""
        return int(self.env.batch_size[0]) if len(self.env.batch_size) else 1

    def _reset_td(self, task: Task | Sequence[Task]) -> TensorDictBase:
        bs = self.env.batch_size
        if isinstance(task, Task):
            start = torch.as_tensor(task.start)
            goal = torch.as_tensor(task.goal)
            if len(bs):
                start = start.expand(*bs, *start.shape).clone()
                goal = goal.expand(*bs, *goal.shape).clone()
        else:  # one task per env (pack_tasks)
            start = torch.stack([torch.as_tensor(t.start) for t in task])
            goal = torch.stack([torch.as_tensor(t.goal) for t in task])
        return TensorDict({self.start_key: start, self.goal_key: goal}, batch_size=bs, device=self.env.device)

    def _episodes(
        self, task: Task | Sequence[Task], policy, callback=None, shown: list | None = None
    ) -> tuple[list[bool], list[int | None]]:
        td = self.env.reset(self._reset_td(task))
        batched = len(self.env.batch_size) > 0
        budget = task.budget if isinstance(task, Task) else task[0].budget
        rollout = self.env.rollout(
            max_steps=budget,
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
            if shown is None:  # the tasks the callback is told (pack_tasks: None for padding)
                shown = [task] * (len(ok) if batched else 1) if isinstance(task, Task) else list(task)
            callback(shown, rollout if batched else rollout.unsqueeze(0), ~after_done)
        return ok.tolist(), [int(f) if o else None for o, f in zip(ok.tolist(), first.tolist())]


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
        is left untouched) and the env with ``env.set_seed(seed)``.

        Args:
            policy: maps a tensordict to one with ``"action"``; ``None`` samples random
                actions from the env's action spec.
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
        success: list[list[bool]] = []
        steps: list[list[int | None]] = []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.env.set_seed(seed)
            ctx = set_exploration_type(exploration_type) if exploration_type is not None else _null()
            with ctx, torch.no_grad():
                if self.pack_tasks:
                    return self._run_packed(policy, seed, callback)
                for task in self.tasks:
                    ok_t: list[bool] = []
                    st_t: list[int | None] = []
                    while len(ok_t) < self.episodes_per_task:
                        ok, st = self._episodes(task, policy, callback)
                        keep = self.episodes_per_task - len(ok_t)
                        ok_t += ok[:keep]
                        st_t += st[:keep]
                    success.append(ok_t)
                    steps.append(st_t)
        return EvalResult(seed=seed, tasks=self.tasks, success=success, steps=steps)

    def _run_packed(self, policy, seed: int, callback=None) -> EvalResult:
        n = self.num_envs
        success: list[list[bool]] = [[] for _ in self.tasks]
        steps: list[list[int | None]] = [[] for _ in self.tasks]
        by_budget: dict[int, list[int]] = {}
        for i, t in enumerate(self.tasks):
            by_budget.setdefault(t.budget, []).extend([i] * self.episodes_per_task)
        for episodes in by_budget.values():
            for b in range(0, len(episodes), n):
                chunk = episodes[b : b + n]
                batch = [self.tasks[i] for i in chunk]
                pad = n - len(chunk)  # padding envs repeat the last task; the callback sees None
                ok, st = self._episodes(batch + [batch[-1]] * pad, policy, callback, shown=batch + [None] * pad)
                for i, o, s_ in zip(chunk, ok, st):
                    success[i].append(o)
                    steps[i].append(s_)
        return EvalResult(seed=seed, tasks=self.tasks, success=success, steps=steps)


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
