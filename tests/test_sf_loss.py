"""SuccessorFeatureLoss: convergence to the closed-form SR, exploring mask, n-step targets;
TimeContrastiveLoss and its triplet sampler."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import HardUpdate

from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss, sample_triplet_indices
from torchrl_sfl.objectives.successor import SuccessorFeatureLoss

N_STATES, N_ACTIONS = 5, 2  # a 5-state ring, actions left / right


def _ring_closed_form(gamma: float) -> torch.Tensor:
    """psi(s, a) of the uniform random policy on the ring with one-hot features, (N, A, N)."""
    P = np.zeros((N_ACTIONS, N_STATES, N_STATES))
    for s in range(N_STATES):
        P[0, s, (s - 1) % N_STATES] = 1.0
        P[1, s, (s + 1) % N_STATES] = 1.0
    M = np.linalg.inv(np.eye(N_STATES) - gamma * P.mean(axis=0))
    return torch.tensor(np.eye(N_STATES)[:, None] + gamma * np.einsum("asj,jk->sak", P, M), dtype=torch.float32)


def _random_walks(B: int, T: int, g: torch.Generator) -> TensorDict:
    """[B, T] slices of uniform random walks on the ring, one-hot observations."""
    s = torch.randint(0, N_STATES, (B,), generator=g)
    states, actions = [s], []
    for _ in range(T):
        a = torch.randint(0, N_ACTIONS, (B,), generator=g)
        s = torch.where(a == 1, (s + 1) % N_STATES, (s - 1) % N_STATES)
        actions.append(a)
        states.append(s)
    oh = torch.eye(N_STATES)[torch.stack(states, 1)]
    return TensorDict(
        {
            "pixels": oh[:, :-1],
            "action": torch.stack(actions, 1),
            "exploring": torch.ones(B, T, dtype=torch.bool),
            "next": {"pixels": oh[:, 1:], "terminated": torch.zeros(B, T, 1, dtype=torch.bool)},
        },
        [B, T],
    )


def _tabular_model(d: int = N_STATES, A: int = N_ACTIONS) -> SuccessorFeatureModel:
    # identity "encoder" (one-hot features) + linear SF net: represents any tabular SR
    return SuccessorFeatureModel(nn.Identity(), SuccessorFeatureNetwork(feature_dim=d, num_actions=A, hidden=()))


@pytest.mark.parametrize("n_steps, tol", [(1, 1e-3), (3, 3e-2)])
def test_sf_loss_converges_to_closed_form_sr(n_steps, tol):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    gamma = 0.6
    truth = _ring_closed_form(gamma)
    model = _tabular_model()
    loss = SuccessorFeatureLoss(model, gamma=gamma, n_steps=n_steps)
    updater = HardUpdate(loss, value_network_update_interval=10)
    opt = torch.optim.Adam(model.sf_net.parameters(), lr=0.02)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, 0.995)
    with torch.no_grad():
        err0 = (model(torch.eye(N_STATES)) - truth).abs().max().item()
    for _ in range(800):
        out = loss(_random_walks(64, 6, g))
        opt.zero_grad()
        out["loss_sf"].backward()
        opt.step()
        updater.step()
        sched.step()
    with torch.no_grad():
        err = (model(torch.eye(N_STATES)) - truth).abs().max().item()
    assert err0 > 1.0  # the untrained net is far from the SR
    assert err < tol, f"max |psi - psi_closed_form| = {err:.4g} after training (n_steps={n_steps})"


def _random_slices(B: int, T: int, d: int, A: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T + 1, d, generator=g)
    return TensorDict(
        {
            "pixels": obs[:, :-1].clone(),
            "action": torch.randint(0, A, (B, T), generator=g),
            "exploring": torch.ones(B, T, dtype=torch.bool),
            "next": {"pixels": obs[:, 1:].clone(), "terminated": torch.zeros(B, T, 1, dtype=torch.bool)},
        },
        [B, T],
    )


def _loss_and_grads(loss: SuccessorFeatureLoss, td: TensorDict):
    for p in loss.sf_net_params.values(True, True):
        p.grad = None
    out = loss(td)
    out["loss_sf"].backward()
    grads = [p.grad.clone() for p in loss.sf_net_params.values(True, True)]
    return out, grads


def test_exploring_mask_excludes_non_random_steps():
    torch.manual_seed(0)
    d, A, B, T = 4, 3, 3, 6
    model = SuccessorFeatureModel(nn.Identity(), SuccessorFeatureNetwork(feature_dim=d, num_actions=A, hidden=(8,)))
    loss = SuccessorFeatureLoss(model, gamma=0.9, n_steps=1)
    td = _random_slices(B, T, d, A, seed=1)
    mask = torch.tensor(
        [[1, 0, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1], [0, 0, 0, 1, 1, 0]], dtype=torch.bool
    )
    td["exploring"] = mask
    ref, ref_grads = _loss_and_grads(loss, td)
    assert ref["sf_valid_fraction"].item() == pytest.approx(mask.float().mean().item())

    # corrupt everything that only masked (landmark-following) transitions read: their
    # actions, and the successor observation of a masked last step of a slice
    bad = td.clone()
    g = torch.Generator().manual_seed(7)
    other = (td["action"] + 1 + torch.randint(0, A - 1, (B, T), generator=g)) % A
    bad["action"] = torch.where(mask, td["action"], other)
    last_masked = ~mask[:, -1]
    bad["next", "pixels"][last_masked, -1] = 1e3
    assert not torch.equal(bad["action"], td["action"])
    out, grads = _loss_and_grads(loss, bad)
    torch.testing.assert_close(out["loss_sf"], ref["loss_sf"])
    torch.testing.assert_close(out["sf_td_error"], ref["sf_td_error"])
    for g1, g2 in zip(grads, ref_grads):
        torch.testing.assert_close(g1, g2)

    # the same corruption on a random-policy step does change the loss (the test can fail)
    bad2 = td.clone()
    bad2["action"][1, 2] = (td["action"][1, 2] + 1) % A
    out2, _ = _loss_and_grads(loss, bad2)
    assert not torch.allclose(out2["loss_sf"], ref["loss_sf"])

    # the loss is the mean over random-policy transitions only
    per_step = []
    for b in range(B):
        for t in range(T):
            if mask[b, t]:
                one = td[b : b + 1, t : t + 1]
                per_step.append(loss(one)["loss_sf"])
    torch.testing.assert_close(ref["loss_sf"], torch.stack(per_step).mean())

    # no random step at all: zero loss (not nan), zero valid fraction
    none = td.clone()
    none["exploring"] = torch.zeros(B, T, dtype=torch.bool)
    out = loss(none)
    assert out["loss_sf"].item() == 0.0 and out["sf_valid_fraction"].item() == 0.0


def test_n_step_mask_needs_all_n_actions_random():
    d, A = 3, 2
    model = _tabular_model(d, A)
    loss = SuccessorFeatureLoss(model, gamma=0.9, n_steps=2)
    td = _random_slices(1, 6, d, A, seed=3)
    td["exploring"][0, 3] = False
    # starts t = 0..4; those whose actions t, t+1 include step 3 (t = 2, 3) are excluded
    assert loss(td)["sf_valid_fraction"].item() == pytest.approx(3 / 5)


def _hand_target(target_net: nn.Module, phi: torch.Tensor, t: int, n: int, gamma: float, not_term: float):
    y = sum(gamma**k * phi[t + k] for k in range(n))
    with torch.no_grad():
        boot = target_net(phi[t + n].unsqueeze(0))[0].mean(dim=0)
    return y + gamma**n * not_term * boot


@pytest.mark.parametrize("terminal", [False, True])
@pytest.mark.parametrize("ignore_terminal", [False, True])
def test_n_step_target_matches_hand_computation(terminal, ignore_terminal):
    torch.manual_seed(0)
    d, A, T, n, gamma = 3, 2, 3, 2, 0.5
    model = SuccessorFeatureModel(nn.Identity(), SuccessorFeatureNetwork(feature_dim=d, num_actions=A, hidden=(5,)))
    # huge Huber threshold: the loss is exactly 0.5 * squared error
    loss = SuccessorFeatureLoss(model, gamma=gamma, n_steps=n, delta_clip=1e6, ignore_terminal=ignore_terminal)
    target_net = copy.deepcopy(model.sf_net)  # the target params are the initial copy
    with torch.no_grad():  # move the online net away from the target net
        for p in model.sf_net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    td = _random_slices(1, T, d, A, seed=5)
    if terminal:
        td["next", "terminated"][0, -1] = True
    phi = torch.cat([td["pixels"][0], td["next", "pixels"][0, -1:]])  # s_0 .. s_T
    sq, ab = [], []
    for t in range(T - n + 1):
        # transition t + n - 1 ends in s_{t+n}; only the last one (t=1) is terminal here
        nt = 0.0 if (terminal and not ignore_terminal and t + n - 1 == T - 1) else 1.0
        y = _hand_target(target_net, phi, t, n, gamma, nt)
        with torch.no_grad():
            pred = model.sf_net(phi[t].unsqueeze(0))[0, td["action"][0, t]]
        sq.append((0.5 * (pred - y) ** 2).mean())
        ab.append((pred - y).abs().mean())
    out = loss(td)
    torch.testing.assert_close(out["loss_sf"].detach(), torch.stack(sq).mean())
    torch.testing.assert_close(out["sf_td_error"], torch.stack(ab).mean())
    # HardUpdate copies the online net into the target: the loss must change accordingly
    HardUpdate(loss, value_network_update_interval=1).step()
    target_net.load_state_dict(model.sf_net.state_dict())
    nt = 0.0 if (terminal and not ignore_terminal) else 1.0
    y = _hand_target(target_net, phi, 1, n, gamma, nt)
    with torch.no_grad():
        pred = model.sf_net(phi[1].unsqueeze(0))[0, td["action"][0, 1]]
    y0 = _hand_target(target_net, phi, 0, n, gamma, 1.0)
    with torch.no_grad():
        pred0 = model.sf_net(phi[0].unsqueeze(0))[0, td["action"][0, 0]]
    expected = torch.stack([(0.5 * (pred0 - y0) ** 2).mean(), (0.5 * (pred - y) ** 2).mean()]).mean()
    torch.testing.assert_close(loss(td)["loss_sf"].detach(), expected)


def test_sf_loss_keys_encoder_gradients_and_errors():
    d, A = 4, 2
    enc = nn.Linear(6, d)
    model = SuccessorFeatureModel(enc, SuccessorFeatureNetwork(feature_dim=d, num_actions=A, hidden=(8,)))
    loss = SuccessorFeatureLoss(model, gamma=0.9)
    loss.set_keys(observation="obs", next_observation=("next", "obs"))
    td = _random_slices(2, 4, 6, A, seed=0)
    td.rename_key_("pixels", "obs")
    td.rename_key_(("next", "pixels"), ("next", "obs"))
    out = loss(td)
    out["loss_sf"].backward()
    # the SF loss trains the SF net only; the encoder has its own loss
    assert enc.weight.grad is None
    assert model.sf_net.net[0].weight.grad is not None and model.sf_net.net[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        loss(td[0])
    with pytest.raises(ValueError, match="too short"):
        long = SuccessorFeatureLoss(model, n_steps=5)
        long.set_keys(observation="obs", next_observation=("next", "obs"))
        long(td)
    with pytest.raises(ValueError, match="gamma"):
        SuccessorFeatureLoss(model, gamma=1.0)
    with pytest.raises(ValueError, match="n_steps"):
        SuccessorFeatureLoss(model, n_steps=0)


# --------------------------------------------------------------- time contrastive
@pytest.mark.parametrize("T", [11, 16, 40])
def test_triplet_indices_windows(T):
    g = torch.Generator().manual_seed(0)
    a, p, n = sample_triplet_indices(T, 5000, generator=g)
    for x in (a, p, n):
        assert x.min() >= 0 and x.max() < T  # inside the slice
    dp, dn = (p - a).abs(), (n - a).abs()
    assert set(dp.unique().tolist()) <= {1, 2}  # positives within +-2, never the anchor
    assert dn.min() >= 10 and dn.max() <= 15  # negatives 10..15 steps away
    assert set((p - a).unique().tolist()) == ({-2, -1, 1, 2} if T > 4 else set())
    # every admissible negative offset occurs (both directions, uniform over the window)
    offs = set((n - a).unique().tolist())
    admissible = {o for o in list(range(-15, -9)) + list(range(10, 16)) if o < T and -o < T}
    assert offs == admissible
    # anchors are exactly the steps that have a negative in the slice
    assert set(a.unique().tolist()) == {t for t in range(T) if t + 10 < T or t - 10 >= 0}


def test_triplet_indices_errors_and_custom_windows():
    with pytest.raises(ValueError, match="neg_min"):
        sample_triplet_indices(10, 4)
    a, p, n = sample_triplet_indices(30, 2000, pos_radius=1, neg_min=5, neg_max=6,
                                     generator=torch.Generator().manual_seed(1))
    assert set((p - a).abs().unique().tolist()) == {1}
    assert set((n - a).abs().unique().tolist()) == {5, 6}
    with pytest.raises(ValueError, match="pos_radius"):
        TimeContrastiveLoss(nn.Identity(), pos_radius=3, neg_min=3)


class _TimeEncoder(nn.Module):
    """Scripted encoder: the observation is the time step itself, f(o_t) = scale * t."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(scale))

    def forward(self, obs):
        return obs.float() * self.scale


