"""Farthest point sampling (FPS), MSS's landmark selection.

MSS (Huang et al., 2019; supplement C.6 of Hoang et al., 2021) chooses landmarks by FPS over
a random subset of replay states, in the feature space of the UVFA's encoder: start from
one point, then repeatedly add the point whose distance to the nearest already chosen point
is largest. The chosen set spreads to the boundary of the explored region.
"""

from __future__ import annotations

import torch

__all__ = ["farthest_point_sampling"]


def farthest_point_sampling(
    points: torch.Tensor,
    num_samples: int,
    *,
    start_index: int = 0,
    distances: torch.Tensor | None = None,
) -> torch.Tensor:
    """Indices of ``num_samples`` points chosen by greedy farthest point sampling.

    Args:
        points: ``(N, d)`` points (ignored when ``distances`` is given; may then be ``None``).
        num_samples: how many to choose, ``1 <= num_samples``; capped at ``N``.

    Keyword Args:
        start_index: index of the first chosen point (MSS draws it at random; pass
            ``torch.randint`` for that).
        distances: optional ``(N, N)`` precomputed distance matrix (non-negative); Euclidean
            distances between ``points`` otherwise.

    Returns:
        ``(min(num_samples, N),)`` long tensor of distinct indices, in selection order.
        Ties go to the lowest index.

    Example:
        >>> import torch
        >>> pts = torch.tensor([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [5.0, 0.0]])
        >>> farthest_point_sampling(pts, 3).tolist()
        [0, 2, 3]
    """
    if distances is not None:
        if distances.dim() != 2 or distances.shape[0] != distances.shape[1]:
            raise ValueError(f"distances must be (N, N); got {tuple(distances.shape)}")
        n = distances.shape[0]
    else:
        if points is None or points.dim() != 2:
            raise ValueError(
                f"points must be an (N, d) tensor; got "
                f"{None if points is None else tuple(points.shape)}"
            )
        n = points.shape[0]
    if n == 0:
        raise ValueError("farthest_point_sampling needs at least one point; got N=0")
    if num_samples < 1:
        raise ValueError(f"num_samples={num_samples} must be >= 1")
    if not 0 <= start_index < n:
        raise ValueError(f"start_index={start_index} is out of range; allowed [0, {n - 1}]")
    k = min(int(num_samples), n)

    def dist_to(i: int) -> torch.Tensor:
        if distances is not None:
            return distances[i].float()
        return (points.float() - points[i].float()).norm(dim=-1)

    chosen = [int(start_index)]
    nearest = dist_to(start_index)
    nearest[start_index] = -1.0
    for _ in range(k - 1):
        nxt = int(torch.argmax(nearest))
        chosen.append(nxt)
        nearest = torch.minimum(nearest, dist_to(nxt))
        nearest[torch.tensor(chosen)] = -1.0
    return torch.tensor(chosen, dtype=torch.long)
