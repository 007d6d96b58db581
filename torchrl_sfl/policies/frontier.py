"""SFL's collector policy: frontier-based exploration over the landmark graph.

Algorithms 1 and 3 of Hoang et al. (2021) as a vectorised, per-environment mode machine
whose state lives in the tensordict.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_sfl.landmarks.planning import sample_frontier
from torchrl_sfl.landmarks.sfs import masked_sfs, normalize
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

__all__ = ["FrontierExplorationPolicy", "LANDMARK", "EXPLORE", "GOAL"]

LANDMARK, EXPLORE, GOAL = 0, 1, 2

_STATE_KEYS = ("sfl_mode", "sfl_target", "sfl_waypoint", "sfl_hop_from", "sfl_hop_steps", "sfl_budget", "sfl_explore_left")


class FrontierExplorationPolicy(TensorDictModuleBase):
    """Plan to a frontier landmark, follow the path, then explore at random.

    Every environment runs its own mode machine, in one batched pass:

    * **landmark mode**: at an episode start (``"is_init"``) or after exploring, sample a
      frontier landmark with probability proportional to ``1 / visits`` among the
      landmarks reachable from the current one, with a step budget of
      ``min(n_land * path_length, n_front)``. Each step heads for the next landmark of the
      shortest path (the waypoint, one gather in the graph's next-hop table) with the SF
      navigation policy ``argmax_a <psi(s,a)/|psi(s,a)|, psi_hat(waypoint)>``,
      epsilon-greedy. The waypoint advances along the path (Algorithm 3) only when the
      agent localises at it or at a landmark closer to the target, not whenever the
      localisation flickers.
      If the next landmark is not reached within ``n_land`` steps the edge is reported as
      failed (``"failed_edge"``, for the learner) and, in training, the agent starts
      exploring where it is; a hop that is made is reported as ``"traversed_edge"``
      (``(B, 2)``, -1 where none), which the graph's ``success_credit`` reads.
    * **explore mode**: ``n_explore`` uniform random actions; these steps are flagged
      ``"exploring"`` and are the only ones that train the successor features.
    * **goal mode** (evaluation, ``mode="eval"``): the goal observation ``goal_key`` is
      linked to a landmark (``goal_link``), the agent plans there through the graph and then
      heads for the goal's own SF. ``goal_link="nearest"`` (default) takes the landmark
      with the highest SFS to the goal, like the authors' code, which joins the goal to that
      landmark; ``"reachable"`` (ours, the MiniGrid presets) takes the most similar
      landmark *among those reachable from the agent's landmark* whenever it plans, so that
      a goal whose nearest landmark is new and not yet connected (no transitions recorded)
      still gets a path to its neighbourhood instead of none. Evaluation does not explore, except that a navigation
      policy stuck for ``n_land`` steps on one hop (``2 n_land`` in goal mode, counted while
      the localised landmark does not change) takes ``n_land`` random steps and re-plans:
      the greedy SF policy can otherwise pick a no-op (turning in place, toggling with no
      door) forever.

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
        goal_key: key of the goal observation (evaluation).
        unstick: in evaluation, take ``n_land`` random steps when navigation stalls (see
            goal mode above); ``False`` keeps following the plan (a failed hop is retried).
        goal_link: ``"reachable"`` or ``"nearest"`` (see goal mode above).
        replan: in evaluation, a hop that failed is removed from this episode's copy of
            the graph (or penalised: see ``replan_cost``) and the agent re-plans around it
            (Algorithm 3's "mark the edge failed and re-plan", applied within the episode;
            the learner's graph is not touched).
            Off by default (the MiniGrid presets turn it on; docs/results.md). Keeps
            ``(B, C, C)`` tables, so only while the graph has at most
            ``replan_max_landmarks`` slots.
        replan_max_landmarks: see ``replan``.
        replan_cost: with ``replan``, what a failure does to its edge for the rest of the
            episode. ``inf`` (default) removes the edge; a finite value adds that much to the
            edge's weight per failure in this episode, so the planner prefers paths with
            fewer failed hops but still takes a failed edge when every path to the target
            has one (removing it would leave no path, and the agent would head for the goal
            with no waypoint). Weights are ``-log`` transition probabilities, so a cost well
            above a path's length (e.g. 100) orders paths by their failures first.
        skip_sfs: ours, evaluation only, off by default. When the waypoint advances, skip
            path landmarks whose SFS to the agent's landmark is at least this value and aim
            at the first one below it (never past the target). A waypoint that is nearly
            indistinguishable from where the agent is in SF space gives the greedy policy no
            signal: in MultiRoom the path often hops to the *same cell with a door open*,
            which only a detour to the door makes. Such a hop gets ``n_land`` steps per edge
            it spans before it fails, and its failure is reported for the path's first
            edge. ``None`` follows the path one landmark at a time (Algorithm 3).
        plan_from_connected: ours, evaluation only, off by default. When the agent localises
            at a landmark with no outgoing edge (typically one added in the last landmark
            addition before the evaluation, which has recorded no transitions yet), plan and
            follow paths from the most SFS-similar landmark that has one instead. Otherwise
            the only landmark "reachable" from such a landmark is itself, and the agent heads
            straight for the goal's SF however far it is.
        avoid_loops: ours, off (0) by default. A window of that many
            navigation steps (landmark and goal mode) in which each env remembers which
            action it took from which observation, for which waypoint. A greedy policy in a
            deterministic env that is back at an observation and would take the same action
            again is in a loop (in MiniGrid, most often "forward" into a wall, which leaves
            the observation as it was); the remembered actions are masked, so it tries the
            next best one. When every action is masked none is. Observations are compared
            through a fixed random hash of their values (exact for the integer grids of
            MiniGrid; continuous observations rarely repeat, so it seldom fires there).
        goal_steps: with ``unstick``, goal mode also unsticks after this many steps in a
            row, whatever the localisation does (a greedy policy next to the goal can turn
            back and forth while its localisation flickers, which counts as progress);
            ``None`` keeps only the no-progress rule.
        generator: optional torch generator (actions and frontier sampling).

    Example:
        >>> import torch
        >>> from torchrl_sfl.landmarks import LandmarkGraph
        >>> from torchrl_sfl.modules import MiniGridEncoder, SuccessorFeatureModel, SuccessorFeatureNetwork
        >>> from torchrl_sfl.transforms.landmark import LandmarkGraphTransform
        >>> from tensordict import TensorDict
        >>> model = SuccessorFeatureModel(MiniGridEncoder(grid_size=9), SuccessorFeatureNetwork(feature_dim=64, num_actions=4))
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
        replan_cost: float = float("inf"),
        skip_sfs: float | None = None,
        plan_from_connected: bool = False,
        avoid_loops: int = 0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if mode not in ("train", "eval"):
            raise ValueError(f"mode={mode!r}: use 'train' or 'eval'")
        if goal_link not in ("reachable", "nearest"):
            raise ValueError(f"goal_link={goal_link!r}: use 'reachable' or 'nearest'")
        for name, v in (("n_land", n_land), ("n_front", n_front), ("n_explore", n_explore), ("num_actions", num_actions)):
            if v < 1:
                raise ValueError(f"{name}={v} must be >= 1")
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon={epsilon} must be in [0, 1]")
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
        if goal_steps is not None and goal_steps < 1:
            raise ValueError(f"goal_steps={goal_steps} must be >= 1 or None")
        self.goal_steps = goal_steps
        self.replan = replan
        if isinstance(replan_cost, bool) or not isinstance(replan_cost, (int, float)) or not replan_cost > 0:
            raise ValueError(f"replan_cost={replan_cost!r}: a positive weight per failure, or inf (remove the edge)")
        if not math.isinf(replan_cost) and not (replan and mode == "eval"):
            raise ValueError(f"replan_cost={replan_cost} only acts with replan=True in mode='eval'")
        self.replan_cost = float(replan_cost)
        if skip_sfs is not None and not -1.0 <= skip_sfs <= 1.0:
            raise ValueError(f"skip_sfs={skip_sfs} is an SFS (cosine) threshold: use a value in [-1, 1] or None")
        if skip_sfs is not None and mode != "eval":
            raise ValueError(
                "skip_sfs is an evaluation option (mode='eval'): in training, a failed skipping hop "
                "would report its first edge as failed although the agent may have passed it"
            )
        self.skip_sfs = skip_sfs
        if plan_from_connected and mode != "eval":
            raise ValueError("plan_from_connected is an evaluation option (mode='eval')")
        self.plan_from_connected = bool(plan_from_connected)
        if avoid_loops < 0:
            raise ValueError(f"avoid_loops={avoid_loops}: a window of >= 0 steps (0: off)")
        self.avoid_loops = int(avoid_loops)
        self._hash_weights: torch.Tensor | None = None
        self.replan_max_landmarks = replan_max_landmarks
        self._episode: dict | None = None  # eval: per-env banned hops and their tables
        self.generator = generator
        in_keys = [localizer.in_key, "is_init", *_STATE_KEYS, *localizer.state_spec().keys()]
        if mode == "eval":
            in_keys += [goal_key, "sfl_goal_sf", "sfl_goal_landmark", "sfl_goal_steps"]
        loop_keys = ["sfl_loop_keys", "sfl_loop_actions"] if self.avoid_loops else []
        self.in_keys = in_keys + loop_keys
        self.out_keys = ["action", "exploring", "failed_edge", "traversed_edge", *_STATE_KEYS, "landmark", "localized", *loop_keys]

    # ------------------------------------------------------------------ specs
    def state_spec(self, batch_shape: torch.Size = torch.Size([])) -> Composite:
        C = self.graph.capacity
        big = 2**31 - 1
        spec = self.localizer.state_spec(batch_shape)
        spec["sfl_mode"] = Bounded(0, 2, shape=batch_shape, dtype=torch.long)
        spec["sfl_target"] = Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long)
        spec["sfl_waypoint"] = Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long)
        spec["sfl_hop_from"] = Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long)
        for k in ("sfl_hop_steps", "sfl_budget", "sfl_explore_left"):
            spec[k] = Bounded(0, big, shape=batch_shape, dtype=torch.long)
        if self.mode == "eval":
            spec["sfl_goal_sf"] = Unbounded(shape=(*batch_shape, self.graph.sf_dim))
            spec["sfl_goal_landmark"] = Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long)
            spec["sfl_goal_steps"] = Bounded(0, big, shape=batch_shape, dtype=torch.long)
        if self.avoid_loops:
            K = self.avoid_loops
            spec["sfl_loop_keys"] = Unbounded(shape=(*batch_shape, K), dtype=torch.int64)
            spec["sfl_loop_actions"] = Bounded(0, self.num_actions, shape=(*batch_shape, K), dtype=torch.long)
        return spec

    def _loop_key(self, obs: torch.Tensor, waypoint: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """A fixed random int64 hash of each env's observation and what it heads for."""
        flat = obs.reshape(obs.shape[0], -1)
        if self._hash_weights is None or self._hash_weights.numel() != flat.shape[1]:
            gen = torch.Generator().manual_seed(12345)
            self._hash_weights = torch.randint(-(2**62), 2**62, (flat.shape[1],), generator=gen, dtype=torch.int64)
        if flat.is_floating_point():  # hash the bits
            flat = flat.double().contiguous().view(torch.int64)
        h = (flat.to(torch.int64) * self._hash_weights).sum(dim=1)  # wraps around: a hash
        return h * 1_000_003 + (waypoint + 2) * 3 + mode

    def make_primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` that carries this policy's per-env state in the env."""
        return TensorDictPrimer(self.state_spec(), default_value=0, expand_specs=True)

    # ------------------------------------------------- per-episode re-planning
    def _episode_tables(self, init: torch.Tensor, B: int) -> dict:
        """Per-env planning tables for the current evaluation episodes (reset at is_init)."""
        g = self.graph
        ep = self._episode
        stale = ep is None or ep["B"] != B or not torch.equal(ep["base"], g.next_hop)
        if stale:
            C = g.capacity
            ep = self._episode = {
                "B": B, "base": g.next_hop.clone(),
                "banned": torch.zeros(B, C, C),  # this episode's failures per edge
                "next_hop": g.next_hop.expand(B, C, C).clone(),
                "hops": g.hops.expand(B, C, C).clone(),
            }
        elif init.any():
            ep["banned"][init] = 0.0
            ep["next_hop"][init] = g.next_hop
            ep["hops"][init] = g.hops
        return ep

    def _ban(self, ep: dict, edges: torch.Tensor, envs: torch.Tensor) -> None:
        for (i, j), b in zip(edges.tolist(), envs.tolist()):
            if i < 0 or j < 0:
                continue
            ep["banned"][b, i, j] += 1.0
            nh, hops = self.graph.planning_tables(ep["banned"][b], ban_cost=self.replan_cost)
            ep["next_hop"][b] = nh
            ep["hops"][b] = hops

    def _connected_landmark(self, td: TensorDictBase, cur: torch.Tensor) -> torch.Tensor:
        """``cur``, or where ``cur`` has no outgoing edge, the landmark with an outgoing edge
        whose SF is most similar to the agent's state SF (see ``plan_from_connected``)."""
        g = self.graph
        has_out = g.adjacency.any(dim=1) & g.valid
        if not bool(has_out.any()):
            return cur
        isolated = (cur >= 0) & ~has_out[cur.clamp_min(0)]
        if not bool(isolated.any()):
            return cur
        s = masked_sfs(td.get("state_sf").reshape(cur.shape[0], -1), g.sf, has_out)
        return torch.where(isolated, s.argmax(dim=1), cur)

    # --------------------------------------------------------------- forward
    def _get(self, td: TensorDictBase, key: str, B: int, fill: int) -> torch.Tensor:
        v = td.get(key, None)
        if v is None:
            return torch.full((B,), fill, dtype=torch.long)
        return v.reshape(B).clone()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if td.batch_dims != 1:
            raise ValueError(
                f"FrontierExplorationPolicy expects a tensordict with one batch dimension (envs); got {td.batch_size}"
            )
        B = td.shape[0]
        g = self.graph
        self.localizer(td)
        loc = td.get("landmark_last")  # where the agent is localised
        localized = td.get("localized")
        # where it plans from: the same, except with plan_from_connected at an edgeless landmark
        cur = self._connected_landmark(td, loc) if self.plan_from_connected else loc
        is_init = td.get("is_init", None)
        init = torch.ones(B, dtype=torch.bool) if is_init is None else is_init.reshape(B)
        mode = self._get(td, "sfl_mode", B, LANDMARK)
        target = self._get(td, "sfl_target", B, -1)
        waypoint = self._get(td, "sfl_waypoint", B, -1)
        hop = self._get(td, "sfl_hop_steps", B, 0)
        budget = self._get(td, "sfl_budget", B, 0)
        expl = self._get(td, "sfl_explore_left", B, 0)
        has_graph = bool(g.valid.any())
        ev = self.mode == "eval"
        ep = self._episode_tables(init, B) if ev and self.replan and g.capacity <= self.replan_max_landmarks else None
        rows = torch.arange(B)

        def next_hop(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return g.next_hop[a, b] if ep is None else ep["next_hop"][rows, a, b]

        def hops_of(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return g.hops[a, b] if ep is None else ep["hops"][rows, a, b]

        def reachable(src: torch.Tensor) -> torch.Tensor:
            if ep is None:
                return g.reachable(src)
            r = ep["hops"][rows, src.clamp_min(0)] >= 0
            return r & (src >= 0).unsqueeze(1) & g.valid.unsqueeze(0)

        if ev:
            goal_sf = td.get("sfl_goal_sf", None)
            goal_lm = self._get(td, "sfl_goal_landmark", B, -1)
            goal_sf = torch.zeros(B, g.sf_dim) if goal_sf is None else goal_sf.reshape(B, -1).clone()
            if init.any():
                model = self.localizer.sf_model
                goal_sf[init] = model.state_sf(td.get(self.goal_key)[init])

        # (1) plan where needed: episode start, or end of an exploration phase.
        plan = init | ((mode == EXPLORE) & (expl <= 0))
        if ev and has_graph and plan.any():
            s = masked_sfs(goal_sf, g.sf, g.valid)  # (B, C) SFS of each env's goal
            if self.goal_link == "reachable":
                reach = reachable(cur)
                s = torch.where(reach.any(1, keepdim=True), s.masked_fill(~reach, float("-inf")), s)
            goal_lm = torch.where(plan, s.argmax(dim=1), goal_lm)
        if ev:
            td.set("sfl_goal_sf", goal_sf)
            td.set("sfl_goal_landmark", goal_lm)
        if plan.any():
            if not has_graph:
                tgt = torch.full((B,), -1, dtype=torch.long)
            elif ev:
                tgt = goal_lm
            else:
                tgt = sample_frontier(g.visits, reachable(cur), generator=self.generator)
            hops = torch.where(
                (cur >= 0) & (tgt >= 0), hops_of(cur.clamp_min(0), tgt.clamp_min(0)), torch.full_like(cur, -1)
            )
            new_budget = (self.n_land * hops.clamp_min(1)).clamp_max(self.n_front)
            target = torch.where(plan, tgt, target)
            budget = torch.where(plan, new_budget, budget)
            mode = torch.where(plan, torch.full_like(mode, LANDMARK), mode)
            hop = torch.where(plan, torch.zeros_like(hop), hop)
            waypoint = torch.where(plan, torch.full_like(waypoint, -1), waypoint)

        # (2) landmark / goal mode bookkeeping. The waypoint (next landmark of the path) is
        # kept until the agent localises at it, or at a landmark fewer hops from the target
        # (it skipped ahead); only then does it advance along the path. Re-deriving it from
        # the current localisation at every step makes it flip whenever localisation
        # flickers between two landmarks, and the agent then turns back and forth forever.
        lm = mode == LANDMARK
        gm = mode == GOAL
        hop_from = self._get(td, "sfl_hop_from", B, -1)
        tgt_ok = target >= 0
        tc = target.clamp_min(0)
        on = (cur >= 0) & tgt_ok

        def aim(src: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
            # the waypoint for a hop starting at landmark src: its next hop to the target,
            # or with skip_sfs the first path landmark that is not SFS-close to src
            nh = torch.where(ok, next_hop(src.clamp_min(0), tc), torch.full_like(src, -1))
            if self.skip_sfs is None:
                return nh
            base = g.sf[src.clamp_min(0)]
            for _ in range(g.capacity):  # a path has fewer hops than slots
                skip = ok & (nh >= 0) & (nh != target) & ((g.sf[nh.clamp_min(0)] * base).sum(-1) >= self.skip_sfs)
                if not skip.any():
                    break
                nh = torch.where(skip, next_hop(nh.clamp_min(0), tc), nh)
            return nh

        nh_cur = aim(cur, on)
        h_cur = torch.where(on, hops_of(cur.clamp_min(0), tc), torch.full_like(cur, -1))
        h_wp = torch.where((waypoint >= 0) & tgt_ok, hops_of(waypoint.clamp_min(0), tc), torch.full_like(cur, -1))
        arrived = lm & tgt_ok & ((cur == target) | (loc == target)) & localized
        # a waypoint that is no longer the next hop of its hop's start (the learner rebuilt
        # the graph, or this episode banned the hop) is re-derived like a fresh plan
        held = lm & (waypoint >= 0) & (hop_from >= 0) & tgt_ok
        stale = held & (aim(hop_from, held) != waypoint)
        fresh = lm & ((waypoint < 0) | stale)
        reached = lm & localized & (waypoint >= 0) & (
            (cur == waypoint) | (loc == waypoint) | ((h_cur >= 0) & (h_cur < h_wp))
        )
        advance = fresh | reached
        # a hop made: the agent localised at the waypoint it was heading for (for the learner's
        # success_credit; skipping ahead to a closer landmark does not count, nor does a
        # "hop" to the landmark it started from, nor a skip_sfs hop, which spans several edges)
        made = reached & ~fresh & (hop_from >= 0) & (hop_from != waypoint) & ((cur == waypoint) | (loc == waypoint))
        made &= self.skip_sfs is None
        traversed_edge = torch.full((B, 2), -1, dtype=torch.long)
        traversed_edge[made, 0] = hop_from[made]
        traversed_edge[made, 1] = waypoint[made]
        hop_from = torch.where(advance, cur, hop_from)
        nh = torch.where(advance, nh_cur, waypoint)
        stuck = lm & ~arrived & (nh < 0)
        # progress: a new hop began (landmark mode) or the landmark changed (goal mode)
        prev_cur = td.get("landmark_from").reshape(B)
        progress = torch.where(gm, loc != prev_cur, advance)
        hop = torch.where((lm | gm) & ~progress, hop + 1, torch.zeros_like(hop))
        goal_t = self._get(td, "sfl_goal_steps", B, 0) if ev else None
        limit = self.n_land
        if self.skip_sfs is not None:  # a skipping hop spans several edges: n_land steps per edge
            span = torch.where(nh >= 0, hops_of(hop_from.clamp_min(0), tc) - hops_of(nh.clamp_min(0), tc),
                               torch.ones_like(nh))
            limit = self.n_land * span.clamp_min(1)
        failed = lm & ~arrived & ~stuck & (hop >= limit)  # n_land steps (per edge) without reaching the hop
        failed_edge = torch.full((B, 2), -1, dtype=torch.long)
        failed_edge[failed, 0] = hop_from[failed]
        first = nh if self.skip_sfs is None else next_hop(hop_from.clamp_min(0), tc)
        failed_edge[failed, 1] = first[failed]
        budget = torch.where(lm, budget - 1, budget)
        if ev:
            # Evaluation never explores for its own sake, but a navigation policy that stops
            # making progress (n_land steps on one hop, 2 n_land in goal mode) takes n_land
            # random steps to get unstuck, then plans again to the goal.
            mode = torch.where(lm & (arrived | stuck), torch.full_like(mode, GOAL), mode)
            goal_t = torch.where(gm, goal_t + 1, torch.zeros_like(goal_t))
            if self.unstick:
                unstuck = failed | (gm & (hop > 2 * self.n_land))
                if self.goal_steps is not None:
                    unstuck = unstuck | (gm & (goal_t >= self.goal_steps))
                mode = torch.where(unstuck, torch.full_like(mode, EXPLORE), mode)
                expl = torch.where(unstuck, torch.full_like(expl, self.n_land), expl)
            hop = torch.where(failed, torch.zeros_like(hop), hop)
        else:
            done_lm = arrived | stuck | failed | (lm & (budget < 0))
            mode = torch.where(lm & done_lm, torch.full_like(mode, EXPLORE), mode)
            expl = torch.where(lm & done_lm, torch.full_like(expl, self.n_explore), expl)
        hop = torch.where(mode == EXPLORE, torch.zeros_like(hop), hop)
        waypoint = torch.where(mode == LANDMARK, nh, torch.full_like(nh, -1))

        # (3) actions.
        explore = mode == EXPLORE
        target_vec = g.sf[waypoint.clamp_min(0)]
        if ev:
            target_vec = torch.where((mode == GOAL).unsqueeze(1), goal_sf, target_vec)
        sf = td.get(self.localizer.sf_key)
        q = torch.einsum("bad,bd->ba", normalize(sf), target_vec)
        if self.avoid_loops:
            K = self.avoid_loops
            hk, ha = td.get("sfl_loop_keys", None), td.get("sfl_loop_actions", None)
            hk = torch.zeros(B, K, dtype=torch.int64) if hk is None else hk.reshape(B, K).clone()
            ha = torch.zeros(B, K, dtype=torch.long) if ha is None else ha.reshape(B, K).clone()
            hk[init], ha[init] = 0, 0  # a new episode remembers nothing
            key = self._loop_key(td.get(self.localizer.in_key), waypoint, mode)
            seen = (hk == key.unsqueeze(1)) & (ha > 0)  # (B, K): this observation, this waypoint
            banned = (torch.nn.functional.one_hot((ha - 1).clamp_min(0), self.num_actions).bool()
                      & seen.unsqueeze(-1)).any(dim=1)
            banned &= ~banned.all(dim=1, keepdim=True)
            q = q.masked_fill(banned, float("-inf"))
        greedy = q.argmax(dim=1)
        rand = torch.randint(0, self.num_actions, (B,), generator=self.generator)
        coin = torch.rand(B, generator=self.generator) < self.epsilon
        action = torch.where(explore | coin, rand, greedy)
        expl = torch.where(explore, expl - 1, expl)
        if self.avoid_loops:
            nav = (mode == LANDMARK) | (mode == GOAL)  # remember navigation steps only
            hk = torch.where(nav.unsqueeze(1), torch.cat([hk[:, 1:], key.unsqueeze(1)], 1), hk)
            ha = torch.where(nav.unsqueeze(1), torch.cat([ha[:, 1:], (action + 1).unsqueeze(1)], 1), ha)
            td.set("sfl_loop_keys", hk)
            td.set("sfl_loop_actions", ha)

        if ep is not None and failed.any():
            self._ban(ep, failed_edge[failed], failed.nonzero().squeeze(1))

        td.set("action", action)
        td.set("exploring", explore)
        td.set("failed_edge", failed_edge)
        td.set("traversed_edge", traversed_edge)
        if ev:
            td.set("sfl_goal_steps", torch.where(mode == GOAL, goal_t, torch.zeros_like(goal_t)))
        for k, v in zip(_STATE_KEYS, (mode, target, waypoint, hop_from, hop, budget.clamp_min(0), expl.clamp_min(0))):
            td.set(k, v)
        return td.squeeze(0) if unbatched else td