@pytest.mark.parametrize("squared", [False, True])
def test_time_contrastive_loss_value(squared):
    B, T, k, margin = 3, 20, 8, 2.0
    obs = torch.arange(T, dtype=torch.float32).view(1, T, 1).expand(B, T, 1).clone()
    td = TensorDict({"pixels": obs}, [B, T])
    for scale in (1.0, 0.1):
        enc = _TimeEncoder(scale)
        loss = TimeContrastiveLoss(
            enc, margin=margin, triplets_per_slice=k, squared=squared, generator=torch.Generator().manual_seed(3)
        )
        out = loss(td)
        # replay the same draws to get the triplets, then compute the hinge by hand
        a, p, n = sample_triplet_indices(T, B * k, generator=torch.Generator().manual_seed(3))
        d_ap, d_an = scale * (a - p).abs().float(), scale * (a - n).abs().float()
        if squared:
            d_ap, d_an = d_ap**2, d_an**2
        expected = torch.relu(margin + d_ap - d_an).mean()
        torch.testing.assert_close(out["loss_tcl"].detach(), expected)
        assert out["tcl_accuracy"].item() == 1.0  # time order is respected by f
    # scale 1: every negative is >= 10 units away, positive <= 2: hinge inactive
    enc = _TimeEncoder(1.0)
    assert TimeContrastiveLoss(enc, margin=margin)(td)["loss_tcl"].item() == 0.0
    # scale 0.1: the hinge is active and its gradient pushes scale up (spreads time apart)
    enc = _TimeEncoder(0.1)
    TimeContrastiveLoss(enc, margin=margin)(td)["loss_tcl"].backward()
    assert enc.scale.grad < 0
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        TimeContrastiveLoss(enc)(td[0])


