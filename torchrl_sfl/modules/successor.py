"""Successor-feature network ``psi_theta(phi(s), a)``."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

__all__ = ["SuccessorFeatureNetwork"]


class SuccessorFeatureNetwork(nn.Module):
    """MLP from features ``phi(s)`` to state-action successor features ``(A, d)``.

    Supplement C.3: a fully connected network on the features; every hidden layer is
    followed by (optional) BatchNorm and ReLU. MiniGrid uses one hidden layer of 512,
    ViZDoom two of 2048 and 1024 with BatchNorm.

    Args:
        feature_dim: width ``d`` of ``phi(s)``; the output SFs have the same width.
        num_actions: number of discrete actions ``|A|``.
        hidden: hidden layer widths.
        batch_norm: insert ``BatchNorm1d`` after each hidden linear layer.
        output_scale: the MLP's output is multiplied by this constant. SFs of a
            ``gamma``-discounted random walk reach ``|phi| / (1 - gamma)`` (about 1000 for
            norm-10 features and gamma=0.99); an Adam step moves each weight by about the
            learning rate, so an unscaled head needs a very long time to grow that large
            and is still far off when the run ends. ``output_scale = 1 / (1 - gamma)``
            lets the MLP work at the scale of ``phi``. It changes the parametrisation
            only, not what is learned. Ours (docs/sfl.md); 1.0 is the plain MLP.
        dueling: ours, off by default. The output is ``psi(s, a) = V(h) + A_a(h) - mean_b A_b(h)``
            on the last hidden layer ``h``: a state part ``V`` that every sample trains, and
            action parts ``A_a`` that only carry how the actions differ (Wang et al., 2016,
            for Q-values). Without it each action's output row is fitted from that action's
            samples alone, so the part all actions share is fitted ``A`` times, each with its
            own error, and those errors enter the differences a greedy policy compares.

    Example:
        >>> import torch
        >>> net = SuccessorFeatureNetwork(feature_dim=64, num_actions=4, hidden=(512,))
        >>> net(torch.randn(8, 64)).shape
        torch.Size([8, 4, 64])
    """

    def __init__(
        self,
        *,
        feature_dim: int,
        num_actions: int,
        hidden: Sequence[int] = (512,),
        batch_norm: bool = False,
        output_scale: float = 1.0,
        dueling: bool = False,
    ) -> None:
        super().__init__()
        if not output_scale > 0:
            raise ValueError(f"output_scale={output_scale} must be > 0")
        self.output_scale = float(output_scale)
        if feature_dim < 1 or num_actions < 1:
            raise ValueError(
                f"feature_dim={feature_dim} and num_actions={num_actions} must be >= 1"
            )
        layers: list[nn.Module] = []
        width = feature_dim
        for h in hidden:
            layers.append(nn.Linear(width, h))
            if batch_norm:
                layers.append(nn.BatchNorm1d(h))
            layers.append(nn.ReLU())
            width = h
        layers.append(nn.Linear(width, num_actions * feature_dim))
        self.net = nn.Sequential(*layers)
        self.feature_dim = feature_dim
        self.num_actions = num_actions
        self.dueling = bool(dueling)
        # the state part V of a dueling head (the action parts are net[-1])
        self.value = nn.Linear(width, feature_dim) if self.dueling else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.shape[-1] != self.feature_dim:
            raise ValueError(
                f"SuccessorFeatureNetwork expects features of width {self.feature_dim}; "
                f"got shape {tuple(features.shape)}"
            )
        batch = features.shape[:-1]
        if self.dueling:
            hidden = self.net[:-1](features.reshape(-1, self.feature_dim))
            adv = self.net[-1](hidden).view(-1, self.num_actions, self.feature_dim)
            out = self.value(hidden).unsqueeze(1) + adv - adv.mean(dim=1, keepdim=True)
        else:
            out = self.net(features.reshape(-1, self.feature_dim))
        if self.output_scale != 1.0:
            out = out * self.output_scale
        return out.reshape(*batch, self.num_actions, self.feature_dim)

    def _check(self, features: torch.Tensor, name: str) -> None:
        if features.shape[-1] != self.feature_dim:
            raise ValueError(
                f"SuccessorFeatureNetwork.{name} expects features of width {self.feature_dim}; "
                f"got shape {tuple(features.shape)}"
            )

    def _head(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The output layer's weight and bias as ``(A, d, H)`` and ``(A, d)``."""
        head = self.net[-1]
        return (head.weight.view(self.num_actions, self.feature_dim, -1),
                head.bias.view(self.num_actions, self.feature_dim))

    def action_mean(self, features: torch.Tensor) -> torch.Tensor:
        """``mean_a psi(s, a)``, ``(*batch, d)``: what :meth:`forward` gives averaged over the
        actions (the SF of the state under uniform random actions), up to float rounding.

        The output layer is linear, so the mean over actions is the hidden layer times the
        action-averaged output weights: one ``(H, d)`` product instead of ``(H, A d)``, ``A``
        times less work in the largest layer (the SF loss's bootstrap target).

        Example:
            >>> import torch
            >>> net = SuccessorFeatureNetwork(feature_dim=16, num_actions=3, hidden=(32,)).eval()
            >>> x = torch.randn(5, 16)
            >>> torch.allclose(net.action_mean(x), net(x).mean(-2), atol=1e-6)
            True
        """
        self._check(features, "action_mean")
        batch = features.shape[:-1]
        hidden = self.net[:-1](features.reshape(-1, self.feature_dim))
        if self.dueling:  # the action parts average to zero
            out = self.value(hidden)
        else:
            weight, bias = self._head()
            out = nn.functional.linear(hidden, weight.mean(0), bias.mean(0))
        if self.output_scale != 1.0:
            out = out * self.output_scale
        return out.reshape(*batch, self.feature_dim)

    def at_actions(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``psi(s, a)`` for one action per row, ``(*batch, d)``: :meth:`forward` gathered at
        ``action`` (integers in ``0..A-1``, shape ``batch``), up to float rounding, with the
        same gradients.

        Rows are grouped by action and each group goes through its action's ``d`` rows of
        the output layer (one product per action present, ``A`` at most), so the largest
        layer costs what one action's output costs instead of ``A``'s.

        Example:
            >>> import torch
            >>> net = SuccessorFeatureNetwork(feature_dim=16, num_actions=3, hidden=(32,)).eval()
            >>> x, a = torch.randn(5, 16), torch.tensor([0, 2, 2, 1, 0])
            >>> ref = net(x)[torch.arange(5), a]
            >>> torch.allclose(net.at_actions(x, a), ref, atol=1e-6)
            True
        """
        self._check(features, "at_actions")
        batch = features.shape[:-1]
        if tuple(action.shape) != tuple(batch):
            raise ValueError(
                f"SuccessorFeatureNetwork.at_actions: action of shape {tuple(action.shape)} does not "
                f"match the features' batch shape {tuple(batch)}"
            )
        action = action.reshape(-1).long()
        if action.numel() and (int(action.min()) < 0 or int(action.max()) >= self.num_actions):
            raise ValueError(f"actions must lie in 0..{self.num_actions - 1}; got {action.min()}..{action.max()}")
        hidden = self.net[:-1](features.reshape(-1, self.feature_dim))
        weight, bias = self._head()
        order = torch.argsort(action, stable=True)
        counts = torch.bincount(action, minlength=self.num_actions).tolist()
        # unbind, not weight[k]: its backward writes the A blocks into one gradient, where each
        # indexing would fill and add a full-size zero gradient per action
        ws, bs = weight.unbind(0), bias.unbind(0)
        parts = [nn.functional.linear(h, ws[k], bs[k])
                 for k, h in enumerate(hidden[order].split(counts)) if counts[k]]
        out = torch.empty(hidden.shape[0], self.feature_dim, dtype=hidden.dtype, device=hidden.device)
        out = out.index_copy(0, order, torch.cat(parts)) if parts else out
        if self.dueling:
            out = out + self.value(hidden) - nn.functional.linear(hidden, weight.mean(0), bias.mean(0))
        if self.output_scale != 1.0:
            out = out * self.output_scale
        return out.reshape(*batch, self.feature_dim)


class SuccessorFeatureModel(nn.Module):
    """Encoder ``phi`` followed by the SF network: observations -> ``psi(s, .)``.

    Args:
        encoder: maps observations to features ``phi(s)`` of width ``sf_net.feature_dim``.
        sf_net: :class:`SuccessorFeatureNetwork`.
        detach_features: stop SF gradients from reaching the encoder (the encoder is
            trained by its own loss, e.g. time-contrastive).
        center: subtract a stored offset ``sf_offset`` (the mean state SF of the agent's
            replay, set by :meth:`set_offset`) from ``psi(s, .)`` wherever SFs are *used*:
            :meth:`state_sf`, :meth:`used_sf`, and so the SFS, localisation and the
            navigation policy. Training (:meth:`forward`) is unchanged. Ours, not the
            paper's: learned features share a large common component (with norm-10
            features, ``|mean phi|`` was about 9), which the SF of a gamma=0.99 random
            walk accumulates, so raw SFS values crowd into [0.9, 1] and alias places;
            removing the common part restores the contrast (docs/sfl.md).

    Example:
        >>> import torch
        >>> from torchrl_sfl.modules import MiniGridEncoder
        >>> m = SuccessorFeatureModel(MiniGridEncoder(grid_size=9),
        ...                           SuccessorFeatureNetwork(feature_dim=64, num_actions=4))
        >>> m(torch.zeros(3, 9, 9, 3, dtype=torch.uint8)).shape
        torch.Size([3, 4, 64])
    """

    def __init__(
        self, encoder: nn.Module, sf_net: SuccessorFeatureNetwork, *, detach_features: bool = True, center: bool = False
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.sf_net = sf_net
        self.detach_features = detach_features
        self.center = center
        self.register_buffer("sf_offset", torch.zeros(sf_net.feature_dim))

    @property
    def num_actions(self) -> int:
        return self.sf_net.num_actions

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(obs)

    def sf_from_features(self, features: torch.Tensor) -> torch.Tensor:
        if self.detach_features:
            features = features.detach()
        return self.sf_net(features)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.sf_from_features(self.features(obs))

    def step_sf(self, obs: torch.Tensor, cache: dict) -> torch.Tensor:
        """:meth:`forward` for one step of a batch of envs, ``cache`` kept by the caller from
        step to step: an encoder with a ``step_features(obs, cache)`` method
        (:meth:`~torchrl_sfl.modules.ViZDoomEncoder.step_features`: frame stacks) encodes only
        what it did not see at the previous step; the result is the same."""
        step = getattr(self.encoder, "step_features", None)
        if step is None or type(self).forward is not SuccessorFeatureModel.forward \
                or type(self).features is not SuccessorFeatureModel.features:
            return self(obs)
        return self.sf_from_features(step(obs, cache))

    def used_sf(self, sf: torch.Tensor) -> torch.Tensor:
        """``psi(s, .)`` as used for SFS and navigation: minus ``sf_offset`` if ``center``."""
        return sf - self.sf_offset if self.center else sf

    @torch.no_grad()
    def set_offset(self, obs: torch.Tensor, batch_size: int = 1024, *, features: bool = False) -> None:
        """Set ``sf_offset`` to the mean (uncentred) state SF of ``obs`` (e.g. a replay sample);
        ``features=True``: ``obs`` are already features ``phi(s)`` (a replay that keeps features)."""
        from torchrl_sfl.landmarks.sfs import state_sf

        psi = self.sf_from_features if features else self
        was = self.training
        self.eval()
        try:
            parts = [state_sf(psi(obs[i : i + batch_size]), normalized=False)
                     for i in range(0, obs.shape[0], batch_size)]
        finally:
            self.train(was)
        self.sf_offset.copy_(torch.cat(parts).mean(0))

    @torch.no_grad()
    def state_sf(self, obs: torch.Tensor, batch_size: int = 1024) -> torch.Tensor:
        """Normalised state SFs of observations (centred if ``center``), in eval mode and in chunks."""
        from torchrl_sfl.landmarks.sfs import state_sf

        was = self.training
        self.eval()
        try:
            outs = [state_sf(self.used_sf(self(obs[i : i + batch_size]))) for i in range(0, obs.shape[0], batch_size)]
        finally:
            self.train(was)
        return torch.cat(outs) if outs else torch.zeros(0, self.sf_net.feature_dim)
