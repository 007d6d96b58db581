"""The SF target's hard update copies BatchNorm buffers."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import HardUpdate

from torchrl_sfl.modules import SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.objectives import HardUpdateWithBuffers, SuccessorFeatureLoss

BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def _bn_loss(seed: int = 0, batch_norm: bool = True, feature_dim: int = 6) -> SuccessorFeatureLoss:
    torch.manual_seed(seed)
    net = SuccessorFeatureNetwork(feature_dim=feature_dim, num_actions=2, hidden=(16, 8), batch_norm=batch_norm)
    return SuccessorFeatureLoss(SuccessorFeatureModel(nn.Identity(), net), gamma=0.9)


def _batch(B: int, d: int, generator: torch.Generator) -> TensorDict:
    """``[B, 2]`` slices of random features (the identity encoder reads them as observations)."""
    obs = torch.randn(B, 2, d, generator=generator)
    return TensorDict({"pixels": obs, "action": torch.randint(0, 2, (B, 2), generator=generator),
                       "exploring": torch.ones(B, 2, dtype=torch.bool),
                       "next": {"pixels": torch.randn(B, 2, d, generator=generator) + 1.0,
                                "terminated": torch.zeros(B, 2, 1, dtype=torch.bool)}}, [B, 2])


def _bn_keys(loss: SuccessorFeatureLoss) -> list:
    return [k for k in loss.sf_net_params.keys(True, True) if k[-1] in BUFFERS]


def _assert_target_equals_online(loss: SuccessorFeatureLoss) -> None:
    for key, value in loss.sf_net_params.items(True, True):
        assert torch.equal(loss.target_sf_net_params[key], value), key


def test_hard_update_copies_batchnorm_buffers_exactly():
    loss = _bn_loss()
    keys = _bn_keys(loss)
    assert len(keys) == 2 * len(BUFFERS)  # two BatchNorm layers
    g = torch.Generator().manual_seed(0)
    # the online statistics moved before the loss existed: the target starts equal to them
    loss.sf_net(torch.randn(32, 6, generator=g) * 3 + 2)
    updater = HardUpdateWithBuffers(loss, value_network_update_interval=3)
    _assert_target_equals_online(loss)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    copies = 0
    for _ in range(10):
        before = {k: loss.target_sf_net_params[k].clone() for k in keys}
        optim.zero_grad()
        loss(_batch(8, 6, g))["loss_sf"].backward()  # train mode: online statistics move
        optim.step()
        updater.step()
        if updater.counter == 0:  # a copy step: the target is the online network, buffers included
            copies += 1
            _assert_target_equals_online(loss)
            assert int(loss.target_sf_net_params[keys[2]]) > 0  # num_batches_tracked followed
        else:  # between copies the target is left alone
            for k in keys:
                assert torch.equal(loss.target_sf_net_params[k], before[k]), k
            assert not torch.equal(loss.target_sf_net_params[keys[0]], loss.sf_net_params[keys[0]])
    assert copies >= 2
    # the buffers are checkpointed with the loss
    state = loss.state_dict()
    assert any(name.startswith("target_sf_net_params") and name.endswith("running_mean") for name in state)


def test_torchrl_hard_update_leaves_the_target_statistics_behind():
    # what the fix is for: torchrl's HardUpdate copies parameters only
    loss = _bn_loss()
    updater = HardUpdate(loss, value_network_update_interval=1)
    loss(_batch(8, 6, torch.Generator().manual_seed(1)))
    updater.step()
    mean = _bn_keys(loss)[0]
    assert torch.equal(loss.target_sf_net_params[mean], torch.zeros(16))
    assert not torch.equal(loss.sf_net_params[mean], torch.zeros(16))


def test_trainer_default_target_updater_copies_buffers():
    from torchrl_sfl.agents import SFLConfig, build_sfl_losses, build_sfl_modules, build_sfl_target_updater
    from torchrl_sfl.modules import MiniGridEncoder

    config = SFLConfig.preset("minigrid-fourroom", sf_batch_norm=True, feature_dim=16, sf_hidden=(8,))
    sf_model = build_sfl_modules(config, encoder=MiniGridEncoder(grid_size=9, feature_dim=16, channels=4),
                                 obs_shape=(9, 9, 3), num_actions=4)[0]
    updater = build_sfl_target_updater(config, build_sfl_losses(config, sf_model)[0])
    assert isinstance(updater, HardUpdateWithBuffers)
    assert updater.value_network_update_interval == config.target_update


def test_network_without_buffers_updates_exactly_as_hard_update():
    # MiniGrid presets have no BatchNorm: the same parameters, losses and gradients as HardUpdate
    runs = []
    for cls in (HardUpdate, HardUpdateWithBuffers):
        loss = _bn_loss(seed=3, batch_norm=False)
        updater = cls(loss, value_network_update_interval=2)
        optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
        g, trace = torch.Generator().manual_seed(0), []
        for _ in range(7):
            optim.zero_grad()
            out = loss(_batch(8, 6, g))["loss_sf"]
            out.backward()
            trace.append(out.detach())
            trace.extend(p.grad.clone() for p in loss.parameters())
            optim.step()
            updater.step()
        trace.extend(loss.target_sf_net_params.values(True, True))
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    assert all(torch.equal(a, b) for a, b in zip(*runs))


def ring_walk_sf_error(updater_cls=HardUpdateWithBuffers, *, states: int = 10, gamma: float = 0.8,
                       updates: int = 1000, seed: int = 0) -> float:
    """Relative error of a BatchNorm SF network trained by TD on a ring random walk.

    ``states`` states on a ring, actions left and right of the uniform random policy,
    one-hot features: ``psi(s, a) = phi(s) + gamma * Psi(s')`` with the state SF
    ``Psi = (I - gamma P)^-1 phi`` in closed form. A 64-64 BatchNorm network learns it from
    batches of 128 uniformly drawn transitions (Adam, lr 2e-3, a target copy every 25 steps);
    the error is ``||psi_hat - psi|| / ||psi||`` over all states and actions, in eval mode.
    """
    torch.manual_seed(seed)
    phi = torch.eye(states)
    s_all = torch.arange(states)
    nxt = torch.stack([(s_all - 1) % states, (s_all + 1) % states], 1)  # (states, actions)
    P = torch.zeros(states, states)
    for a in range(2):
        P[s_all, nxt[:, a]] += 0.5
    Psi = torch.linalg.solve(torch.eye(states) - gamma * P, phi)
    true = phi[:, None] + gamma * Psi[nxt]  # (states, actions, d)
    net = SuccessorFeatureNetwork(feature_dim=states, num_actions=2, hidden=(64, 64), batch_norm=True,
                                  output_scale=1.0 / (1.0 - gamma))
    loss = SuccessorFeatureLoss(SuccessorFeatureModel(nn.Identity(), net), gamma=gamma)
    updater = updater_cls(loss, value_network_update_interval=25)
    optim = torch.optim.Adam(net.parameters(), lr=2e-3)
    g, B = torch.Generator().manual_seed(seed), 128
    for _ in range(updates):
        s = torch.randint(0, states, (B,), generator=g)
        a = torch.randint(0, 2, (B,), generator=g)
        td = TensorDict({"pixels": phi[s][:, None], "action": a[:, None],
                         "exploring": torch.ones(B, 1, dtype=torch.bool),
                         "next": {"pixels": phi[nxt[s, a]][:, None],
                                  "terminated": torch.zeros(B, 1, 1, dtype=torch.bool)}}, [B, 1])
        optim.zero_grad()
        loss(td)["loss_sf"].backward()
        optim.step()
        updater.step()
    net.eval()
    with torch.no_grad():
        return float((net(phi) - true).norm() / true.norm())


def test_ring_walk_batchnorm_sf_converges_to_closed_form():
    # measured: 0.090 / 0.094 / 0.081 for seeds 0 / 1 / 2; with torchrl's HardUpdate
    # (parameters only) the same runs end at 0.796 / 0.726 / 0.749, the target normalising
    # with running statistics 0 and 1
    torch.set_num_threads(1)
    assert ring_walk_sf_error(seed=0) < 0.2
