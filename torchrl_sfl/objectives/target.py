"""A hard target update that copies buffers (BatchNorm running statistics) with the parameters."""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.objectives import HardUpdate, LossModule

__all__ = ["HardUpdateWithBuffers"]


class HardUpdateWithBuffers(HardUpdate):
    """:class:`torchrl.objectives.HardUpdate` that also copies the source network's buffers.

    ``HardUpdate`` copies only the *parameters* of ``<name>_params`` into
    ``target_<name>_params`` (the functional copies made by ``convert_to_functional``):
    buffers do not require gradients, so TorchRL leaves them out of the update. A target
    network with BatchNorm therefore keeps the ``running_mean`` / ``running_var`` it was
    built with (0 and 1) forever, and a target evaluated in ``eval()`` mode (as
    :class:`~torchrl_sfl.objectives.SuccessorFeatureLoss` runs it) normalises with those
    instead of the online network's statistics. This updater copies every buffer
    (``running_mean``, ``running_var``, ``num_batches_tracked``) at the same moments as the
    parameters, so the target is a full ``state_dict`` copy of the online network at each
    hard update, as in the authors' code. At construction the buffers are copied too (as
    ``HardUpdate`` already does for every entry).

    A network without buffers is updated exactly as by ``HardUpdate``.

    Args:
        loss_module: a loss holding ``target_*_params`` (e.g. ``SuccessorFeatureLoss``).

    Keyword Args:
        value_network_update_interval: :meth:`step` calls between two copies, as
            ``HardUpdate``'s (default 1000).

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_sfl.modules import SuccessorFeatureModel, SuccessorFeatureNetwork
        >>> from torchrl_sfl.objectives import SuccessorFeatureLoss
        >>> net = SuccessorFeatureNetwork(feature_dim=4, num_actions=2, hidden=(8,), batch_norm=True)
        >>> loss = SuccessorFeatureLoss(SuccessorFeatureModel(nn.Identity(), net))
        >>> updater = HardUpdateWithBuffers(loss, value_network_update_interval=1)
        >>> _ = net(torch.randn(16, 4))            # train mode: running statistics move
        >>> updater.step()
        >>> key = ("net", "1", "running_mean")
        >>> torch.equal(loss.target_sf_net_params[key], loss.sf_net_params[key])
        True
    """

    def __init__(self, loss_module: LossModule, *, value_network_update_interval: int = 1000) -> None:
        super().__init__(loss_module, value_network_update_interval=value_network_update_interval)
        self._buffer_keys: list[tuple[str, NestedKey]] = []
        for source_name in self._source_names:
            source = getattr(loss_module, source_name)
            for key, value in source.items(True, True):
                if not isinstance(value, torch.nn.Parameter) and not value.requires_grad:
                    self._buffer_keys.append((source_name, key))
        self._copy_buffers()

    @torch.no_grad()
    def _copy_buffers(self) -> None:
        """Copy every source buffer into its target (looked up now: robust to ``.to()``)."""
        loss = self.loss_module
        for source_name, key in self._buffer_keys:
            target = getattr(loss, "target_" + source_name).get(key)
            source = getattr(loss, source_name).get(key)
            if target.data_ptr() != source.data_ptr():
                target.copy_(source)

    def step(self) -> None:
        """Advance the counter; on a copy step, copy parameters *and* buffers.

        ``HardUpdate`` sets its counter back to 0 exactly on the steps that copy (torchrl 0.14
        and 0.15 alike, whatever their counting convention), so the buffers follow then.
        """
        super().step()
        if self.counter == 0:
            self._copy_buffers()