@pytest.mark.parametrize("k", [2, 16])
def test_time_contrastive_encodes_each_frame_once(k):
    # the loss encodes every distinct frame of the batch once; its value and its gradient
    # must equal encoding anchors, positives and negatives separately (the textbook form)
    from torchrl_sfl.modules import MiniGridEncoder

    torch.manual_seed(0)
    B, T = 4, 16
    enc = MiniGridEncoder(grid_size=9)
    obs = torch.randint(0, 11, (B, T, 9, 9, 3), dtype=torch.uint8)
    td = TensorDict({"pixels": obs}, [B, T])
    calls = []
    hook = enc.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    loss = TimeContrastiveLoss(enc, triplets_per_slice=k, generator=torch.Generator().manual_seed(7))
    out = loss(td)
    out["loss_tcl"].backward()
    hook.remove()
    got = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    a, p, n = sample_triplet_indices(T, B * k, generator=torch.Generator().manual_seed(7))
    rows = torch.arange(B).repeat_interleave(k)
    fa, fp, fn = (enc(obs[rows, i]) for i in (a, p, n))
    ref = torch.relu(2.0 + (fa - fp).norm(dim=-1) - (fa - fn).norm(dim=-1)).mean()
    ref.backward()
    torch.testing.assert_close(out["loss_tcl"].detach(), ref.detach())
    for g, p_ in zip(got, enc.parameters()):
        torch.testing.assert_close(g, p_.grad, rtol=1e-4, atol=1e-6)
    distinct = (rows.unsqueeze(1) * T + torch.stack([a, p, n], 1)).unique().numel()
    assert calls == [distinct] and distinct <= min(B * T, 3 * B * k)


