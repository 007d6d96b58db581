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


def _reference_localisation(S: torch.Tensor, valid: torch.Tensor, state: dict, fresh: torch.Tensor, *,
                            window: int, delta_local: float | None, rule: str) -> dict:
    """The localisation as written before the selection-network median: a sort per window,
    the history shifted by one step. ``S``: ``(B, C)`` SFS (-inf in unused slots)."""
    from torchrl_sfl.landmarks.sfs import window_median_reference

    B, C = S.shape
    last = state.get("landmark_last")
    last = torch.full((B,), -1, dtype=torch.long) if last is None else last.reshape(B).clone()
    last[fresh] = -1
    out = {"landmark_from": last.clone()}
    if window > 1:
        hist, count = state.get("sfs_history"), state.get("sfs_count")
        if hist is None:
            hist, count = torch.zeros(B, window, C), torch.zeros(B, dtype=torch.long)
        hist = torch.cat([hist[:, 1:], S.clamp_min(-1.0).unsqueeze(1)], dim=1)
        count = torch.where(fresh, torch.ones_like(count.reshape(B)), (count.reshape(B) + 1).clamp_max(window))
        agg = window_median_reference(hist, count, rule=rule).masked_fill(~valid, float("-inf"))
        out["sfs_history"], out["sfs_count"] = hist, count
    else:
        agg = S
    best, idx = agg.max(dim=1)
    localized = torch.full((B,), bool(valid.any())) if delta_local is None else best > delta_local
    idx = torch.where(torch.isfinite(best), idx, torch.full_like(idx, -1))
    best = torch.where(torch.isfinite(best), best, torch.full_like(best, -1.0))
    localized &= idx >= 0
    out["sfs"] = torch.where(torch.isfinite(agg), agg, torch.full_like(agg, -1.0))
    out.update(landmark=idx, landmark_sfs=best, localized=localized, landmark_last=torch.where(localized, idx, last))
    return out


@pytest.mark.parametrize("window, delta_local, rule", [(8, 0.5, "lower"), (8, 0.5, "authors"), (3, None, "lower"),
                                                       (4, 0.0, "authors"), (1, 0.5, "lower")])
def test_localisation_equals_the_sort_based_reference(window, delta_local, rule):
    # random SFs on a coarse grid (ties between landmarks, duplicated landmarks), unused slots
    # between used ones, NaN state SFs for some envs at some steps, episode starts of single
    # envs mid-batch (windows still filling): every output of every step is the reference's
    g = torch.Generator().manual_seed(7)
    B, C, d, A = 5, 12, 4, 3
    graph = LandmarkGraph(capacity=C, obs_shape=(1,), sf_dim=d)
    lm = torch.nn.functional.normalize(torch.randint(-2, 3, (9, d), generator=g).float() + 0.01, dim=1)
    lm[3] = lm[1]  # a duplicated landmark: equal SFS, the first slot wins
    graph.add(torch.zeros(9, 1, dtype=torch.uint8), lm)
    graph.valid[[2, 6]] = False  # holes
    t = LandmarkGraphTransform(graph, None, in_key="obs", window=window, delta_local=delta_local, median_rule=rule)
    state, ref_state = {}, {}
    for step in range(40):
        sf = torch.randint(-2, 3, (B, A, d), generator=g).float()
        sf[torch.rand(B, generator=g) < 0.1] = float("nan")
        init = torch.rand(B, generator=g) < 0.15 if step else torch.ones(B, dtype=torch.bool)
        td = t(TensorDict({"sf": sf, "is_init": init.unsqueeze(1), **state}, [B]))
        state = {k: td[k] for k in t.state_spec().keys()}
        S, _ = graph.localize(td["state_sf"])  # what the transform read before
        ref = _reference_localisation(S, graph.valid, ref_state, init, window=window, delta_local=delta_local,
                                      rule=rule)
        ref_state = {k: ref[k] for k in t.state_spec().keys()}
        for k, want in ref.items():
            got = td[k]
            assert got.dtype == want.dtype and ((got == want) | (got.isnan() & want.isnan())).all(), (step, k)
