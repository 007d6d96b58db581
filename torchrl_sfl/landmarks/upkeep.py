"""Graph upkeep: what the learner does to the landmark graph after every collected batch.

:class:`LandmarkGraphUpkeep` is the single writer of a :class:`LandmarkGraph` during
training (Algorithm 1 of Hoang et al., 2021, with the authors' code's choices):

1. count visits, failures and landmark transitions; a transition into step ``t`` counts only
   when the action that led to it (the one at step ``t - 1``) was random, i.e. the batch's
   ``exploring`` mask shifted by one step (the authors' random-step edges), and, with
   ``max_transition_gap``, only when the agent was localised at most that many steps before
   ``t`` (:func:`transition_gaps`);
2. on an empty graph, the batch's first observation becomes landmark 0 and edges are formed;
3. steps whose best SFS to the landmarks is below ``delta_add`` are offered as candidates,
   time-major (so the candidate ring buffer's newest entries are the latest steps);
4. every ``n_add`` frames the buffered candidates are re-checked and up to ``N_cand`` added
   (edges formed again if any was); every ``n_update`` frames the landmarks' SFs are
   recomputed (after refreshing the SF centre when centring is on); every ``n_form_edges``
   frames the edges are formed again.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_sfl.landmarks import LandmarkGraph, LandmarkGraphUpkeep
    >>> g = LandmarkGraph(capacity=4, obs_shape=(2,), sf_dim=2, obs_dtype=torch.float32)
    >>> upkeep = LandmarkGraphUpkeep(g, n_add=10, n_update=10, n_form_edges=10)
    >>> batch = TensorDict({"pixels": torch.rand(1, 3, 2), "landmark": torch.full((1, 3), -1),
    ...     "localized": torch.zeros(1, 3, dtype=torch.bool), "landmark_from": torch.full((1, 3), -1),
    ...     "failed_edge": torch.full((1, 3, 2), -1), "exploring": torch.ones(1, 3, dtype=torch.bool),
    ...     "landmark_sfs": torch.ones(1, 3)}, [1, 3])
    >>> upkeep.step(batch, frames=3, state_sf_fn=lambda obs: torch.ones(obs.shape[0], 2))["first"]
    True
"""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase

from torchrl_sfl.landmarks.graph import LandmarkGraph

__all__ = ["LandmarkGraphUpkeep", "SF_CENTER_SAMPLES", "transition_gaps"]

#: replay states averaged for the mean state SF that centring subtracts (at every SF refresh)
SF_CENTER_SAMPLES = 2048


