"""LandmarkGraphTransform: its specs against what it writes, and its two paths (inside an env,
as a policy module) giving the same localisation."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.landmarks import LandmarkGraph
from torchrl_sfl.modules import MiniGridEncoder, SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

WRITTEN = ("state_sf", "landmark", "landmark_from", "landmark_sfs", "localized", "landmark_last", "sfs")


def _model() -> SuccessorFeatureModel:
    torch.manual_seed(0)
    return SuccessorFeatureModel(MiniGridEncoder(grid_size=9, feature_dim=8),
                                 SuccessorFeatureNetwork(feature_dim=8, num_actions=4, hidden=(16,)))


def _graph(model: SuccessorFeatureModel, n: int = 4) -> LandmarkGraph:
    """A graph whose landmarks are observations of a short random walk."""
    env = MiniGridGoalEnv(layout="fourroom")
    env.set_seed(1)
    walk = env.rollout(40, break_when_any_done=False)["next", "pixels"]
    g = LandmarkGraph(capacity=n + 2, obs_shape=(9, 9, 3), sf_dim=8)
    obs = walk[:: 40 // n][:n]
    g.add(obs, model.state_sf(obs))
    return g


def _env(transform: LandmarkGraphTransform, n_envs: int | None = None) -> TransformedEnv:
    base = MiniGridGoalEnv(layout="fourroom", max_steps=12) if n_envs is None else SerialEnv(
        n_envs, lambda: MiniGridGoalEnv(layout="fourroom", max_steps=12))
    return TransformedEnv(base, Compose(InitTracker(), transform))


@pytest.mark.parametrize("window, delta_local", [(1, None), (3, 0.5)])
def test_observation_spec_declares_what_the_env_path_writes(window, delta_local):
    model = _model()
    t = LandmarkGraphTransform(_graph(model), model, window=window, delta_local=delta_local)
    env = _env(t)
    check_env_specs(env, seed=0)
    added = set(env.observation_spec.keys()) - set(env.base_env.observation_spec.keys()) - {"is_init"}
    state = {"sfs_history", "sfs_count"} if window > 1 else set()
    assert added == {*WRITTEN, "sf", *state} == set(t.output_spec_dict())
    env.set_seed(0)
    r = env.rollout(30, break_when_any_done=False)  # two resets on the way (max_steps=12)
    assert r["next", "done"].sum() == 2
    spec = env.observation_spec
    for k in added:
        for td in (r, r["next"]):
            assert td[k].dtype == spec[k].dtype and td[k].shape[1:] == spec[k].shape, k
            assert all(spec[k].is_in(v) for v in td[k]), k
    assert r["next", "localized"].any() and (r["landmark_from"] >= 0).any()


def _module_replay(t: LandmarkGraphTransform, obs: torch.Tensor, init: torch.Tensor) -> list[TensorDict]:
    """Localise a sequence [T, B, ...] with the module path, carrying the state by hand."""
    out, state = [], {}
    for o, i in zip(obs, init):
        td = TensorDict({t.in_key: o, "is_init": i.reshape(-1, 1), **state}, [o.shape[0]])
        td = t(td)
        state = {k: td[k] for k in t.state_spec().keys()}
        out.append(td)
    return out


@pytest.mark.parametrize("window", [1, 3])
def test_env_path_and_module_path_localise_alike(window):
    model = _model()
    t = LandmarkGraphTransform(_graph(model), model, window=window, delta_local=0.2)
    env = _env(t)
    env.set_seed(0)
    r = env.rollout(30, break_when_any_done=False)
    # the observation localised at step k: the reset's for k = 0, then the previous step's "next"
    # (after an episode end the env path localised the reset observation, which the root then holds)
    obs = r["pixels"].unsqueeze(1)
    init = r["is_init"].reshape(-1, 1)
    assert init.sum() == 3  # the first reset and two automatic ones
    got = _module_replay(t, obs, init)
    for k in (*WRITTEN, "sf", "sfs_count"):
        if k in r.keys():
            assert torch.equal(torch.stack([g[k][0] for g in got]), r[k]), k
    if window > 1:  # the history entries in use agree (older ones, before a reset, are ignored)
        for g, hist, count in zip(got, r["sfs_history"], r["sfs_count"]):
            assert torch.equal(g["sfs_history"][0, window - count :], hist[window - count :])
    # a step's "next" localisation equals the module's at the following step unless an episode ended
    cont = ~r["next", "done"].reshape(-1)[:-1]
    for k in WRITTEN:
        assert torch.equal(r["next", k][:-1][cont], torch.stack([g[k][0] for g in got[1:]])[cont]), k


def test_partial_reset_of_a_batched_env_restarts_only_that_env():
    model = _model()
    t = LandmarkGraphTransform(_graph(model), model, window=3, delta_local=0.2)
    env = _env(t, n_envs=2)
    env.set_seed(0)
    td = env.reset()
    for _ in range(5):
        td = env.rand_step(td)
        td = td["next"].exclude("reward", "done", "terminated", "truncated", "success").clone()
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False]]))
    after = env.reset(td)
    assert after["landmark_from"][0] == -1 and after["sfs_count"][0] == 1
    assert torch.equal(after["landmark_last"][1], before["landmark_last"][1])
    assert torch.equal(after["sfs_count"][1], before["sfs_count"][1])
    env.close()


def test_state_spec_primes_the_module_path_and_a_stateless_call_is_refused():
    model = _model()
    t = LandmarkGraphTransform(_graph(model), model, window=3)
    spec = t.state_spec(torch.Size([2]))
    assert set(spec.keys()) == {"landmark_last", "sfs_history", "sfs_count"}
    assert spec["sfs_history"].shape == (2, 3, t.graph.capacity)
    with pytest.raises(RuntimeError, match="carries state"):
        t._call(TensorDict({"pixels": torch.zeros(1, 9, 9, 3, dtype=torch.uint8)}, [1]))
    with pytest.raises(ValueError, match="window"):
        LandmarkGraphTransform(t.graph, model, window=0)
    with pytest.raises(ValueError, match="delta_local"):
        LandmarkGraphTransform(t.graph, model, delta_local=2.0)
