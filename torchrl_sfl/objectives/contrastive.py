"""Time-contrastive feature learning (supplement C.2)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from torchrl_sfl.objectives._common import check_reduction, encode_slices, read_key

__all__ = ["TimeContrastiveLoss", "sample_triplet_indices"]


def sample_triplet_indices(
    T: int,
    num: int,
    *,
    pos_radius: int = 2,
    neg_min: int = 10,
    neg_max: int = 15,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Anchor/positive/negative time indices within slices of length ``T``.

    Positives are uniform in ``[t - pos_radius, t + pos_radius] \\ {t}``, negatives uniform
    in ``[t - neg_max, t - neg_min] U [t + neg_min, t + neg_max]``, both clipped to the slice.
    Anchors are drawn among the steps that have at least one admissible negative.

    Returns three ``(num,)`` long tensors.
    """
    if T <= neg_min:
        raise ValueError(f"slice length T={T} must exceed neg_min={neg_min} to find negatives")
    t_all = torch.arange(T)
    offs_n = torch.cat([torch.arange(-neg_max, -neg_min + 1), torch.arange(neg_min, neg_max + 1)])
    offs_p = torch.tensor([o for o in range(-pos_radius, pos_radius + 1) if o != 0])
    cand_n = t_all[:, None] + offs_n[None]  # (T, 2k)
    ok_n = (cand_n >= 0) & (cand_n < T)
    anchors_ok = ok_n.any(dim=1)
    a = t_all[anchors_ok][torch.randint(0, int(anchors_ok.sum()), (num,), generator=generator)]
    cand_p = a[:, None] + offs_p[None]
    ok_p = (cand_p >= 0) & (cand_p < T)
    p = cand_p.gather(1, torch.multinomial(ok_p.float(), 1, generator=generator)).squeeze(1)
    cn = a[:, None] + offs_n[None]
    okn = (cn >= 0) & (cn < T)
    n = cn.gather(1, torch.multinomial(okn.float(), 1, generator=generator)).squeeze(1)
    return a, p, n


