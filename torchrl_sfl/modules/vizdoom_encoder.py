"""Per-frame convolutional encoder for stacked ViZDoom frames (the ``phi`` of SFL in ViZDoom).

Supplement C.2 of Hoang et al. (2021) encodes each of the 4 stacked first-person frames with
SPTM's ResNet-18 (512 features per frame) and concatenates them into a 2048-d feature. Those
pretrained weights are not available, so this encoder is trained inside the package (by the
time-contrastive loss on the agent's own exploration data, see
:class:`~torchrl_sfl.objectives.contrastive.TimeContrastiveLoss`). It keeps the paper's
structure: one frame network shared by all frames of the stack, features concatenated in
stack order, the concatenation rescaled to a fixed L2 norm (10, as the MiniGrid encoder, so
that the triplet margin of 2 is meaningful).

Two presets (:data:`VIZDOOM_ENCODER_PRESETS`):

* ``"cpu"``: grayscale 80x60 frames (``ViZDoomGoalEnv(grayscale=True, downsample=2)``), a
  three-layer Atari-style conv net (16-32-32 channels), 32 features per frame -> 128-d.
* ``"paper"``: RGB 160x120 frames, a ResNet-18 trunk (BasicBlocks 64-128-256-512, global
  average pooling) -> 512 features per frame -> 2048-d, as SPTM's network; meant for GPUs.
"""

from __future__ import annotations

import itertools
from typing import Any, Callable, Sequence

import torch
from torch import nn

from torchrl_sfl.modules.encoders import fixed_norm

__all__ = ["ViZDoomEncoder", "VIZDOOM_ENCODER_PRESETS", "ResNet18Trunk", "step_stack_features"]

#: Encoder presets: frame format and widths. ``frame_size`` is (H, W).
VIZDOOM_ENCODER_PRESETS: dict[str, dict] = {
    "cpu": dict(frame_channels=1, frame_size=(60, 80), arch="conv", per_frame_dim=32, channels=(16, 32, 32)),
    "paper": dict(frame_channels=3, frame_size=(120, 160), arch="resnet18", per_frame_dim=512),
}


class _BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet18Trunk(nn.Module):
    """ResNet-18 feature trunk (no classifier): ``(N, C, H, W) -> (N, 512)``.

    The standard layout (7x7/2 stem, 3x3/2 max pool, four stages of two BasicBlocks with
    64, 128, 256, 512 channels, global average pooling), written here because torchvision
    is not importable beside the CPU torch build of this project.

    Example:
        >>> import torch
        >>> ResNet18Trunk(3)(torch.zeros(2, 3, 120, 160)).shape
        torch.Size([2, 512])
    """

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        layers = []
        cin = 64
        for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers += [_BasicBlock(cin, cout, stride), _BasicBlock(cout, cout, 1)]
            cin = cout
        self.layers = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.layers(self.stem(x))).flatten(1)