def transition_gaps(localized: torch.Tensor, carried: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unlocalised steps between each step and the last localised step before it.

    Args:
        localized: ``(B, T)`` bool, whether each step was localised.
        carried: ``(B,)`` the gap of step 0: unlocalised steps at the end of the previous batch
            (0 when its last step was localised).

    Returns:
        ``gap`` ``(B, T)`` (0: the step before was localised) and the ``carried`` of the next
        batch.

    Example:
        >>> import torch
        >>> loc = torch.tensor([[True, False, False, True, True]])
        >>> gap, nxt = transition_gaps(loc, torch.tensor([5]))
        >>> gap.tolist(), nxt.tolist()
        ([[5, 0, 1, 2, 0]], [0])
    """
    B, T = localized.shape
    t = torch.arange(T, device=localized.device).expand(B, T)
    last = torch.where(localized, t, torch.full_like(t, -1)).cummax(dim=1).values  # last localised <= t
    before = torch.cat([torch.full((B, 1), -1, dtype=last.dtype, device=last.device), last[:, :-1]], dim=1)
    gap = torch.where(before >= 0, t - 1 - before, carried.reshape(B, 1) + t)
    nxt = torch.where(last[:, -1] >= 0, T - 1 - last[:, -1], carried.reshape(B) + T)
    return gap, nxt


class LandmarkGraphUpkeep:
    """The learner's per-batch graph maintenance (see the module docstring).

    Args:
        graph: the graph to maintain.

    Keyword Args:
        n_add, n_update, n_form_edges: frames between candidate additions, landmark-SF
            refreshes and edge formations (N_add, N_update, N_form_edges of table 6).
        delta_add: candidate threshold on a step's best SFS (default: ``graph.delta_add``).
        obs_key: the observation key of the batch (landmarks store these observations).
        center_model: a :class:`~torchrl_sfl.modules.successor.SuccessorFeatureModel` whose
            SF centre (``set_offset``) is refreshed from ``SF_CENTER_SAMPLES`` replay states
            before every landmark-SF refresh; ``None``: no centring.
        center_min_samples: centre only once the replay holds this many entries.
        generator: draws the replay states of the centre (default: seeded with 0).
        rebuild_once: form the edges at most once per call: an edge formation due in the same
            call as an addition (which already rebuilt) is skipped. ``False`` keeps both, which
            with ``n_add == n_form_edges`` rebuilds twice and decays the failures twice.
        max_transition_gap: count a transition ``landmark_from -> landmark`` only when the agent
            was localised at most this many steps before (0: at the step before); ``None``
            counts it after any gap (the authors' code). Batches must keep one env per row
            from one call to the next (the collectors do); the gap carries over between them.

    Counters (the frames of the last addition, refresh and edge formation) are in
    :meth:`state_dict`, so a resumed run keeps the schedule.
    """

    def __init__(
        self,
        graph: LandmarkGraph,
        *,
        n_add: int,
        n_update: int,
        n_form_edges: int,
        delta_add: float | None = None,
        obs_key: str = "pixels",
        center_model=None,
        center_min_samples: int = 1,
        generator: torch.Generator | None = None,
        rebuild_once: bool = False,
        max_transition_gap: int | None = None,
    ) -> None:
        for name, value in (("n_add", n_add), ("n_update", n_update), ("n_form_edges", n_form_edges)):
            if value < 1:
                raise ValueError(f"{name}={value} must be >= 1 (frames between two of its steps)")
        self.graph = graph
        self.n_add, self.n_update, self.n_form_edges = n_add, n_update, n_form_edges
        self.delta_add = graph.delta_add if delta_add is None else delta_add
        self.obs_key = obs_key
        self.center_model = center_model
        self.center_min_samples = center_min_samples
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.rebuild_once = rebuild_once
        if max_transition_gap is not None and (isinstance(max_transition_gap, bool)
                                               or not isinstance(max_transition_gap, int) or max_transition_gap < 0):
            raise ValueError(f"max_transition_gap={max_transition_gap!r}: a number of steps >= 0, or None (no limit)")
        self.max_transition_gap = max_transition_gap
        self._gap: torch.Tensor | None = None  # (B,) unlocalised steps at the end of the last batch
        self.last = {"add": 0, "update": 0, "edges": 0}

    @classmethod
    def from_config(cls, config, graph: LandmarkGraph, *, sf_model=None, obs_key: str = "pixels",
                    generator: torch.Generator | None = None) -> "LandmarkGraphUpkeep":
        """The upkeep :class:`~torchrl_sfl.agents.SFLTrainer` runs for an ``SFLConfig``
        (``sf_model`` is needed only with ``config.sf_center``)."""
        if config.sf_center and sf_model is None:
            raise ValueError("SFLConfig.sf_center=True: pass sf_model= (its SF centre is refreshed)")
        return cls(
            graph, n_add=config.n_add, n_update=config.n_update, n_form_edges=config.n_form_edges,
            delta_add=config.delta_add, obs_key=obs_key,
            center_model=sf_model if config.sf_center else None, center_min_samples=config.slice_len,
            generator=generator if generator is not None else torch.Generator().manual_seed(config.seed),
            rebuild_once=config.rules == "authors", max_transition_gap=config.max_transition_gap,
        )

    @staticmethod
    def transition_mask(exploring: torch.Tensor) -> torch.Tensor:
        """``[B, T]`` mask of the steps whose incoming action was random: ``exploring``
        shifted one step later (step 0's incoming action is not in the batch)."""
        mask = torch.zeros_like(exploring)
        mask[:, 1:] = exploring[:, :-1]
        return mask

    def record(self, batch: TensorDictBase) -> None:
        """Step 1: visits, failures and random-step transitions of a ``[B, T]`` batch."""
        localized = batch.get("localized")
        mask = self.transition_mask(batch.get("exploring"))
        if self.max_transition_gap is not None:
            B, T = batch.batch_size[:2]
            loc = localized.reshape(B, T) & (batch.get("landmark").reshape(B, T) >= 0)
            if self._gap is None or self._gap.shape[0] != B:
                self._gap = torch.full((B,), 1 << 30, dtype=torch.long)
            gap, self._gap = transition_gaps(loc, self._gap)
            mask = mask & (gap <= self.max_transition_gap).reshape(mask.shape)
        self.graph.record(
            landmark=batch.get("landmark"),
            localized=localized,
            transition_from=batch.get("landmark_from"),
            transition_mask=mask,
            failed_edges=batch.get("failed_edge"),
        )

    def step(
        self,
        batch: TensorDictBase,
        frames: int,
        state_sf_fn: Callable[[torch.Tensor], torch.Tensor],
        *,
        replay=None,
    ) -> dict:
        """All of the upkeep for one collected batch ``[B, T]`` (or ``[T]``).

        Args:
            batch: the collector's batch (policy outputs ``landmark``, ``localized``,
                ``landmark_from``, ``failed_edge``, ``exploring``, ``landmark_sfs``).
            frames: env steps collected so far, this batch included (the schedule's clock).
            state_sf_fn: observations -> state SFs (e.g. ``sf_model.state_sf``).
            replay: the replay buffer the SF centre is estimated from (centring only).

        Returns:
            what was done: ``first`` (landmark 0 added), ``added`` (candidates added),
            ``refreshed`` (landmark SFs recomputed) and ``rebuilds`` (edge formations).
        """
        g = self.graph
        if batch.batch_dims == 1:
            batch = batch.unsqueeze(0)
        out = {"first": False, "added": 0, "refreshed": False, "rebuilds": 0}
        self.record(batch)
        obs = batch.get(self.obs_key).transpose(0, 1).flatten(0, 1)  # time-major
        if not bool(g.valid.any()):
            g.add(obs[:1], state_sf_fn(obs[:1]))
            g.rebuild()
            out["first"], out["rebuilds"] = True, 1
        cand = (batch.get("landmark_sfs") < self.delta_add).transpose(0, 1).flatten()
        if cand.any():
            g.offer_candidates(obs[cand])
        if frames - self.last["add"] >= self.n_add:
            self.last["add"] = frames
            out["added"] = int(g.add_candidates(state_sf_fn))
            if out["added"]:
                g.rebuild()
                out["rebuilds"] += 1
        if frames - self.last["update"] >= self.n_update:
            self.last["update"] = frames
            self._refresh_center(replay)
            g.refresh_sf(state_sf_fn)
            out["refreshed"] = True
        if frames - self.last["edges"] >= self.n_form_edges:
            # without rebuild_once, n_add == n_form_edges rebuilds twice here (the "ours" rules)
            self.last["edges"] = frames
            if not (self.rebuild_once and out["rebuilds"]):
                g.rebuild()
                out["rebuilds"] += 1
        return out

    def _refresh_center(self, replay) -> None:
        if self.center_model is None or replay is None or len(replay) < self.center_min_samples:
            return
        n = min(SF_CENTER_SAMPLES, len(replay))
        idx = torch.randint(len(replay), (n,), generator=self.generator)
        states = replay.storage[idx]
        if self.obs_key in states.keys():
            self.center_model.set_offset(states.get(self.obs_key))
        else:  # a replay that keeps features phi(s) instead of observations (SFLTrainer.replay_features)
            self.center_model.set_offset(states.get("features"), features=True)

    def state_dict(self) -> dict:
        """The schedule's counters and the centre's generator state."""
        return {"last": dict(self.last), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.last = dict(state["last"])
        self.generator.set_state(state["generator"])