def _ring_loss_batch(B: int, T: int, seed: int = 0) -> TensorDict:
    td = _random_walks(B, T, torch.Generator().manual_seed(seed))
    td["exploring"] = torch.rand(B, T, generator=torch.Generator().manual_seed(seed + 1)) < 0.6
    return td


def test_sf_loss_keys_follow_set_keys():
    model = _tabular_model()
    loss = SuccessorFeatureLoss(model, gamma=0.9)
    assert loss.in_keys == ["pixels", ("next", "pixels"), "action", "exploring", ("next", "terminated")]
    assert loss.out_keys == ["loss_sf", "sf_td_error", "sf_valid_fraction"]
    td = _ring_loss_batch(4, 6)
    ref = loss(td)
    assert sorted(ref.keys()) == sorted(loss.out_keys)
    loss.set_keys(observation="obs", next_observation=("next", "obs"), action="act", exploring="random",
                  terminated=("next", "end"))
    assert loss.in_keys == ["obs", ("next", "obs"), "act", "random", ("next", "end")]
    renamed = TensorDict({"obs": td["pixels"], "act": td["action"], "random": td["exploring"],
                          "next": {"obs": td["next", "pixels"], "end": td["next", "terminated"]}}, td.batch_size)
    assert set(renamed.keys(True, True)) == set(loss.in_keys)
    out = loss(renamed.select(*loss.in_keys))
    for k in loss.out_keys:
        assert torch.equal(out[k], ref[k]), k
    loss.set_keys(observation=None)  # None restores the default
    assert loss.in_keys[0] == "pixels"
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(pixels="obs")


