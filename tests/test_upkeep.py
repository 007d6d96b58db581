"""LandmarkGraphUpkeep on tiny hand-made batches: exactly what it asks of the graph, and when."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_sfl.landmarks import LandmarkGraph, LandmarkGraphUpkeep


def _batch(obs, *, exploring, sfs, landmark=None, landmark_from=None) -> TensorDict:
    """A [B, T] collector batch with scalar observations ``obs``."""
    obs = torch.tensor(obs, dtype=torch.float32)
    B, T = obs.shape
    lm = torch.tensor(landmark) if landmark is not None else torch.full((B, T), -1)
    src = torch.tensor(landmark_from) if landmark_from is not None else torch.full((B, T), -1)
    return TensorDict({
        "pixels": obs.unsqueeze(-1), "landmark": lm, "localized": lm >= 0, "landmark_from": src,
        "exploring": torch.tensor(exploring), "failed_edge": torch.full((B, T, 2), -1),
        "landmark_sfs": torch.tensor(sfs, dtype=torch.float32),
    }, [B, T])


class SpyGraph(LandmarkGraph):
    """A real graph that logs the upkeep's calls."""

    def __init__(self, **kw):
        super().__init__(capacity=4, obs_shape=(1,), sf_dim=2, obs_dtype=torch.float32, **kw)
        self.calls: list = []

    def record(self, **kw):
        self.calls.append(("record", kw["transition_mask"].tolist()))
        super().record(**kw)

    def add(self, obs, sf):
        self.calls.append(("add", obs.flatten().tolist()))
        return super().add(obs, sf)

    def offer_candidates(self, obs):
        self.calls.append(("offer", obs.flatten().tolist()))
        super().offer_candidates(obs)

    def add_candidates(self, sf_fn):
        n = super().add_candidates(sf_fn)
        self.calls.append(("add_candidates", n))
        return n

    def refresh_sf(self, sf_fn, batch_size=512):
        self.calls.append(("refresh_sf",))
        super().refresh_sf(sf_fn, batch_size)

    def rebuild(self):
        self.calls.append(("rebuild",))
        super().rebuild()


def _sf(obs):  # a state SF per scalar observation: distinct directions
    x = obs.reshape(-1, 1)
    return torch.cat([torch.cos(x), torch.sin(x)], dim=1)


def test_first_batch_mask_landmark_zero_and_time_major_candidates():
    g = SpyGraph(delta_add=0.5)
    upkeep = LandmarkGraphUpkeep(g, n_add=100, n_update=100, n_form_edges=100)
    # 2 envs x 3 steps; env 0 explores at t=0, env 1 at t=1; candidates: SFS below 0.5
    batch = _batch([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]], exploring=[[True, False, False], [False, True, True]],
                   sfs=[[0.9, 0.1, 0.9], [0.2, 0.9, 0.3]])
    out = upkeep.step(batch, frames=6, state_sf_fn=_sf)
    assert out == {"first": True, "added": 0, "refreshed": False, "rebuilds": 1}
    assert g.calls == [
        ("record", [[False, True, False], [False, False, True]]),  # exploring shifted one step later
        ("add", [0.0]),                                            # landmark 0: env 0's first step
        ("rebuild",),
        ("offer", [10.0, 1.0, 12.0]),                              # time-major: t=0 env 1, t=1 env 0, t=2 env 1
    ]
    assert int(g.num_landmarks) == 1 and torch.equal(g.obs[0], torch.tensor([0.0]))


def test_random_step_transitions_only():
    g = SpyGraph()
    g.add(torch.zeros(3, 1), torch.eye(3, 2))
    upkeep = LandmarkGraphUpkeep(g, n_add=10**9, n_update=10**9, n_form_edges=10**9)
    batch = _batch([[0.0] * 5], exploring=[[False, True, True, False, False]], sfs=[[1.0] * 5],
                   landmark=[[0, 1, 2, 1, 0]], landmark_from=[[-1, 0, 1, 2, 1]])
    upkeep.step(batch, frames=5, state_sf_fn=_sf)
    got = {(i, j): int(g.counts[i, j]) for i, j in g.counts.nonzero().tolist()}
    assert got == {(1, 2): 1, (2, 1): 1}  # the transitions the random actions at steps 1 and 2 made
    assert g.visits[:3].tolist() == [2.0, 2.0, 1.0]


def test_transition_gaps_carry_over_batches():
    from torchrl_sfl.landmarks.upkeep import transition_gaps

    loc = torch.tensor([[True, False, False, True], [False, False, False, False]])
    gap, nxt = transition_gaps(loc, torch.tensor([0, 3]))
    assert gap.tolist() == [[0, 0, 1, 2], [3, 4, 5, 6]] and nxt.tolist() == [0, 7]
    gap, nxt = transition_gaps(torch.tensor([[False, True], [True, True]]), nxt)
    assert gap.tolist() == [[0, 1], [7, 0]] and nxt.tolist() == [0, 0]


