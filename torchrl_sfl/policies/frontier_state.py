"""The per-step state of :class:`~torchrl_sfl.policies.FrontierExplorationPolicy`'s mode machine.

Modes, the ``sfl_*`` keys the env carries between steps, the dataclasses one step works on,
and the planning tables (the graph's, or an evaluation episode's copy per env).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchrl_sfl.landmarks.graph import LandmarkGraph

__all__ = ["LANDMARK", "EXPLORE", "GOAL"]

LANDMARK, EXPLORE, GOAL = 0, 1, 2

_STATE_KEYS = ("sfl_mode", "sfl_target", "sfl_waypoint", "sfl_hop_from", "sfl_hop_steps", "sfl_budget",
               "sfl_explore_left")


@dataclass
class _EnvState:
    """The per-env state of the mode machine in one step: the ``sfl_*`` keys, ``(B,)`` each
    (the goal fields only in evaluation, ``None`` in training)."""

    mode: torch.Tensor
    target: torch.Tensor
    waypoint: torch.Tensor
    hop_from: torch.Tensor
    hop_steps: torch.Tensor
    budget: torch.Tensor
    explore_left: torch.Tensor
    goal_sf: torch.Tensor | None = None
    goal_landmark: torch.Tensor | None = None
    goal_steps: torch.Tensor | None = None


@dataclass
class _Location:
    """Where the agent is: the localisation transform's outputs, ``(B,)`` each."""

    landmark: torch.Tensor  # the landmark it is (last) localised at, -1 if none yet
    localized: torch.Tensor  # bool, localised at this step
    previous: torch.Tensor  # the last localised landmark before this step
    nearest: torch.Tensor | None = None  # the argmax landmark of this step, -1 with no graph
    sfs: torch.Tensor | None = None  # (B, C) windowed SFS to every landmark slot


@dataclass
class _HopUpdate:
    """What :meth:`FrontierExplorationPolicy._advance_waypoint` found, ``(B,)`` each."""

    arrived: torch.Tensor  # landmark mode, localised at the target
    advanced: torch.Tensor  # a new hop begins at the agent's landmark
    stuck: torch.Tensor  # landmark mode, not arrived, and no path to follow
    next_waypoint: torch.Tensor  # the waypoint to head for, -1 where none


class _PlanningTables:
    """Shortest-path tables a step plans with: the graph's, or this episode's copy per env.

    Args:
        graph: the landmark graph.
        episode: per-env tables of the current evaluation episodes (``replan``), or ``None``.
        batch: number of envs.
    """

    def __init__(self, graph: LandmarkGraph, episode: dict | None, batch: int) -> None:
        self.graph = graph
        self.episode = episode
        self.rows = torch.arange(batch)
        # the graph's on-demand paths, looked up once per step rather than per read
        self.paths = graph.paths() if episode is None else None

    def next_hop(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The next landmark on the shortest path from ``source`` to ``target`` (-1: none)."""
        if self.episode is None:
            return self.paths.next_hop(source, target)
        return self.episode["next_hop"][self.rows, source, target]

    def hops(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The number of hops from ``source`` to ``target`` (-1: unreachable)."""
        if self.episode is None:
            return self.paths.hops(source, target)
        return self.episode["hops"][self.rows, source, target]

    def reachable(self, source: torch.Tensor) -> torch.Tensor:
        """``(B, C)`` bool: the landmarks reachable from each env's ``source`` (-1: none)."""
        if self.episode is None:
            return self.paths.reachable(source)
        reach = self.episode["hops"][self.rows, source.clamp_min(0)] >= 0
        return reach & (source >= 0).unsqueeze(1) & self.graph.valid.unsqueeze(0)
