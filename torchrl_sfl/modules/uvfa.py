"""Universal value function approximator Q(s, g, .) of the MSS baseline.

Supplement C.6 of Hoang et al. (2021), MiniGrid: the observation and the goal observation are
embedded by one encoder with the architecture of supplement C.2
(:class:`~torchrl_sfl.modules.encoders.MiniGridEncoder`), the two feature vectors are
concatenated and a fully connected network with one hidden layer of 512 units (ReLU) outputs
one Q-value per action. Trained with DQN + HER on the reward 0 (goal reached) / -1, the
greedy value is minus an (approximate, discounted) step distance: ``d(s, g) = -max_a Q``.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueActor

from torchrl_sfl.modules.encoders import MiniGridEncoder

__all__ = ["UVFANetwork", "make_uvfa_actor"]


class UVFANetwork(nn.Module):
    """``Q(s, g, a)`` on MiniGrid grids: shared C.2 encoder, concat, MLP with one hidden layer.

    Args:
        grid_size: grid side (9 FourRoom, 25 MultiRoom).

    Keyword Args:
        num_actions: number of discrete actions (4).
        feature_dim: encoder output width (64, as in C.2).
        hidden: hidden units of the head (512 in the paper).
        channels: conv channels of the encoder (32).
        out_norm: fixed L2 norm of the encoder output; ``None`` (default) keeps the raw
            features, since the fixed norm belongs to SFL's triplet loss, not to MSS.

    Example:
        >>> import torch
        >>> q = UVFANetwork(grid_size=9)
        >>> s = torch.randint(0, 11, (5, 9, 9, 3), dtype=torch.uint8)
        >>> q(s, s).shape
        torch.Size([5, 4])
        >>> q.distance(s, s).shape
        torch.Size([5])
    """

    def __init__(
        self,
        grid_size: int,
        *,
        num_actions: int = 4,
        feature_dim: int = 64,
        hidden: int = 512,
        channels: int = 32,
        out_norm: float | None = None,
    ) -> None:
        super().__init__()
        if num_actions < 1:
            raise ValueError(f"num_actions={num_actions} must be >= 1")
        if hidden < 1:
            raise ValueError(f"hidden={hidden} must be >= 1")
        self.encoder = MiniGridEncoder(
            grid_size=grid_size, feature_dim=feature_dim, out_norm=out_norm, channels=channels
        )
        self.head = nn.Sequential(
            nn.Linear(2 * feature_dim, hidden), nn.ReLU(), nn.Linear(hidden, num_actions)
        )
        self.num_actions = num_actions
        self.feature_dim = feature_dim

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Features ``f(obs)`` of shape ``(*batch, feature_dim)`` (also the FPS space)."""
        return self.encoder(obs)

    def q_from_features(self, fs: torch.Tensor, fg: torch.Tensor) -> torch.Tensor:
        """Q-values from already encoded state and goal features (broadcast over batch)."""
        fs, fg = torch.broadcast_tensors(fs, fg)
        return self.head(torch.cat([fs, fg], dim=-1))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.q_from_features(self.encode(obs), self.encode(goal))

    @torch.no_grad()
    def distance(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """UVFA distance ``-max_a Q(obs, goal, a)`` (no gradient)."""
        return -self(obs, goal).max(dim=-1).values


def make_uvfa_actor(
    net: UVFANetwork,
    *,
    observation_key: NestedKey = "pixels",
    goal_key: NestedKey = "goal_pixels",
) -> QValueActor:
    """Wrap a :class:`UVFANetwork` as a greedy :class:`~torchrl.modules.QValueActor`.

    The actor reads ``(observation_key, goal_key)`` and writes ``"action_value"``,
    ``"chosen_action_value"`` and a categorical ``"action"``, which is what
    :class:`~torchrl.objectives.DQNLoss` expects.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_uvfa_actor(UVFANetwork(grid_size=9))
        >>> td = TensorDict(pixels=torch.zeros(3, 9, 9, 3, dtype=torch.uint8),
        ...                 goal_pixels=torch.zeros(3, 9, 9, 3, dtype=torch.uint8), batch_size=[3])
        >>> actor(td)["action"].shape
        torch.Size([3])
    """
    module = TensorDictModule(net, in_keys=[observation_key, goal_key], out_keys=["action_value"])
    return QValueActor(module, spec=Categorical(net.num_actions), action_space="categorical")