@pytest.mark.parametrize("n_steps", [1, 2])
def test_sf_loss_reductions(n_steps):
    B, T = 4, 4 + n_steps - 1  # B * (T - n + 1) = 16 starts: a power of two, so * n and / n are exact
    S = T - n_steps + 1
    td = _ring_loss_batch(B, T, seed=3)
    torch.manual_seed(0)
    model = _tabular_model()
    out = {r: SuccessorFeatureLoss(model, gamma=0.9, n_steps=n_steps, reduction=r)(td) for r in ("mean", "sum", "none")}
    default = SuccessorFeatureLoss(model, gamma=0.9, n_steps=n_steps)(td)
    assert torch.equal(default["loss_sf"], out["mean"]["loss_sf"])
    per = out["none"]["loss_sf"]
    assert per.shape == (B, S)
    valid = torch.stack([td["exploring"][:, k : k + S] for k in range(n_steps)], 2).all(2)
    assert 0 < int(valid.sum()) < B * S
    assert (per[~valid] == 0).all() and (per[valid] > 0).all()
    assert torch.equal(per.sum(), out["sum"]["loss_sf"])
    assert torch.equal(out["mean"]["loss_sf"], out["sum"]["loss_sf"] / valid.sum())
    for k in ("sf_td_error", "sf_valid_fraction"):  # diagnostics do not depend on the reduction
        assert torch.equal(out["none"][k], default[k]) and torch.equal(out["sum"][k], default[k])
    # all transitions valid: sum == mean * n exactly (n = 16)
    td["exploring"] = torch.ones(B, T, dtype=torch.bool)
    mean = SuccessorFeatureLoss(model, gamma=0.9, n_steps=n_steps)(td)["loss_sf"]
    total = SuccessorFeatureLoss(model, gamma=0.9, n_steps=n_steps, reduction="sum")(td)["loss_sf"]
    assert torch.equal(total, mean * (B * S))
    # the gradient of the sum is the gradient of the per-element losses' sum
    grads = {}
    for r in ("none", "sum"):
        model.zero_grad()
        SuccessorFeatureLoss(model, gamma=0.9, n_steps=n_steps, reduction=r)(td)["loss_sf"].sum().backward()
        grads[r] = [p.grad.clone() for p in model.sf_net.parameters()]
    for a, b in zip(grads["none"], grads["sum"]):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="reduction"):
        SuccessorFeatureLoss(model, reduction="max")


