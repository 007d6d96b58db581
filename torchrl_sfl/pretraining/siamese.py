"""SPTM's siamese reachability classifier: are two frames a few steps apart, or far?

SPTM's network (Savinov et al. 2018, public code): one branch per frame, shared between the
two frames of a pair (a ResNet-18 on RGB 160x120 giving a 512-d embedding), the two embeddings
concatenated, four fully connected layers of 512 units with BatchNorm and ReLU, and a 2-way
softmax trained with cross-entropy. SFL then used the branch alone, frozen, as its per-frame
feature map, standardised by the moving statistics of the branch's top BatchNorm.

:class:`FrameEmbedding` is the branch: a trunk of the package's per-frame encoder
(:class:`~torchrl_sfl.modules.vizdoom_encoder.ViZDoomEncoder` with one frame: the small conv of
its ``"cpu"`` preset, or :class:`~torchrl_sfl.modules.vizdoom_encoder.ResNet18Trunk`) followed
by that top ``BatchNorm1d``. :class:`SiameseReachability` adds the head. Sizes are named presets
(:data:`SIAMESE_PRESETS`):

* ``"cpu"``: grayscale 80x60 frames (the CPU encoder preset's), the 16-32-32 conv trunk, a
  64-d embedding, a 4 x 256 head: trainable on a 2-core CPU within an hour.
* ``"cpu-rgb"``: the same network on RGB 80x60 frames (colour is a cue to place on SPTM's
  maps; only the first conv layer grows).
* ``"paper"``: RGB 160x120, ResNet-18, 512-d, a 4 x 512 head: SPTM's sizes, for a GPU.

Example:
    >>> import torch
    >>> net = SiameseReachability.preset("cpu")
    >>> a = torch.randint(0, 256, (3, 1, 60, 80), dtype=torch.uint8)
    >>> net(a, a).shape, net.branch(a).shape
    (torch.Size([3, 2]), torch.Size([3, 64]))
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

__all__ = ["SIAMESE_PRESETS", "FrameEmbedding", "SiameseReachability", "resolve_device"]

#: Network sizes. ``frame_size`` is (H, W); ``head_hidden`` the widths of the pair head.
SIAMESE_PRESETS: dict[str, dict] = {
    "cpu": dict(
        frame_channels=1,
        frame_size=(60, 80),
        arch="conv",
        embedding_dim=64,
        channels=(16, 32, 32),
        head_hidden=(256, 256, 256, 256),
    ),
    "paper": dict(
        frame_channels=3,
        frame_size=(120, 160),
        arch="resnet18",
        embedding_dim=512,
        channels=(16, 32, 32),
        head_hidden=(512, 512, 512, 512),
    ),
}
SIAMESE_PRESETS["cpu-rgb"] = {**SIAMESE_PRESETS["cpu"], "frame_channels": 3}  # the cpu network on RGB frames


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``None`` or ``"auto"``: CUDA when present, else CPU; anything else as ``torch.device``.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class FrameEmbedding(nn.Module):
    """The per-frame branch: conv or ResNet-18 trunk, linear to ``embedding_dim``, BatchNorm.

    :meth:`raw` is the trunk's embedding before the top BatchNorm; :meth:`forward` applies the
    BatchNorm (batch statistics in train mode, moving statistics in eval mode, with its affine
    parameters) as the pair head sees it. SFL's frozen features are ``raw`` standardised by the
    moving statistics alone (:class:`~torchrl_sfl.pretraining.encoder.FrozenStackEncoder`).

    Inputs: frames ``(*batch, frame_channels, H, W)``, uint8 (scaled by 1/255) or float.

    Args:
        frame_channels: 1 (grayscale) or 3 (RGB).
        frame_size: ``(H, W)``, (60, 80) or (120, 160).
        arch: ``"conv"`` or ``"resnet18"`` (see :class:`ViZDoomEncoder`).
        embedding_dim: width of the embedding.
        channels: the conv widths of ``arch="conv"``.
        device: where the parameters live (``None``/``"auto"``: CUDA when present).

    Example:
        >>> emb = FrameEmbedding(frame_channels=1, frame_size=(60, 80), arch="conv", embedding_dim=8)
        >>> emb(torch.zeros(2, 5, 1, 60, 80)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(
        self,
        *,
        frame_channels: int = 1,
        frame_size: Sequence[int] = (60, 80),
        arch: str = "conv",
        embedding_dim: int = 64,
        channels: Sequence[int] = (16, 32, 32),
        device: str | torch.device | None = None,
    ) -> None:
        super().__init__()
        self.trunk = ViZDoomEncoder(
            frame_stack=1,
            frame_channels=frame_channels,
            frame_size=frame_size,
            arch=arch,
            per_frame_dim=embedding_dim,
            channels=channels,
            out_norm=None,
        )
        self.norm = nn.BatchNorm1d(embedding_dim)
        self.frame_channels = int(frame_channels)
        self.frame_size = tuple(int(v) for v in frame_size)
        self.embedding_dim = int(embedding_dim)
        self.to(resolve_device(device))

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """One frame's shape ``(C, H, W)``."""
        return (self.frame_channels, *self.frame_size)

    def _flat(self, frames: torch.Tensor) -> torch.Tensor:
        if tuple(frames.shape[-3:]) != self.frame_shape:
            raise ValueError(
                f"{type(self).__name__} expects frames (*batch, {', '.join(map(str, self.frame_shape))}); "
                f"got {tuple(frames.shape)}. Match the env's grayscale/downsample to the preset."
            )
        return frames.reshape(-1, *self.frame_shape)

    def raw(self, frames: torch.Tensor) -> torch.Tensor:
        """The embedding before the top BatchNorm, ``(*batch, embedding_dim)``."""
        batch = frames.shape[:-3]
        return self.trunk.frame_features(self._flat(frames)).reshape(*batch, self.embedding_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        batch = frames.shape[:-3]
        z = self.trunk.frame_features(self._flat(frames))
        return self.norm(z).reshape(*batch, self.embedding_dim)


class SiameseReachability(nn.Module):
    """Siamese reachability classifier: logits ``(N, 2)`` (index 1 = reachable) of frame pairs.

    Both frames go through one :class:`FrameEmbedding` in a single batch (so its BatchNorm sees
    both halves of the pairs); the embeddings are concatenated ``[e(a), e(b)]`` and passed
    through ``len(head_hidden)`` layers of Linear, BatchNorm and ReLU, then a Linear to 2.

    Args:
        frame_channels, frame_size, arch, embedding_dim, channels: the branch
            (:class:`FrameEmbedding`).
        head_hidden: widths of the head's hidden layers (SPTM: four of 512).
        device: where the parameters live (``None``/``"auto"``: CUDA when present).

    Example:
        >>> net = SiameseReachability(embedding_dim=16, head_hidden=(32,), device="cpu")
        >>> x = torch.zeros(4, 1, 60, 80)
        >>> net(x, x).shape, net.reachability(x, x).shape
        (torch.Size([4, 2]), torch.Size([4]))
    """

    def __init__(
        self,
        *,
        frame_channels: int = 1,
        frame_size: Sequence[int] = (60, 80),
        arch: str = "conv",
        embedding_dim: int = 64,
        channels: Sequence[int] = (16, 32, 32),
        head_hidden: Sequence[int] = (256, 256, 256, 256),
        device: str | torch.device | None = None,
    ) -> None:
        super().__init__()
        head_hidden = tuple(int(h) for h in head_hidden)
        if any(h < 1 for h in head_hidden):
            raise ValueError(f"head_hidden={head_hidden} must hold widths >= 1")
        self.net_kwargs = dict(
            frame_channels=int(frame_channels),
            frame_size=[int(v) for v in frame_size],
            arch=arch,
            embedding_dim=int(embedding_dim),
            channels=[int(c) for c in channels],
            head_hidden=list(head_hidden),
        )
        device = resolve_device(device)
        self.branch = FrameEmbedding(
            frame_channels=frame_channels,
            frame_size=frame_size,
            arch=arch,
            embedding_dim=embedding_dim,
            channels=channels,
            device=device,
        )
        layers: list[nn.Module] = []
        width = 2 * int(embedding_dim)
        for h in head_hidden:
            layers += [nn.Linear(width, h), nn.BatchNorm1d(h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, 2))
        self.head = nn.Sequential(*layers).to(device)

    @classmethod
    def preset(cls, name: str, *, device: str | torch.device | None = None, **overrides) -> "SiameseReachability":
        """A network of :data:`SIAMESE_PRESETS` (``"cpu"`` or ``"paper"``) with overrides."""
        if name not in SIAMESE_PRESETS:
            raise ValueError(f"unknown siamese preset {name!r}; choose one of {sorted(SIAMESE_PRESETS)}")
        return cls(**{**SIAMESE_PRESETS[name], **overrides}, device=device)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """One frame's shape ``(C, H, W)``."""
        return self.branch.frame_shape

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        if a.shape != b.shape:
            raise ValueError(
                f"the two frames of each pair must have one shape; got {tuple(a.shape)} and {tuple(b.shape)}"
            )
        e = self.branch(torch.cat([a.reshape(-1, *self.frame_shape), b.reshape(-1, *self.frame_shape)]))
        ea, eb = e.chunk(2)
        return self.head(torch.cat([ea, eb], dim=-1))

    def reachability(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Probability ``(N,)`` that each pair is reachable (the softmax's class 1)."""
        return torch.softmax(self(a, b), dim=-1)[:, 1]
