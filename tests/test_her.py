"""Tests of HERTransform (torchrl_sfl/transforms/her.py)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    HERReplayBuffer,
    LazyTensorStorage,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from torchrl_sfl.transforms import ExactGoalReward, FeatureCosineGoalReward, HERTransform


class TokenEnv(EnvBase):
    """Batched toy env: obs = (episode token, step). Episodes end at a random length 3..12.

    Every episode draws a fresh random token, so a goal (an achieved obs) reveals which
    episode and which step it came from.
    """

    def __init__(self, n_envs: int, seed: int = 0):
        super().__init__(batch_size=torch.Size([n_envs]))
        self.gen = torch.Generator().manual_seed(seed)
        self.observation_spec = Composite(
            obs=Unbounded(shape=(n_envs, 2)), goal=Unbounded(shape=(n_envs, 2)), shape=(n_envs,)
        )
        self.action_spec = Categorical(n=2, shape=(n_envs,))
        self.reward_spec = Unbounded(shape=(n_envs, 1))
        self.token = torch.zeros(n_envs)
        self.t = torch.zeros(n_envs)
        self.length = torch.zeros(n_envs)

    def _new(self, mask):
        k = int(mask.sum())
        self.token[mask] = torch.rand(k, generator=self.gen) * 1e6
        self.t[mask] = 0
        self.length[mask] = torch.randint(3, 13, (k,), generator=self.gen).float()

    def _obs(self):
        return torch.stack([self.token, self.t], -1)

    def _reset(self, td):
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if td is not None and "_reset" in td.keys():
            mask = td["_reset"].reshape(self.batch_size)
        self._new(mask)
        return TensorDict(obs=self._obs(), goal=torch.full((*self.batch_size, 2), -1.0),
                          batch_size=self.batch_size)

    def _step(self, td):
        self.t += 1
        term = (self.t >= self.length).unsqueeze(-1)
        return TensorDict(
            obs=self._obs(), goal=torch.full((*self.batch_size, 2), -1.0),
            reward=torch.zeros(*self.batch_size, 1), done=term.clone(), terminated=term.clone(),
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        self.gen.manual_seed(int(seed or 0))


def collect(n_envs=3, frames_per_batch=21, total=840, seed=0):
    torch.manual_seed(seed)
    env = TokenEnv(n_envs, seed=seed)
    col = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=total)
    batches = [b.reshape(-1).clone() for b in col]
    col.shutdown()
    return batches


def make_rb(batches, capacity=10_000, **kw):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=256)
    kw.setdefault("observation_key", "obs")
    kw.setdefault("goal_key", "goal")
    her = HERTransform(ExactGoalReward(obs_ndim=1), storage=rb.storage, **kw)
    rb.append_transform(her)
    for b in batches:
        rb.extend(b)
    return rb, her


def test_future_goals_same_trajectory_and_within_limit_batched():
    batches = collect()
    rb, _ = make_rb(batches, future_limit=4, relabel_ratio=1.0)
    torch.manual_seed(1)
    offsets = []
    for _ in range(20):
        s = rb.sample()
        assert s["her_relabeled"].all()
        assert torch.equal(s["goal"][:, 0], s["obs"][:, 0]), "goal from another trajectory"
        off = s["goal"][:, 1] - s["obs"][:, 1]
        assert ((off >= 1) & (off <= 4)).all()
        offsets.append(off)
    offsets = torch.cat(offsets)
    # every allowed offset occurs (the draw is not degenerate)
    assert set(offsets.long().tolist()) == {1, 2, 3, 4}


def test_torchrl_herreplaybuffer_mixes_trajectories_on_same_batches():
    """Same batched-collection data: torchrl's HERReplayBuffer takes other episodes' goals."""
    batches = collect()
    rb = HERReplayBuffer(
        reward_fn=lambda td: torch.zeros(td.shape[0], 1), her_ratio=1.0, strategy="future",
        goal_key="goal", achieved_goal_key="achieved", storage=LazyTensorStorage(10_000),
        batch_size=256,
    )
    for b in batches:
        b = b.clone()
        b["achieved"] = b["next", "obs"]
        rb.extend(b)
    torch.manual_seed(1)
    cross = sum(
        (s["goal"][:, 0] != s["obs"][:, 0]).sum().item() for s in (rb.sample() for _ in range(20))
    )
    assert cross > 0  # the known defect our transform fixes (test above)


def test_rewards_and_done_follow_reward_fn():
    batches = collect(seed=3)
    rb, _ = make_rb(batches, future_limit=3, relabel_ratio=0.5)
    torch.manual_seed(0)
    s = rb.sample()
    reached = (s["next", "obs"] == s["goal"]).all(-1, keepdim=True)
    assert torch.equal(s["next", "reward"], torch.where(reached, 0.0, -1.0))
    assert torch.equal(s["next", "terminated"], reached)
    assert "truncated" not in s["next"].keys()  # TokenEnv has no truncation: done == reached
    assert torch.equal(s["next", "done"], reached)
    # 128 of 256 rows relabelled; un-relabelled rows keep the env goal (-1, never reached)
    assert int(s["her_relabeled"].sum()) == 128
    kept = ~s["her_relabeled"].squeeze(-1)
    assert (s["goal"][kept] == -1).all() and (s["next", "reward"][kept] == -1).all()
    assert (s["next", "reward"][~kept] == 0).any()


@pytest.mark.parametrize("strategy", ["final", "episode"])
def test_final_and_episode_strategies(strategy):
    batches = collect(seed=5)
    rb, _ = make_rb(batches, strategy=strategy, future_limit=None, relabel_ratio=1.0)
    allrows = torch.cat(batches)
    last_t = {}
    for tok, t in allrows["next", "obs"].tolist():
        last_t[tok] = max(t, last_t.get(tok, 0))
    torch.manual_seed(2)
    s = rb.sample()
    assert torch.equal(s["goal"][:, 0], s["obs"][:, 0])
    for (tok, tg), (_, t) in zip(s["goal"].tolist(), s["obs"].tolist()):
        if strategy == "final":
            assert tg == last_t[tok]
        else:
            assert 1 <= tg <= last_t[tok]
    if strategy == "episode":  # past goals occur too
        assert (s["goal"][:, 1] <= s["obs"][:, 1]).any()


def test_circular_storage_wraparound_keeps_trajectories():
    batches = collect(total=2100, seed=7)
    rb, _ = make_rb(batches, capacity=100, future_limit=5, relabel_ratio=1.0)
    assert len(rb.storage) == 100
    torch.manual_seed(0)
    for _ in range(5):
        s = rb.sample()
        assert torch.equal(s["goal"][:, 0], s["obs"][:, 0])
        off = s["goal"][:, 1] - s["obs"][:, 1]
        assert ((off >= 1) & (off <= 5)).all()


def test_step_key_from_step_counter_and_image_observations():
    """Image observations (H, W, 3) uint8 and StepCounter positions instead of write order."""

    class ImgTokenEnv(TokenEnv):
        def __init__(self, n_envs, seed=0):
            super().__init__(n_envs, seed)
            B = n_envs
            self.observation_spec = Composite(
                pixels=Bounded(0, 255, shape=(B, 5, 5, 3), dtype=torch.uint8),
                goal_pixels=Bounded(0, 255, shape=(B, 5, 5, 3), dtype=torch.uint8),
                shape=(B,),
            )

        def _img(self):
            img = torch.zeros(*self.batch_size, 5, 5, 3, dtype=torch.uint8)
            img[..., 0, 0, 0] = (self.token % 251).to(torch.uint8)
            img[..., 0, 0, 1] = self.t.to(torch.uint8)
            return img

        def _reset(self, td):
            super()._reset(td)
            return TensorDict(pixels=self._img(), goal_pixels=torch.zeros_like(self._img()),
                              batch_size=self.batch_size)

        def _step(self, td):
            out = super()._step(td)
            return TensorDict(pixels=self._img(), goal_pixels=torch.zeros_like(self._img()),
                              reward=out["reward"], done=out["done"],
                              terminated=out["terminated"], batch_size=self.batch_size)

    torch.manual_seed(0)
    env = TransformedEnv(ImgTokenEnv(2, seed=11), StepCounter())
    col = Collector(env, None, frames_per_batch=14, total_frames=420)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=128)
    her = HERTransform(ExactGoalReward(obs_ndim=3), storage=rb.storage, future_limit=3,
                       relabel_ratio=1.0, step_key="step_count")
    rb.append_transform(her)
    for b in col:
        rb.extend(b.reshape(-1))
    col.shutdown()
    s = rb.sample()
    g, o = s["goal_pixels"][..., 0, 0, :2].long(), s["pixels"][..., 0, 0, :2].long()
    assert torch.equal(g[:, 0], o[:, 0])
    off = g[:, 1] - o[:, 1]
    assert ((off >= 1) & (off <= 3)).all()
    assert torch.equal(s["next", "reward"].squeeze(-1) == 0,
                       (s["next", "pixels"] == s["goal_pixels"]).flatten(1).all(1))


def test_feature_cosine_reward_threshold():
    r = FeatureCosineGoalReward(encoder=torch.nn.Identity(), threshold=0.8)
    a = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    ang = torch.tensor([0.5, 0.7, 1.0])  # cos = 0.878, 0.765, 0.540
    g = torch.stack([ang.cos(), ang.sin()], -1) * 3.0
    assert r(a, g).squeeze(-1).tolist() == [0.0, -1.0, -1.0]
    with pytest.raises(ValueError, match="threshold"):
        FeatureCosineGoalReward(encoder=torch.nn.Identity(), threshold=1.5)


def test_bad_arguments_raise():
    rew = ExactGoalReward()
    with pytest.raises(ValueError, match="strategy"):
        HERTransform(rew, strategy="random")
    with pytest.raises(ValueError, match="future_limit"):
        HERTransform(rew, future_limit=0)
    with pytest.raises(ValueError, match="relabel_ratio"):
        HERTransform(rew, relabel_ratio=1.5)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
    rb.extend(TensorDict(obs=torch.zeros(4, 2), batch_size=[4]))
    her = HERTransform(rew, observation_key="obs", goal_key="goal")
    rb.append_transform(her)
    with pytest.raises(ValueError, match="no storage"):
        rb.sample()