def test_time_contrastive_keys_and_reductions():
    B, T, k = 2, 20, 8  # 16 triplets: a power of two
    obs = (torch.arange(T).view(1, T, 1) + 100 * torch.arange(B).view(B, 1, 1)).float()
    td = TensorDict({"pixels": obs}, [B, T])

    def run(reduction=None):
        loss = TimeContrastiveLoss(_TimeEncoder(0.1), triplets_per_slice=k, reduction=reduction,
                                   generator=torch.Generator().manual_seed(5))
        return loss, loss(td)

    loss, mean = run()
    assert loss.in_keys == ["pixels"] and loss.out_keys == ["loss_tcl", "tcl_accuracy"]
    assert sorted(mean.keys()) == sorted(loss.out_keys)
    _, total = run("sum")
    _, none = run("none")
    assert none["loss_tcl"].shape == (B, k)
    a, p, n = sample_triplet_indices(T, B * k, generator=torch.Generator().manual_seed(5))
    expected = torch.relu(2.0 + 0.1 * (a - p).abs().float() - 0.1 * (a - n).abs().float()).view(B, k)
    torch.testing.assert_close(none["loss_tcl"].detach(), expected)
    assert (none["loss_tcl"] > 0).any()
    assert torch.equal(total["loss_tcl"], mean["loss_tcl"] * (B * k))
    assert torch.equal(none["loss_tcl"].sum(), total["loss_tcl"])
    assert torch.equal(none["tcl_accuracy"], mean["tcl_accuracy"])
    # renamed keys: read from the renamed entry only
    loss, _ = run()
    loss.set_keys(observation="frames", features="phi")
    assert loss.in_keys == ["frames"]
    loss.generator.manual_seed(5)
    out = loss(TensorDict({"frames": obs}, [B, T]))
    assert torch.equal(out["loss_tcl"], mean["loss_tcl"])
    with pytest.raises(KeyError):
        loss(td)
    with pytest.raises(ValueError, match="reduction"):
        TimeContrastiveLoss(_TimeEncoder(1.0), reduction="avg")


def test_output_scale_reparametrises_the_sf_head():
    from torchrl_sfl.agents import SFLConfig, build_sfl_modules
    from torchrl_sfl.modules import MiniGridEncoder

    torch.manual_seed(0)
    plain = SuccessorFeatureNetwork(feature_dim=8, num_actions=3)
    scaled = SuccessorFeatureNetwork(feature_dim=8, num_actions=3, output_scale=10.0)
    scaled.load_state_dict(plain.state_dict())
    x = torch.randn(5, 8)
    torch.testing.assert_close(scaled(x), 10.0 * plain(x))
    with pytest.raises(ValueError, match="output_scale"):
        SuccessorFeatureNetwork(feature_dim=8, num_actions=3, output_scale=0.0)
    cfg = SFLConfig.preset("minigrid-fourroom", sf_output_scale="horizon", gamma=0.98)
    sf_model = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)[0]
    assert sf_model.sf_net.output_scale == pytest.approx(50.0)
    with pytest.raises(ValueError, match="sf_output_scale"):
        build_sfl_modules(SFLConfig.preset("minigrid-fourroom", sf_output_scale="big"),
                          encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)


def test_scaled_head_learns_the_ring_sr_faster():
    # gamma = 0.95: |psi| ~ 20; the same budget of Adam steps gets the scaled head closer
    gamma = 0.95
    target = _ring_closed_form(gamma)
    errs = {}
    for scale in (1.0, 1.0 / (1.0 - gamma)):
        torch.manual_seed(0)
        net = SuccessorFeatureNetwork(feature_dim=N_STATES, num_actions=N_ACTIONS, hidden=(64,), output_scale=scale)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        phi = torch.eye(N_STATES)
        for _ in range(300):  # regress on the closed form directly: isolates the head's scale
            loss = (net(phi) - target).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        errs[scale] = float((net(phi) - target).norm() / target.norm())
    assert errs[1.0 / (1.0 - gamma)] < 0.5 * errs[1.0], errs


