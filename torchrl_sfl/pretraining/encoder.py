"""SFL's fixed features from a pretrained branch: per frame, standardised, 4 frames concatenated.

SFL (supplement C.2 and the authors' code) used SPTM's siamese branch, frozen, on each of the 4
frames of an observation, standardised each 512-d embedding by the moving mean and variance of
the branch's top BatchNorm (mean-centred and scaled per dimension; *not* L2-normalised) and
concatenated the four into its 2048-d feature. :class:`FrozenStackEncoder` does exactly that
with a :class:`~torchrl_sfl.pretraining.siamese.FrameEmbedding` trained by
:func:`~torchrl_sfl.pretraining.train.pretrain`; :func:`load_pretrained_encoder` reads a weights
file (hash checked) and returns the frozen branch and its statistics.

The encoder is a fixed feature map in the way :class:`~torchrl_sfl.modules.OraclePoseEncoder`
is: no trainable parameters (``requires_grad`` is off), ``feature_dim`` and ``obs_shape``
properties, and it is used with ``SFLConfig.feature_train_frames=0``; it reads the env's
``"pixels"`` stack (``make_vizdoom_env``: ``CatFrames`` along channels, oldest frame first) and
goals from ``"goal_pixels"``. ``examples/sfl_vizdoom.py --encoder pretrained --encoder-weights
DIR/encoder.pt`` selects it
(:func:`~torchrl_sfl.evaluation.pose_diagnostics.vizdoom_encoder`).

Example:
    >>> import torch
    >>> from torchrl_sfl.pretraining.siamese import FrameEmbedding
    >>> enc = FrozenStackEncoder(FrameEmbedding(embedding_dim=8, device="cpu"), frame_stack=4)
    >>> obs = torch.randint(0, 256, (5, 4, 60, 80), dtype=torch.uint8)
    >>> enc(obs).shape, enc.feature_dim, enc.obs_shape
    (torch.Size([5, 32]), 32, (4, 60, 80))
"""

from __future__ import annotations

import copy
import itertools
import os
from typing import NamedTuple

import torch
from torch import nn

from torchrl_sfl.modules.vizdoom_encoder import step_stack_features
from torchrl_sfl.pretraining.siamese import FrameEmbedding, resolve_device

__all__ = ["PRETRAINED_ENCODER", "PretrainedEncoder", "FrozenStackEncoder", "load_pretrained_encoder"]

#: The name that selects the pretrained encoder where an encoder preset is chosen
#: (``examples/sfl_vizdoom.py --encoder pretrained``).
PRETRAINED_ENCODER = "pretrained"


class PretrainedEncoder(NamedTuple):
    """What :func:`load_pretrained_encoder` returns.

    Attributes:
        embedding: the frozen per-frame branch (:class:`FrameEmbedding`, eval mode, no grad).
        mean, var: the moving mean and variance of its top BatchNorm, ``(embedding_dim,)``.
        eps: that BatchNorm's epsilon.
        record: the weights file's record (sizes, config, data source, metrics, hash).
    """

    embedding: FrameEmbedding
    mean: torch.Tensor
    var: torch.Tensor
    eps: float
    record: dict


def load_pretrained_encoder(
    path: str | os.PathLike, *, device: str | torch.device | None = "cpu", expected_sha256: str | None = None
) -> PretrainedEncoder:
    """The frozen branch of a weights file and its BatchNorm statistics (hash checked).

    Raises:
        FileNotFoundError: no such file (the message names the command that makes one).
        ValueError: an unreadable or corrupted file, or weights that do not match their hash.
    """
    from torchrl_sfl.pretraining.weights import load_pretrained

    net, record = load_pretrained(path, device=device, expected_sha256=expected_sha256)
    emb = net.branch
    emb.eval().requires_grad_(False)
    norm = emb.norm
    return PretrainedEncoder(
        emb, norm.running_mean.detach().clone(), norm.running_var.detach().clone(), float(norm.eps), record
    )


