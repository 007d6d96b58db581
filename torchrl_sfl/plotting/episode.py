"""One evaluation episode of a trained run, recorded step by step for pictures.

:func:`record_episode` runs one episode of the run's evaluation policy with the package's
:class:`~torchrl_sfl.evaluation.Evaluator` (the examples' protocol: the task's start and goal
through the env's reset keys, the torch RNG seeded inside a forked state, the env seeded),
and keeps from its rollout what a picture needs at every step: the agent's true position
(ground truth, never shown to the agent), the policy's mode, the landmark it is localised at,
its waypoint and target, the plan (the landmarks from where it is to its target through the
graph's shortest-path table), and optionally a picture of the step.

The plan is read back from the rollout: the waypoint and target the policy wrote, then the
graph's next-hop table from the waypoint to the target. With ``eval_replan`` (the MiniGrid
presets) the policy plans on a copy of the graph without the hops that failed earlier in the
episode; the recorded plan bans the same hops (the rollout's ``failed_edge`` entries).

Example:
    >>> from torchrl_sfl.plotting.episode import plan_path
    >>> import torch
    >>> next_hop = torch.tensor([[0, 1, 1], [0, 1, 2], [1, 1, 2]])  # a chain 0 - 1 - 2
    >>> plan_path(next_hop, start=0, waypoint=1, target=2)
    [0, 1, 2]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

__all__ = ["EpisodeRecord", "plan_path", "record_episode", "MODE_NAMES"]

#: what the frontier policy's modes are called in pictures (``sfl_mode`` 0, 1, 2)
MODE_NAMES = ("landmark", "explore", "goal")


def plan_path(next_hop: torch.Tensor, *, start: int, waypoint: int, target: int) -> list[int]:
    """The landmarks of a plan: ``start`` (where the agent is localised), the ``waypoint`` it
    heads for, then the next-hop table's path from the waypoint to ``target``.

    Args:
        next_hop: ``(C, C)`` next-hop table (``next_hop[s, t]``: the next landmark from ``s``
            towards ``t``, -1 where unreachable).
        start: the agent's landmark (-1: none yet).
        waypoint: the landmark it heads for (-1: none; the path then starts at ``start``).
        target: the plan's target (-1: no plan).

    Returns:
        Landmark slots, empty when there is no plan; a path that breaks off (unreachable)
        ends where it breaks.
    """
    if target < 0:
        return []
    path: list[int] = [start] if start >= 0 else []
    here = waypoint if waypoint >= 0 else start
    if here < 0:
        return []
    if not path or path[-1] != here:
        path.append(here)
    for _ in range(next_hop.shape[0]):
        if here == target:
            break
        here = int(next_hop[here, target])
        if here < 0:
            break
        path.append(here)
    return path


@dataclass
class EpisodeRecord:
    """One recorded evaluation episode.

    Attributes:
        task: the :class:`~torchrl_sfl.evaluation.Task` it ran.
        success: whether it reached the goal within the budget.
        steps: agent steps taken.
        positions: ``(steps + 1, 2)`` true positions, the start's first.
        modes: ``(steps,)`` policy mode at each step (:data:`MODE_NAMES`).
        landmarks: ``(steps,)`` the landmark the agent was last localised at (-1: none).
        waypoints, targets: ``(steps,)`` the landmark it headed for and its plan's target.
        goal_landmarks: ``(steps,)`` the landmark the goal is linked to.
        plans: the plan at each step (:func:`plan_path`; empty outside landmark mode).
        frames: a picture of every step and of the last state (``steps + 1``), if recorded.
    """

    task: object
    success: bool
    steps: int
    positions: np.ndarray
    modes: np.ndarray
    landmarks: np.ndarray
    waypoints: np.ndarray
    targets: np.ndarray
    goal_landmarks: np.ndarray
    plans: list[list[int]]
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def first_plan(self) -> list[int]:
        """The first plan of the episode with at least one hop (empty if it never planned one)."""
        return next((p for p in self.plans if len(p) > 1), next((p for p in self.plans if p), []))


def _column(rollout, key: str, n: int, fill: int = -1) -> np.ndarray:
    value = rollout.get(key, None)
    if value is None:
        return np.full(n, fill)
    return value.reshape(n, -1)[:, 0].cpu().numpy().astype(int)


def record_episode(
    run,
    *,
    task=None,
    start: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    level: str | None = None,
    seed: int | None = None,
    max_steps: int | None = None,
    frames: bool = False,
) -> EpisodeRecord:
    """Run one evaluation episode of a trained run and record it.

    Args:
        run: a :class:`~torchrl_sfl.plotting.runs.TrainedRun`.
        task: the task; default from ``start`` / ``goal`` / ``level``
            (:meth:`~torchrl_sfl.plotting.worlds.MiniGridWorld.task`: MiniGrid's default task,
            ViZDoom's first pair of ``level``, the hardest by default).
        start, goal: override the task's start pose and goal.
        level: the ViZDoom evaluation level of the default pair.
        seed: the evaluation seed (default the run's seed, as the examples evaluate).
        max_steps: cut the episode's budget to this many steps.
        frames: also keep a picture of every step (MiniGrid's rendering, ViZDoom's first-person frame).

    Returns:
        The :class:`EpisodeRecord`.

    Raises:
        ValueError: a start or goal that is not a free place, or ``max_steps < 1``.
    """
    from torchrl_sfl.evaluation import Evaluator, Task

    world = run.world
    if task is None:
        task = world.task(start, goal, level)
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps}: an episode needs at least one step")
        task = Task(start=task.start, goal=task.goal, budget=min(task.budget, int(max_steps)),
                    difficulty=task.difficulty, name=task.name)
    seed = run.seed if seed is None else int(seed)
    policy = run.eval_policy
    env = world.make_eval_env(policy, seed=seed)
    seen = []
    try:
        ev = Evaluator(env, [task], episodes_per_task=1, start_key=world.start_key, goal_key=world.goal_key)
        res = ev.run(policy, seed=seed, callback=lambda tasks, rollout, mask: seen.append((rollout[0], mask[0])))
    finally:
        env.close(raise_if_closed=False)
    rollout, mask = seen[0]
    n = int(mask.sum())
    rollout = rollout[:n]
    positions = np.stack([world.position(rollout[t]) for t in range(n)] + [world.position(rollout[n - 1]["next"])])
    modes = _column(rollout, "sfl_mode", n, 0)
    landmarks = _column(rollout, "landmark_last", n)
    waypoints = _column(rollout, "sfl_waypoint", n)
    targets = _column(rollout, "sfl_target", n)
    goal_landmarks = _column(rollout, "sfl_goal_landmark", n)
    graph = run.graph
    replans = bool(getattr(policy, "replan", False)) and graph.capacity <= getattr(policy, "replan_max_landmarks", 0)
    failed = rollout.get("failed_edge", None)
    banned = torch.zeros(graph.capacity, graph.capacity)
    next_hop = graph.next_hop
    plans = []
    for t in range(n):
        if replans and failed is not None:
            edge = failed[t].reshape(-1, 2)
            edge = edge[(edge >= 0).all(1)]
            if len(edge):
                banned[edge[:, 0], edge[:, 1]] += 1.0
                next_hop = graph.planning_tables(banned)[0]
        if modes[t] != 0:  # exploring, or heading for the goal itself
            plans.append([])
            continue
        plans.append(plan_path(next_hop, start=int(landmarks[t]), waypoint=int(waypoints[t]), target=int(targets[t])))
    pictures = []
    if frames:
        pictures = [world.frame(rollout[t], goal=task.goal) for t in range(n)]
        pictures.append(world.frame(rollout[n - 1]["next"], goal=task.goal))
    return EpisodeRecord(task=task, success=bool(res.success[0][0]), steps=n, positions=positions, modes=modes,
                         landmarks=landmarks, waypoints=waypoints, targets=targets, goal_landmarks=goal_landmarks,
                         plans=plans, frames=pictures)
