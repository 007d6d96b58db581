"""The SFL collector policy inside TorchRL collectors, in-process and in spawned workers.

Factories live in ``tests/_factories.py`` so that spawned workers can import them.
"""

from __future__ import annotations

import functools

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import SerialEnv

from _factories import FEATURES, GRID, make_fourroom_env, make_policy

CAPACITY = 6


def _learner_view(policy, batch):
    """Recompute on the learner what the actors should have written."""
    g, model = policy.graph, policy.localizer.sf_model
    obs = batch["pixels"].reshape(-1, GRID, GRID, 3)
    ssf = model.state_sf(obs)
    S, _ = g.localize(ssf)
    return ssf, S


def _assert_localised_with(policy, batch, atol=1e-5):
    """The actors' state SFs and landmarks agree with the learner's model and graph.

    A random-init SF net gives nearly equal SFs for all states, so argmax ties are broken
    by float noise: require the chosen landmark to be a (near-)maximiser instead.
    """
    ssf, S = _learner_view(policy, batch)
    torch.testing.assert_close(batch["state_sf"].reshape(-1, FEATURES), ssf, atol=atol, rtol=0)
    lm = batch["landmark"].reshape(-1)
    assert (lm >= 0).all() and policy.graph.valid[lm].all()
    best = S.max(dim=1).values
    torch.testing.assert_close(batch["landmark_sfs"].reshape(-1), best, atol=atol, rtol=0)
    assert (S.gather(1, lm.unsqueeze(1)).squeeze(1) >= best - atol).all()
    # planning state uses the learner's next-hop table
    mode = batch["sfl_mode"].reshape(-1)
    wp, tgt, src = (batch[k].reshape(-1) for k in ("sfl_waypoint", "sfl_target", "sfl_hop_from"))
    lm_rows = (mode == 0) & (tgt >= 0)
    assert torch.equal(wp[lm_rows], policy.graph.next_hop[src[lm_rows], tgt[lm_rows]])


def _add_landmarks(policy, obs):
    g = policy.graph
    slots = g.add(obs, policy.localizer.sf_model.state_sf(obs))
    # a chain of edges between consecutive new landmarks, so that plans have several hops
    src, dst = slots[:-1].repeat(3), slots[1:].repeat(3)
    g.record(
        landmark=torch.cat([dst, src]),
        localized=torch.ones(2 * src.numel(), dtype=torch.bool),
        transition_from=torch.cat([src, dst]),
    )
    g.rebuild()
    return slots


def test_policy_in_single_process_collector():
    torch.manual_seed(0)
    policy = make_policy(capacity=CAPACITY)
    env = SerialEnv(2, functools.partial(make_fourroom_env, capacity=CAPACITY))
    env.set_seed(0)
    collector = Collector(env, policy, frames_per_batch=40, total_frames=120)
    try:
        it = iter(collector)
        batch = next(it)
        assert batch.shape == (2, 20)
        # empty graph: every step explores, no landmark, no plan
        assert batch["exploring"].all() and (batch["landmark"] == -1).all()
        assert ((batch["action"] >= 0) & (batch["action"] < 4)).all()
        # the learner grows the graph in place: the next batch is localised and planned on it
        _add_landmarks(policy, batch["pixels"].reshape(-1, GRID, GRID, 3)[[0, 9, 19, 29]])
        collector.update_policy_weights_()  # a no-op in-process, as the trainer calls it
        batch = next(it)
        _assert_localised_with(policy, batch)
        assert (batch["sfl_target"] >= 0).any()  # plans were made on the new graph
        # the per-env state resets at episode starts (primer + InitTracker)
        init = batch["is_init"].squeeze(-1)
        assert (batch["landmark_from"][init] == -1).all()
    finally:
        collector.shutdown()


def test_policy_in_multisync_collector_sees_learner_updates():
    torch.manual_seed(0)
    policy = make_policy(capacity=CAPACITY)
    env_fn = functools.partial(make_fourroom_env, capacity=CAPACITY)
    collector = MultiSyncCollector([env_fn, env_fn], policy, frames_per_batch=40, total_frames=400)
    try:
        it = iter(collector)
        batch = next(it)
        assert batch.numel() == 40
        assert (batch["landmark"] == -1).all() and batch["exploring"].all()

        # update 1: landmarks and edges in the learner's graph
        obs = batch["pixels"].reshape(-1, GRID, GRID, 3)
        slots = _add_landmarks(policy, obs[[0, 7, 15, 19]])
        assert slots.tolist() == [0, 1, 2, 3]
        collector.update_policy_weights_()
        batch = next(it)
        _assert_localised_with(policy, batch)
        assert (batch["sfl_target"] >= 0).any()  # the workers plan on the new graph

        # update 2: new SF weights and two more landmarks; one of them (slot 5) is the mean
        # direction of the actors' recent state SFs, so that most steps localise to it
        with torch.no_grad():
            for p in policy.localizer.sf_model.sf_net.parameters():
                p.add_(0.05 * torch.randn_like(p))
        old_ssf = batch["state_sf"].reshape(-1, FEATURES)
        obs = batch["pixels"].reshape(-1, GRID, GRID, 3)
        new_ssf = policy.localizer.sf_model.state_sf(obs)
        assert (new_ssf - old_ssf).abs().max() > 1e-3  # the perturbation matters
        g = policy.graph
        # On CPU the collector shares the policy's tensors with the workers, so the graph's
        # in-place writes above reached them without copying. Fresh storage for the
        # landmark SFs and slots (as a graph restored by re-assigning its buffers would
        # have) reaches the workers only through update_policy_weights_.
        g.sf = g.sf.clone()
        g.valid = g.valid.clone()
        g.refresh_sf(policy.localizer.sf_model.state_sf)  # old landmarks under the new weights
        assert g.add(obs[:1], new_ssf[:1]).tolist() == [4]
        mean_dir = torch.nn.functional.normalize(new_ssf.mean(0, keepdim=True), dim=-1)
        assert g.add(obs[1:2], mean_dir).tolist() == [5]
        g.rebuild()
        collector.update_policy_weights_()
        batch = next(it)
        _assert_localised_with(policy, batch)
        assert (batch["landmark"] >= 4).any(), batch["landmark"].unique()  # new slots reached
    finally:
        collector.shutdown()
