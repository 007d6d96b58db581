"""A replay of features: with a fixed encoder the trainer stores phi(s) in place of the
observations, trains to the same weights as the frame replay with its feature cache, resumes
from a checkpoint of it, and refuses what it cannot honour."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict

from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder

SETTINGS = dict(total_frames=1024, num_envs=2, frames_per_batch=64, frames_per_update=16, n_add=256, n_update=256,
                n_form_edges=256, init_random_frames=128, batch_size=32, slice_len=16, seed=3, feature_train_frames=0,
                checkpoint_interval=512)


def _trainer(tmp_path=None, **overrides) -> SFLTrainer:
    cfg = SFLConfig.preset("minigrid-fourroom", **{**SETTINGS, **overrides})
    torch.manual_seed(0)
    encoder = MiniGridEncoder(grid_size=9, feature_dim=cfg.feature_dim)
    sf_model, graph, policy, _ = build_sfl_modules(cfg, encoder=encoder, obs_shape=(9, 9, 3), num_actions=4)
    return SFLTrainer(cfg, env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"), sf_model=sf_model,
                      graph=graph, policy=policy, progress=False,
                      checkpoint_path=None if tmp_path is None else tmp_path / "checkpoint.pt")


@pytest.fixture(scope="module")
def pair():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        frames = _trainer(replay_features=False)
        frames.train()
        feats = _trainer(replay_features=True)
        feats.train()
    finally:
        torch.set_num_threads(threads)
    return frames, feats


def test_a_replay_of_features_trains_to_the_same_weights_as_the_feature_cache(pair):
    frames, feats = pair
    assert frames.updates == feats.updates > 0
    for (name, a), b in zip(frames.sf_model.state_dict().items(), feats.sf_model.state_dict().values()):
        assert torch.equal(a, b), name
    for (name, a), b in zip(frames.graph.state_dict().items(), feats.graph.state_dict().values()):
        assert torch.equal(a, b), name  # the same landmarks, SFs and edges
    stored = feats.replay.storage[: len(feats.replay)]
    assert "pixels" not in stored.keys() and ("next", "pixels") not in stored.keys(True)
    assert stored.get("features").shape == (len(feats.replay), feats.config.feature_dim)
    # the stored features are the encoder's features of the frames the other replay kept
    kept = frames.replay.storage[: len(frames.replay)]
    with torch.no_grad():
        torch.testing.assert_close(stored.get("features"), frames.sf_model.encoder(kept.get("pixels")))


def test_a_feature_replay_resumes_from_its_checkpoint(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        first = _trainer(tmp_path, replay_features=True, total_frames=512)
        first.train()
        resumed = _trainer(tmp_path, replay_features=True)
        assert resumed.frames == 512 and len(resumed.replay) == len(first.replay)
        assert resumed.replay_features() is True
        resumed.train()
        assert resumed.frames == 1024
        with pytest.raises(ValueError, match="loaded replay keeps features"):
            _trainer(tmp_path, replay_features=False).replay_features()
    finally:
        torch.set_num_threads(threads)


def test_the_automatic_choice_stores_features_only_when_they_are_smaller():
    trainer = _trainer()  # replay_features None, a fixed encoder of 64 features (256 bytes)
    small = TensorDict({"pixels": torch.zeros(4, 9, 9, 3, dtype=torch.uint8)}, [4])  # 243 bytes
    assert trainer.replay_features(small) is False
    trainer = _trainer()
    big = TensorDict({"pixels": torch.zeros(4, 4, 60, 80, dtype=torch.uint8)}, [4])  # 19,200 bytes
    assert trainer.replay_features(big) is True
    learned = _trainer(feature_train_frames=None)  # the encoder trains: frames
    assert learned.replay_features(big) is False


def test_features_in_the_replay_need_a_fixed_encoder():
    with pytest.raises(ValueError, match="replay_features"):
        SFLConfig.preset("minigrid-fourroom", replay_features=True, feature_train_frames=1000)
