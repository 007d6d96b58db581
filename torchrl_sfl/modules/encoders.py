"""Observation encoders (the feature map ``phi`` of the paper).

The MiniGrid encoder follows supplement C.2 of Hoang et al. (2021): two 3x3 convolutions
with 32 channels (strides 2 and 1) and ReLU, a linear layer to 64 units, and an output
rescaled to a fixed L2 norm (10 in the paper) so that the time-contrastive margin is
meaningful.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["MiniGridEncoder", "fixed_norm"]


def fixed_norm(x: torch.Tensor, norm: float, eps: float = 1e-8) -> torch.Tensor:
    """Rescale the last dimension of ``x`` to L2 norm ``norm``."""
    return norm * x / x.norm(dim=-1, keepdim=True).clamp_min(eps)


class MiniGridEncoder(nn.Module):
    """Conv encoder for MiniGrid full top-down encodings.

    Args:
        grid_size: side of the square grid (9 for FourRoom, 25 for MultiRoom).
        in_channels: channels of the object encoding (3: object, colour, state).
        feature_dim: output width ``d`` (64 in the paper).
        out_norm: L2 norm of the output; ``None`` leaves it unnormalised.
        channels: convolution width (32 in the paper).

    Inputs are ``(*batch, H, W, C)`` integer grids (as ``MiniGridGoalEnv`` emits) or floats;
    they are scaled by ``1 / 10`` (object ids go up to 10) and moved channel-first.

    Example:
        >>> import torch
        >>> enc = MiniGridEncoder(grid_size=9)
        >>> obs = torch.randint(0, 11, (5, 9, 9, 3), dtype=torch.uint8)
        >>> enc(obs).shape
        torch.Size([5, 64])
        >>> round(enc(obs).norm(dim=-1)[0].item(), 3)
        10.0
    """

    def __init__(
        self,
        *,
        grid_size: int,
        in_channels: int = 3,
        feature_dim: int = 64,
        out_norm: float | None = 10.0,
        channels: int = 32,
    ) -> None:
        super().__init__()
        if grid_size < 4:
            raise ValueError(f"grid_size={grid_size} is too small; use a grid of side >= 4")
        self.grid_size = grid_size
        self.out_norm = out_norm
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, channels, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n = self.conv(torch.zeros(1, in_channels, grid_size, grid_size)).shape[-1]
        self.head = nn.Linear(n, feature_dim)
        self.feature_dim = feature_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-3] != self.grid_size or obs.shape[-2] != self.grid_size:
            raise ValueError(
                f"MiniGridEncoder(grid_size={self.grid_size}) got observations of shape "
                f"{tuple(obs.shape)}; expected (*batch, {self.grid_size}, {self.grid_size}, C)"
            )
        batch = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).float().div(10.0).permute(0, 3, 1, 2)
        out = self.head(self.conv(x)).reshape(*batch, -1)
        if self.out_norm is not None:
            out = fixed_norm(out, self.out_norm)
        return out
