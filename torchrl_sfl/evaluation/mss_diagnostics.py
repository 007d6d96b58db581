"""Ground-truth diagnostics of an MSS agent on a MiniGrid layout (metrics only).

What a baseline author checks before reading a success rate:

* :func:`uvfa_distance_report`: the UVFA distance ``-max_a Q(s, g, a)`` against the exact
  number of steps from ``s`` to ``g``, over *every* pair of poses (cell, heading) of the layout
  (or a seeded subset): Pearson and Spearman correlations, the mean error, the share of
  negative distances, the mean UVFA distance per true distance, the start-to-goal distance of
  the evaluation task, and how often the greedy action starts a shortest path or does nothing
  (:func:`greedy_action_quality`), beside a uniformly random action.
* :func:`noop_share`: the share of stored transitions whose next observation equals the
  observation (a turn always changes the heading, so these are forward steps into a wall or
  a closed door, and toggles that change nothing), per action too.
* :func:`goal_coverage`: how many achieved states of the replay lie on, or within a few
  cells of, the evaluation goal, and how many equal the goal observation exactly (the only
  states whose relabelled reward teaches the UVFA that goal).
* :func:`landmark_report`: the landmarks' cells and how many graph edges are trusted.

Exact distances come from :func:`pose_distance_table`, a breadth-first search over poses
under the env's actions with every door open (the state the goal observation shows; with
all doors open, toggling only closes them, which never shortens a path, so the distances are
exact for the door-open observations built by :func:`pose_observation`).

:func:`mss_diagnostics` gathers them all for a trained agent.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import torch
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.stats import pearsonr, spearmanr

__all__ = [
    "agent_cells",
    "pose_observation",
    "pose_distance_table",
    "cell_distances_from",
    "distance_correlation",
    "greedy_action_quality",
    "uvfa_distance_report",
    "noop_share",
    "goal_coverage",
    "landmark_report",
    "mss_diagnostics",
]

_AGENT = OBJECT_TO_IDX["agent"]
_AGENT_COLOR = COLOR_TO_IDX["red"]
_DX = (1, 0, -1, 0)  # minigrid DIR_TO_VEC: 0 right (+x), 1 down (+y), 2 left, 3 up
_DY = (0, 1, 0, -1)


def agent_cells(obs: torch.Tensor) -> torch.Tensor:
    """``(N, 2)`` ``[x, y]`` of the agent in a batch of ``(N, W, H, 3)`` MiniGrid encodings.

    Example:
        >>> import torch
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> agent_cells(env.reset()["pixels"][None]).tolist()
        [[1, 1]]
    """
    if obs.ndim != 4 or obs.shape[-1] != 3:
        raise ValueError(f"expected (N, W, H, 3) observations, got shape {tuple(obs.shape)}")
    mask = obs[..., 0] == _AGENT
    if not bool((mask.flatten(1).sum(1) == 1).all()):
        raise ValueError("every observation must show exactly one agent cell")
    flat = mask.flatten(1).float().argmax(1)
    h = obs.shape[2]
    return torch.stack([flat // h, flat % h], dim=1)


def _passable(env) -> np.ndarray:
    return ~env.wall_mask.numpy()  # floor and doors (all open)


def pose_observation(env, x: int, y: int, direction: int) -> torch.Tensor:
    """The observation of the agent at ``(x, y)`` facing ``direction`` with every door open.

    For the goal cell and ``env.goal_dir`` this is the evaluation's goal observation.

    Example:
        >>> import torch
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> torch.equal(pose_observation(env, 6, 7, 0), env.goal_image([6, 7]))
        True
    """
    enc = env.static_encoding(doors_open=True)
    if not (0 <= x < enc.shape[0] and 0 <= y < enc.shape[1]) or bool(env.wall_mask[x, y]):
        raise ValueError(f"pose ({x}, {y}) is not a passable cell of this layout")
    if not 0 <= direction <= 3:
        raise ValueError(f"direction={direction} is out of range; allowed 0..3")
    enc[x, y] = torch.tensor([_AGENT, _AGENT_COLOR, direction], dtype=enc.dtype)
    return enc


def pose_distance_table(env, cells: Sequence[tuple[int, int]] | None = None) -> tuple[list, np.ndarray]:
    """Exact step counts between poses ``(x, y, direction)`` under turn left / turn right / forward.

    The search runs over every passable cell (floor and open doors); the table is returned for
    the poses of ``cells`` (default ``env.free_cells()``, the valid start and goal cells).

    Returns:
        ``(poses, dist)``: the ``P`` poses in order (cells in the given order, headings 0..3)
        and the ``(P, P)`` int64 table, ``dist[i, j]`` steps from pose ``i`` to pose ``j``
        (``-1`` if unreachable).

    Example:
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> poses, d = pose_distance_table(env, [(1, 1), (2, 1)])
        >>> int(d[poses.index((1, 1, 0)), poses.index((2, 1, 0))])  # one step forward
        1
        >>> int(d[poses.index((2, 1, 0)), poses.index((1, 1, 0))])  # turn, turn, forward, turn, turn
        5
    """
    all_poses, succ, graph = _pose_graph(env)
    index = {p: i for i, p in enumerate(all_poses)}
    cells = [tuple(c) for c in (env.free_cells() if cells is None else cells)]
    for c in cells:
        if (c[0], c[1], 0) not in index:
            raise ValueError(f"cell {c} is not a passable cell of this layout")
    poses = [(x, y, d) for (x, y) in cells for d in range(4)]
    rows = [index[p] for p in poses]
    full = shortest_path(graph, method="D", unweighted=True, indices=rows)
    table = full[:, rows]
    out = np.where(np.isfinite(table), table, -1).astype(np.int64)
    return poses, out


def _pose_graph(env) -> tuple[list, np.ndarray, csr_matrix]:
    """Every pose of the passable cells, its successor under each of the 4 actions (turn left,
    turn right, forward, toggle: with doors open a toggle changes nothing worth having, so it
    stays), and the transition graph."""
    passable = _passable(env)
    w, h = passable.shape
    all_cells = [(x, y) for x in range(w) for y in range(h) if passable[x, y]]
    poses = [(x, y, d) for (x, y) in all_cells for d in range(4)]
    index = {p: i for i, p in enumerate(poses)}
    succ = np.empty((len(poses), 4), np.int64)
    for (x, y, d), i in index.items():
        fx, fy = x + _DX[d], y + _DY[d]
        fwd = (fx, fy, d) if (0 <= fx < w and 0 <= fy < h and passable[fx, fy]) else (x, y, d)
        succ[i] = [index[(x, y, (d - 1) % 4)], index[(x, y, (d + 1) % 4)], index[fwd], i]
    src = np.repeat(np.arange(len(poses)), 4)
    dst = succ.reshape(-1)
    moved = src != dst
    n = len(poses)
    graph = csr_matrix((np.ones(int(moved.sum())), (src[moved], dst[moved])), shape=(n, n))
    return poses, succ, graph


def cell_distances_from(env, cell: Sequence[int]) -> np.ndarray:
    """``(W, H)`` number of moves between 4-neighbour cells from ``cell`` (doors open; -1: unreachable).

    Example:
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> d = cell_distances_from(MiniGridGoalEnv(layout="fourroom"), (1, 1))
        >>> int(d[1, 1]), int(d[3, 1]), int(d[0, 0])
        (0, 2, -1)
    """
    passable = _passable(env)
    w, h = passable.shape
    x0, y0 = int(cell[0]), int(cell[1])
    if not (0 <= x0 < w and 0 <= y0 < h and passable[x0, y0]):
        raise ValueError(f"cell {tuple(cell)} is not a passable cell of this layout")
    d = np.full((w, h), -1, np.int64)
    d[x0, y0] = 0
    q = deque([(x0, y0)])
    while q:
        x, y = q.popleft()
        for k in range(4):
            nx, ny = x + _DX[k], y + _DY[k]
            if 0 <= nx < w and 0 <= ny < h and passable[nx, ny] and d[nx, ny] < 0:
                d[nx, ny] = d[x, y] + 1
                q.append((nx, ny))
    return d


def distance_correlation(estimate, truth) -> dict:
    """Pearson and Spearman correlation of estimated against true distances, the mean absolute
    error and the share of negative estimates.

    Example:
        >>> r = distance_correlation([1.0, 2.0, 4.0, 3.0], [1, 2, 3, 4])
        >>> round(r["pearson"], 3), round(r["spearman"], 3), r["negative_share"]
        (0.8, 0.8, 0.0)
    """
    e = np.asarray(estimate, dtype=np.float64).reshape(-1)
    t = np.asarray(truth, dtype=np.float64).reshape(-1)
    if e.shape != t.shape or e.size < 2:
        raise ValueError(f"need two equally long sequences of at least 2 values; got {e.size} and {t.size}")
    const = np.ptp(e) == 0 or np.ptp(t) == 0
    return {
        "pearson": float("nan") if const else float(pearsonr(e, t).statistic),
        "spearman": float("nan") if const else float(spearmanr(e, t).statistic),
        "mean_abs_error": float(np.abs(e - t).mean()),
        "negative_share": float((e < 0).mean()),
    }


@torch.no_grad()
def _uvfa_pair_q(uvfa, obs: torch.Tensor, i: np.ndarray, j: np.ndarray, chunk: int = 8192) -> np.ndarray:
    f = uvfa.encode(obs)
    out = []
    for k in range(0, len(i), chunk):
        a = torch.as_tensor(i[k:k + chunk])
        b = torch.as_tensor(j[k:k + chunk])
        out.append(uvfa.q_from_features(f[a], f[b]))
    return torch.cat(out).double().numpy()


def greedy_action_quality(q: np.ndarray, succ: np.ndarray, table: np.ndarray, i: np.ndarray, j: np.ndarray) -> dict:
    """How good the greedy action ``argmax_a q`` is on pose pairs ``(i, j)``, by the exact table.

    Args:
        q: ``(N, A)`` action values of the pairs (state ``i[n]``, goal ``j[n]``).
        succ: ``(P, A)`` successor pose of each pose under each action.
        table: ``(P, P)`` exact steps between poses.

    Returns:
        ``optimal_share``: the greedy action starts a shortest path (the step count to the goal
        drops by one); ``noop_share``: it leaves the pose unchanged (forward into a wall, or a
        toggle); ``random_optimal_share`` / ``random_noop_share``: the same for a uniformly random
        action, the floor to compare with.

    Example:
        >>> import numpy as np
        >>> succ = np.array([[1, 0], [1, 0]])  # pose 0: action 0 -> 1, action 1 stays; pose 1: 0 stays
        >>> table = np.array([[0, 1], [1, 0]])
        >>> r = greedy_action_quality(np.array([[0.0, -1.0]]), succ, table, np.array([0]), np.array([1]))
        >>> r["optimal_share"], r["noop_share"], r["random_optimal_share"]
        (1.0, 0.0, 0.5)
    """
    a = q.argmax(-1)
    s_next = succ[i]  # (N, A)
    good = table[s_next, j[:, None]] == (table[i, j] - 1)[:, None]  # (N, A)
    stay = s_next == i[:, None]
    rows = np.arange(len(i))
    return {
        "optimal_share": float(good[rows, a].mean()),
        "noop_share": float(stay[rows, a].mean()),
        "random_optimal_share": float(good.mean()),
        "random_noop_share": float(stay.mean()),
    }


@torch.no_grad()
def uvfa_distance_report(uvfa, env, *, max_pairs: int | None = None, seed: int = 0) -> dict:
    """The UVFA distance against the exact step count over pose pairs of ``env``'s layout.

    Args:
        uvfa: a :class:`~torchrl_sfl.modules.uvfa.UVFANetwork` (anything with ``encode`` and
            ``q_from_features``).
        env: a :class:`~torchrl_sfl.envs.MiniGridGoalEnv` (its layout, start and goal).

    Keyword Args:
        max_pairs: ``None`` takes every ordered pair of distinct poses (a grid over the layout;
            25,440 in FourRoom); a number draws that many pairs (seeded by ``seed``).

    Returns:
        ``pairs``, ``pearson``, ``spearman``, ``mean_abs_error``, ``negative_share`` (over the
        pairs), ``by_true_distance`` (``{steps: mean UVFA distance}``), and for the evaluation
        task ``start_goal_uvfa`` (start observation to goal observation) against
        ``start_goal_true`` (steps to the goal pose) and ``start_goal_cell_true`` (steps to the
        goal cell, any heading: what success needs).
    """
    poses, table = pose_distance_table(env)
    all_poses, succ_all, _ = _pose_graph(env)
    obs = torch.stack([pose_observation(env, *p) for p in poses])
    P = len(poses)
    i, j = np.nonzero(~np.eye(P, dtype=bool) & (table >= 0))
    if max_pairs is not None:
        if max_pairs < 2:
            raise ValueError(f"max_pairs={max_pairs} must be >= 2 (or None: every pair)")
        pick = np.random.default_rng(seed).choice(len(i), size=min(max_pairs, len(i)), replace=False)
        i, j = i[pick], j[pick]
    q = _uvfa_pair_q(uvfa, obs, i, j)
    ud = -q.max(-1)
    true = table[i, j]
    out = {"pairs": int(len(i)), **distance_correlation(ud, true)}
    # the greedy action, judged on the poses' own table: a successor on a door cell (MultiRoom)
    # lies outside it and counts as not optimal
    local = {p: k for k, p in enumerate(poses)}
    succ = np.array([[local.get(all_poses[s], -1) for s in row] for row in succ_all[[all_poses.index(p)
                                                                                   for p in poses]]])
    padded = np.pad(table, ((0, 1), (0, 1)), constant_values=-10**6)  # index -1: an outside pose
    for k, v in greedy_action_quality(q, succ, padded, i, j).items():
        out[f"greedy_{k}"] = v
    out["by_true_distance"] = {int(t): round(float(ud[true == t].mean()), 3) for t in np.unique(true)}
    sx, sy, sd = env.default_start_pose
    gx, gy = env.default_goal_pos
    start = pose_observation(env, sx, sy, sd)
    goal = env.goal_image([gx, gy])
    out["start_goal_uvfa"] = float(-uvfa(start[None], goal[None]).max(-1).values)
    s = poses.index((sx, sy, sd))
    out["start_goal_true"] = int(table[s, poses.index((gx, gy, env.goal_dir))])
    out["start_goal_cell_true"] = int(min(table[s, poses.index((gx, gy, d))] for d in range(4)))
    return out


def noop_share(pixels: torch.Tensor, next_pixels: torch.Tensor, action: torch.Tensor | None = None,
               num_actions: int | None = None) -> dict:
    """Share of transitions whose next observation equals the observation.

    Args:
        pixels, next_pixels: ``(N, ...)`` observations before and after each transition.
        action: optional ``(N,)`` actions, for the per-action shares.
        num_actions: number of actions (default ``action.max() + 1``).

    Returns:
        ``noop_share``, ``transitions``; with ``action`` also ``action_share`` (how often each
        action was taken) and ``noop_share_by_action`` (the no-op share among each action's
        transitions, ``nan`` for an action never taken).

    Example:
        >>> import torch
        >>> s = torch.tensor([[0], [0], [1], [1]])
        >>> r = noop_share(s, torch.tensor([[0], [1], [1], [1]]), torch.tensor([2, 2, 3, 0]), 4)
        >>> r["noop_share"], r["noop_share_by_action"]
        (0.75, [1.0, nan, 0.5, 1.0])
    """
    if pixels.shape != next_pixels.shape or pixels.shape[0] == 0:
        raise ValueError(f"pixels {tuple(pixels.shape)} and next_pixels {tuple(next_pixels.shape)} must have "
                         "the same non-empty shape")
    same = (pixels == next_pixels).reshape(pixels.shape[0], -1).all(1)
    out = {"noop_share": float(same.float().mean()), "transitions": int(same.numel())}
    if action is not None:
        a = action.reshape(-1).long()
        if a.shape[0] != same.shape[0]:
            raise ValueError(f"action has {a.shape[0]} rows, pixels {same.shape[0]}")
        k = int(num_actions if num_actions is not None else a.max() + 1)
        counts = torch.bincount(a, minlength=k).double()
        noops = torch.bincount(a[same], minlength=k).double()
        out["action_share"] = (counts / counts.sum()).tolist()
        out["noop_share_by_action"] = [float(n / c) if c > 0 else float("nan") for n, c in zip(noops, counts)]
    return out


def goal_coverage(achieved: torch.Tensor, env, goal_pos: Sequence[int] | None = None, *, radius: int = 2) -> dict:
    """How much of the replay lies at or near an evaluation goal.

    Args:
        achieved: ``(N, W, H, 3)`` achieved states (the replay's next observations).
        env: the :class:`~torchrl_sfl.envs.MiniGridGoalEnv` (layout and goal image).
        goal_pos: the goal cell (default ``env.default_goal_pos``).

    Keyword Args:
        radius: "near" means at most this many moves between cells from the goal cell.

    Returns:
        ``states``; ``exact_goal_obs`` (states equal to the goal observation); ``at_goal_cell``;
        ``near_goal`` (within ``radius`` moves); ``cells_visited`` (distinct agent cells); and
        the same counts as shares of ``states`` (``*_share``).

    Example:
        >>> import torch
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> from torchrl_sfl.evaluation.mss_diagnostics import pose_observation
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> states = torch.stack([env.goal_image([6, 7]), pose_observation(env, 6, 7, 1),
        ...                       pose_observation(env, 5, 7, 0), pose_observation(env, 1, 1, 0)])
        >>> r = goal_coverage(states, env, radius=1)
        >>> r["exact_goal_obs"], r["at_goal_cell"], r["near_goal"], r["cells_visited"]
        (1, 2, 3, 3)
    """
    if radius < 0:
        raise ValueError(f"radius={radius} must be >= 0")
    goal = tuple(env.default_goal_pos if goal_pos is None else goal_pos)
    cells = agent_cells(achieved)
    d = torch.as_tensor(cell_distances_from(env, goal))[cells[:, 0], cells[:, 1]]
    g_img = env.goal_image(list(goal))
    exact = int((achieved == g_img).reshape(achieved.shape[0], -1).all(1).sum())
    n = int(achieved.shape[0])
    out = {
        "states": n,
        "exact_goal_obs": exact,
        "at_goal_cell": int((d == 0).sum()),
        "near_goal": int(((d >= 0) & (d <= radius)).sum()),
        "cells_visited": int(torch.unique(cells, dim=0).shape[0]),
        "radius": int(radius),
    }
    for k in ("exact_goal_obs", "at_goal_cell", "near_goal"):
        out[f"{k}_share"] = out[k] / max(n, 1)
    return out


def landmark_report(planner, env) -> dict:
    """The landmarks' agent cells, their distinct cells, the trusted graph edges
    (:meth:`~torchrl_sfl.policies.mss.MSSPlanner.trusted_edges`) out of ``n (n - 1)``, and the
    cell distance from the nearest landmark to the goal cell."""
    n = planner.n
    if n == 0:
        return {"landmarks": 0}
    cells = agent_cells(planner.landmarks[:n])
    d_goal = torch.as_tensor(cell_distances_from(env, env.default_goal_pos))[cells[:, 0], cells[:, 1]]
    reach = d_goal[d_goal >= 0]
    return {
        "landmarks": n,
        "landmark_cells": [tuple(c) for c in cells.tolist()],
        "landmark_distinct_cells": int(torch.unique(cells, dim=0).shape[0]),
        "trusted_edges": planner.trusted_edges(),
        "possible_edges": n * (n - 1),
        "nearest_landmark_to_goal": int(reach.min()) if reach.numel() else -1,
    }


@torch.no_grad()
def mss_diagnostics(uvfa, planner, replay, env, *, max_pairs: int | None = None, radius: int = 2,
                    last: int | None = None) -> dict:
    """Every diagnostic of this module for a trained MSS agent, as one flat dict.

    Args:
        uvfa: the agent's :class:`~torchrl_sfl.modules.uvfa.UVFANetwork`.
        planner: its :class:`~torchrl_sfl.policies.mss.MSSPlanner`.
        replay: the stored transitions (a tensordict with ``"pixels"``, ``("next", "pixels")``
            and ``"action"``, e.g. ``rb.storage[:len(rb)]``).
        env: the :class:`~torchrl_sfl.envs.MiniGridGoalEnv` of the evaluation task.

    Keyword Args:
        max_pairs: pose pairs of :func:`uvfa_distance_report` (``None``: all).
        radius: "near the goal" in moves between cells (:func:`goal_coverage`).
        last: only the last ``last`` stored transitions for the no-op share (``None``: all).

    Returns:
        ``uvfa_*`` (distance report), ``noop_*`` (replay no-op shares), ``goal_*`` (coverage),
        ``landmark_*`` / ``trusted_edges`` (graph).
    """
    out: dict = {}
    for k, v in uvfa_distance_report(uvfa, env, max_pairs=max_pairs).items():
        out[f"uvfa_{k}"] = v
    pix, nxt, act = replay["pixels"], replay["next", "pixels"], replay["action"]
    if last is not None:
        pix, nxt, act = pix[-last:], nxt[-last:], act[-last:]
    for k, v in noop_share(pix, nxt, act, uvfa.num_actions).items():
        out[k if k.startswith("noop") else f"noop_{k}"] = v
    for k, v in goal_coverage(replay["next", "pixels"], env, radius=radius).items():
        out[f"goal_{k}"] = v
    for k, v in landmark_report(planner, env).items():
        out[k if k.startswith(("landmark", "trusted", "possible")) else f"landmark_{k}"] = v
    return out
