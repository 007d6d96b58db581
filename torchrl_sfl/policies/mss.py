"""MSS planner and policy (Mapping State Space, Huang et al. 2019; SFL supplement C.6).

The planner keeps a small set of landmark observations. Edge ``i -> j`` of the landmark
graph has weight ``d(l_i, l_j) = -max_a Q(l_i, l_j, a)`` (the UVFA distance) and exists only
when that distance is within the clip threshold (``Q >= clip``, e.g. ``clip = -3`` keeps
edges of at most ~3 steps). All-pairs shortest paths are computed once per landmark
refresh (scipy Dijkstra, :func:`torchrl_sfl.landmarks.planning.shortest_path_tables`).

At each step, the current state ``s`` and the goal ``g`` are joined to the graph with the
same clipped UVFA distances, and the agent heads for the first landmark of the shortest
path ``s -> l_i -> ... -> l_j -> g``, or for ``g`` itself when the direct distance is no
longer than that path (or no path exists). When ``s`` is already at its first landmark
(distance below ``reach_distance``) the next landmark of the path is used instead.

With ``rule="map_planner"`` the graph and the waypoint follow the MSS authors' planner
(``map_planner``, ``planner/goal_plan.py``) instead:

* *reserve*: a landmark (or the goal) whose every incoming edge is beyond the clip keeps its
  nearest incoming edge(s) (:func:`mss_edge_weights` with ``reserve=True``);
* edges beyond the clip are not removed but cost :data:`CLIP_PENALTY` extra, so a path
  always exists and prefers the fewest untrusted edges (the authors subtract ``1e6``);
* the goal is *trusted* when ``d(s, g) <= min(-clip, 10)``: the agent then heads for it
  directly; otherwise the waypoint is *sampled* among the landmarks and the goal with
  probabilities ``softmax(-heat * (d(s, l) + D(l, g)))``, redrawn at every step (``heat``
  0.9), where ``d(s, l)`` is penalised beyond the clip and ``D`` is the path cost to the goal.
  When every landmark is beyond the clip this still ranks them by their unclipped cost: the
  authors' fallback for a goal in an untrusted region.

The authors compute ``D`` by a soft (softmax-weighted, heat 0.9) value iteration; here it is
the hard shortest path (its limit for a large heat), as in the ``"ours"`` rule.

:class:`MSSPolicy` acts on it:

* evaluation: every step, plan towards the episode goal (``"goal_pixels"``) and act
  ``eps_eval``-greedily on ``Q(s, subgoal)``;
* training (supplement C.6, MiniGrid): at each episode start draw a *planner goal* (a random
  landmark) and an *exploration goal* (a random stored state), each redrawn once reached
  (our reading: a reached goal would otherwise pin the agent in place); at every step, with
  probability ``eps_plan`` act ``eps_plan_act``-greedily on ``Q(s, subgoal)`` of the plan to
  the planner goal, otherwise ``eps_explore``-greedily on ``Q(s, exploration goal)``. Before
  any landmark exists it acts uniformly at random.

The goal the action was conditioned on is written to ``"mss_goal"``: HER relabels that key.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sfl.landmarks.planning import extract_path, shortest_path_tables
from torchrl_sfl.modules.uvfa import UVFANetwork

__all__ = ["CLIP_PENALTY", "PLANNER_RULES", "mss_edge_weights", "reserve_clip_mask", "MSSPlanner", "MSSPolicy"]

#: planner rules: ours (hard clip, deterministic waypoint) and the MSS authors'
PLANNER_RULES = ("ours", "map_planner")
#: extra cost of an edge beyond the clip under ``rule="map_planner"`` (the authors: 1e6)
CLIP_PENALTY = 1e6
#: the authors' planner trusts the goal only within this distance, whatever the clip
_UNTRUSTED = 10.0


def reserve_clip_mask(distance: torch.Tensor, clip: float, *, dim: int = -2,
                      exclude_diagonal: bool = True) -> torch.Tensor:
    """Which distances survive the MSS authors' clip with reserve (``clip_dist(reserve=True)``).

    An entry survives when it is within the clip (``d <= -clip``) or, for a target none of
    whose entries is within the clip, when it is that target's smallest one: every target
    keeps at least its nearest source.

    Args:
        distance: distances whose ``dim`` indexes the sources (``(L, L)``: ``d[i, j]`` from
            ``i`` to ``j``, sources along dim 0; ``(B, L)`` landmark-to-goal rows: ``dim=-1``).
        clip: the clip threshold on Q (negative).

    Keyword Args:
        dim: the sources' dimension.
        exclude_diagonal: for a square matrix, ignore ``d[j, j]`` when finding the nearest source.

    Returns:
        a bool tensor of ``distance``'s shape.

    Example:
        >>> import torch
        >>> d = torch.tensor([[0.0, 2.0, 7.0], [2.0, 0.0, 9.0], [8.0, 6.0, 0.0]])
        >>> reserve_clip_mask(d, -3).int().tolist()  # landmark 2's nearest source (0, at 7) is kept
        [[1, 1, 1], [1, 1, 0], [0, 0, 1]]
    """
    if clip >= 0:
        raise ValueError(f"clip={clip} must be negative (a Q-value threshold, e.g. -3)")
    d = distance.detach().float()
    probe = d
    if exclude_diagonal and d.ndim == 2 and d.shape[0] == d.shape[1]:
        probe = d + torch.diag(torch.full((d.shape[0],), float("inf")))
    nearest = probe.min(dim=dim, keepdim=True).values
    return d <= torch.maximum(nearest, torch.full_like(nearest, -clip))


def mss_edge_weights(distance: torch.Tensor, clip: float, *, reserve: bool = False,
                     penalty: float | None = None) -> torch.Tensor:
    """Clip UVFA distances into graph edge weights.

    Args:
        distance: ``(L, L)`` distances ``d[i, j] = -max_a Q(l_i, l_j, a)``.
        clip: the clip threshold on Q (negative, table 8: -3 FourRoom, -5 MultiRoom); edges
            with ``d > -clip`` are removed.

    Keyword Args:
        reserve: keep each landmark's nearest incoming edge when none is within the clip
            (the MSS authors' ``clip_dist(reserve=True)``, :func:`reserve_clip_mask`).
        penalty: ``None`` removes a clipped edge (``inf``); a number keeps it at
            ``d + penalty`` (the authors: 1e6, :data:`CLIP_PENALTY`).

    Returns:
        ``(L, L)`` non-negative weights, ``inf`` for missing edges and on the diagonal.

    Example:
        >>> import torch
        >>> mss_edge_weights(torch.tensor([[0.0, 2.0], [4.0, 0.0]]), clip=-3).tolist()
        [[inf, 2.0], [inf, inf]]
        >>> mss_edge_weights(torch.tensor([[0.0, 2.0], [4.0, 0.0]]), clip=-3, reserve=True).tolist()
        [[inf, 2.0], [4.0, inf]]
    """
    if clip >= 0:
        raise ValueError(f"clip={clip} must be negative (a Q-value threshold, e.g. -3)")
    keep = reserve_clip_mask(distance, clip) if reserve else distance <= -clip
    w = distance.detach().float().clamp_min(0.0).clone()
    if penalty is None:
        w[~keep] = float("inf")
    else:
        w = w + float(penalty) * (~keep).float()
    w.fill_diagonal_(float("inf"))
    return w


class MSSPlanner(nn.Module):
    """Landmark graph over UVFA distances with all-pairs shortest paths.

    Args:
        max_landmarks: capacity (table 8: 10 FourRoom, 30 MultiRoom).
        obs_shape: shape of one observation (``(H, W, 3)``).

    Keyword Args:
        clip: clip threshold on Q (negative).
        reach_distance: a state whose UVFA distance to a landmark is below this counts as
            being at that landmark (the plan then continues from it; ``rule="ours"`` only).
        rule: ``"ours"`` (hard clip, deterministic waypoint) or ``"map_planner"`` (the MSS
            authors' reserve, penalised clip and sampled waypoint; see the module docs).
        heat: inverse temperature of the sampled waypoint (``rule="map_planner"``; 0.9).

    State (module buffers, so ``state_dict`` carries the graph): ``landmarks`` (L, *obs_shape),
    ``num_landmarks``, ``edge_weight``, ``path_dist``, ``next_hop``.

    Example:
        >>> import torch
        >>> p = MSSPlanner(3, (2,), clip=-3)
        >>> d = torch.tensor([[0.0, 1.0, 9.0], [1.0, 0.0, 2.0], [9.0, 2.0, 0.0]])
        >>> p.set_graph(torch.zeros(3, 2), d)
        >>> p.plan_path(0, 2)
        [0, 1, 2]
    """

    def __init__(
        self,
        max_landmarks: int,
        obs_shape: tuple[int, ...],
        *,
        clip: float,
        reach_distance: float = 1.0,
        rule: str = "ours",
        heat: float = 0.9,
        obs_dtype: torch.dtype = torch.uint8,
    ) -> None:
        super().__init__()
        if max_landmarks < 1:
            raise ValueError(f"max_landmarks={max_landmarks} must be >= 1")
        if rule not in PLANNER_RULES:
            raise ValueError(f"rule={rule!r} is not a planner rule; choose one of {PLANNER_RULES}")
        if not heat > 0:
            raise ValueError(f"heat={heat} must be > 0 (the waypoint softmax's inverse temperature)")
        self.rule = rule
        self.heat = float(heat)
        if clip >= 0:
            raise ValueError(f"clip={clip} must be negative (a Q-value threshold, e.g. -3)")
        if reach_distance < 0:
            raise ValueError(f"reach_distance={reach_distance} must be >= 0")
        self.max_landmarks = int(max_landmarks)
        self.clip = float(clip)
        self.reach_distance = float(reach_distance)
        L = self.max_landmarks
        self.register_buffer("landmarks", torch.zeros(L, *obs_shape, dtype=obs_dtype))
        self.register_buffer("num_landmarks", torch.zeros((), dtype=torch.long))
        self.register_buffer("edge_weight", torch.full((L, L), float("inf")))
        self.register_buffer("path_dist", torch.full((L, L), float("inf")))
        self.register_buffer("next_hop", torch.full((L, L), -1, dtype=torch.long))

    @property
    def n(self) -> int:
        return int(self.num_landmarks)

    def trusted_edges(self) -> int:
        """Landmark edges within the clip (with ``rule="map_planner"`` the reserved ones too)."""
        n = self.n
        w = self.edge_weight[:n, :n]
        return int((torch.isfinite(w) & (w < CLIP_PENALTY)).sum())

    def set_graph(self, landmarks: torch.Tensor, distance: torch.Tensor) -> None:
        """Install ``landmarks`` (n, *obs_shape) and their pairwise UVFA ``distance`` (n, n)."""
        n = landmarks.shape[0]
        if not 1 <= n <= self.max_landmarks:
            raise ValueError(f"got {n} landmarks; allowed 1..{self.max_landmarks}")
        if distance.shape != (n, n):
            raise ValueError(f"distance must be ({n}, {n}); got {tuple(distance.shape)}")
        if self.rule == "map_planner":
            w = mss_edge_weights(distance, self.clip, reserve=True, penalty=CLIP_PENALTY)
        else:
            w = mss_edge_weights(distance, self.clip)
        nh, _, dist = shortest_path_tables(w)
        self.landmarks.zero_()
        self.landmarks[:n] = landmarks.to(self.landmarks.dtype)
        self.num_landmarks.fill_(n)
        self.edge_weight.fill_(float("inf"))
        self.edge_weight[:n, :n] = w
        self.path_dist.fill_(float("inf"))
        self.path_dist[:n, :n] = dist
        self.next_hop.fill_(-1)
        self.next_hop[:n, :n] = nh

    @torch.no_grad()
    def build(self, landmarks: torch.Tensor, uvfa: UVFANetwork, *, chunk: int = 1024) -> None:
        """Compute pairwise UVFA distances between ``landmarks`` and install the graph."""
        n = landmarks.shape[0]
        f = uvfa.encode(landmarks)
        fi = f.unsqueeze(1).expand(n, n, -1).reshape(n * n, -1)
        fj = f.unsqueeze(0).expand(n, n, -1).reshape(n * n, -1)
        q = torch.cat(
            [uvfa.q_from_features(fi[k : k + chunk], fj[k : k + chunk]) for k in range(0, n * n, chunk)]
        )
        self.set_graph(landmarks, -q.max(-1).values.reshape(n, n))

    def plan_path(self, source: int, target: int) -> list[int]:
        """Landmark indices of the shortest path ``source -> target`` ([] if unreachable)."""
        n = self.n
        if not (0 <= source < n and 0 <= target < n):
            raise ValueError(f"source={source}, target={target} must lie in [0, {n - 1}]")
        return extract_path(self.next_hop[:n, :n], source, target)

    def _cache_key(self, uvfa: UVFANetwork) -> tuple:
        # everything the landmark features depend on: the landmark buffers and the UVFA
        # parameters (tensor version counters move with every in-place write, e.g. an
        # optimizer step or load_state_dict)
        return (
            id(uvfa), self.landmarks.data_ptr(), self.landmarks._version,
            self.num_landmarks._version,
            tuple((p.data_ptr(), p._version) for p in self._params(uvfa)),
        )

    def _params(self, uvfa: UVFANetwork) -> tuple:
        cache = getattr(self, "_params_cache", None)
        if cache is None or cache[0] is not uvfa:
            cache = (uvfa, tuple(uvfa.parameters()))
            self._params_cache = cache
        return cache[1]

    @torch.no_grad()
    def landmark_features(self, uvfa: UVFANetwork) -> torch.Tensor:
        """``uvfa.encode(landmarks[:n])``, cached until the landmarks or the UVFA weights change.

        The trainer updates the UVFA between collector batches only, so within a batch the
        landmarks are encoded once instead of at every step.
        """
        key = self._cache_key(uvfa)
        cache = getattr(self, "_feat_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        f = uvfa.encode(self.landmarks[: self.n])
        self._feat_cache = (key, f)
        return f

    @torch.no_grad()
    def subgoal_from_features(
        self, fs: torch.Tensor, fg: torch.Tensor, uvfa: UVFANetwork
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`subgoal` on encoded states ``fs`` and goals ``fg`` (``(B, feature_dim)``).

        Returns:
            ``(landmark_index (B,), subgoal_features (B, feature_dim))``; index ``-1`` means
            the goal itself (its features are ``fg``).
        """
        B, n = fs.shape[0], self.n
        if n == 0:
            return torch.full((B,), -1, dtype=torch.long), fg
        fl = self.landmark_features(uvfa)
        d_sg = -uvfa.q_from_features(fs, fg).max(-1).values  # (B,)
        d_sl = -uvfa.q_from_features(fs.unsqueeze(1), fl.unsqueeze(0)).max(-1).values  # (B, n)
        d_lg = -uvfa.q_from_features(fl.unsqueeze(0), fg.unsqueeze(1)).max(-1).values  # (B, n)
        idx = self.choose(d_sg, d_sl, d_lg, -self.clip)
        m = idx >= 0
        fsub = torch.where(m.unsqueeze(-1), fl[idx.clamp_min(0)], fg)
        return idx, fsub

    def landmark_obs(self, idx: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Observations of waypoints ``idx`` (``-1``: the row of ``goal``)."""
        sub = goal.clone()
        m = idx >= 0
        if m.any():
            sub[m] = self.landmarks[idx[m]].to(sub.dtype)
        return sub

    @torch.no_grad()
    def subgoal(
        self, obs: torch.Tensor, goal: torch.Tensor, uvfa: UVFANetwork
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Next waypoint towards ``goal`` for a batch of states.

        Args:
            obs: ``(B, *obs_shape)`` current observations.
            goal: ``(B, *obs_shape)`` goal observations.
            uvfa: the distance function.

        Returns:
            ``(subgoal_obs (B, *obs_shape), landmark_index (B,))``; index ``-1`` means the
            goal itself.
        """
        B = obs.shape[0]
        if self.n == 0:
            return goal, torch.full((B,), -1, dtype=torch.long)
        idx, _ = self.subgoal_from_features(uvfa.encode(obs), uvfa.encode(goal), uvfa)
        return self.landmark_obs(idx, goal), idx

    def _path_dist0(self, n: int) -> torch.Tensor:
        # path_dist[:n, :n] with a zero diagonal, cached until path_dist is written
        key = (self.path_dist.data_ptr(), self.path_dist._version, n)
        cache = getattr(self, "_pd_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        pd = self.path_dist[:n, :n].clone()
        pd.fill_diagonal_(0.0)
        self._pd_cache = (key, pd)
        return pd

    def choose(
        self, d_sg: torch.Tensor, d_sl: torch.Tensor, d_lg: torch.Tensor, thr: float | None = None
    ) -> torch.Tensor:
        """Pick the waypoint index from distances (``-1``: the goal). See the module docs.

        ``rule="map_planner"`` draws the waypoint from the global torch RNG (seed it for a
        reproducible rollout).
        """
        thr = -self.clip if thr is None else thr
        if self.rule == "map_planner":
            return self._choose_map_planner(d_sg, d_sl, d_lg, thr)
        n = self.n
        inf = torch.tensor(float("inf"))
        e_sl = torch.where(d_sl <= thr, d_sl.clamp_min(0.0), inf)
        e_lg = torch.where(d_lg <= thr, d_lg.clamp_min(0.0), inf)
        # via[b, i] = min_j path_dist[i, j] + e_lg[b, j] (path_dist has 0 on the diagonal)
        pd = self._path_dist0(n)
        c = pd.unsqueeze(0) + e_lg.unsqueeze(1)  # (B, n, n)
        via, jstar = c.min(-1)
        total = e_sl + via
        best, istar = total.min(-1)
        direct = torch.where(d_sg <= thr, d_sg.clamp_min(0.0), inf)
        use_goal = ~torch.isfinite(best) | (direct <= best)
        out = torch.where(use_goal, torch.full_like(istar, -1), istar)
        # already at the first landmark: continue with the next hop of its path
        at = (~use_goal) & (d_sl.gather(1, istar[:, None]).squeeze(1) < self.reach_distance)
        if at.any():
            j = jstar.gather(1, istar[:, None]).squeeze(1)
            nxt = self.next_hop[:n, :n][istar, j]
            out = torch.where(at, torch.where(nxt == istar, torch.full_like(nxt, -1), nxt), out)
        return out


    def _choose_map_planner(self, d_sg, d_sl, d_lg, thr: float) -> torch.Tensor:
        n = self.n
        pen = CLIP_PENALTY
        # landmark -> goal: the goal keeps its nearest landmark when none is within the clip
        keep_lg = reserve_clip_mask(d_lg, -thr, dim=-1, exclude_diagonal=False)
        c_lg = d_lg.double().clamp_min(0.0) + pen * (~keep_lg).double()
        pd = self.path_dist[:n, :n].double().clone()
        pd.fill_diagonal_(0.0)
        to_goal = (pd.unsqueeze(0) + c_lg.unsqueeze(1)).min(-1).values  # (B, n)
        # state -> landmark / goal: a hard clip, penalised rather than removed
        c_sl = d_sl.double().clamp_min(0.0) + pen * (d_sl > thr).double()
        c_sg = d_sg.double().clamp_min(0.0) + pen * (d_sg > thr).double()
        total = torch.cat([c_sl + to_goal, c_sg.unsqueeze(-1)], dim=-1)  # (B, n + 1), goal last
        # a non-finite distance (a diverged UVFA) costs more than any finite one: the draw stays
        # defined, and the trainer's finite-loss check is what stops such a run
        total = torch.nan_to_num(total, nan=4 * pen, posinf=4 * pen, neginf=4 * pen)
        logits = -self.heat * (total - total.min(-1, keepdim=True).values)
        pick = torch.multinomial(torch.softmax(logits, -1).float(), 1).squeeze(-1)
        out = torch.where(pick == n, torch.full_like(pick, -1), pick)
        trusted = d_sg <= min(thr, _UNTRUSTED)
        return torch.where(trusted, torch.full_like(out, -1), out)


class MSSPolicy(TensorDictModuleBase):
    """Epsilon-greedy UVFA policy steered by an :class:`MSSPlanner` (training and evaluation).

    Args:
        uvfa: the Q network.
        planner: the landmark planner.

    Keyword Args:
        eps_plan: probability of a planner step during training (0.75).
        eps_plan_act: epsilon of the planner steps' actions during training (0: greedy).
        eps_explore: epsilon of the exploration-goal steps during training (0.1).
        eps_eval: epsilon during evaluation (0.1 FourRoom, 0.05 MultiRoom).
        observation_key, goal_key: current observation and episode goal.
        plan_goal_key, explore_goal_key: per-episode training goals (carried by a
            ``TensorDictPrimer``), redrawn where ``is_init_key`` is set.
        out_goal_key: goal the action was conditioned on (relabelled by HER).
        reached_fn: ``(obs, goal) -> bool (B,)`` deciding that a training goal is reached and
            is redrawn; exact equality of observations by default (MiniGrid).

    Exploration goals are drawn from a pool of stored states set with :meth:`set_goal_pool`.

    Training or evaluation behaviour follows ``policy.train()`` / ``policy.eval()``.
    """

    def __init__(
        self,
        uvfa: UVFANetwork,
        planner: MSSPlanner,
        *,
        eps_plan: float = 0.75,
        eps_explore: float = 0.1,
        eps_eval: float = 0.05,
        eps_plan_act: float = 0.0,
        observation_key: NestedKey = "pixels",
        goal_key: NestedKey = "goal_pixels",
        plan_goal_key: NestedKey = "mss_plan_goal",
        explore_goal_key: NestedKey = "mss_explore_goal",
        out_goal_key: NestedKey = "mss_goal",
        is_init_key: NestedKey = "is_init",
        action_key: NestedKey = "action",
        reached_fn=None,
    ) -> None:
        super().__init__()
        for name, v in (("eps_plan", eps_plan), ("eps_explore", eps_explore), ("eps_eval", eps_eval),
                        ("eps_plan_act", eps_plan_act)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v} must lie in [0, 1]")
        self.uvfa = uvfa
        self.planner = planner
        self.eps_plan, self.eps_explore, self.eps_eval = eps_plan, eps_explore, eps_eval
        self.eps_plan_act = eps_plan_act
        self.observation_key, self.goal_key = observation_key, goal_key
        self.plan_goal_key, self.explore_goal_key = plan_goal_key, explore_goal_key
        self.out_goal_key, self.is_init_key, self.action_key = out_goal_key, is_init_key, action_key
        self.reached_fn = reached_fn
        self.in_keys = [observation_key, goal_key, plan_goal_key, explore_goal_key, is_init_key]
        self.out_keys = [action_key, out_goal_key, "mss_planned", plan_goal_key, explore_goal_key]
        self.register_buffer("goal_pool", torch.zeros(0, *planner.landmarks.shape[1:], dtype=planner.landmarks.dtype))

    def set_goal_pool(self, states: torch.Tensor) -> None:
        """States to draw exploration goals from (a random replay subset)."""
        self.goal_pool = states.to(self.planner.landmarks.dtype).clone()

    def _reached(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if self.reached_fn is not None:
            return torch.as_tensor(self.reached_fn(obs, goal)).reshape(obs.shape[0]).bool()
        return (obs == goal).reshape(obs.shape[0], -1).all(-1)

    def _eps_greedy(self, q: torch.Tensor, eps: float) -> torch.Tensor:
        a = q.argmax(-1)
        rnd = torch.rand(a.shape) < eps
        return torch.where(rnd, torch.randint(q.shape[-1], a.shape), a)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # work on flat (B, ...) tensors; reshaping the tensordict itself costs more than the
        # whole forward for a single env
        bs = tensordict.batch_size
        nb = len(bs)
        obs = tensordict.get(self.observation_key)
        B = bs.numel()
        obs = obs.reshape((B,) + tuple(obs.shape[nb:]))

        def get(key):
            v = tensordict.get(key, None)
            return None if v is None else v.reshape((B,) + tuple(v.shape[nb:]))

        def put(key, v):
            tensordict.set(key, v.reshape(tuple(bs) + tuple(v.shape[1:])))

        planned = torch.zeros(B, dtype=torch.bool)
        uvfa, planner = self.uvfa, self.planner
        if not self.training:
            # one encoding of the state and the goal serves the plan and the action: Q(s,
            # subgoal) reads the waypoint's features (cached landmark features or the goal's)
            goal = get(self.goal_key)
            fs, fg = uvfa.encode(obs), uvfa.encode(goal)
            idx, fsub = planner.subgoal_from_features(fs, fg, uvfa)
            sub = planner.landmark_obs(idx, goal) if planner.n > 0 else goal
            action = self._eps_greedy(uvfa.q_from_features(fs, fsub), self.eps_eval)
            planned[:] = True
        else:
            zero = torch.zeros_like(obs)
            pg = get(self.plan_goal_key)
            eg = get(self.explore_goal_key)
            pg = zero.clone() if pg is None else pg.clone()
            eg = zero.clone() if eg is None else eg.clone()
            init = get(self.is_init_key)
            init = torch.ones(B, dtype=torch.bool) if init is None else init.reshape(B).bool()
            n, pool = planner.n, self.goal_pool
            # new goals at episode start, and as soon as the current one is reached
            new_pg = init | self._reached(obs, pg)
            new_eg = init | self._reached(obs, eg)
            if new_pg.any() and n > 0:
                k = int(new_pg.sum())
                pg[new_pg] = planner.landmarks[torch.randint(n, (k,))].to(pg.dtype)
            if new_eg.any() and pool.shape[0] > 0:
                k = int(new_eg.sum())
                eg[new_eg] = pool[torch.randint(pool.shape[0], (k,))].to(eg.dtype)
            if n == 0 or pool.shape[0] == 0:  # warm-up: uniform random actions
                action = torch.randint(uvfa.num_actions, (B,))
                sub = zero
            else:
                planned = torch.rand(B) < self.eps_plan
                ex = ~planned
                # each row is conditioned on one goal: the planner goal (planned rows) or the
                # exploration goal; encode states and those goals once for plan and action
                bshape = (B,) + (1,) * (obs.ndim - 1)
                goal = torch.where(planned.reshape(bshape), pg, eg)
                fs, fg = uvfa.encode(obs), uvfa.encode(goal)
                sub, fsub = eg.clone(), fg
                if planned.any():
                    idx, f_p = planner.subgoal_from_features(fs[planned], fg[planned], uvfa)
                    sub[planned] = planner.landmark_obs(idx, pg[planned])
                    fsub = fg.clone()
                    fsub[planned] = f_p
                q = uvfa.q_from_features(fs, fsub)
                action = torch.empty(B, dtype=torch.long)
                if planned.any():
                    qp = q[planned]  # greedy draws nothing (the RNG stream of eps_plan_act = 0 runs)
                    eps = self.eps_plan_act
                    action[planned] = self._eps_greedy(qp, eps) if eps > 0 else qp.argmax(-1)
                if ex.any():
                    action[ex] = self._eps_greedy(q[ex], self.eps_explore)
            put(self.plan_goal_key, pg)
            put(self.explore_goal_key, eg)
        put(self.action_key, action)
        put(self.out_goal_key, sub.to(obs.dtype))
        put("mss_planned", planned.unsqueeze(-1))
        return tensordict
