"""SFL's collector policy: frontier-based exploration over the landmark graph.

Algorithms 1 and 3 of Hoang et al. (2021) as a vectorised, per-environment mode machine
whose state lives in the tensordict; :meth:`FrontierExplorationPolicy.forward` lists its phases.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_sfl.landmarks.planning import sample_frontier
from torchrl_sfl.landmarks.sfs import masked_sfs, normalize
from torchrl_sfl.policies import sfs_traversal
from torchrl_sfl.policies.frontier_state import (
    _STATE_KEYS,
    EXPLORE,
    GOAL,
    LANDMARK,
    _EnvState,
    _HopUpdate,
    _Location,
    _PlanningTables,
)
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

__all__ = ["FrontierExplorationPolicy", "LANDMARK", "EXPLORE", "GOAL"]


class FrontierExplorationPolicy(TensorDictModuleBase):
    """Plan to a frontier landmark, follow the path, then explore at random.

    Every environment runs its own mode machine, in one batched pass:

    * **landmark mode**: at an episode start (``"is_init"``) or after exploring, sample a frontier
      landmark with probability proportional to ``1 / visits`` among the landmarks reachable from
      the current one, with a step budget of ``min(n_land * path_length, n_front)``. Each step heads
      for the next landmark of the shortest path (the waypoint, one gather in the graph's next-hop
      table) with the SF navigation policy ``argmax_a <psi(s,a)/|psi(s,a)|, psi_hat(waypoint)>``,
      epsilon-greedy. The waypoint advances along the path (Algorithm 3) only when the agent
      localises at it or at a landmark closer to the target, not whenever the localisation flickers.
      If the next landmark is not reached within ``n_land`` steps the edge is reported as failed
      (``"failed_edge"``, ``(B, 2)``, -1 where none, for the learner) and, in training, the agent
      starts exploring where it is.
    * **explore mode**: ``n_explore`` uniform random actions; these steps are flagged
      ``"exploring"`` and are the only ones that train the successor features.
    * **goal mode** (evaluation, ``mode="eval"``): the goal observation (``goal_key``) is linked to
      a landmark (``goal_link``), the agent plans there through the graph and then heads for the
      goal's own SF. ``goal_link="nearest"`` (default) takes the landmark with the highest SFS to
      the goal, like the authors' code, which joins the goal to that landmark; ``"reachable"``
      (ours, the MiniGrid presets) takes the most similar landmark *among those reachable from the
      agent's landmark* whenever it plans, so that a goal whose nearest landmark is new and not yet
      connected (no transitions recorded) still gets a path to its neighbourhood instead of none.
      Evaluation does not explore, except that a navigation policy stuck for ``n_land`` steps on one
      hop (``2 n_land`` in goal mode, counted while the localised landmark does not change) takes
      ``n_land`` random steps and re-plans: the greedy SF policy can otherwise pick a no-op (turning
      in place, toggling with no door) forever.

    The state (``sfl_*`` keys) must be carried between steps by the env: append
    :meth:`make_primer` (and ``InitTracker``) to it.

    Args:
        localizer: a :class:`LandmarkGraphTransform` holding the graph and the SF model.
        num_actions: size of the discrete action space.
        mode: ``"train"`` or ``"eval"``.
        n_land: steps allowed per landmark on a path.
        n_front: step limit for reaching the frontier.
        n_explore: random steps at the frontier.
        epsilon: epsilon of the navigation policy.
        goal_key: key of the goal observation, read in evaluation at each episode start
            (default ``"goal_pixels"``, what :class:`~torchrl_sfl.envs.MiniGridGoalEnv`
            writes); it must be an observation the SF model takes.
        unstick: in evaluation, take ``n_land`` random steps when navigation stalls (see
            goal mode above); ``False`` keeps following the plan (a failed hop is retried).
        goal_link: ``"reachable"`` or ``"nearest"`` (see goal mode above).
        goal_steps: with ``unstick``, goal mode also unsticks after this many steps in a
            row, whatever the localisation does (a greedy policy next to the goal can turn
            back and forth while its localisation flickers, which counts as progress);
            ``None`` keeps only the no-progress rule.
        replan: in evaluation, a hop that failed is removed from this episode's copy of
            the graph and the agent re-plans around it (Algorithm 3's "mark the edge failed
            and re-plan", applied within the episode; the learner's graph is not touched).
            Off by default (the MiniGrid presets turn it on). Keeps ``(B, C, C)`` tables,
            so only while the graph has at most ``replan_max_landmarks`` slots.
        replan_max_landmarks: see ``replan``.
        avoid_loops: ours, off (0) by default. A window of that many navigation steps (landmark and
            goal mode) in which each env remembers which action it took from which observation, for
            which waypoint. A greedy policy in a deterministic env that is back at an observation
            and would take the same action again is in a loop (in MiniGrid, most often "forward"
            into a wall, which leaves the observation as it was); the remembered actions are masked,
            so it tries the next best one. When every action is masked none is. Observations are
            compared through a fixed random hash of their values (exact for the integer grids of
            MiniGrid; continuous observations rarely repeat, so it seldom fires there).
        traversal: how a path is followed. ``"localized"`` (ours, the default): the rules above.
            ``"sfs"`` (the authors' code): a plan starts at the landmark most similar to the
            current state (localised or not), whose SFS the agent first raises above
            ``reach_sfs``; a waypoint is reached when its (window-median) SFS exceeds
            ``reach_sfs``, and the path is then followed as planned; a hop not reached within
            ``n_land`` steps is reported as failed and the agent re-plans from its most similar
            landmark to the same target, with no random steps (``unstick`` is ignored); in
            evaluation goal mode re-plans the same way after ``n_land`` steps.
        reach_sfs: the SFS a waypoint must exceed under ``traversal="sfs"`` (the authors: 0.9).
        generator: optional torch generator (actions and frontier sampling).

    Example:
        >>> import torch
        >>> from torchrl_sfl.landmarks import LandmarkGraph
        >>> from torchrl_sfl.modules import MiniGridEncoder, SuccessorFeatureModel, SuccessorFeatureNetwork
        >>> from torchrl_sfl.transforms.landmark import LandmarkGraphTransform
        >>> from tensordict import TensorDict
        >>> model = SuccessorFeatureModel(MiniGridEncoder(grid_size=9),
        ...                               SuccessorFeatureNetwork(feature_dim=64, num_actions=4))
        >>> graph = LandmarkGraph(capacity=10, obs_shape=(9, 9, 3), sf_dim=64)
        >>> policy = FrontierExplorationPolicy(LandmarkGraphTransform(graph, model), num_actions=4)
        >>> td = TensorDict({"pixels": torch.zeros(2, 9, 9, 3, dtype=torch.uint8),
        ...                  "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
        >>> policy(td)["exploring"]  # an empty graph: explore
        tensor([True, True])
    """

    def __init__(
        self,
        localizer: LandmarkGraphTransform,
        *,
        num_actions: int,
        mode: str = "train",
        n_land: int = 8,
        n_front: int = 40,
        n_explore: int = 40,
        epsilon: float = 0.1,
        goal_key: str = "goal_pixels",
        unstick: bool = True,
        goal_link: str = "nearest",
        goal_steps: int | None = None,
        replan: bool = False,
        replan_max_landmarks: int = 1024,
        avoid_loops: int = 0,
        traversal: str = "localized",
        reach_sfs: float = 0.9,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if mode not in ("train", "eval"):
            raise ValueError(f"mode={mode!r}: use 'train' or 'eval'")
        if traversal not in ("localized", "sfs"):
            raise ValueError(f"traversal={traversal!r}: use 'localized' or 'sfs'")
        if not -1.0 <= reach_sfs <= 1.0:
            raise ValueError(f"reach_sfs={reach_sfs} must be a cosine similarity in [-1, 1]")
        if goal_link not in ("reachable", "nearest"):
            raise ValueError(f"goal_link={goal_link!r}: use 'reachable' or 'nearest'")
        for name, value in (("n_land", n_land), ("n_front", n_front), ("n_explore", n_explore),
                            ("num_actions", num_actions)):
            if value < 1:
                raise ValueError(f"{name}={value} must be >= 1")
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon={epsilon} must be in [0, 1]")
        if goal_steps is not None and goal_steps < 1:
            raise ValueError(f"goal_steps={goal_steps} must be >= 1 or None")
        if avoid_loops < 0:
            raise ValueError(f"avoid_loops={avoid_loops}: a window of >= 0 steps (0: off)")
        self.localizer = localizer
        self.graph = localizer.graph
        self.num_actions = num_actions
        self.mode = mode
        self.n_land = n_land
        self.n_front = n_front
        self.n_explore = n_explore
        self.epsilon = epsilon
        self.goal_key = goal_key
        self.unstick = unstick
        self.goal_link = goal_link
        self.goal_steps = goal_steps
        self.replan = replan
        self.replan_max_landmarks = replan_max_landmarks
        self.avoid_loops = int(avoid_loops)
        self.traversal = traversal
        self.reach_sfs = float(reach_sfs)
        self.generator = generator
        self._hash_weights: torch.Tensor | None = None
        self._episode: dict | None = None  # eval: per-env banned hops and their tables
        in_keys = [localizer.in_key, "is_init", *_STATE_KEYS, *localizer.state_spec().keys()]
        if mode == "eval":
            in_keys += [goal_key, "sfl_goal_sf", "sfl_goal_landmark", "sfl_goal_steps"]
        loop_keys = ["sfl_loop_keys", "sfl_loop_actions"] if self.avoid_loops else []
        self.in_keys = in_keys + loop_keys
        self.out_keys = ["action", "exploring", "failed_edge", *_STATE_KEYS, "landmark", "localized", *loop_keys]

    def state_spec(self, batch_shape: torch.Size = torch.Size([])) -> Composite:
        """The spec of the per-env state this policy carries between steps (``sfl_*`` keys).

        Args:
            batch_shape: leading shape of every entry (e.g. the number of envs).
        """
        capacity = self.graph.capacity
        big = 2**31 - 1
        spec = self.localizer.state_spec(batch_shape)
        spec["sfl_mode"] = Bounded(0, 2, shape=batch_shape, dtype=torch.long)
        for key in ("sfl_target", "sfl_waypoint", "sfl_hop_from"):
            spec[key] = Bounded(-1, capacity - 1, shape=batch_shape, dtype=torch.long)
        for key in ("sfl_hop_steps", "sfl_budget", "sfl_explore_left"):
            spec[key] = Bounded(0, big, shape=batch_shape, dtype=torch.long)
        if self.mode == "eval":
            spec["sfl_goal_sf"] = Unbounded(shape=(*batch_shape, self.graph.sf_dim))
            spec["sfl_goal_landmark"] = Bounded(-1, capacity - 1, shape=batch_shape, dtype=torch.long)
            spec["sfl_goal_steps"] = Bounded(0, big, shape=batch_shape, dtype=torch.long)
        if self.avoid_loops:
            window = self.avoid_loops
            spec["sfl_loop_keys"] = Unbounded(shape=(*batch_shape, window), dtype=torch.int64)
            spec["sfl_loop_actions"] = Bounded(0, self.num_actions, shape=(*batch_shape, window), dtype=torch.long)
        return spec

    def make_primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` that carries this policy's per-env state in the env."""
        return TensorDictPrimer(self.state_spec(), default_value=0, expand_specs=True)

    def _episode_tables(self, init: torch.Tensor, batch: int) -> dict:
        """Per-env planning tables for the current evaluation episodes (reset at ``init``)."""
        graph = self.graph
        episode = self._episode
        version = int(graph.tables_version)
        if episode is None or episode["B"] != batch or episode["version"] != version:
            capacity = graph.capacity
            episode = self._episode = {
                "B": batch, "version": version,
                "banned": torch.zeros(batch, capacity, capacity),  # this episode's failures per edge
                "next_hop": graph.next_hop.expand(batch, capacity, capacity).clone(),
                "hops": graph.hops.expand(batch, capacity, capacity).clone(),
            }
        elif init.any():
            episode["banned"][init] = 0.0
            episode["next_hop"][init] = graph.next_hop
            episode["hops"][init] = graph.hops
        return episode

    def _ban(self, episode: dict, edges: torch.Tensor, envs: torch.Tensor) -> None:
        """Remove failed ``edges`` (``(N, 2)``) from the episode tables of ``envs`` (``(N,)``)."""
        for (source, dest), env in zip(edges.tolist(), envs.tolist()):
            if source < 0 or dest < 0:
                continue
            episode["banned"][env, source, dest] += 1.0
            next_hop, hops = self.graph.planning_tables(episode["banned"][env])
            episode["next_hop"][env] = next_hop
            episode["hops"][env] = hops

    def _planning_tables(self, init: torch.Tensor, batch: int) -> _PlanningTables:
        """The tables of this step: per-episode copies with ``replan`` in evaluation."""
        replans = self.mode == "eval" and self.replan and self.graph.capacity <= self.replan_max_landmarks
        return _PlanningTables(self.graph, self._episode_tables(init, batch) if replans else None, batch)

    def _localise(self, td: TensorDictBase) -> _Location:
        """Run the localisation transform on ``td`` (it writes its keys there)."""
        self.localizer(td)
        batch = td.shape[0]
        return _Location(
            landmark=td.get("landmark_last"),
            localized=td.get("localized"),
            previous=td.get("landmark_from").reshape(batch),
            nearest=td.get("landmark").reshape(batch),
            sfs=td.get("sfs").reshape(batch, -1),
        )

    @staticmethod
    def _get(td: TensorDictBase, key: str, batch: int, fill: int) -> torch.Tensor:
        """A ``(B,)`` copy of ``td[key]``, or ``fill`` where the key is missing."""
        value = td.get(key, None)
        if value is None:
            return torch.full((batch,), fill, dtype=torch.long)
        return value.reshape(batch).clone()

    def _read_state(self, td: TensorDictBase, init: torch.Tensor) -> _EnvState:
        """The mode machine's state from ``td``; in evaluation, the goal's SF at ``init``."""
        batch = td.shape[0]
        state = _EnvState(
            mode=self._get(td, "sfl_mode", batch, LANDMARK),
            target=self._get(td, "sfl_target", batch, -1),
            waypoint=self._get(td, "sfl_waypoint", batch, -1),
            hop_from=self._get(td, "sfl_hop_from", batch, -1),
            hop_steps=self._get(td, "sfl_hop_steps", batch, 0),
            budget=self._get(td, "sfl_budget", batch, 0),
            explore_left=self._get(td, "sfl_explore_left", batch, 0),
        )
        if self.mode == "eval":
            goal_sf = td.get("sfl_goal_sf", None)
            state.goal_landmark = self._get(td, "sfl_goal_landmark", batch, -1)
            goal_sf = torch.zeros(batch, self.graph.sf_dim) if goal_sf is None else goal_sf.reshape(batch, -1).clone()
            if init.any():
                goal_sf[init] = self.localizer.sf_model.state_sf(td.get(self.goal_key)[init])
            state.goal_sf = goal_sf
            state.goal_steps = self._get(td, "sfl_goal_steps", batch, 0)
        return state

    def _plan(self, state: _EnvState, landmark: torch.Tensor, init: torch.Tensor,
              tables: _PlanningTables) -> torch.Tensor:
        """Choose a new target where an episode starts or an exploration phase ended.

        Training samples a frontier landmark reachable from ``landmark`` (the generator's
        only draw besides the actions); evaluation links the goal to a landmark
        (``goal_link``) and targets it. A new plan starts in landmark mode with no waypoint,
        no hop steps and a budget of ``min(n_land * hops, n_front)``.

        Returns:
            ``(B,)`` bool, the envs that planned.
        """
        graph = self.graph
        planning = init | ((state.mode == EXPLORE) & (state.explore_left <= 0))
        has_graph = bool(graph.valid.any())
        evaluating = self.mode == "eval"
        if evaluating and has_graph and planning.any():
            similarity = masked_sfs(state.goal_sf, graph.sf, graph.valid)  # (B, C) SFS of each env's goal
            if self.goal_link == "reachable":
                reach = tables.reachable(landmark)
                similarity = torch.where(reach.any(1, keepdim=True),
                                         similarity.masked_fill(~reach, float("-inf")), similarity)
            state.goal_landmark = torch.where(planning, similarity.argmax(dim=1), state.goal_landmark)
        if not planning.any():
            return planning
        if not has_graph:
            target = torch.full((landmark.shape[0],), -1, dtype=torch.long)
        elif evaluating:
            target = state.goal_landmark
        else:
            target = sample_frontier(graph.visits, tables.reachable(landmark), generator=self.generator)
        hops = torch.where((landmark >= 0) & (target >= 0), tables.hops(landmark.clamp_min(0), target.clamp_min(0)),
                           torch.full_like(landmark, -1))
        budget = (self.n_land * hops.clamp_min(1)).clamp_max(self.n_front)
        state.target = torch.where(planning, target, state.target)
        state.budget = torch.where(planning, budget, state.budget)
        state.mode = torch.where(planning, torch.full_like(state.mode, LANDMARK), state.mode)
        state.hop_steps = torch.where(planning, torch.zeros_like(state.hop_steps), state.hop_steps)
        state.waypoint = torch.where(planning, torch.full_like(state.waypoint, -1), state.waypoint)
        return planning

    def _advance_waypoint(self, state: _EnvState, where: _Location, tables: _PlanningTables) -> _HopUpdate:
        """Keep or advance the waypoint (the next landmark of the path) in landmark mode.

        The waypoint is kept until the agent localises at it, or at a landmark fewer hops
        from the target (it skipped ahead); only then does a new hop begin at the agent's
        landmark (``state.hop_from``). Re-deriving it from the current localisation at every
        step would make it flip whenever the localisation flickers between two landmarks,
        and the agent would turn back and forth forever. A waypoint that is no longer the
        next hop of its hop's start (the learner rebuilt the graph, or this episode removed
        the hop) is re-derived like a fresh plan.

        Returns:
            arrival, new hops, no path and the waypoint to head for, per env (:class:`_HopUpdate`).
        """
        landmark, localized = where.landmark, where.localized
        target, waypoint, hop_from = state.target, state.waypoint, state.hop_from
        navigating = state.mode == LANDMARK
        has_target = target >= 0
        target_slot = target.clamp_min(0)
        none = torch.full_like(landmark, -1)
        on_graph = (landmark >= 0) & has_target
        next_from_here = torch.where(on_graph, tables.next_hop(landmark.clamp_min(0), target_slot), none)
        hops_from_here = torch.where(on_graph, tables.hops(landmark.clamp_min(0), target_slot), none)
        hops_from_waypoint = torch.where((waypoint >= 0) & has_target,
                                         tables.hops(waypoint.clamp_min(0), target_slot), none)
        arrived = navigating & has_target & (landmark == target) & localized
        held = navigating & (waypoint >= 0) & (hop_from >= 0) & has_target
        next_from_start = torch.where(held, tables.next_hop(hop_from.clamp_min(0), target_slot), none)
        stale = held & (next_from_start != waypoint)
        fresh = navigating & ((waypoint < 0) | stale)
        closer = (hops_from_here >= 0) & (hops_from_here < hops_from_waypoint)
        reached = navigating & localized & (waypoint >= 0) & ((landmark == waypoint) | closer)
        advanced = fresh | reached
        state.hop_from = torch.where(advanced, landmark, hop_from)
        next_waypoint = torch.where(advanced, next_from_here, waypoint)
        stuck = navigating & ~arrived & (next_waypoint < 0)
        return _HopUpdate(arrived=arrived, advanced=advanced, stuck=stuck, next_waypoint=next_waypoint)

    def _count_hop_steps(self, state: _EnvState, where: _Location,
                         hop: _HopUpdate) -> tuple[torch.Tensor, torch.Tensor]:
        """Count navigation steps without progress; a hop fails after ``n_land`` of them.

        Progress is a new hop (landmark mode) or a change of the localised landmark (goal
        mode); other navigation steps add one to ``state.hop_steps``, and the other modes
        reset it. Landmark mode also spends one step of the budget.

        Returns:
            ``failed`` (``(B,)`` bool) and ``failed_edge`` (``(B, 2)``: the failed hop's
            start and waypoint, -1 where none failed).
        """
        navigating = state.mode == LANDMARK
        in_goal_mode = state.mode == GOAL
        progress = torch.where(in_goal_mode, where.landmark != where.previous, hop.advanced)
        state.hop_steps = torch.where((navigating | in_goal_mode) & ~progress, state.hop_steps + 1,
                                      torch.zeros_like(state.hop_steps))
        failed = navigating & ~hop.arrived & ~hop.stuck & (state.hop_steps >= self.n_land)
        failed_edge = torch.full((failed.shape[0], 2), -1, dtype=torch.long)
        failed_edge[failed, 0] = state.hop_from[failed]
        failed_edge[failed, 1] = hop.next_waypoint[failed]
        state.budget = torch.where(navigating, state.budget - 1, state.budget)
        return failed, failed_edge

    def _transition_modes(self, state: _EnvState, hop: _HopUpdate, failed: torch.Tensor) -> None:
        """Switch modes after the hop bookkeeping, and set the waypoint to head for.

        Training: landmark mode ends (arrived, stuck, failed, or out of budget) in
        ``n_explore`` steps of exploration. Evaluation: arriving or having no path leads to
        goal mode; with ``unstick``, a failed hop, ``2 n_land`` goal-mode steps without
        progress, or ``goal_steps`` goal-mode steps lead to ``n_land`` random steps.
        """
        navigating = state.mode == LANDMARK
        in_goal_mode = state.mode == GOAL
        mode, explore_left = state.mode, state.explore_left
        if self.mode == "eval":
            mode = torch.where(navigating & (hop.arrived | hop.stuck), torch.full_like(mode, GOAL), mode)
            state.goal_steps = torch.where(in_goal_mode, state.goal_steps + 1, torch.zeros_like(state.goal_steps))
            if self.unstick:
                unstuck = failed | (in_goal_mode & (state.hop_steps > 2 * self.n_land))
                if self.goal_steps is not None:
                    unstuck = unstuck | (in_goal_mode & (state.goal_steps >= self.goal_steps))
                mode = torch.where(unstuck, torch.full_like(mode, EXPLORE), mode)
                explore_left = torch.where(unstuck, torch.full_like(explore_left, self.n_land), explore_left)
            state.hop_steps = torch.where(failed, torch.zeros_like(state.hop_steps), state.hop_steps)
        else:
            done = navigating & (hop.arrived | hop.stuck | failed | (state.budget < 0))
            mode = torch.where(done, torch.full_like(mode, EXPLORE), mode)
            explore_left = torch.where(done, torch.full_like(explore_left, self.n_explore), explore_left)
        state.mode, state.explore_left = mode, explore_left
        state.hop_steps = torch.where(mode == EXPLORE, torch.zeros_like(state.hop_steps), state.hop_steps)
        state.waypoint = torch.where(mode == LANDMARK, hop.next_waypoint, torch.full_like(hop.next_waypoint, -1))

    def _act(self, td: TensorDictBase, state: _EnvState,
             init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Choose the actions: epsilon-greedy SF navigation, or random in explore mode.

        The greedy action maximises ``<psi(s,a)/|psi(s,a)|, psi_hat(waypoint)>`` (the goal's
        SF in goal mode), with the actions of a remembered loop masked (``avoid_loops``).
        Every step draws ``B`` random actions and ``B`` epsilon coins, in that order.

        Returns:
            ``action``, ``exploring`` (``(B,)`` each) and the loop memory to write (empty
            without ``avoid_loops``).
        """
        exploring = state.mode == EXPLORE
        heading = self.graph.sf[state.waypoint.clamp_min(0)]
        if self.mode == "eval":
            heading = torch.where((state.mode == GOAL).unsqueeze(1), state.goal_sf, heading)
        values = torch.einsum("bad,bd->ba", normalize(td.get(self.localizer.sf_key)), heading)
        memory: dict[str, torch.Tensor] = {}
        if self.avoid_loops:
            values, memory = self._mask_loops(td, state, init, values)
        greedy = values.argmax(dim=1)
        batch = values.shape[0]
        random_action = torch.randint(0, self.num_actions, (batch,), generator=self.generator)
        coin = torch.rand(batch, generator=self.generator) < self.epsilon
        action = torch.where(exploring | coin, random_action, greedy)
        state.explore_left = torch.where(exploring, state.explore_left - 1, state.explore_left)
        if self.avoid_loops:
            memory = self._remember_loops(state, memory, action)
        return action, exploring, memory

    def _loop_key(self, obs: torch.Tensor, waypoint: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """A fixed random int64 hash of each env's observation and what it heads for."""
        flat = obs.reshape(obs.shape[0], -1)
        if self._hash_weights is None or self._hash_weights.numel() != flat.shape[1]:
            gen = torch.Generator().manual_seed(12345)
            self._hash_weights = torch.randint(-(2**62), 2**62, (flat.shape[1],), generator=gen, dtype=torch.int64)
        if flat.is_floating_point():  # hash the bits
            flat = flat.double().contiguous().view(torch.int64)
        hashed = (flat.to(torch.int64) * self._hash_weights).sum(dim=1)  # wraps around: a hash
        return hashed * 1_000_003 + (waypoint + 2) * 3 + mode

    def _mask_loops(self, td: TensorDictBase, state: _EnvState, init: torch.Tensor,
                    values: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Mask the actions already taken from this observation for this waypoint.

        Returns:
            the masked action values and the loop memory (``"keys"``, ``"actions"``, each
            ``(B, avoid_loops)``, actions stored plus one so that 0 is empty; ``"key"``, this
            step's ``(B,)`` key).
        """
        batch, window = values.shape[0], self.avoid_loops
        keys, actions = (torch.zeros(batch, window, dtype=torch.int64) if value is None
                         else value.reshape(batch, window).clone()
                         for value in (td.get("sfl_loop_keys", None), td.get("sfl_loop_actions", None)))
        keys[init], actions[init] = 0, 0  # a new episode remembers nothing
        key = self._loop_key(td.get(self.localizer.in_key), state.waypoint, state.mode)
        seen = (keys == key.unsqueeze(1)) & (actions > 0)  # (B, K): this observation, this waypoint
        taken = torch.nn.functional.one_hot((actions - 1).clamp_min(0), self.num_actions).bool()
        banned = (taken & seen.unsqueeze(-1)).any(dim=1)
        banned &= ~banned.all(dim=1, keepdim=True)
        return values.masked_fill(banned, float("-inf")), {"keys": keys, "actions": actions, "key": key}

    @staticmethod
    def _remember_loops(state: _EnvState, memory: dict[str, torch.Tensor],
                        action: torch.Tensor) -> dict[str, torch.Tensor]:
        """Append this step's key and action to the window of each navigating env."""
        keys, actions, key = memory["keys"], memory["actions"], memory["key"]
        navigating = ((state.mode == LANDMARK) | (state.mode == GOAL)).unsqueeze(1)
        keys = torch.where(navigating, torch.cat([keys[:, 1:], key.unsqueeze(1)], 1), keys)
        actions = torch.where(navigating, torch.cat([actions[:, 1:], (action + 1).unsqueeze(1)], 1), actions)
        return {"sfl_loop_keys": keys, "sfl_loop_actions": actions}

    def _write(self, td: TensorDictBase, state: _EnvState, action: torch.Tensor, exploring: torch.Tensor,
               failed_edge: torch.Tensor, memory: dict[str, torch.Tensor]) -> None:
        """Write the step's outputs and the next state into ``td``."""
        if self.mode == "eval":
            td.set("sfl_goal_sf", state.goal_sf)
            td.set("sfl_goal_landmark", state.goal_landmark)
        for key, value in memory.items():
            td.set(key, value)
        td.set("action", action)
        td.set("exploring", exploring)
        td.set("failed_edge", failed_edge)
        if self.mode == "eval":
            goal_steps = torch.where(state.mode == GOAL, state.goal_steps, torch.zeros_like(state.goal_steps))
            td.set("sfl_goal_steps", goal_steps)
        values = (state.mode, state.target, state.waypoint, state.hop_from, state.hop_steps,
                  state.budget.clamp_min(0), state.explore_left.clamp_min(0))
        for key, value in zip(_STATE_KEYS, values):
            td.set(key, value)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One step of every env's mode machine: writes ``"action"`` and the next state.

        The phases, each a method: :meth:`_localise` (where the agent is in the graph),
        :meth:`_read_state`, :meth:`_plan` (a new target where an episode starts or an
        exploration phase ends), :meth:`_advance_waypoint` (the next landmark of the path),
        :meth:`_count_hop_steps` (steps on the hop, and its failure), :meth:`_transition_modes`
        (landmark, explore and goal mode), :meth:`_act` (SF navigation or a random action),
        then the removal of failed hops (``replan``) and :meth:`_write`.

        Args:
            tensordict: one batch dimension (envs), or none (a single env).
        """
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if td.batch_dims != 1:
            raise ValueError(
                f"FrontierExplorationPolicy expects a tensordict with one batch dimension (envs); got {td.batch_size}"
            )
        batch = td.shape[0]
        where = self._localise(td)
        is_init = td.get("is_init", None)
        init = torch.ones(batch, dtype=torch.bool) if is_init is None else is_init.reshape(batch)
        state = self._read_state(td, init)
        tables = self._planning_tables(init, batch)
        if self.traversal == "sfs":
            self._plan(state, where.nearest, init, tables)
            hop = sfs_traversal.follow_path(state, where, tables, reach_sfs=self.reach_sfs)
            failed, failed_edge = sfs_traversal.count_path_steps(state, hop, n_land=self.n_land)
            sfs_traversal.transition_modes(state, hop, failed, where.nearest, evaluating=self.mode == "eval",
                                           n_land=self.n_land, n_explore=self.n_explore)
        else:
            self._plan(state, where.landmark, init, tables)
            hop = self._advance_waypoint(state, where, tables)
            failed, failed_edge = self._count_hop_steps(state, where, hop)
            self._transition_modes(state, hop, failed)
        action, exploring, memory = self._act(td, state, init)
        if tables.episode is not None and failed.any():
            self._ban(tables.episode, failed_edge[failed], failed.nonzero().squeeze(1))
        self._write(td, state, action, exploring, failed_edge, memory)
        return td.squeeze(0) if unbatched else td
