"""Planning over the landmark graph: next-hop tables and frontier sampling.

Shortest paths are stored as next-hop and hop-count tables: ``next_hop[s, t]`` is the
landmark to head for next when at ``s`` and bound for ``t``. Per-step planning for B
environments is then a single gather, with no Python loop over environments or path nodes.

:func:`shortest_path_tables` computes the tables for *all* pairs (one scipy Dijkstra per
target). :class:`ShortestPaths` computes them lazily, a column per target the first time a
plan heads there, and the reachable set per source the first time a plan starts there: a
policy only ever reads the columns of the targets it plans to (the frontier landmarks of
an exploration round, the goals' landmarks), so a graph of 5,000 landmarks answers its
plans after a handful of single-target searches instead of 5,000 of them.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = ["shortest_path_tables", "next_hop_tables", "ShortestPaths", "tree_depths", "extract_path",
           "sample_frontier"]

# Pointer jumping runs over blocks of this many (tree, vertex) pairs: a block's pointers,
# spans and gathered values (about 30 bytes per pair) stay in the CPU cache. At L = 5,000
# this measured about three times faster than one pass over the whole table per round.
_CACHE_PAIRS = 1 << 17
# Targets per Dijkstra call: their rows are then written into the column block of the
# (s, t) tables at once (wide blocks make the transposed writes cheap).
_TARGET_BLOCK = 512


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
    return _tables(weights, with_dist=True)


def next_hop_tables(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``next_hop`` and ``hops`` tables of :func:`shortest_path_tables`, without ``dist``.

    What :class:`~torchrl_sfl.landmarks.LandmarkGraph` keeps; skipping the distance table
    saves its transposed float copy.

    Example:
        >>> import torch
        >>> inf = float("inf")
        >>> w = torch.tensor([[inf, 1.0, inf], [inf, inf, 1.0], [inf, inf, inf]])
        >>> nh, hops = next_hop_tables(w)
        >>> nh[0].tolist(), hops[:, 2].tolist()
        ([0, 1, 1], [2, 1, 0])
    """
    next_hop, hops, _ = _tables(weights, with_dist=False)
    return next_hop, hops


