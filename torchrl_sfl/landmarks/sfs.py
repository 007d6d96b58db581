"""Successor feature similarity (SFS), the distance-like metric of SFL.

``SFS(s, s')`` is the cosine similarity of the *state* successor features
``psi(s) = mean_a psi(s, a)`` of the fixed uniform random policy (Hoang et al., 2021,
section 3.1). Following the authors' code we average over actions first and normalise
afterwards. All functions are batched: B queries against L landmarks are one matmul.
"""

from __future__ import annotations

import functools

import torch

__all__ = [
    "normalize",
    "state_sf",
    "sfs",
    "masked_sfs",
    "window_median",
    "window_median_reference",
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

    Computed for every landmark with a selection network over the ``W`` steps (elementwise
    ``minimum`` / ``maximum`` of ``(B, L)`` slices, only the comparisons the median needs),
    not a sort of ``B * L`` windows; the result equals :func:`window_median_reference` (the
    sort-based definition) exactly, NaN and infinite entries included, on any device.

    Args:
        history: ``(B, W, L)`` SFS vectors of the last W steps (most recent last), floating point.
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
    B, W, L = _check_history(history, count, rule)
    if rule == "authors":
        full = _authors_full_median(history) if W > 1 else history[:, -1]
        if count is None:
            return full
        filling = (count.reshape(B).to(history.device) < W).unsqueeze(1)
        return torch.where(filling, history[:, -1], full)
    return _lower_median(history, count)


def window_median_reference(history: torch.Tensor, count: torch.Tensor | None = None, *,
                            rule: str = "lower") -> torch.Tensor:
    """The definition :func:`window_median` computes: a sort of every landmark's window.

    ``"lower"``: the valid entries of a window sorted (the missing ones pushed to ``+inf``;
    ``torch.sort`` puts NaN after ``+inf``), then the entry at ``(count - 1) // 2``;
    ``torch.median`` without ``count``. ``"authors"``: ``torch.quantile(0.5)`` of the full
    window, the last value while it fills. Kept as the reference of the tests and benchmarks.

    Example:
        >>> import torch
        >>> h = torch.tensor([[[0.1], [0.9], [0.5], [0.7]]])
        >>> window_median_reference(h, torch.tensor([3]))  # lower median of 0.9, 0.5, 0.7
        tensor([[0.7000]])
    """
    B, W, L = _check_history(history, count, rule)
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


def _check_history(history: torch.Tensor, count: torch.Tensor | None, rule: str) -> tuple[int, int, int]:
    """``(B, W, L)`` of a valid history, or a ``ValueError`` naming the problem."""
    if history.dim() != 3:
        raise ValueError(f"history must be (B, W, L); got {tuple(history.shape)}")
    if rule not in ("lower", "authors"):
        raise ValueError(f"rule={rule!r}: use 'lower' or 'authors'")
    if not history.is_floating_point():
        raise ValueError(f"history must be a floating-point tensor; got dtype {history.dtype}")
    B, W, L = history.shape
    if count is not None and count.numel() != B:
        raise ValueError(f"count must hold one entry per window (B={B}); got shape {tuple(count.shape)}")
    return B, W, L


@functools.lru_cache(maxsize=None)
def _sorting_network(n: int) -> tuple[tuple[int, int], ...]:
    """Batcher's odd-even merge sort on ``n`` wires: comparators ``(i, j)``, ``i < j``, in order.

    Built for the next power of two; comparators touching the padding wires are dropped
    (padding wires hold ``+inf``, so those comparators never move a value).

    Example:
        >>> _sorting_network(3)
        ((0, 1), (0, 2), (1, 2))
    """
    size = 1
    while size < n:
        size *= 2
    pairs = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    a, b = i + j, i + j + k
                    if a // (2 * p) == b // (2 * p) and b < n:
                        pairs.append((a, b))
            k //= 2
        p *= 2
    return tuple(pairs)


@functools.lru_cache(maxsize=None)
def _selection_plan(n: int, positions: tuple[int, ...]) -> tuple[tuple[int, int, bool, bool], ...]:
    """The comparators of :func:`_sorting_network` that the sorted ``positions`` depend on.

    Returns ``(i, j, want_min, want_max)``: which of a comparator's two outputs is still read.

    Example:
        >>> len(_sorting_network(8)), len(_selection_plan(8, (3,)))
        (19, 17)
    """
    needed = set(positions)
    plan = []
    for i, j in reversed(_sorting_network(n)):
        want_min, want_max = i in needed, j in needed
        if want_min or want_max:
            plan.append((i, j, want_min, want_max))
            needed |= {i, j}
    return tuple(reversed(plan))


def _select(values: list[torch.Tensor], positions: tuple[int, ...]) -> list[torch.Tensor]:
    """The entries at sorted ``positions`` of ``values`` (same-shape tensors, no NaN), elementwise."""
    wires = list(values)
    for i, j, want_min, want_max in _selection_plan(len(wires), positions):
        a, b = wires[i], wires[j]
        if want_min:
            wires[i] = torch.minimum(a, b)
        if want_max:
            wires[j] = torch.maximum(a, b)
    return [wires[p] for p in positions]


def _on_host(t: torch.Tensor) -> bool:
    """Whether reading a flag of ``t`` on the host is free (a CPU tensor).

    The medians skip the work that only NaN, infinities or filling windows need after such a
    read; on an accelerator they take the general path instead of a device synchronisation.
    """
    return t.device.type == "cpu"


def _lower_median(history: torch.Tensor, count: torch.Tensor | None) -> torch.Tensor:
    """``"lower"`` rule of :func:`window_median` by a selection network.

    The lower median of ``c`` valid entries is the sorted entry ``k = (c - 1) // 2``. Filling
    ``m - k`` of the ``W - c`` missing entries with ``-inf`` and the others with ``+inf``
    (``m = (W - 1) // 2``) moves it to the fixed position ``m`` of every window. NaN sorts
    last in ``torch.sort``: with ``n`` NaN among the valid entries the result is NaN exactly
    when ``k >= W - n`` (``torch.median``, without ``count``: when ``n > 0``); the network
    sees them as ``+inf``.
    """
    B, W, L = history.shape
    device = history.device
    m = (W - 1) // 2
    inf = float("inf")
    finite = _on_host(history) and bool(torch.isfinite(history.sum()))  # no NaN, no infinity
    if finite:
        clean, isnan = history, None
    else:
        isnan = history.isnan()
        clean = torch.nan_to_num(history, nan=inf, posinf=inf, neginf=-inf)
    nan_result = None
    if count is None:  # torch.median: NaN wherever the window holds one
        x = clean
        if not finite:
            nan_result = isnan.any(dim=1)
    elif _on_host(count) and bool((count >= W).all()):  # every window full: nothing to fill
        x = clean
        if not finite:
            nan_result = isnan.sum(dim=1) >= W - m
    else:
        count = count.reshape(B).to(device).clamp(1, W)
        k = (count - 1) // 2
        steps = torch.arange(W, device=device).unsqueeze(0)
        valid = (steps >= (W - count).unsqueeze(1)).unsqueeze(-1)  # (B, W, 1): the last `count` steps
        fill = torch.full((B, W, 1), inf, dtype=history.dtype, device=device)
        fill.masked_fill_((steps < (m - k).unsqueeze(1)).unsqueeze(-1), -inf)
        x = torch.where(valid, clean, fill)
        if not finite:
            nan_result = k.unsqueeze(1) >= W - (isnan & valid).sum(dim=1)
    (median,) = _select(list(x.unbind(1)), (m,))
    return median if nan_result is None else median.masked_fill(nan_result, float("nan"))


def _authors_full_median(history: torch.Tensor) -> torch.Tensor:
    """``torch.quantile(history, 0.5, dim=1)`` by a selection network, bit for bit.

    ``quantile`` takes the sorted entries below and above rank ``0.5 (W - 1)`` and
    ``lerp``s them with weight ``rank - floor(rank)`` (also when the two are one entry, so
    that a window of ``+inf`` gives NaN as it does there); a window holding NaN gives NaN.
    """
    W = history.shape[1]
    below, above = (W - 1) // 2, W // 2
    weight = torch.tensor(0.5 if below != above else 0.0, dtype=history.dtype, device=history.device)
    finite = _on_host(history) and bool(torch.isfinite(history.sum()))
    x = history if finite else history.nan_to_num(nan=float("inf"), posinf=float("inf"), neginf=-float("inf"))
    picked = _select(list(x.unbind(1)), (below,) if below == above else (below, above))
    out = torch.lerp(picked[0], picked[-1], weight)
    return out if finite else out.masked_fill(history.isnan().any(dim=1), float("nan"))