def test_max_transition_gap_drops_transitions_after_unlocalised_stretches():
    def counts(max_gap):
        g = SpyGraph()
        g.add(torch.zeros(3, 1), torch.eye(3, 2))
        upkeep = LandmarkGraphUpkeep(g, n_add=10**9, n_update=10**9, n_form_edges=10**9,
                                     max_transition_gap=max_gap)
        # env 0: at 0, unlocalised for 2 steps, then at 1 (gap 2), then at 2 (gap 0)
        # env 1: at 0, unlocalised for the last step of batch 1 and the first of batch 2, then at 2 (gap 2)
        upkeep.step(_batch([[0.0] * 5, [0.0] * 5], exploring=[[True] * 5] * 2, sfs=[[1.0] * 5] * 2,
                           landmark=[[0, -1, -1, 1, 2], [0, 0, 0, 0, -1]],
                           landmark_from=[[-1, 0, 0, 0, 1], [-1, 0, 0, 0, 0]]), frames=10, state_sf_fn=_sf)
        upkeep.step(_batch([[0.0] * 2] * 2, exploring=[[True] * 2] * 2, sfs=[[1.0] * 2] * 2,
                           landmark=[[2, 2], [-1, 2]], landmark_from=[[2, 2], [0, 0]]), frames=14, state_sf_fn=_sf)
        return {(i, j): int(g.counts[i, j]) for i, j in g.counts.nonzero().tolist()}

    assert counts(None) == {(0, 1): 1, (1, 2): 1, (0, 2): 1}
    assert counts(2) == {(0, 1): 1, (1, 2): 1, (0, 2): 1}
    assert counts(1) == {(1, 2): 1}
    assert counts(0) == {(1, 2): 1}
    with pytest.raises(ValueError, match="max_transition_gap"):
        LandmarkGraphUpkeep(SpyGraph(), n_add=1, n_update=1, n_form_edges=1, max_transition_gap=-1)


def test_schedule_of_additions_refreshes_and_edge_formations_and_its_state():
    g = SpyGraph(delta_add=0.5)
    upkeep = LandmarkGraphUpkeep(g, n_add=4, n_update=6, n_form_edges=4)
    kinds = []
    for frames in (2, 4, 6, 8):
        g.calls.clear()
        batch = _batch([[float(frames), frames + 0.5]], exploring=[[True, True]], sfs=[[0.1, 0.1]])
        out = upkeep.step(batch, frames=frames, state_sf_fn=_sf)
        kinds.append([c[0] for c in g.calls if c[0] != "record"])
        if frames == 4:
            assert out["added"] == 1 and out["rebuilds"] == 2
    assert kinds == [
        ["add", "rebuild", "offer"],                                    # 2: landmark 0
        ["offer", "add", "add_candidates", "rebuild", "rebuild"],       # 4: N_add and N_form_edges: two rebuilds
        ["offer", "refresh_sf"],                                        # 6: N_update
        ["offer", "add", "add_candidates", "rebuild", "rebuild"],       # 8: N_add and N_form_edges again
    ]
    assert upkeep.last == {"add": 8, "update": 6, "edges": 8}
    again = LandmarkGraphUpkeep(SpyGraph(), n_add=4, n_update=6, n_form_edges=4)
    again.load_state_dict(upkeep.state_dict())
    assert again.last == upkeep.last


def test_sf_centre_refresh_draws_replay_states_with_its_generator():
    class Model:
        def __init__(self):
            self.offsets = []

        def set_offset(self, obs):
            self.offsets.append(obs.clone())

    class Replay:
        def __init__(self, n):
            self.storage = TensorDict({"pixels": torch.arange(n, dtype=torch.float32).unsqueeze(1)}, [n])

        def __len__(self):
            return self.storage.shape[0]

    model, g = Model(), SpyGraph()
    upkeep = LandmarkGraphUpkeep(g, n_add=10**9, n_update=2, n_form_edges=10**9, center_model=model,
                                 center_min_samples=16, generator=torch.Generator().manual_seed(3))
    batch = _batch([[0.0, 1.0]], exploring=[[True, True]], sfs=[[0.9, 0.9]])
    upkeep.step(batch, frames=2, state_sf_fn=_sf, replay=Replay(8))  # too few states: no centring
    assert model.offsets == [] and ("refresh_sf",) in g.calls
    upkeep.step(batch, frames=4, state_sf_fn=_sf, replay=Replay(40))
    idx = torch.randint(40, (40,), generator=torch.Generator().manual_seed(3))
    assert torch.equal(model.offsets[0], idx.float().unsqueeze(1))  # min(SF_CENTER_SAMPLES, 40) draws


def test_from_config_and_bad_periods():
    from torchrl_sfl.agents import SFLConfig

    cfg = SFLConfig.preset("minigrid-multiroom")
    g = LandmarkGraph(capacity=2, obs_shape=(1,), sf_dim=2, obs_dtype=torch.float32)
    u = LandmarkGraphUpkeep.from_config(cfg, g)
    assert (u.n_add, u.n_update, u.n_form_edges, u.delta_add, u.center_model) == (3000, 1000, 1000, 0.99, None)
    with pytest.raises(ValueError, match="sf_center=True: pass sf_model="):
        LandmarkGraphUpkeep.from_config(SFLConfig.preset("minigrid-multiroom", sf_center=True), g)
    with pytest.raises(ValueError, match="n_add=0 must be >= 1"):
        LandmarkGraphUpkeep(g, n_add=0, n_update=1, n_form_edges=1)
