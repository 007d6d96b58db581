"""TD learning of successor features of the uniform random policy (supplement C.3)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from torchrl_sfl.modules.successor import SuccessorFeatureModel
from torchrl_sfl.objectives._common import check_reduction, encode_slices, masked_reduce, read_key

__all__ = ["SuccessorFeatureLoss"]


class SuccessorFeatureLoss(LossModule):
    """n-step TD loss for ``psi(phi(s), a)`` of the fixed uniform random policy.

    Works on time-contiguous trajectory slices of shape ``[B, T]`` (as returned by
    ``torchrl.data.SliceSampler``, reshaped), and forms a target for every start
    ``t <= T - n``:

    ``y_t = sum_{k<n} gamma^k phi(s_{t+k}) + gamma^n (1 - term) mean_a psi_target(phi(s_{t+n}), a)``

    (supplement eq. 10; the bootstrap uses the *uniform* policy, hence the mean over
    actions). The loss is the Huber loss with ``delta_clip`` between ``y_t`` and
    ``psi(phi(s_t), a_t)``, averaged over feature dimensions and over the transitions
    whose ``n`` actions ``a_t..a_{t+n-1}`` were all taken by the random policy
    (``exploring`` mask): landmark-following steps never train the SF.

    The target network is a copy of the SF network's parameters and buffers
    (``convert_to_functional``), run in ``eval()`` mode, so a BatchNorm target normalises with
    its stored running statistics: update it with
    :class:`~torchrl_sfl.objectives.HardUpdateWithBuffers`, which copies the buffers with the
    parameters (``torchrl.objectives.HardUpdate`` copies parameters only and would leave the
    target's statistics at their initial 0 and 1). Features are computed by the model's
    encoder without gradient (the encoder has its own loss), unless the slices already carry
    them under the ``features`` and ``next_features`` keys (e.g. cached while the encoder
    is frozen, or shared with the feature loss's forward pass); those are used detached.

    Args:
        sf_model: a :class:`SuccessorFeatureModel`.
        gamma: discount.
        n_steps: n of the n-step return.
        delta_clip: Huber threshold.
        ignore_terminal: bootstrap through ``terminated`` too. The SF describes the maze's
            dynamics under the random policy; a training env that ends episodes at a goal
            cell (MiniGrid) would otherwise make that cell absorbing in the SF.
        random_steps_only: train only on transitions whose actions were random (the
            paper). With ``n_steps=1`` the target bootstraps with the uniform policy's mean
            over actions whatever action was taken, so every transition is valid data for
            ``psi(s, a)``; ``False`` uses them all (an option of ours, off by default).
        reduction: how ``loss_sf`` reduces the per-transition losses (each the Huber loss
            averaged over feature dimensions), as in TorchRL losses: ``"mean"`` (default)
            over the valid transitions, ``"sum"`` over them, or ``"none"``: a
            ``[B, T - n_steps + 1]`` tensor, one entry per start ``t``, 0 where the
            transition is not valid.

    Keys (``set_keys``; :attr:`in_keys` lists the ones always read): ``observation``
    ("pixels"), ``action``, ``exploring``, ``terminated`` (("next", "terminated")),
    ``next_observation`` (("next", "pixels")), and the optional precomputed ``features``
    ("features", ``phi(s_t)``) and ``next_features`` (("next", "features"),
    ``phi(s_{t+1})``), both ``[B, T, d]``, read when both are present.

    Returns a TensorDict with the :attr:`out_keys`: ``loss_sf`` and the diagnostics
    ``sf_td_error`` (mean absolute TD error over the valid transitions) and
    ``sf_valid_fraction``, both scalars whatever the reduction.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sfl.modules import MiniGridEncoder, SuccessorFeatureModel, SuccessorFeatureNetwork
        >>> model = SuccessorFeatureModel(MiniGridEncoder(grid_size=9),
        ...                               SuccessorFeatureNetwork(feature_dim=64, num_actions=4))
        >>> loss = SuccessorFeatureLoss(model, gamma=0.99)
        >>> B, T = 4, 3
        >>> obs = torch.randint(0, 11, (B, T, 9, 9, 3), dtype=torch.uint8)
        >>> td = TensorDict({"pixels": obs, "action": torch.randint(0, 4, (B, T)),
        ...     "exploring": torch.ones(B, T, dtype=torch.bool),
        ...     "next": {"pixels": obs, "terminated": torch.zeros(B, T, 1, dtype=torch.bool)}}, [B, T])
        >>> out = loss(td)
        >>> out["loss_sf"].shape
        torch.Size([])
        >>> loss.in_keys
        ['pixels', ('next', 'pixels'), 'action', 'exploring', ('next', 'terminated')]
        >>> SuccessorFeatureLoss(model, reduction="none")(td)["loss_sf"].shape
        torch.Size([4, 3])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss."""

        observation: NestedKey = "pixels"
        next_observation: NestedKey = ("next", "pixels")
        action: NestedKey = "action"
        exploring: NestedKey = "exploring"
        terminated: NestedKey = ("next", "terminated")
        features: NestedKey = "features"
        next_features: NestedKey = ("next", "features")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_sf", "sf_td_error", "sf_valid_fraction"]
    sf_net: nn.Module
    sf_net_params: TensorDictParams
    target_sf_net_params: TensorDictParams

    def __init__(
        self,
        sf_model: SuccessorFeatureModel,
        *,
        gamma: float = 0.99,
        n_steps: int = 1,
        delta_clip: float = 1.0,
        ignore_terminal: bool = False,
        random_steps_only: bool = True,
        reduction: str | None = None,
    ) -> None:
        reduction = check_reduction(reduction)
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma={gamma} must be in [0, 1)")
        if n_steps < 1:
            raise ValueError(f"n_steps={n_steps} must be >= 1")
        super().__init__()
        self.encoder = sf_model.encoder
        self.convert_to_functional(sf_model.sf_net, "sf_net", create_target_params=True)
        self.gamma = gamma
        self.n_steps = n_steps
        self.delta_clip = delta_clip
        self.ignore_terminal = ignore_terminal
        if not random_steps_only and n_steps > 1:
            raise ValueError(
                "random_steps_only=False is only valid for n_steps=1: an n-step return follows "
                "the behaviour policy's intermediate actions, so they must be random"
            )
        self.random_steps_only = random_steps_only
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys the loss always reads (the optional ``features`` keys aside)."""
        k = self.tensor_keys
        return [k.observation, k.next_observation, k.action, k.exploring, k.terminated]

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        if tensordict.batch_dims != 2:
            raise ValueError(
                "SuccessorFeatureLoss expects trajectory slices of shape [B, T]; got batch size "
                f"{tuple(tensordict.batch_size)} (reshape SliceSampler output to [num_slices, slice_len])"
            )
        B, T = tensordict.shape
        n = self.n_steps
        if T < n:
            raise ValueError(f"slices of length T={T} are too short for n_steps={n}")
        def read(key: NestedKey, name: str) -> torch.Tensor:
            return read_key(tensordict, key, name, "SuccessorFeatureLoss")

        feats = tensordict.get(keys.features, None)
        next_feats = tensordict.get(keys.next_features, None)
        if feats is not None and next_feats is not None:  # precomputed phi(s_0..s_T)
            phi = torch.cat([feats, next_feats[:, -1:]], dim=1).detach()
        else:
            obs = read(keys.observation, "observation")
            next_last = read(keys.next_observation, "next_observation")[:, -1:]
            frames = torch.cat([obs, next_last], dim=1)  # s_0 .. s_T
            with torch.no_grad():  # (a frame-stack encoder encodes each distinct frame once: encode_slices)
                phi = encode_slices(self.encoder, frames).reshape(B, T + 1, -1)
        # Successor states: s_{t+1} is obs[t+1] inside the slice, next_obs[T-1] at the end.
        action = read(keys.action, "action").reshape(B, T).long()
        exploring = read(keys.exploring, "exploring").reshape(B, T).bool()
        term = read(keys.terminated, "terminated").reshape(B, T).float()
        S = T - n + 1  # starts t = 0 .. T-n
        disc = self.gamma ** torch.arange(n, dtype=phi.dtype)
        cumulant = torch.stack([phi[:, k : k + S] for k in range(n)], dim=2)  # (B, S, n, d)
        cumulant = (cumulant * disc.view(1, 1, n, 1)).sum(dim=2)
        boot_phi = phi[:, n : n + S]  # s_{t+n}
        d = phi.shape[-1]
        with torch.no_grad(), self.target_sf_net_params.to_module(self.sf_net, preserve_module_state=False):
            was = self.sf_net.training
            self.sf_net.eval()
            if hasattr(self.sf_net, "action_mean"):  # mean_a psi(s', a), A times cheaper in the head
                boot = self.sf_net.action_mean(boot_phi.reshape(-1, d)).reshape(B, S, d)
            else:
                boot = self.sf_net(boot_phi.reshape(-1, d)).mean(dim=-2).reshape(B, S, d)
            self.sf_net.train(was)
        not_term = 1.0 - term[:, n - 1 : n - 1 + S]
        if self.ignore_terminal:
            not_term = torch.ones_like(not_term)
        target = cumulant + (self.gamma**n) * not_term.unsqueeze(-1) * boot
        a = action[:, :S]
        with self.sf_net_params.to_module(self.sf_net, preserve_module_state=False):
            if hasattr(self.sf_net, "at_actions"):  # psi(s, a) of the taken action only
                pred = self.sf_net.at_actions(phi[:, :S].reshape(-1, d), a.reshape(-1)).reshape(B, S, d)
            else:
                psi = self.sf_net(phi[:, :S].reshape(-1, d)).reshape(B, S, -1, d)
                pred = psi.gather(2, a.view(B, S, 1, 1).expand(B, S, 1, d)).squeeze(2)
        mask = torch.stack([exploring[:, k : k + S] for k in range(n)], dim=2).all(dim=2).float()
        if not self.random_steps_only:
            mask = torch.ones_like(mask)
        per = F.huber_loss(pred, target, delta=self.delta_clip, reduction="none").mean(dim=-1)
        loss = masked_reduce(per, mask, self.reduction)
        err = masked_reduce((pred - target).abs().mean(dim=-1), mask, "mean")
        return TensorDict(
            {
                "loss_sf": loss,
                "sf_td_error": err.detach(),
                "sf_valid_fraction": mask.mean().detach(),
            },
            [],
        )