class TimeContrastiveLoss(LossModule):
    """Triplet loss that pulls temporally close observations together (supplement C.2).

    For an anchor ``o_t`` of a trajectory slice, a positive within ``+-pos_radius`` steps
    and a negative ``neg_min..neg_max`` steps away, the loss is
    ``max(0, margin + |f(a) - f(p)| - |f(a) - f(n)|)`` (the authors' code, non-squared
    distances) or, with ``squared=True``, the paper's eq. 9 with squared distances.

    Args:
        encoder: the feature encoder ``f`` (e.g. :class:`MiniGridEncoder`, norm 10).
        margin: triplet margin ``m`` (2).
        pos_radius: positives are at most this many steps from the anchor (2).
        neg_min: negatives are at least this many steps from the anchor (10).
        neg_max: negatives are at most this many steps from the anchor (15).
        triplets_per_slice: anchors drawn per slice.
        squared: use squared distances.
        generator: torch generator for the triplet draws (``None``: the global RNG).
        reduction: how ``loss_tcl`` reduces the per-triplet hinge losses, as in TorchRL
            losses: ``"mean"`` (default), ``"sum"``, or ``"none"``: a ``[B,
            triplets_per_slice]`` tensor, one row per slice.

    Keys (``set_keys``; :attr:`in_keys` lists the one always read): ``observation``
    ("pixels") of slices ``[B, T]`` with ``T > neg_min``; optional ``features``
    ("features", ``[B, T, d]``): the encoder's output for those frames, computed by the
    caller *with* gradient (e.g. one encoder pass shared with :class:`SuccessorFeatureLoss`);
    when present the encoder is not called.

    Returns a TensorDict with the :attr:`out_keys`: ``loss_tcl`` and the scalar diagnostic
    ``tcl_accuracy`` (the fraction of triplets whose positive is nearer than the negative).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sfl.modules import MiniGridEncoder
        >>> loss = TimeContrastiveLoss(MiniGridEncoder(grid_size=9))
        >>> td = TensorDict({"pixels": torch.randint(0, 11, (2, 20, 9, 9, 3), dtype=torch.uint8)}, [2, 20])
        >>> sorted(loss(td).keys())
        ['loss_tcl', 'tcl_accuracy']
        >>> loss.in_keys
        ['pixels']
        >>> TimeContrastiveLoss(MiniGridEncoder(grid_size=9), reduction="none")(td)["loss_tcl"].shape
        torch.Size([2, 8])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss."""

        observation: NestedKey = "pixels"
        features: NestedKey = "features"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_tcl", "tcl_accuracy"]

    def __init__(
        self,
        encoder: nn.Module,
        *,
        margin: float = 2.0,
        pos_radius: int = 2,
        neg_min: int = 10,
        neg_max: int = 15,
        triplets_per_slice: int = 8,
        squared: bool = False,
        generator: torch.Generator | None = None,
        reduction: str | None = None,
    ) -> None:
        reduction = check_reduction(reduction)
        if not 0 < pos_radius < neg_min <= neg_max:
            raise ValueError(
                f"need 0 < pos_radius ({pos_radius}) < neg_min ({neg_min}) <= neg_max ({neg_max})"
            )
        super().__init__()
        self.encoder = encoder
        self.margin = margin
        self.pos_radius = pos_radius
        self.neg_min = neg_min
        self.neg_max = neg_max
        self.triplets_per_slice = triplets_per_slice
        self.squared = squared
        self.generator = generator
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys the loss always reads (the optional ``features`` key aside)."""
        return [self.tensor_keys.observation]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.batch_dims != 2:
            raise ValueError(
                f"TimeContrastiveLoss expects slices [B, T]; got batch size {tuple(tensordict.batch_size)}"
            )
        B, T = tensordict.shape
        k = self.triplets_per_slice
        a, p, n = sample_triplet_indices(
            T, B * k, pos_radius=self.pos_radius, neg_min=self.neg_min, neg_max=self.neg_max, generator=self.generator
        )
        rows = torch.arange(B).repeat_interleave(k)
        idx = torch.stack([a, p, n], dim=1)  # (B*k, 3)
        # Encode each distinct frame once (a slice of T frames serves up to 3k triplet slots):
        # for an encoder that treats samples independently (no BatchNorm in training mode, no
        # dropout) the same loss and gradient as encoding anchors, positives and negatives
        # separately, at a third of the encoder cost when 3k >= T (MiniGrid: k = T = 16).
        # A BatchNorm encoder sees each frame once in its batch statistics instead of as
        # often as it is drawn.
        flat = rows.unsqueeze(1) * T + idx  # (B*k, 3) into the flattened slices
        feats = tensordict.get(self.tensor_keys.features, None)
        if feats is not None:  # the caller's encoder pass (with gradient)
            f = feats.flatten(0, 1).flatten(1)[flat]
        else:
            uniq, inverse = torch.unique(flat, return_inverse=True)
            obs = read_key(tensordict, self.tensor_keys.observation, "observation", "TimeContrastiveLoss")
            emb = encode_slices(self.encoder, obs, uniq).flatten(1)  # (frame stacks: each frame once)
            f = emb[inverse]  # (B*k, 3, d)
        d_ap = (f[:, 0] - f[:, 1]).norm(dim=-1)
        d_an = (f[:, 0] - f[:, 2]).norm(dim=-1)
        if self.squared:
            d_ap, d_an = d_ap**2, d_an**2
        hinge = torch.relu(self.margin + d_ap - d_an)  # (B*k,), slice by slice
        if self.reduction == "none":
            loss = hinge.reshape(B, k)
        else:
            loss = hinge.mean() if self.reduction == "mean" else hinge.sum()
        accuracy = (d_ap < d_an).float().mean().detach()
        return TensorDict({"loss_tcl": loss, "tcl_accuracy": accuracy}, [])