class ViZDoomEncoder(nn.Module):
    """Shared per-frame encoder over a frame stack, features concatenated (supplement C.2).

    Input: uint8 (or float in [0, 255]) stacks ``(*batch, frame_stack * frame_channels, H, W)``
    as :func:`~torchrl_sfl.envs.vizdoom.make_vizdoom_env` emits them (``CatFrames`` along
    channels, oldest frame first). Each frame goes through the same network; the per-frame
    features are concatenated in stack order and rescaled to L2 norm ``out_norm``.

    Args:
        frame_stack: frames per observation (4 in the paper).
        frame_channels: 1 (grayscale) or 3 (RGB).
        frame_size: ``(H, W)`` of one frame: (60, 80) or (120, 160).
        arch: ``"conv"`` (three conv layers + linear, CPU-sized) or ``"resnet18"``
            (SPTM's trunk, then a linear layer if ``per_frame_dim != 512``).
        per_frame_dim: features per frame; the output width is ``frame_stack * per_frame_dim``.
        channels: the three conv widths of ``arch="conv"`` (kernels 8/4/3, strides 4/2/1).
        out_norm: L2 norm of the output (``None``: unnormalised).

    Raises:
        ValueError: bad sizes or an input whose shape does not match.

    Example:
        >>> import torch
        >>> enc = ViZDoomEncoder.preset("cpu")
        >>> obs = torch.randint(0, 256, (5, 4, 60, 80), dtype=torch.uint8)
        >>> enc(obs).shape, enc.feature_dim
        (torch.Size([5, 128]), 128)
        >>> round(enc(obs).norm(dim=-1)[0].item(), 3)
        10.0
    """

    def __init__(
        self,
        *,
        frame_stack: int = 4,
        frame_channels: int = 1,
        frame_size: Sequence[int] = (60, 80),
        arch: str = "conv",
        per_frame_dim: int = 32,
        channels: Sequence[int] = (16, 32, 32),
        out_norm: float | None = 10.0,
    ) -> None:
        super().__init__()
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
            raise ValueError(f"frame_stack={frame_stack!r} must be an int >= 1")
        if frame_channels not in (1, 3):
            raise ValueError(f"frame_channels={frame_channels!r} must be 1 (grayscale) or 3 (RGB)")
        frame_size = tuple(int(s) for s in frame_size)
        if len(frame_size) != 2 or min(frame_size) < 36:
            raise ValueError(f"frame_size={frame_size!r} must be (H, W) with both >= 36 pixels")
        if arch not in ("conv", "resnet18"):
            raise ValueError(f"arch={arch!r}: use 'conv' or 'resnet18'")
        if per_frame_dim < 1:
            raise ValueError(f"per_frame_dim={per_frame_dim!r} must be >= 1")
        if out_norm is not None and not out_norm > 0:
            raise ValueError(f"out_norm={out_norm!r} must be > 0 or None")
        self.frame_stack = frame_stack
        self.frame_channels = frame_channels
        self.frame_size = frame_size
        self.arch = arch
        self.per_frame_dim = per_frame_dim
        self.out_norm = out_norm
        if arch == "conv":
            if len(channels) != 3 or min(channels) < 1:
                raise ValueError(f"channels={tuple(channels)!r} must be three positive widths")
            c1, c2, c3 = channels
            trunk = nn.Sequential(
                nn.Conv2d(frame_channels, c1, 8, stride=4), nn.ReLU(),
                nn.Conv2d(c1, c2, 4, stride=2), nn.ReLU(),
                nn.Conv2d(c2, c3, 3, stride=1), nn.ReLU(),
                nn.Flatten(),
            )
        else:
            trunk = ResNet18Trunk(frame_channels)
        with torch.no_grad():
            was = trunk.training
            trunk.eval()
            n = trunk(torch.zeros(1, frame_channels, *frame_size)).shape[-1]
            trunk.train(was)
        self.trunk = trunk
        self.head = nn.Identity() if (arch == "resnet18" and per_frame_dim == n) else nn.Linear(n, per_frame_dim)

    @classmethod
    def preset(cls, name: str, **overrides) -> "ViZDoomEncoder":
        """An encoder from :data:`VIZDOOM_ENCODER_PRESETS` (``"cpu"`` or ``"paper"``)."""
        if name not in VIZDOOM_ENCODER_PRESETS:
            raise ValueError(f"unknown encoder preset {name!r}; choose one of {sorted(VIZDOOM_ENCODER_PRESETS)}")
        return cls(**{**VIZDOOM_ENCODER_PRESETS[name], **overrides})

    @property
    def feature_dim(self) -> int:
        """Output width: ``frame_stack * per_frame_dim``."""
        return self.frame_stack * self.per_frame_dim

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """Expected observation shape ``(frame_stack * frame_channels, H, W)``."""
        return (self.frame_stack * self.frame_channels, *self.frame_size)

    def frame_features(self, frames: torch.Tensor) -> torch.Tensor:
        """Features of single frames ``(N, frame_channels, H, W)`` -> ``(N, per_frame_dim)``."""
        x = frames.float()
        if frames.dtype == torch.uint8:
            x = x / 255.0
        return self.head(self.trunk(x))

    def batch_independent(self) -> bool:
        """Whether a frame's features do not depend on the other frames of its batch (no
        BatchNorm in training mode, no dropout): then frames may be encoded in any grouping."""
        return not any(m.training and isinstance(m, (nn.modules.batchnorm._BatchNorm, nn.modules.dropout._DropoutNd))
                       for m in self.modules())

    def slice_features(self, slices: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """Features of the stacks of time-contiguous slices, each distinct frame encoded once.

        In a slice of consecutive steps of one episode (a ``SliceSampler`` slice of ``CatFrames``
        observations), stack ``t + 1`` is stack ``t`` shifted by one frame, so ``L`` stacks hold
        ``L + frame_stack - 1`` distinct frames instead of ``frame_stack * L``: the frame network
        runs on those only, and each stack's features are gathered from its frames' (the
        per-frame features are the same whichever batch computes them, so the result is
        ``self(slices.flatten(0, 1)[index])``; bit for bit where the frame network's kernels
        do not depend on the batch size, as on the x86 CPUs tested).

        Falls back to encoding the stacks when they do not overlap so (checked on the pixels),
        or when the frame network's output depends on its batch (:meth:`batch_independent`).

        Args:
            slices: ``(B, L, frame_stack * frame_channels, H, W)``.
            index: flat indices into the ``B * L`` stacks to encode (default: all, in order).

        Returns:
            ``(len(index), feature_dim)`` (``(B * L, feature_dim)`` without ``index``).

        Example:
            >>> import torch
            >>> enc = ViZDoomEncoder.preset("cpu")
            >>> frames = torch.randint(0, 256, (2, 8, 1, 60, 80), dtype=torch.uint8)
            >>> slices = torch.stack([frames[:, t : t + 4].flatten(2, 3) for t in range(5)], 1)  # (2, 5, 4, 60, 80)
            >>> torch.allclose(enc.slice_features(slices), enc(slices.flatten(0, 1)), atol=1e-6)
            True
        """
        B, L = slices.shape[:2]
        S, C = self.frame_stack, self.frame_channels
        flat = slices.flatten(0, 1)
        if index is None:
            index = torch.arange(B * L, device=slices.device)
        stacks = slices.reshape(B, L, S, C, *slices.shape[-2:])
        if (S == 1 or L == 1 or not self.batch_independent()
                or not torch.equal(stacks[:, 1:, :-1], stacks[:, :-1, 1:])):
            return self(flat[index])
        self._check_shape(slices)
        F = L + S - 1  # distinct frames per slice: the first stack's, then each stack's newest
        frames = torch.cat([stacks[:, 0], stacks[:, 1:, -1]], dim=1).flatten(0, 1)  # (B * F, C, H, W)
        needed = ((index // L) * F + index % L).unsqueeze(1) + torch.arange(S, device=slices.device)  # (N, S)
        distinct, inverse = torch.unique(needed, return_inverse=True)
        f = self.frame_features(frames[distinct])[inverse].reshape(index.shape[0], self.feature_dim)
        if self.out_norm is not None:
            f = fixed_norm(f, self.out_norm)
        return f

    def step_features(self, obs: torch.Tensor, cache: dict) -> torch.Tensor:
        """Features of one step's observations ``(B, frame_stack * frame_channels, H, W)`` of
        ``B`` envs, reusing the frames of their previous step's stacks.

        A frame stack holds its env's last ``frame_stack`` frames, so from one step to the next
        ``frame_stack - 1`` frames of each env's stack are those of its previous stack: their
        features are kept in ``cache`` (a dict owned by the caller, e.g. a policy's localiser,
        that sees its envs step after step) and only each env's newest frame is encoded. An env
        whose stack is not its previous one shifted by one frame (a new episode, another env,
        the first call) gets its whole stack encoded. The reuse is checked on the pixels and on
        the weights: the cache keeps a copy of the parameters and buffers, and any difference
        (an optimiser step, ``load_state_dict``, a collector's weight sync through ``.data``,
        replaced tensors) makes every stack be encoded again.

        The result is ``self(obs)``, bit for bit: the first time each number of frames is
        encoded, and every ``cache["check_every"]`` calls (default 1024), it is compared with
        encoding the stacks, and a difference (frame-network kernels whose results depend on the
        batch size) turns the reuse off for good (``cache["disabled"]``). Without gradient only,
        and only while the frame network is :meth:`batch_independent`; otherwise it is
        ``self(obs)``.

        Example:
            >>> import torch
            >>> enc, cache = ViZDoomEncoder.preset("cpu"), {}
            >>> frames = torch.randint(0, 256, (4, 6, 1, 60, 80), dtype=torch.uint8)  # 4 envs, 6 steps
            >>> with torch.no_grad():
            ...     out = [enc.step_features(frames[:, t : t + 4].flatten(1, 2), cache) for t in range(3)]
            >>> cache["encoded"], cache["reused"]  # 16 frames, then 4 per step; 12 per step reused
            (24, 24)
            >>> with torch.no_grad():
            ...     torch.equal(out[-1], enc(frames[:, 2:6].flatten(1, 2)))
            True
        """
        self._check_shape(obs)
        if torch.is_grad_enabled() or not self.batch_independent():
            return self(obs)
        return step_stack_features(
            obs, cache, frame_stack=self.frame_stack, frame_shape=(self.frame_channels, *self.frame_size),
            frame_features=self.frame_features, encode=self, version=self._weights_version,
            finish=None if self.out_norm is None else (lambda f: fixed_norm(f, self.out_norm)))

    def _weights_version(self, seen: list | None) -> tuple[bool, list]:
        """(whether ``seen``, a copy of the parameters and buffers, equals them; the copy to keep)."""
        weights = list(itertools.chain(self.parameters(), self.buffers()))
        same = seen is not None and len(seen) == len(weights) and all(
            a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)
            for a, b in zip(seen, weights))
        return same, (seen if same else [t.detach().clone() for t in weights])

    def _check_shape(self, obs: torch.Tensor) -> None:
        if tuple(obs.shape[-3:]) != self.obs_shape:
            raise ValueError(
                f"ViZDoomEncoder expects observations (*batch, {', '.join(map(str, self.obs_shape))}) "
                f"({self.frame_stack} stacked frames of {self.frame_channels} channels); got {tuple(obs.shape)}. "
                "Match the env's grayscale/downsample options to the encoder preset."
            )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self._check_shape(obs)
        batch = obs.shape[:-3]
        frames = obs.reshape(-1, self.frame_channels, *self.frame_size)
        f = self.frame_features(frames).reshape(*batch, self.feature_dim)
        if self.out_norm is not None:
            f = fixed_norm(f, self.out_norm)
        return f


def step_stack_features(
    obs: torch.Tensor,
    cache: dict,
    *,
    frame_stack: int,
    frame_shape: Sequence[int],
    frame_features: Callable[[torch.Tensor], torch.Tensor],
    encode: Callable[[torch.Tensor], torch.Tensor],
    version: Callable[[Any], tuple[bool, Any]],
    finish: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """One policy step's features of frame stacks ``(B, frame_stack * C, H, W)``, each env's
    previous frames reused: the shared part of :meth:`ViZDoomEncoder.step_features` and
    :meth:`~torchrl_sfl.pretraining.encoder.FrozenStackEncoder.step_features`.

    An env's cached per-frame features are reused only if its stack is its previous stack
    shifted by one frame (checked on the pixels) and ``version(cache["weights"])`` says the
    encoder is unchanged; ``version(seen) -> (same, token)`` also gives the token to keep. The
    result is ``encode(obs)``: the first time each number of new frames is encoded, and every
    ``cache["check_every"]`` calls (default 1024), it is compared bit for bit with ``encode(obs)``,
    and a difference turns the reuse off for good (``cache["disabled"]``).

    Args:
        obs: the stacks, shape already checked by the caller.
        cache: the caller's dict, kept from step to step (one per set of envs).
        frame_stack, frame_shape: frames per stack and one frame's ``(C, H, W)``.
        frame_features: frames ``(N, C, H, W)`` -> per-frame features ``(N, d)``.
        encode: stacks -> features (the encoder's ``forward``), for the self-checks and fallbacks.
        version: see above.
        finish: applied to the concatenated ``(B, frame_stack * d)`` features (a norm, a device move).
    """
    S = frame_stack
    if obs.dim() != 4 or S == 1 or cache.get("disabled"):
        return encode(obs)
    B = obs.shape[0]
    stacks = obs.reshape(B, S, *frame_shape)
    prev = cache.get("stacks")
    same_weights, token = version(cache.get("weights"))
    if prev is not None and prev.shape == stacks.shape and prev.dtype == stacks.dtype and same_weights:
        a, b = stacks, prev
        if a.dtype == torch.uint8 and a.shape[-1] % 8 == 0 and all(  # 8 pixels at a time
                x.is_contiguous() and x.storage_offset() % 8 == 0 for x in (a, b)):
            a, b = a.view(torch.int64), b.view(torch.int64)
        keep = (a[:, :-1] == b[:, 1:]).flatten(1).all(dim=1)
    else:
        keep = torch.zeros(B, dtype=torch.bool, device=obs.device)
    n_kept = int(keep.sum())
    if n_kept == B:  # every env goes on: its newest frame
        new = stacks[:, -1]
        frames = torch.cat([cache["frames"][:, 1:], frame_features(new).unsqueeze(1)], dim=1)
    elif n_kept == 0:  # every stack, as forward encodes them
        new = stacks.flatten(0, 1)
        frames = frame_features(new).reshape(B, S, -1)
    else:
        kept, fresh = keep.nonzero().squeeze(1), (~keep).nonzero().squeeze(1)
        new = torch.cat([stacks[kept, -1], stacks[fresh].flatten(0, 1)])  # kept envs' newest, others' stacks
        f_new = frame_features(new)
        kept, fresh = kept.to(f_new.device), fresh.to(f_new.device)
        frames = f_new.new_empty(B, S, f_new.shape[-1])
        frames[fresh] = f_new[n_kept:].reshape(fresh.numel(), S, f_new.shape[-1])
        frames[kept] = torch.cat([cache["frames"][kept, 1:], f_new[:n_kept].unsqueeze(1)], dim=1)
    f = frames.reshape(B, -1)
    if finish is not None:
        f = finish(f)
    cache["calls"] = cache.get("calls", 0) + 1
    checked = cache.setdefault("checked", set())
    if n_kept and (new.shape[0] not in checked or cache["calls"] % cache.get("check_every", 1024) == 0):
        full = encode(obs)
        if not torch.equal(full, f):  # kernels whose results depend on the batch size: no reuse
            cache.clear()
            cache["disabled"] = True
            return full
        checked.add(new.shape[0])
    cache.update(stacks=stacks.clone(), frames=frames, weights=token,
                 encoded=cache.get("encoded", 0) + new.shape[0], reused=cache.get("reused", 0) + (S - 1) * n_kept)
    return f