def test_precomputed_features_give_the_same_losses_and_gradients():
    # the "features" keys are an alternative to encoding in the loss: the SF loss reads them
    # detached (same loss, same SF gradient); the time-contrastive loss backpropagates
    # through them into the encoder (same loss, same encoder gradient)
    from torchrl_sfl.modules import MiniGridEncoder

    torch.manual_seed(0)
    B, T, A = 3, 16, 4
    enc = MiniGridEncoder(grid_size=9)
    model = SuccessorFeatureModel(enc, SuccessorFeatureNetwork(feature_dim=64, num_actions=A, hidden=(32,)))
    obs = torch.randint(0, 11, (B, T + 1, 9, 9, 3), dtype=torch.uint8)
    td = TensorDict({"pixels": obs[:, :T], "action": torch.randint(0, A, (B, T)),
                     "exploring": torch.rand(B, T) < 0.7,
                     "next": {"pixels": obs[:, 1:], "terminated": torch.zeros(B, T, 1, dtype=torch.bool)}}, [B, T])
    sf_loss = SuccessorFeatureLoss(model, gamma=0.9)
    ref = sf_loss(td)
    ref["loss_sf"].backward()
    ref_grads = [p.grad.clone() for p in model.sf_net.parameters()]
    model.zero_grad()
    phi = enc(obs.flatten(0, 1)).reshape(B, T + 1, -1)
    with_f = td.clone(False)
    with_f.set("features", phi[:, :T])
    with_f.set(("next", "features"), phi[:, 1:])
    calls = []
    hook = enc.register_forward_hook(lambda m, i, o: calls.append(1))
    got = sf_loss(with_f)
    got["loss_sf"].backward()
    torch.testing.assert_close(got["loss_sf"], ref["loss_sf"])
    for g, p in zip(ref_grads, model.sf_net.parameters()):
        torch.testing.assert_close(p.grad, g)
    assert enc.head.weight.grad is None and calls == []  # detached, and no encoder pass

    tcl = lambda: TimeContrastiveLoss(enc, generator=torch.Generator().manual_seed(5))  # noqa: E731
    hook.remove()
    ref_t = tcl()(td)
    ref_t["loss_tcl"].backward()
    ref_enc = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    phi = enc(obs.flatten(0, 1)).reshape(B, T + 1, -1)
    with_f.set("features", phi[:, :T])
    got_t = tcl()(with_f)
    got_t["loss_tcl"].backward()
    torch.testing.assert_close(got_t["loss_tcl"], ref_t["loss_tcl"])
    for g, p in zip(ref_enc, enc.parameters()):
        torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-6)


class _FullHead(SuccessorFeatureNetwork):
    """The SF network without its per-action shortcuts: the loss falls back to the full forward."""

    def __getattribute__(self, name):
        if name in ("action_mean", "at_actions"):
            raise AttributeError(name)
        return super().__getattribute__(name)


