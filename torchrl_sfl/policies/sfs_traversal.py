"""The authors' traversal of a landmark path (``FrontierExplorationPolicy(traversal="sfs")``).

Three batched steps of the mode machine, in place of the policy's own waypoint, hop-count and
mode-switch phases (Algorithm 3 as the authors' ViZDoom code runs it):

1. :func:`follow_path`: a fresh plan heads first for the landmark most similar to the current
   state (localised or not); a waypoint is reached when its window-median SFS exceeds
   ``reach_sfs``, and the next waypoint is then the next hop from it to the target;
2. :func:`count_path_steps`: a hop fails after ``n_land`` steps without reaching its waypoint;
3. :func:`transition_modes`: a failed hop re-plans at once from the most similar landmark (no
   random steps); training explores after arriving, finding no path or spending the budget;
   evaluation heads for the goal after arriving or finding no path, and re-plans to the
   goal's landmark after ``n_land`` steps in goal mode.

Each works on the ``(B,)`` tensors of :class:`~torchrl_sfl.policies.frontier_state._EnvState`
and updates it in place.
"""

from __future__ import annotations

import torch

from torchrl_sfl.policies.frontier_state import (
    EXPLORE,
    GOAL,
    LANDMARK,
    _EnvState,
    _HopUpdate,
    _Location,
    _PlanningTables,
)

__all__ = ["follow_path", "count_path_steps", "transition_modes"]


def follow_path(state: _EnvState, where: _Location, tables: _PlanningTables, *, reach_sfs: float) -> _HopUpdate:
    """Keep or advance the waypoint along the planned path (landmark mode).

    Returns:
        arrival at the target, new hops (a fresh plan counts as one), no path to the target,
        and the waypoint to head for, per env.
    """
    navigating = state.mode == LANDMARK
    target = state.target
    has_target = target >= 0
    none = torch.full_like(target, -1)
    fresh = navigating & (state.waypoint < 0)
    waypoint = torch.where(fresh, where.nearest, state.waypoint)
    hop_from = torch.where(fresh, none, state.hop_from)
    rows = torch.arange(waypoint.shape[0])
    sfs_at = where.sfs[rows, waypoint.clamp_min(0)]
    reached = navigating & (waypoint >= 0) & (sfs_at > reach_sfs)
    arrived = reached & has_target & (waypoint == target)
    on_path = (waypoint >= 0) & has_target
    following = torch.where(on_path, tables.next_hop(waypoint.clamp_min(0), target.clamp_min(0)), none)
    advanced = reached & ~arrived
    state.hop_from = torch.where(advanced, waypoint, hop_from)
    next_waypoint = torch.where(advanced, following, waypoint)
    hops_left = torch.where((next_waypoint >= 0) & has_target,
                            tables.hops(next_waypoint.clamp_min(0), target.clamp_min(0)), none)
    stuck = navigating & ~arrived & (hops_left < 0)
    return _HopUpdate(arrived=arrived, advanced=advanced | fresh, stuck=stuck, next_waypoint=next_waypoint)


def count_path_steps(state: _EnvState, hop: _HopUpdate, *, n_land: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Count the steps on the current hop; it fails after ``n_land`` of them.

    Returns:
        ``failed`` (``(B,)`` bool) and ``failed_edge`` (``(B, 2)``: the failed hop's start and
        waypoint, -1 where none failed or the hop had no start, i.e. the first of a plan).
    """
    navigating = state.mode == LANDMARK
    state.hop_steps = torch.where(navigating & ~hop.advanced, state.hop_steps + 1, torch.zeros_like(state.hop_steps))
    failed = navigating & ~hop.arrived & ~hop.stuck & (state.hop_steps >= n_land)
    failed_edge = torch.full((failed.shape[0], 2), -1, dtype=torch.long)
    edge = failed & (state.hop_from >= 0)
    failed_edge[edge, 0] = state.hop_from[edge]
    failed_edge[edge, 1] = hop.next_waypoint[edge]
    state.budget = torch.where(navigating, state.budget - 1, state.budget)
    return failed, failed_edge


def transition_modes(state: _EnvState, hop: _HopUpdate, failed: torch.Tensor, nearest: torch.Tensor, *,
                     evaluating: bool, n_land: int, n_explore: int) -> None:
    """Switch modes and set the waypoint to head for (see the module docstring).

    Args:
        nearest: ``(B,)`` the landmark most similar to each env's state, where a re-plan starts.
        evaluating: evaluation (goal mode) rather than training (exploration).
    """
    navigating = state.mode == LANDMARK
    in_goal_mode = state.mode == GOAL
    mode, explore_left = state.mode, state.explore_left
    waypoint = torch.where(failed, nearest, hop.next_waypoint)
    state.hop_from = torch.where(failed, torch.full_like(state.hop_from, -1), state.hop_from)
    if evaluating:
        mode = torch.where(navigating & (hop.arrived | hop.stuck), torch.full_like(mode, GOAL), mode)
        state.goal_steps = torch.where(in_goal_mode, state.goal_steps + 1, torch.zeros_like(state.goal_steps))
        replan = in_goal_mode & (state.goal_steps >= n_land)
        mode = torch.where(replan, torch.full_like(mode, LANDMARK), mode)
        state.goal_steps = torch.where(replan, torch.zeros_like(state.goal_steps), state.goal_steps)
        waypoint = torch.where(replan, nearest, waypoint)
        state.hop_from = torch.where(replan, torch.full_like(state.hop_from, -1), state.hop_from)
        state.target = torch.where(replan, state.goal_landmark, state.target)
    else:
        done = navigating & (hop.arrived | hop.stuck | (state.budget < 0))
        mode = torch.where(done, torch.full_like(mode, EXPLORE), mode)
        explore_left = torch.where(done, torch.full_like(explore_left, n_explore), explore_left)
    state.mode, state.explore_left = mode, explore_left
    state.hop_steps = torch.where(failed | (mode != LANDMARK), torch.zeros_like(state.hop_steps), state.hop_steps)
    state.waypoint = torch.where(mode == LANDMARK, waypoint, torch.full_like(waypoint, -1))
