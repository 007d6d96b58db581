"""Planning over the landmark graph: all-pairs next-hop tables and frontier sampling.

Shortest paths are computed once per edge rebuild for *all* pairs with scipy's
Dijkstra, and stored as a next-hop table: ``next_hop[s, t]`` is the landmark to head for
next when at ``s`` and bound for ``t``. Per-step planning for B environments is then a
single gather, with no Python loop over environments or path nodes.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = ["shortest_path_tables", "extract_path", "sample_frontier"]


def shortest_path_tables(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All-pairs weighted shortest paths as next-hop, hop-count and distance tables.

    Args:
        weights: ``(L, L)`` edge weights; ``inf`` (or nan) marks a missing edge ``i -> j``.
            Weights must be non-negative.

    Returns:
        ``next_hop`` (long, ``(L, L)``): first landmark after ``s`` on the shortest path
        ``s -> t``; ``t`` itself if adjacent, ``s`` on the diagonal, ``-1`` if unreachable.
        ``hops`` (long): number of edges on that path (``-1`` if unreachable).
        ``dist`` (float): path weight (``inf`` if unreachable).

    Example:
        >>> import torch
        >>> inf = float("inf")
        >>> w = torch.tensor([[inf, 1.0, inf], [inf, inf, 1.0], [inf, inf, inf]])
        >>> nh, hops, dist = shortest_path_tables(w)
        >>> nh[0].tolist(), hops[0].tolist()
        ([0, 1, 1], [0, 1, 2])
    """
    if weights.dim() != 2 or weights.shape[0] != weights.shape[1]:
        raise ValueError(f"weights must be a square (L, L) matrix; got {tuple(weights.shape)}")
    w = weights.detach().cpu().double().numpy()
    finite = np.isfinite(w)
    if (w[finite] < 0).any():
        raise ValueError("edge weights must be non-negative for Dijkstra")
    L = w.shape[0]
    if L == 0:
        empty = torch.zeros(0, 0, dtype=torch.long)
        return empty, empty.clone(), torch.zeros(0, 0)
    # Zero-weight edges would vanish in a sparse matrix: lift them to a tiny epsilon.
    w = np.where(finite, np.maximum(w, 1e-12), 0.0)
    np.fill_diagonal(w, 0.0)
    # Dijkstra on the reversed graph from every target t: the predecessor of s in that
    # search tree is the successor of s on the shortest path s -> t in the original graph.
    graph_t = csr_matrix(w.T)
    dist_t, pred_t = dijkstra(graph_t, directed=True, return_predecessors=True)
    dist = dist_t.T  # dist[s, t]
    next_hop = pred_t.T.astype(np.int64)  # next_hop[s, t] = pred_t[t, s]
    next_hop[next_hop < 0] = -1
    np.fill_diagonal(next_hop, np.arange(L))
    # Hop counts by pointer jumping along next_hop (vectorised over all pairs).
    reach = np.isfinite(dist)
    hops = np.where(reach, 0, -1).astype(np.int64)
    cur = np.where(reach, np.broadcast_to(np.arange(L)[:, None], (L, L)), -1)
    tgt = np.broadcast_to(np.arange(L)[None, :], (L, L))
    active = reach & (cur != tgt)
    for _ in range(L):
        if not active.any():
            break
        cur = np.where(active, next_hop[np.where(active, cur, 0), tgt], cur)
        hops = hops + active
        active = active & (cur != tgt)
    return (
        torch.from_numpy(next_hop),
        torch.from_numpy(hops),
        torch.from_numpy(dist).float(),
    )


def extract_path(next_hop: torch.Tensor, source: int, target: int) -> list[int]:
    """The landmark path ``source -> ... -> target`` from a next-hop table ([] if none)."""
    if next_hop[source, target] < 0:
        return []
    path = [source]
    while path[-1] != target:
        path.append(int(next_hop[path[-1], target]))
        if len(path) > next_hop.shape[0] + 1:
            raise RuntimeError("next_hop table contains a cycle")
    return path


def sample_frontier(
    visits: torch.Tensor,
    candidates: torch.Tensor,
    *,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Sample one frontier landmark per row with probability proportional to 1 / visits.

    Args:
        visits: ``(L,)`` visit counts (values < 1 are treated as 1).
        candidates: ``(B, L)`` bool mask of admissible landmarks per environment (the
            landmarks reachable from its current landmark).
        generator: optional torch generator for reproducibility.

    Returns:
        ``(B,)`` long landmark indices; ``-1`` for rows without any candidate.

    Example:
        >>> import torch
        >>> v = torch.tensor([1.0, 3.0, 100.0])
        >>> m = torch.tensor([[True, True, False], [False, False, False]])
        >>> sample_frontier(v, m, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([2])
    """
    if candidates.dim() != 2 or candidates.shape[1] != visits.shape[0]:
        raise ValueError(
            f"candidates must be (B, {visits.shape[0]}); got {tuple(candidates.shape)}"
        )
    w = candidates.float() / visits.float().clamp_min(1.0).unsqueeze(0)
    has = candidates.any(dim=1)
    w = torch.where(has.unsqueeze(1), w, torch.ones_like(w))
    idx = torch.multinomial(w, 1, generator=generator).squeeze(1)
    return torch.where(has, idx, torch.full_like(idx, -1))
