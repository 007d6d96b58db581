"""Successor feature similarity (SFS), the distance-like metric of SFL.

``SFS(s, s')`` is the cosine similarity of the *state* successor features
``psi(s) = mean_a psi(s, a)`` of the fixed uniform random policy (Hoang et al., 2021,
section 3.1). Following the authors' code we average over actions first and normalise
afterwards. All functions are batched: B queries against L landmarks are one matmul.
"""

from __future__ import annotations

import torch

__all__ = [
    "normalize",
    "state_sf",
    "sfs",
    "masked_sfs",
    "window_median",
]


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """L2-normalise the last dimension of ``x``."""
    return x / x.norm(dim=-1, keepdim=True).clamp_min(eps)


def state_sf(sf: torch.Tensor, *, normalized: bool = True) -> torch.Tensor:
    """State successor features from state-action SFs.

    Args:
        sf: ``(*batch, A, d)`` state-action successor features ``psi(s, a)``.
        normalized: return ``psi(s) / |psi(s)|`` (what landmarks store) if True.

    Returns:
        ``(*batch, d)``.

    Example:
        >>> import torch
        >>> psi = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # one state, 2 actions, d=2
        >>> state_sf(psi)
        tensor([[0.7071, 0.7071]])
    """
    if sf.dim() < 2:
        raise ValueError(f"sf must have shape (*batch, A, d); got {tuple(sf.shape)}")
    out = sf.mean(dim=-2)
    return normalize(out) if normalized else out


def sfs(query: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
    """Cosine SFS of B normalised state SFs against L normalised landmark SFs.

    Args:
        query: ``(B, d)`` normalised state SFs.
        landmarks: ``(L, d)`` normalised landmark SFs.

    Returns:
        ``(B, L)`` similarities in ``[-1, 1]``, computed as one matmul.

    Example:
        >>> import torch
        >>> q = torch.eye(2)
        >>> sfs(q, torch.tensor([[1.0, 0.0], [0.6, 0.8]]))
        tensor([[1.0000, 0.6000],
                [0.0000, 0.8000]])
    """
    if query.shape[-1] != landmarks.shape[-1]:
        raise ValueError(
            f"query SF width {query.shape[-1]} != landmark SF width {landmarks.shape[-1]}"
        )
    return query @ landmarks.transpose(-1, -2)


def masked_sfs(query: torch.Tensor, landmarks: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Like :func:`sfs` but with ``-inf`` in the columns of unused landmark slots.

    Args:
        query: ``(B, d)``.
        landmarks: ``(L_max, d)`` landmark storage.
        valid: ``(L_max,)`` bool mask of used slots.
    """
    out = sfs(query, landmarks)
    return out.masked_fill(~valid, float("-inf"))


def window_median(history: torch.Tensor, count: torch.Tensor | None = None, *, rule: str = "lower") -> torch.Tensor:
    """Median over the time window of SFS histories (supplement D.1).

    Args:
        history: ``(B, W, L)`` SFS vectors of the last W steps (most recent last).
        count: optional ``(B,)`` number of valid entries at the end of each window (after
            an episode start fewer than W steps exist). Missing entries are ignored.
        rule: ``"lower"`` (ours): the lower median of the valid steps, also over a window that
            is still filling; ``"authors"`` (the authors' code): the true median (the mean of
            the two middle values for an even count) of a full window, and the last value while
            the window fills.

    Returns:
        ``(B, L)``: for each landmark, the median over the valid steps.

    Example:
        >>> import torch
        >>> h = torch.tensor([[[0.1], [0.9], [0.5], [0.7]]])
        >>> window_median(h)
        tensor([[0.5000]])
        >>> window_median(h, rule="authors")
        tensor([[0.6000]])
        >>> window_median(h, torch.tensor([2]))  # the last two steps are valid
        tensor([[0.5000]])
        >>> window_median(h, torch.tensor([2]), rule="authors")  # filling: the last value
        tensor([[0.7000]])
    """
    if history.dim() != 3:
        raise ValueError(f"history must be (B, W, L); got {tuple(history.shape)}")
    if rule not in ("lower", "authors"):
        raise ValueError(f"rule={rule!r}: use 'lower' or 'authors'")
    B, W, L = history.shape
    if rule == "authors":
        full = history.quantile(0.5, dim=1) if W > 1 else history[:, -1]
        if count is None:
            return full
        filling = (count.reshape(B) < W).unsqueeze(1)
        return torch.where(filling, history[:, -1], full)
    if count is None:
        return history.median(dim=1).values
    count = count.clamp(1, W)
    steps = torch.arange(W, device=history.device)
    valid = steps.unsqueeze(0) >= (W - count).unsqueeze(1)  # (B, W)
    # Sort with invalid entries pushed to +inf, then pick the lower median of valid ones.
    filled = history.masked_fill(~valid.unsqueeze(-1), float("inf"))
    sorted_h = filled.sort(dim=1).values
    idx = ((count - 1) // 2).view(B, 1, 1).expand(B, 1, L)
    return sorted_h.gather(1, idx).squeeze(1)
