"""Shared by the losses: the ``reduction`` argument (as TorchRL losses take it) and key reads."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

REDUCTIONS = ("mean", "sum", "none")


def check_reduction(reduction: str | None) -> str:
    """``reduction`` validated; ``None`` is ``"mean"`` (TorchRL's default)."""
    if reduction is None:
        return "mean"
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction={reduction!r}: use one of {REDUCTIONS}")
    return reduction


def masked_reduce(per: torch.Tensor, mask: torch.Tensor, reduction: str) -> torch.Tensor:
    """Reduce per-element losses over the elements where ``mask`` (float, 0 or 1) is 1.

    ``"mean"``: the sum over the masked elements divided by their number (at least 1, so
    an empty mask gives 0); ``"sum"``: that sum; ``"none"``: ``per * mask``, the shape of
    ``per`` with zeros where the mask is 0.
    """
    masked = per * mask
    if reduction == "none":
        return masked
    total = masked.sum()
    if reduction == "sum":
        return total
    return total / mask.sum().clamp_min(1.0)


def read_key(tensordict: TensorDictBase, key: NestedKey, name: str, loss: str) -> torch.Tensor:
    """``tensordict[key]``, or a ``KeyError`` that names the key and its ``set_keys`` name."""
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(f"{loss} reads {name!r} from {key!r}, which the input lacks "
                       f"(rename it with set_keys({name}=...))")
    return value


def encode_slices(encoder, slices: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """``encoder`` on the observations of trajectory slices ``[B, L, ...]``: all of them
    (``[B * L, d]``), or those at the flat ``index`` into the ``B * L``.

    An encoder of frame stacks with a ``slice_features`` method (``ViZDoomEncoder``) encodes each
    distinct frame of a slice once there; any other is called on the flattened observations.
    """
    fn = getattr(encoder, "slice_features", None)
    if fn is not None:
        return fn(slices, index)
    flat = slices.flatten(0, 1)
    return encoder(flat if index is None else flat[index])