def tree_depths(pred: np.ndarray, roots: np.ndarray) -> np.ndarray:
    """Depth of every vertex in shortest-path trees given as predecessor rows.

    Pointer jumping (Wyllie's list ranking): every vertex keeps a pointer up its tree and
    the number of edges it spans; each round doubles the span, so ``ceil(log2(depth)) + 1``
    vectorised rounds suffice instead of one round per level.

    Args:
        pred: ``(B, L)`` integer array; ``pred[i, v]`` is the parent of ``v`` in the tree
            rooted at ``roots[i]``, negative where ``v`` has none (the root, unreachable
            vertices), as scipy's Dijkstra returns it.
        roots: ``(B,)`` the root of each row.

    Returns:
        ``(B, L)`` int32: edges from ``v`` up to the root, ``0`` at the root, ``-1`` where
        ``v`` is not in the tree.

    Example:
        >>> import numpy as np
        >>> # tree of 0: 2 -> 1 -> 0, 3 outside; tree of 3: 1 -> 0 -> 3, 2 outside
        >>> pred = np.array([[-9999, 0, 1, -9999], [3, 0, -9999, -9999]])
        >>> tree_depths(pred, np.array([0, 3])).tolist()
        [[0, 1, 2, -1], [1, 2, -1, 0]]
    """
    B, L = pred.shape
    depth = np.empty((B, L), dtype=np.int32)
    step = max(1, _CACHE_PAIRS // max(L, 1))
    for start in range(0, B, step):
        rows = slice(start, start + step)
        depth[rows] = _pointer_jumping(pred[rows], roots[rows])
    return depth


def _pointer_jumping(pred: np.ndarray, roots: np.ndarray) -> np.ndarray:
    """:func:`tree_depths` of one block of rows, in one pass of vectorised rounds."""
    B, L = pred.shape
    rows = np.arange(B)
    parent = pred >= 0
    # flat pointers into the block; the root (and every vertex outside the tree) points at
    # the root, which spans 0 edges
    index = np.int32 if B * L < 2**31 else np.int64
    offset = (rows * L).astype(index)[:, None]
    root = offset + roots.astype(index)[:, None]
    up = np.where(parent, pred.astype(index, copy=False) + offset, root).ravel()
    span = parent.astype(np.int32).ravel()
    gathered = np.empty_like(span)
    jumped = np.empty_like(up)
    while True:
        np.take(span, up, out=gathered, mode="wrap")
        span += gathered
        np.take(up, up, out=jumped, mode="wrap")
        if np.array_equal(jumped, up):
            break
        up, jumped = jumped, up
    depth = span.reshape(B, L)
    parent[rows, roots] = True  # in the tree: the vertices with a parent, and the root
    depth[~parent] = -1
    return depth


def _reversed_graph(weights: torch.Tensor) -> csr_matrix:
    """The reversed graph as a csr matrix: entry ``(t, s)`` holds the weight of edge ``s -> t``.

    Built from the edge list, not from a dense copy. Zero weights would vanish in a sparse
    matrix: they are lifted to 1e-12. Self-loops are dropped. The entries of a row are in
    increasing ``s``, as in ``csr_matrix`` of the dense transpose (Dijkstra breaks ties by
    the order it scans a row, so this keeps its choices).
    """
    if weights.dim() != 2 or weights.shape[0] != weights.shape[1]:
        raise ValueError(f"weights must be a square (L, L) matrix; got {tuple(weights.shape)}")
    w = weights.detach().cpu()
    edge = torch.isfinite(w)
    src, dst = edge.nonzero(as_tuple=True)  # row-major: sorted by source, then target
    values = w[src, dst].double().numpy()
    if (values < 0).any():
        raise ValueError("edge weights must be non-negative for Dijkstra")
    off_diagonal = (src != dst).numpy()
    L = w.shape[0]
    return csr_matrix(
        (np.maximum(values[off_diagonal], 1e-12), (dst.numpy()[off_diagonal], src.numpy()[off_diagonal])),
        shape=(L, L),
    )


def _tables(weights: torch.Tensor, *, with_dist: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """:func:`shortest_path_tables`, the distance table only ``with_dist``.

    Dijkstra runs on the reversed graph from every target ``t``, a block of targets at a
    time: the predecessor of ``s`` in the search tree of ``t`` is the successor of ``s`` on
    the shortest path ``s -> t``, and the depth of ``s`` in that tree is the path's number of
    edges (:func:`tree_depths`). Each block is written into column block ``t`` of the tables.
    """
    graph_t = _reversed_graph(weights)
    L = graph_t.shape[0]
    next_hop = torch.empty((L, L), dtype=torch.long)
    hops = torch.empty((L, L), dtype=torch.long)
    dist = torch.empty((L, L), dtype=torch.float32) if with_dist else None
    for start in range(0, L, _TARGET_BLOCK):
        targets = np.arange(start, min(start + _TARGET_BLOCK, L))
        dist_t, pred_t = dijkstra(graph_t, directed=True, indices=targets, return_predecessors=True)
        cols = slice(start, start + targets.size)
        hops.numpy()[:, cols] = tree_depths(pred_t, targets).T
        successor = np.where(pred_t >= 0, pred_t, -1)
        successor[np.arange(targets.size), targets] = targets
        next_hop.numpy()[:, cols] = successor.T
        if dist is not None:
            dist.numpy()[:, cols] = dist_t.T
    return next_hop, hops, dist


class ShortestPaths:
    """Shortest-path tables over fixed edge weights, computed column by column on demand.

    Reads give the values of :func:`next_hop_tables` on the same weights (the same Dijkstra
    searches, run only for the targets asked for), with rows of the ``invalid`` landmarks set
    to ``-1``. Computed columns are kept in a compact store (``(L, K)`` for ``K`` targets so
    far), so memory grows with what was asked, not with ``L^2``.

    Args:
        weights: ``(L, L)`` non-negative edge weights, ``inf`` where there is no edge.
        valid: ``(L,)`` bool, the landmark slots in use (``None``: all).

    Example:
        >>> import torch
        >>> inf = float("inf")
        >>> w = torch.tensor([[inf, 1.0, inf], [inf, inf, 1.0], [inf, inf, inf]])
        >>> paths = ShortestPaths(w)
        >>> paths.next_hop(torch.tensor([0, 1]), torch.tensor([2, 2])).tolist()
        [1, 2]
        >>> paths.hops(torch.tensor([0]), torch.tensor([2])).tolist(), paths.num_columns
        ([2], 1)
        >>> paths.reachable(torch.tensor([1, -1])).tolist()
        [[False, True, True], [False, False, False]]
    """

    def __init__(self, weights: torch.Tensor, valid: torch.Tensor | None = None) -> None:
        self._reversed = _reversed_graph(weights)
        L = self.size = self._reversed.shape[0]
        self._invalid = None if valid is None else (~valid.detach().cpu().bool()).numpy()
        self._column = torch.full((L,), -1, dtype=torch.long)  # target -> column of the store
        self._next_hop = torch.empty((L, 0), dtype=torch.long)
        self._hops = torch.empty((L, 0), dtype=torch.long)
        self._row = torch.full((L,), -1, dtype=torch.long)  # source -> row of the reachability store
        self._reach = torch.empty((0, L), dtype=torch.bool)
        self._forward: csr_matrix | None = None
        self._full: tuple[torch.Tensor, torch.Tensor] | None = None
        self.num_columns = 0
        self.num_rows = 0

    def _ensure_columns(self, target: torch.Tensor) -> torch.Tensor:
        """Columns of ``target`` in the store, computing the missing ones in one Dijkstra call."""
        target = target.reshape(-1)
        missing = target[self._column[target] < 0]
        if missing.numel():  # the common case, every column already there, skips the unique
            missing = torch.unique(missing)
        for start in range(0, missing.numel(), _TARGET_BLOCK):
            self._add_columns(missing[start:start + _TARGET_BLOCK])
        return self._column[target]

    def _add_columns(self, missing: torch.Tensor) -> None:
        """Run Dijkstra from the ``missing`` targets on the reversed graph and store their columns."""
        targets = missing.numpy()
        _, pred_t = dijkstra(self._reversed, directed=True, indices=targets, return_predecessors=True)
        hops = tree_depths(pred_t, targets).T.astype(np.int64)
        successor = np.where(pred_t >= 0, pred_t, -1)
        successor[np.arange(targets.size), targets] = targets
        successor = successor.T
        if self._invalid is not None:
            successor[self._invalid] = -1
            hops[self._invalid] = -1
        n, k = self.num_columns, targets.size
        if n + k > self._next_hop.shape[1]:  # grow the store by doubling
            width = min(self.size, max(2 * self._next_hop.shape[1], n + k, 8))
            grow = torch.empty((self.size, width - n), dtype=torch.long)
            self._next_hop = torch.cat([self._next_hop[:, :n], grow], dim=1)
            self._hops = torch.cat([self._hops[:, :n], torch.empty_like(grow)], dim=1)
        self._next_hop[:, n:n + k] = torch.from_numpy(np.ascontiguousarray(successor))
        self._hops[:, n:n + k] = torch.from_numpy(np.ascontiguousarray(hops))
        self._column[missing] = torch.arange(n, n + k)
        self.num_columns = n + k

    def next_hop(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``next_hop[source, target]`` elementwise (same shapes, on ``source``'s device; -1: no path)."""
        column = self._ensure_columns(target.cpu()).reshape(target.shape)
        return self._next_hop[source.cpu(), column].to(source.device)

    def hops(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``hops[source, target]`` elementwise (-1: unreachable)."""
        column = self._ensure_columns(target.cpu()).reshape(target.shape)
        return self._hops[source.cpu(), column].to(source.device)

    def reachable(self, source: torch.Tensor) -> torch.Tensor:
        """``(B, L)`` bool: the valid landmarks reachable from each ``source`` (``(B,)``; -1: none).

        The same set as ``hops[source] >= 0`` of the full tables, from one breadth-first
        search per new source (unweighted Dijkstra on the forward graph).
        """
        device = source.device
        source = source.reshape(-1).cpu()
        ok = source >= 0
        src = source.clamp_min(0)
        missing = torch.unique(src[ok & (self._row[src] < 0)])
        if missing.numel():
            if self._forward is None:
                self._forward = self._reversed.T.tocsr()
            dist = dijkstra(self._forward, directed=True, indices=missing.numpy(), unweighted=True)
            reach = torch.from_numpy(np.isfinite(dist))
            if self._invalid is not None:
                reach[:, torch.from_numpy(self._invalid)] = False
                reach[torch.from_numpy(self._invalid[missing.numpy()])] = False
            self._reach = torch.cat([self._reach[:self.num_rows], reach])
            self._row[missing] = torch.arange(self.num_rows, self.num_rows + missing.numel())
            self.num_rows += missing.numel()
        rows = self._reach[self._row[src].clamp_min(0)] if self.num_rows else torch.zeros(
            (source.numel(), self.size), dtype=torch.bool)
        return (rows & ok.unsqueeze(1)).to(device)

    def tables(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The full ``(next_hop, hops)`` tables (all ``L`` columns; the cost of
        :func:`next_hop_tables`, paid once). Read-only views: do not write into them."""
        if self._full is None:
            columns = self._ensure_columns(torch.arange(self.size))
            self._full = self._next_hop[:, columns], self._hops[:, columns]
        return self._full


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