@pytest.mark.parametrize("dueling", [False, True])
@pytest.mark.parametrize("batch_norm", [False, True])
def test_per_action_head_gives_the_losses_and_gradients_of_the_full_forward(batch_norm, dueling):
    # the loss reads mean_a psi(s', a) through the averaged head and psi(s, a_t) through the
    # taken action's rows only; both must equal the full (A, d) forward up to rounding,
    # BatchNorm in train mode (online) and eval mode (target) included
    torch.manual_seed(3)
    B, T, A, d = 4, 12, 7, 40
    fast = SuccessorFeatureNetwork(feature_dim=d, num_actions=A, hidden=(32, 16), batch_norm=batch_norm,
                                   output_scale=10.0, dueling=dueling)
    full = _FullHead(feature_dim=d, num_actions=A, hidden=(32, 16), batch_norm=batch_norm, output_scale=10.0,
                     dueling=dueling)
    full.load_state_dict(fast.state_dict())
    assert not hasattr(full, "at_actions") and hasattr(fast, "at_actions")
    td = TensorDict({"pixels": torch.zeros(B, T, 1), "action": torch.randint(0, A, (B, T)),
                     "exploring": torch.rand(B, T) < 0.8, "features": torch.randn(B, T, d),
                     "next": {"pixels": torch.zeros(B, T, 1), "features": torch.randn(B, T, d),
                              "terminated": torch.rand(B, T, 1) < 0.1}}, [B, T])
    td["next", "features"][:, :-1] = td["features"][:, 1:]
    out, grads = [], []
    for net in (fast, full):
        loss_fn = SuccessorFeatureLoss(SuccessorFeatureModel(nn.Identity(), net), gamma=0.95, n_steps=3,
                                       delta_clip=1000.0)
        with torch.no_grad():  # a target different from the online net, BatchNorm statistics included
            for p in loss_fn.target_sf_net_params.values(True, True):
                if p.is_floating_point():
                    p.mul_(0.5).add_(0.1)
        res = loss_fn(td)
        res["loss_sf"].backward()
        out.append(res)
        grads.append({k: v.grad.clone() for k, v in loss_fn.sf_net_params.items(True, True) if v.grad is not None})
    torch.testing.assert_close(out[0]["loss_sf"], out[1]["loss_sf"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out[0]["sf_td_error"], out[1]["sf_td_error"], rtol=1e-5, atol=1e-6)
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 0
    for k in grads[0]:  # by norm: a linear bias before BatchNorm has a gradient of rounding noise only
        assert float((grads[0][k] - grads[1][k]).norm()) <= 1e-5 * float(grads[1][k].norm()) + 1e-5, k


def test_per_action_head_methods_match_the_forward_and_refuse_bad_input():
    torch.manual_seed(0)
    net = SuccessorFeatureNetwork(feature_dim=8, num_actions=3, hidden=(16,), output_scale=5.0).eval()
    x = torch.randn(2, 5, 8)
    a = torch.tensor([[0, 2, 2, 1, 0], [1, 1, 1, 1, 1]])  # every action, and a batch row with one only
    ref = net(x)
    torch.testing.assert_close(net.action_mean(x), ref.mean(-2))
    torch.testing.assert_close(net.at_actions(x, a), ref.gather(-2, a[..., None, None].expand(2, 5, 1, 8)).squeeze(-2))
    with pytest.raises(ValueError, match="width 8"):
        net.action_mean(torch.randn(3, 7))
    with pytest.raises(ValueError, match="does not match"):
        net.at_actions(x, a[:, :4])
    with pytest.raises(ValueError, match=r"0\.\.2"):
        net.at_actions(x, torch.full((2, 5), 3))


def test_dueling_head_splits_a_state_part_from_zero_mean_action_parts():
    torch.manual_seed(0)
    net = SuccessorFeatureNetwork(feature_dim=6, num_actions=4, hidden=(10,), dueling=True).eval()
    x = torch.randn(5, 6)
    psi = net(x)
    hidden = net.net[:-1](x)
    torch.testing.assert_close(psi.mean(-2), net.value(hidden))  # the action parts average to zero
    with torch.no_grad():
        net.value.weight.add_(1.0)  # the state part moves every action's SF alike
    shifted = net(x)
    torch.testing.assert_close(shifted - shifted.mean(-2, keepdim=True), psi - psi.mean(-2, keepdim=True))
    plain = SuccessorFeatureNetwork(feature_dim=6, num_actions=4, hidden=(10,))
    assert plain.value is None and "value.weight" in net.state_dict()


def test_make_adam_is_fused_and_steps_like_the_default():
    from torchrl_sfl.agents.build import make_adam

    torch.manual_seed(0)
    a, b = nn.Linear(6, 4), nn.Linear(6, 4)
    b.load_state_dict(a.state_dict())
    opt_a, opt_b = make_adam(a.parameters(), lr=1e-2), torch.optim.Adam(b.parameters(), lr=1e-2)
    assert opt_a.defaults["fused"] is True
    x = torch.randn(16, 6)
    for _ in range(5):
        for net, opt in ((a, opt_a), (b, opt_b)):
            opt.zero_grad()
            (net(x) ** 2).mean().backward()
            opt.step()
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError):
        make_adam(nn.Linear(2, 2).parameters(), lr=-1.0)