class FrozenStackEncoder(nn.Module):
    """Frozen per-frame embedding of each frame of a stack, standardised, concatenated.

    ``forward(obs)`` with ``obs`` of shape ``(*batch, frame_stack * C, H, W)`` (uint8 or float
    in [0, 255]) gives ``(*batch, frame_stack * embedding_dim)``: per frame
    ``(raw(frame) - mean) / sqrt(var + eps)`` with the branch's moving BatchNorm statistics,
    frames in stack order. It computes on its own device and returns the features on the
    input's device (a CPU learner can use a CUDA encoder). The branch stays in eval mode
    whatever ``train()`` is called with, and nothing here takes gradients.

    Args:
        embedding: the branch (a copy is kept).
        frame_stack: frames per observation (4 in the paper).
        mean, var, eps: standardisation statistics (default: the branch's top BatchNorm's).
        chunk: frames embedded per forward pass (bounds memory on large batches).
        device: where it runs (default ``None``: the branch's device; ``"auto"``: CUDA when present).

    Example:
        >>> enc = FrozenStackEncoder(FrameEmbedding(embedding_dim=4, device="cpu"), frame_stack=2)
        >>> sum(p.requires_grad for p in enc.parameters()), enc(torch.zeros(3, 2, 60, 80)).shape
        (0, torch.Size([3, 8]))
    """

    def __init__(
        self,
        embedding: FrameEmbedding,
        *,
        frame_stack: int = 4,
        mean: torch.Tensor | None = None,
        var: torch.Tensor | None = None,
        eps: float | None = None,
        chunk: int = 1024,
        device: str | torch.device | None = None,
    ) -> None:
        super().__init__()
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
            raise ValueError(f"frame_stack={frame_stack!r} must be an int >= 1")
        if chunk < 1:
            raise ValueError(f"chunk={chunk} must be >= 1")
        self.embedding = copy.deepcopy(embedding).eval().requires_grad_(False)
        norm = self.embedding.norm
        mean = norm.running_mean if mean is None else torch.as_tensor(mean, dtype=torch.float32)
        var = norm.running_var if var is None else torch.as_tensor(var, dtype=torch.float32)
        eps = float(norm.eps if eps is None else eps)
        d = self.embedding.embedding_dim
        if mean.shape != (d,) or var.shape != (d,):
            raise ValueError(f"mean and var must have shape ({d},); got {tuple(mean.shape)} and {tuple(var.shape)}")
        self.register_buffer("mean", mean.detach().clone().float())
        self.register_buffer("inv_std", (var.detach().float() + eps).rsqrt())
        self.frame_stack = frame_stack
        self.chunk = int(chunk)
        self.to(next(self.embedding.parameters()).device if device is None else resolve_device(device))

    @classmethod
    def from_file(
        cls,
        path: str | os.PathLike,
        *,
        frame_stack: int = 4,
        device: str | torch.device | None = None,
        expected_sha256: str | None = None,
        **kwargs,
    ) -> "FrozenStackEncoder":
        """The encoder of a weights file (:func:`load_pretrained_encoder`; hash checked), on
        ``device`` (``None``: CUDA when present). Its ``record`` attribute holds the file's record."""
        pre = load_pretrained_encoder(path, device="cpu", expected_sha256=expected_sha256)
        enc = cls(
            pre.embedding,
            frame_stack=frame_stack,
            mean=pre.mean,
            var=pre.var,
            eps=pre.eps,
            device=resolve_device(device),
            **kwargs,
        )
        enc.record = pre.record
        return enc

    def train(self, mode: bool = True) -> "FrozenStackEncoder":
        super().train(mode)
        self.embedding.eval()  # frozen: BatchNorm keeps its moving statistics
        return self

    @property
    def per_frame_dim(self) -> int:
        """Features per frame (the embedding width)."""
        return self.embedding.embedding_dim

    @property
    def feature_dim(self) -> int:
        """Output width: ``frame_stack * per_frame_dim``."""
        return self.frame_stack * self.per_frame_dim

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """Expected observation shape ``(frame_stack * C, H, W)``."""
        c, h, w = self.embedding.frame_shape
        return (self.frame_stack * c, h, w)

    @torch.no_grad()
    def frame_features(self, frames: torch.Tensor) -> torch.Tensor:
        """Standardised features of single frames ``(N, C, H, W)`` -> ``(N, per_frame_dim)``."""
        frames = frames.to(self.mean.device)
        out = [self.embedding.raw(frames[i : i + self.chunk]) for i in range(0, frames.shape[0], self.chunk)]
        z = torch.cat(out) if out else frames.new_zeros((0, self.per_frame_dim), dtype=torch.float32)
        return (z - self.mean) * self.inv_std

    def step_features(self, obs: torch.Tensor, cache: dict) -> torch.Tensor:
        """Features of one step's observations ``(B, frame_stack * C, H, W)`` of ``B`` envs,
        reusing the frames of their previous step's stacks (the policy step's encoding, through
        :meth:`~torchrl_sfl.modules.SuccessorFeatureModel.step_sf`, as
        :meth:`~torchrl_sfl.modules.ViZDoomEncoder.step_features`).

        ``frame_stack - 1`` frames of an env's stack are those of its previous stack: their
        features are kept in ``cache`` (a dict owned by the caller, e.g. the localiser) and only
        each env's newest frame is embedded. An env whose stack is not its previous stack
        shifted by one frame (checked on the pixels: a new episode, another env, the first call)
        gets its whole stack embedded. The branch is frozen, so the weights check is light: the
        cache keeps the parameter and buffer tensors it saw with their version counters and
        storage pointers, which ``load_state_dict``, in-place updates and ``.to(device)``
        change (every stack is then embedded again). A write through ``.data`` and a tensor
        replaced by assignment (``load_state_dict(..., assign=True)``) are not seen by it, only
        by the periodic self-check below; either way a frame's cached features serve at most
        ``frame_stack - 1`` more steps of its env.

        The result is ``self(obs)``, bit for bit: the first time each number of frames is
        embedded, and every ``cache["check_every"]`` calls (default 1024), it is compared with
        encoding the stacks, and a difference (kernels whose results depend on the batch size)
        turns the reuse off for good (``cache["disabled"]``).

        Example:
            >>> enc, cache = FrozenStackEncoder(FrameEmbedding(embedding_dim=4, device="cpu")), {}
            >>> frames = torch.randint(0, 256, (3, 6, 1, 60, 80), dtype=torch.uint8)  # 3 envs, 6 steps
            >>> out = [enc.step_features(frames[:, t : t + 4].flatten(1, 2), cache) for t in range(3)]
            >>> cache["encoded"], cache["reused"]  # 12 frames, then 3 per step; 9 per step reused
            (18, 18)
            >>> torch.equal(out[-1], enc(frames[:, 2:6].flatten(1, 2)))
            True
        """
        self._check_shape(obs)
        dev = obs.device
        return step_stack_features(
            obs, cache, frame_stack=self.frame_stack, frame_shape=self.embedding.frame_shape,
            frame_features=self.frame_features, encode=self, version=self._weights_version,
            finish=lambda f: f.to(dev))

    def _weights_version(self, seen: list | None) -> tuple[bool, list]:
        """(whether the tensors in ``seen`` are unchanged: same versions and storage; the token
        to keep). The parameter and buffer tensors are listed again only when ``seen`` is stale."""
        if seen is not None and all(t._version == v and t.data_ptr() == p for t, v, p in seen):
            return True, seen
        return False, [(t, t._version, t.data_ptr()) for t in itertools.chain(self.parameters(), self.buffers())]

    def _check_shape(self, obs: torch.Tensor) -> None:
        if tuple(obs.shape[-3:]) != self.obs_shape:
            raise ValueError(
                f"FrozenStackEncoder expects observations (*batch, {', '.join(map(str, self.obs_shape))}) "
                f"({self.frame_stack} stacked frames of {self.embedding.frame_channels} channels); got "
                f"{tuple(obs.shape)}. Match the env's grayscale/downsample to the pretrained network's frames."
            )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self._check_shape(obs)
        batch = obs.shape[:-3]
        frames = obs.reshape(-1, *self.embedding.frame_shape)
        return self.frame_features(frames).reshape(*batch, self.feature_dim).to(obs.device)
