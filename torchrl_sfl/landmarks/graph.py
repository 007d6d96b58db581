"""The landmark graph of SFL (Algorithm 2 of Hoang et al., 2021).

Everything lives in fixed-capacity tensors registered as module buffers, so the graph
checkpoints with ``state_dict`` and ships to collector workers with
``update_policy_weights_``. The learner is the single writer (``record``, ``add``,
``refresh_sf``, ``rebuild``); actors only read ``sf``, ``valid``, ``visits`` and the edge
weights, and plan with :meth:`LandmarkGraph.next_hop_at`, :meth:`LandmarkGraph.hops_at` and
:meth:`LandmarkGraph.reachable`: shortest paths computed on demand per target
(:class:`~torchrl_sfl.landmarks.planning.ShortestPaths`), for the weights of the last
``rebuild``, in whichever process plans.

The algorithmic steps are small pure functions (``edge_threshold``, ``filter_edges``,
``edge_weights``) so that they can be tested exactly on hand-made counts.
"""

from __future__ import annotations

from typing import Callable, Sequence

import networkx as nx
import torch
from torch import nn

from torchrl_sfl.landmarks.planning import ShortestPaths, next_hop_tables
from torchrl_sfl.landmarks.sfs import masked_sfs, sfs

__all__ = [
    "LandmarkGraph",
    "edge_threshold",
    "filter_edges",
    "edge_weights",
    "symmetrize",
]


def symmetrize(counts: torch.Tensor, *, block: int = 512) -> torch.Tensor:
    """``counts + counts.T``, a block of rows at a time.

    The transposed operand is read as column blocks of ``block`` columns, which keeps the
    reads cache-friendly for large ``L``; the values are those of ``counts + counts.T``.

    Example:
        >>> import torch
        >>> symmetrize(torch.tensor([[0.0, 3.0], [1.0, 0.0]]), block=1).tolist()
        [[0.0, 4.0], [4.0, 0.0]]
    """
    out = torch.empty_like(counts)
    for start in range(0, counts.shape[0], block):
        rows = slice(start, start + block)
        torch.add(counts[rows], counts[:, rows].T, out=out[rows])
    return out


def edge_threshold(counts: torch.Tensor, delta_edge: float | str) -> float:
    """The transition-count threshold for an edge.

    Args:
        counts: ``(L, L)`` landmark transition counts.
        delta_edge: a number, or ``"median"`` for the median of the non-zero counts
            (supplement D.2, used in ViZDoom).
    """
    if delta_edge == "median":
        nz = counts[counts > 0]
        return float(nz.median()) if nz.numel() else 0.0
    if isinstance(delta_edge, str):
        raise ValueError(f"delta_edge={delta_edge!r}: use a number or 'median'")
    return float(delta_edge)


def filter_edges(
    counts: torch.Tensor,
    valid: torch.Tensor,
    *,
    threshold: float,
    top_k: int | None = None,
    order: torch.Tensor | None = None,
    temporal_window: int | None = None,
    failures: torch.Tensor | None = None,
    max_failures: float = 1.0,
    inclusive: bool = False,
    sfs: torch.Tensor | None = None,
    min_sfs: float | None = None,
) -> torch.Tensor:
    """Boolean adjacency ``i -> j`` from transition counts and the paper's filters.

    An edge exists when ``counts[i, j] > threshold`` (``inclusive``: ``>=``, and ``> 0``), both
    landmarks are valid and ``i != j``; then

    * ``top_k``: each vertex keeps only its ``k`` outgoing edges with the most transitions
      (SGM's k-nearest filter, random spawn);
    * ``temporal_window``: keep only edges with ``|order[i] - order[j]| < temporal_window``
      where ``order`` is the landmarks' insertion order (fixed spawn, supplement D.3);
    * ``failures``: drop edges whose (decayed) failure count is ``>= max_failures``;
    * ``min_sfs`` (ours): drop edges whose landmarks' SFS ``sfs[i, j]`` is below it, i.e.
      transitions between places the SF says are far apart (counted after the agent was
      localised at one, lost its way, and re-localised at the other).

    Args:
        counts: ``(L, L)`` landmark transition counts.
        valid: ``(L,)`` bool mask of used landmark slots.
        threshold: an edge needs more than this many transitions.
        top_k: keep each vertex's ``k`` most frequent outgoing edges (``None``: all).
        order: ``(L,)`` insertion order of the landmarks (needed by ``temporal_window``).
        temporal_window: maximal insertion-order gap, exclusive (``None``: no limit).
        failures: ``(L, L)`` decayed failure counts (``None``: no failure filter).
        max_failures: an edge is dropped while its failure count is at least this.
        inclusive: keep counts equal to the threshold (the authors' code: at least the median).
        sfs: ``(L, L)`` SFS between the landmarks (needed by ``min_sfs``).
        min_sfs: an edge needs ``sfs[i, j] >= min_sfs`` (``None``: no SFS floor).

    Returns:
        ``(L, L)`` bool adjacency.

    Example:
        >>> import torch
        >>> counts = torch.tensor([[0.0, 3.0], [1.0, 0.0]])
        >>> filter_edges(counts, torch.ones(2, dtype=torch.bool), threshold=1.0).tolist()
        [[False, True], [False, False]]
    """
    L = counts.shape[0]
    eye = torch.eye(L, dtype=torch.bool, device=counts.device)
    kept = ((counts >= threshold) & (counts > 0)) if inclusive else (counts > threshold)
    adj = kept & valid.unsqueeze(0) & valid.unsqueeze(1) & ~eye
    if temporal_window is not None:
        if order is None:
            raise ValueError("temporal_window needs the landmarks' insertion order")
        gap = (order.unsqueeze(0) - order.unsqueeze(1)).abs()
        adj &= gap < temporal_window
    if failures is not None:
        adj &= failures < max_failures
    if min_sfs is not None:
        if sfs is None:
            raise ValueError("min_sfs needs the landmarks' SFS matrix (sfs=)")
        if sfs.shape != counts.shape:
            raise ValueError(f"sfs has shape {tuple(sfs.shape)}; expected the counts' {tuple(counts.shape)}")
        adj &= sfs >= min_sfs
    if top_k is not None and top_k < L:
        kth = counts.float().masked_fill(~adj, -1.0).topk(top_k, dim=1).indices
        keep = torch.zeros_like(adj)
        keep.scatter_(1, kth, True)
        adj &= keep
    return adj


def edge_weights(
    counts: torch.Tensor,
    adj: torch.Tensor,
    *,
    failures: torch.Tensor | None = None,
    failure_penalty: float = 0.0,
    rule: str = "neglog",
    penalty_above: float | None = None,
) -> torch.Tensor:
    """Edge weights, ``inf`` off-edge.

    ``rule="neglog"``: ``-log(N_ij / sum_j N_ij)`` (the authors' MiniGrid choice). The paper's
    ``exp(-N)`` underflows for large counts; the negative log of the empirical transition
    probability stays finite and is still smaller for frequent transitions.
    ``rule="inverse"``: ``1 / N_ij`` (the authors' ViZDoom code).

    Failures: with ``penalty_above=None``, ``failure_penalty * failures[i, j]`` is added; with a
    number, ``failure_penalty`` is added once to every edge whose failure count is above it (the
    authors' code adds the landmark capacity to edges with more than one failure).

    Example:
        >>> import torch
        >>> counts = torch.tensor([[0.0, 4.0], [2.0, 0.0]])
        >>> adj = counts > 0
        >>> edge_weights(counts, adj, rule="inverse").tolist()
        [[inf, 0.25], [0.5, inf]]
        >>> edge_weights(counts, adj, rule="inverse", failures=torch.tensor([[0.0, 2.0], [1.0, 0.0]]),
        ...              failure_penalty=10.0, penalty_above=1.0).tolist()
        [[inf, 10.25], [0.5, inf]]
    """
    if rule not in ("neglog", "inverse"):
        raise ValueError(f"edge weight rule={rule!r}: use 'neglog' or 'inverse'")
    c = counts.float() * adj
    if rule == "inverse":
        w = c.clamp_min_(1.0).reciprocal_()
    else:
        row = c.sum(dim=1, keepdim=True).clamp_min(1e-12)
        w = c.div_(row).clamp_min_(1e-12).log_().neg_()
    if failures is not None and failure_penalty:
        if penalty_above is None:
            w = w + failure_penalty * failures
        else:
            w = w + failure_penalty * (failures > penalty_above).float()
    return w.clamp_min_(0.0).masked_fill_(~adj, float("inf"))


_CHOICES = {
    "replace": ("least_visited", "redundant"),
    "candidate_order": ("newest", "novel"),
    "temporal_order": ("insertion", "slot"),
    "weight_rule": ("neglog", "inverse"),
    "failure_rule": ("remove", "penalty"),
}


def _check_options(*, capacity: int, delta_add: float, delta_edge: float | str, n_cand: int, **choices: str) -> None:
    """Raise ``ValueError`` for an invalid :class:`LandmarkGraph` option."""
    for name, value in choices.items():
        if value not in _CHOICES[name]:
            raise ValueError(f"{name}={value!r}: use {' or '.join(map(repr, _CHOICES[name]))}")
    if capacity < 1:
        raise ValueError(f"capacity={capacity} must be >= 1")
    if not -1.0 <= delta_add <= 1.0:
        raise ValueError(f"delta_add={delta_add} must be a cosine similarity in [-1, 1]")
    if not isinstance(delta_edge, str) and delta_edge < 0:
        raise ValueError(f"delta_edge={delta_edge} must be >= 0 or 'median'")
    edge_threshold(torch.zeros(1, 1), delta_edge)  # validates strings
    if n_cand < 1:
        raise ValueError(f"n_cand={n_cand} must be >= 1")


class LandmarkGraph(nn.Module):
    """Fixed-capacity landmark graph with candidate buffer, edges and planning tables.

    The buffers (landmark observations and SFs, visits, transition and failure counts,
    adjacency, next-hop and hop tables, candidate ring buffer) checkpoint with
    ``state_dict``. Edges are formed by :meth:`rebuild` from the transition counts
    recorded by :meth:`record`, filtered by :func:`filter_edges` and weighted by
    :func:`edge_weights`.

    Args:
        capacity: maximum number of landmarks (10 FourRoom, 30 MultiRoom, 2500/5000 ViZDoom).
        obs_shape: shape of a stored landmark observation.
        sf_dim: width of the successor features.
        obs_dtype: dtype of stored observations.
        delta_add: a state is a candidate when its best SFS to the landmarks is below this.
        delta_edge: transition-count threshold, or ``"median"``.
        n_cand: at most this many candidates are added per ``add_candidates`` call.
        candidate_capacity: size of the candidate ring buffer kept between additions.
        top_k: keep each vertex's top-k edges (``None`` disables).
        temporal_filter: keep edges between landmarks added at similar times, with window
            ``max(int(temporal_fraction * |L|), temporal_min)``.
        temporal_fraction: see ``temporal_filter``.
        temporal_min: see ``temporal_filter``.
        symmetric: symmetrise transition counts before thresholding (ViZDoom).
        max_failures: an edge is removed while its decayed failure count is at least this.
        failure_penalty: weight added per failure to an edge that is kept.
        failure_decay: with ``failure_rule="remove"``, failure counts are multiplied by this at
            every rebuild; with ``"penalty"``, this is subtracted from them (floored at 0), as in
            the authors' code (0.25 per rebuild every 20K steps: a failure fades in ~80K steps).
        failure_rule: ``"remove"`` (ours): an edge is left out while its decayed failure count is
            at least ``max_failures``; ``"penalty"`` (the authors' code): an edge whose failure
            count is above ``max_failures`` stays, with the landmark capacity added to its weight.
        inclusive_threshold: an edge needs at least ``delta_edge`` transitions (the authors'
            code, ``>=`` the median) rather than more than it (ours, ``>``).
        temporal_order: what ``temporal_filter`` compares: ``"insertion"`` (ours: the order the
            landmarks were added in, exclusive window) or ``"slot"`` (the authors' code: the
            landmarks' storage indices, inclusive window; a replaced landmark keeps its slot).
        weight_rule: ``"neglog"`` (``-log`` transition probability) or ``"inverse"`` (``1 / N``,
            the authors' ViZDoom code); see :func:`edge_weights`.
        min_edge_sfs: ours: an edge also needs its two landmarks' SFS to be at least this
            (``None``: no floor, the paper and the authors' configs); see :func:`filter_edges`.
        replace: which landmark a new one replaces when the graph is full:
            ``"least_visited"`` (the authors' code) or ``"redundant"`` (ours: the landmark
            with the highest SFS to another landmark, so that frontier landmarks, which are
            new and so rarely visited, are not the first to go).
        candidate_order: which buffered candidates :meth:`add_candidates` tries first:
            ``"newest"`` (the latest exploration at the frontier) or ``"novel"`` (ours: the
            candidate least similar to every landmark, re-evaluated after each addition,
            i.e. farthest-point selection in SFS; with one addition per ``N_add`` steps it
            spends the landmark budget on the least-covered place seen in that window).

    Example:
        >>> import torch
        >>> g = LandmarkGraph(capacity=4, obs_shape=(2,), sf_dim=2, delta_edge=0)
        >>> g.add(torch.zeros(2, 2, dtype=torch.uint8), torch.eye(2))
        tensor([0, 1])
        >>> g.record(landmark=torch.tensor([0, 1]), localized=torch.tensor([True, True]),
        ...          transition_from=torch.tensor([-1, 0]))
        >>> g.rebuild()
        >>> g.adjacency[:2, :2].tolist(), int(g.next_hop[0, 1])
        ([[False, True], [False, False]], 1)
    """

    def __init__(
        self,
        *,
        capacity: int,
        obs_shape: Sequence[int],
        sf_dim: int,
        obs_dtype: torch.dtype = torch.uint8,
        delta_add: float = 0.99,
        delta_edge: float | str = 1.0,
        n_cand: int = 1,
        candidate_capacity: int = 256,
        top_k: int | None = None,
        temporal_filter: bool = False,
        temporal_fraction: float = 0.1,
        temporal_min: int = 10,
        symmetric: bool = False,
        max_failures: float = 1.0,
        failure_penalty: float = 0.0,
        failure_decay: float = 0.25,
        replace: str = "least_visited",
        candidate_order: str = "newest",
        failure_rule: str = "remove",
        inclusive_threshold: bool = False,
        temporal_order: str = "insertion",
        weight_rule: str = "neglog",
        min_edge_sfs: float | None = None,
    ) -> None:
        super().__init__()
        if min_edge_sfs is not None and (isinstance(min_edge_sfs, bool) or not isinstance(min_edge_sfs, (int, float))
                                         or not -1.0 <= min_edge_sfs <= 1.0):
            raise ValueError(f"min_edge_sfs={min_edge_sfs!r}: an SFS (cosine) in [-1, 1], or None (no floor)")
        self.min_edge_sfs = min_edge_sfs
        _check_options(capacity=capacity, delta_add=delta_add, delta_edge=delta_edge, n_cand=n_cand,
                       replace=replace, candidate_order=candidate_order, failure_rule=failure_rule,
                       temporal_order=temporal_order, weight_rule=weight_rule)
        self.failure_rule = failure_rule
        self.inclusive_threshold = inclusive_threshold
        self.temporal_order = temporal_order
        self.weight_rule = weight_rule
        self.candidate_order = candidate_order
        self.replace = replace
        self.capacity = capacity
        self.obs_shape = tuple(obs_shape)
        self.sf_dim = sf_dim
        self.delta_add = delta_add
        self.delta_edge = delta_edge
        self.n_cand = n_cand
        self.top_k = top_k
        self.temporal_filter = temporal_filter
        self.temporal_fraction = temporal_fraction
        self.temporal_min = temporal_min
        self.symmetric = symmetric
        self.max_failures = max_failures
        self.failure_penalty = failure_penalty
        self.failure_decay = failure_decay
        C = capacity
        self.register_buffer("obs", torch.zeros(C, *self.obs_shape, dtype=obs_dtype))
        self.register_buffer("sf", torch.zeros(C, sf_dim))
        self.register_buffer("valid", torch.zeros(C, dtype=torch.bool))
        self.register_buffer("visits", torch.zeros(C))
        self.register_buffer("counts", torch.zeros(C, C))
        self.register_buffer("failures", torch.zeros(C, C))
        self.register_buffer("order", torch.zeros(C, dtype=torch.long))
        self.register_buffer("adjacency", torch.zeros(C, C, dtype=torch.bool))
        # the edge weights the plans use (inf: no edge), and a counter that changes whenever they
        # or the landmark set change: each process's path cache is valid for one value of it
        self.register_buffer("edge_weight", torch.full((C, C), float("inf")))
        self.register_buffer("tables_version", torch.zeros((), dtype=torch.long))
        self.register_buffer("next_order", torch.zeros((), dtype=torch.long))
        # Candidate ring buffer (learner side, checkpointed with the graph).
        K = candidate_capacity
        self.register_buffer("cand_obs", torch.zeros(K, *self.obs_shape, dtype=obs_dtype))
        self.register_buffer("cand_seen", torch.zeros((), dtype=torch.long))
        self._paths: ShortestPaths | None = None
        self._paths_version = -1
        self._register_load_state_dict_pre_hook(self._upgrade_state_dict)

    # ------------------------------------------------------------------ read side
    @property
    def num_landmarks(self) -> torch.Tensor:
        return self.valid.sum()

    def localize(self, state_sf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SFS of B normalised state SFs to every landmark slot, ``(B, C)`` (-inf unused)."""
        s = masked_sfs(state_sf, self.sf, self.valid)
        best, idx = s.max(dim=1)
        return s, idx

    def paths(self) -> ShortestPaths:
        """The shortest paths over the current edge weights, computed on demand and cached
        until the next :meth:`rebuild` or :meth:`add` (or a load of other buffers)."""
        version = int(self.tables_version)
        if self._paths is None or self._paths_version != version:
            self._paths = ShortestPaths(self.edge_weight, self.valid)
            self._paths_version = version
        return self._paths

    def next_hop_at(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The landmark after ``source`` on the shortest path to ``target``, elementwise
        (``target`` itself if adjacent, ``source`` if equal, -1 if unreachable or unused)."""
        return self.paths().next_hop(source, target)

    def hops_at(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Edges on the shortest path ``source -> target``, elementwise (-1: unreachable)."""
        return self.paths().hops(source, target)

    def reachable(self, source: torch.Tensor) -> torch.Tensor:
        """``(B, C)`` mask of landmarks reachable from each source landmark (-1: none)."""
        return self.paths().reachable(source)

    @property
    def next_hop(self) -> torch.Tensor:
        """The full ``(C, C)`` next-hop table: ``next_hop[s, t]`` as :meth:`next_hop_at`.

        Computes every column (one Dijkstra per landmark slot): for inspection and small
        graphs; planning reads single entries with :meth:`next_hop_at`.
        """
        return self.paths().tables()[0].to(self.edge_weight.device)

    @property
    def hops(self) -> torch.Tensor:
        """The full ``(C, C)`` hop-count table (see :attr:`next_hop`)."""
        return self.paths().tables()[1].to(self.edge_weight.device)

    # ----------------------------------------------------------------- write side
    def _tables_changed(self) -> None:
        self.tables_version += 1

    def _upgrade_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                            error_msgs) -> None:
        """Load hook: checkpoints that stored full ``next_hop``/``hops`` tables instead of the
        edge weights get their weights back from their counts and adjacency."""
        self._paths = None
        for key in ("next_hop", "hops"):
            state_dict.pop(prefix + key, None)
        if prefix + "edge_weight" not in state_dict and prefix + "counts" in state_dict:
            counts = state_dict[prefix + "counts"]
            if self.symmetric:
                counts = symmetrize(counts)
            failures = state_dict.get(prefix + "failures", torch.zeros_like(counts))
            state_dict[prefix + "edge_weight"] = self._edge_weights(counts, state_dict[prefix + "adjacency"],
                                                                    failures=failures)
            state_dict.setdefault(prefix + "tables_version", torch.ones((), dtype=torch.long))

    def add(self, obs: torch.Tensor, sf: torch.Tensor) -> torch.Tensor:
        """Insert landmarks (no threshold check); a full graph replaces one (see ``replace``).

        Returns the slot indices used.
        """
        if obs.shape[1:] != self.obs.shape[1:]:
            raise ValueError(
                f"landmark observations must have shape (N, {', '.join(map(str, self.obs_shape))}); "
                f"got {tuple(obs.shape)}"
            )
        slots = []
        for o, f in zip(obs, sf):
            free = (~self.valid).nonzero()
            if free.numel():
                i = int(free[0])
            elif self.replace == "least_visited":
                i = int(self.visits.argmin())
            else:  # "redundant": the landmark most similar to another one
                sim = masked_sfs(self.sf, self.sf, self.valid)
                sim.fill_diagonal_(float("-inf"))
                i = int(sim.max(dim=1).values.argmax())
            self.obs[i] = o
            self.sf[i] = f
            self.valid[i] = True
            self.visits[i] = 0.0
            self.counts[i].zero_()
            self.counts[:, i].zero_()
            self.failures[i].zero_()
            self.failures[:, i].zero_()
            self.adjacency[i].zero_()
            self.adjacency[:, i].zero_()
            self.edge_weight[i] = float("inf")
            self.edge_weight[:, i] = float("inf")
            self.order[i] = self.next_order
            self.next_order += 1
            slots.append(i)
        if slots:
            self._tables_changed()
        return torch.tensor(slots, dtype=torch.long)

    def offer_candidates(self, obs: torch.Tensor) -> None:
        """Append candidate observations (states whose best SFS is below ``delta_add``) to a
        ring buffer; when it is full the oldest candidates are overwritten."""
        K = self.cand_obs.shape[0]
        obs = obs[-K:]
        n = obs.shape[0]
        if n == 0:
            return
        start = int(self.cand_seen) % K
        idx = (torch.arange(n) + start) % K
        self.cand_obs[idx] = obs.to(self.cand_obs.dtype)
        self.cand_seen += n

    def add_candidates(self, sf_fn: Callable[[torch.Tensor], torch.Tensor]) -> int:
        """Re-check buffered candidates against the current landmarks (including ones added
        in this call) and add up to ``n_cand`` that are still below ``delta_add``, trying
        them newest first (``candidate_order="newest"``: the latest candidates come from the
        latest exploration at the frontier) or least similar first (``"novel"``).

        ``sf_fn`` maps observations to normalised state SFs with the current network.
        Returns the number of landmarks added; the candidate buffer is emptied.
        """
        K = self.cand_obs.shape[0]
        seen = int(self.cand_seen)
        n = min(seen, K)
        if n == 0:
            return 0
        newest_first = (seen - 1 - torch.arange(n)) % K
        cands = self.cand_obs[newest_first]
        with torch.no_grad():
            cand_sf = sf_fn(cands)
        added = 0
        if self.candidate_order == "novel":
            left = torch.ones(n, dtype=torch.bool)
            while added < self.n_cand and left.any():
                if self.valid.any():
                    best = masked_sfs(cand_sf, self.sf, self.valid).max(dim=1).values
                else:
                    best = torch.full((n,), -1.0)
                best = best.masked_fill(~left, float("inf"))
                i = int(best.argmin())  # ties: the newest (lowest index)
                if best[i] >= self.delta_add:
                    break
                self.add(cands[i : i + 1], cand_sf[i : i + 1])
                left[i] = False
                added += 1
            self.cand_seen.zero_()
            return added
        for o, f in zip(cands, cand_sf):
            if added >= self.n_cand:
                break
            if self.valid.any():
                best = masked_sfs(f.unsqueeze(0), self.sf, self.valid).max()
                if best >= self.delta_add:
                    continue
            self.add(o.unsqueeze(0), f.unsqueeze(0))
            added += 1
        self.cand_seen.zero_()
        return added

    def refresh_sf(self, sf_fn: Callable[[torch.Tensor], torch.Tensor], batch_size: int = 512) -> None:
        """Recompute the landmarks' normalised SFs from their stored observations."""
        idx = self.valid.nonzero().squeeze(1)
        with torch.no_grad():
            for start in range(0, idx.numel(), batch_size):
                sl = idx[start : start + batch_size]
                self.sf[sl] = sf_fn(self.obs[sl])

    def record(
        self,
        *,
        landmark: torch.Tensor,
        localized: torch.Tensor,
        transition_from: torch.Tensor | None = None,
        transition_mask: torch.Tensor | None = None,
        failed_edges: torch.Tensor | None = None,
    ) -> None:
        """Count visits, landmark transitions and traversal failures from collected steps.

        Args:
            landmark: ``(N,)`` localised landmark of each step.
            localized: ``(N,)`` bool, whether the step was localised.
            transition_from: ``(N,)`` previous localised landmark (-1 if none); a transition
                ``from -> landmark`` is counted when both are valid and differ.
            transition_mask: ``(N,)`` bool, restricts which steps may form transitions
                (e.g. random-policy steps only).
            failed_edges: ``(N, 2)`` edges the navigation policy failed to traverse
                (rows with -1 are ignored).
        """
        landmark = landmark.reshape(-1)
        localized = localized.reshape(-1)
        ok = localized & (landmark >= 0)
        self.visits.index_add_(0, landmark[ok], torch.ones(int(ok.sum())))
        if transition_from is not None:
            src = transition_from.reshape(-1)
            m = ok & (src >= 0) & (src != landmark)
            if transition_mask is not None:
                m &= transition_mask.reshape(-1)
            C = self.capacity
            flat = src[m] * C + landmark[m]
            self.counts.view(-1).index_add_(0, flat, torch.ones(flat.numel()))
        if failed_edges is not None:
            e = failed_edges.reshape(-1, 2)
            e = e[(e >= 0).all(dim=1)]
            if e.numel():
                self.failures.view(-1).index_add_(0, e[:, 0] * self.capacity + e[:, 1], torch.ones(e.shape[0]))

    def rebuild(self) -> None:
        """Form edges from counts and filters, recompute the planning tables, then decay the
        failure counts (``failures *= failure_decay``).

        The failure filter reads the counts as they are *before* this call's decay: the
        failures recorded since the previous rebuild plus the older ones, already decayed by
        it. A rebuild outside the training schedule (e.g. of a loaded checkpoint before an
        evaluation) therefore changes the edges even under an unchanged config: it applies
        the failures recorded after the last scheduled rebuild, and restores the edges that
        rebuild cut for failures whose decayed count is now below ``max_failures``.
        """
        counts = symmetrize(self.counts) if self.symmetric else self.counts
        valid = self.valid
        n = int(valid.sum())
        thr = edge_threshold(counts if n == self.capacity else counts[valid][:, valid], self.delta_edge)
        window, order = None, self.order
        if self.temporal_filter:
            window = max(int(self.temporal_fraction * n), self.temporal_min)
            if self.temporal_order == "slot":  # |i - j| <= window over storage indices
                order, window = torch.arange(self.capacity, device=counts.device), window + 1
        removing = self.failure_rule == "remove"
        adj = filter_edges(
            counts,
            valid,
            threshold=thr,
            top_k=self.top_k,
            order=order,
            temporal_window=window,
            failures=self.failures if removing else None,
            max_failures=self.max_failures,
            inclusive=self.inclusive_threshold,
            sfs=sfs(self.sf, self.sf) if self.min_edge_sfs is not None else None,
            min_sfs=self.min_edge_sfs,
        )
        self.adjacency.copy_(adj)
        self.edge_weight.copy_(self._edge_weights(counts, adj))
        self._tables_changed()
        if removing:
            self.failures.mul_(self.failure_decay)
        else:
            self.failures.sub_(self.failure_decay).clamp_(min=0.0)

    def _edge_weights(self, counts: torch.Tensor, adj: torch.Tensor,
                      failures: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`edge_weights` under this graph's weight and failure rules."""
        failures = self.failures if failures is None else failures
        if self.failure_rule == "penalty":
            return edge_weights(counts, adj, failures=failures, failure_penalty=float(self.capacity),
                                rule=self.weight_rule, penalty_above=self.max_failures)
        return edge_weights(counts, adj, failures=failures, failure_penalty=self.failure_penalty,
                            rule=self.weight_rule)

    def planning_tables(self, banned: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Next-hop and hop-count tables over the edge weights of the last :meth:`rebuild`.

        Args:
            banned: ``(C, C)`` edges to leave out (e.g. an evaluation episode's failed hops),
                as a bool mask or as counts (an edge with a count above 0 is removed);
                ``None``: the graph's own tables.

        Returns:
            ``(next_hop, hops)``, both ``(C, C)`` long, ``-1`` where unreachable or unused.
        """
        if banned is None:
            nh, hops = self.paths().tables()
            return nh.clone(), hops.clone()
        w = self.edge_weight.masked_fill(banned > 0, float("inf"))
        nh, hops = next_hop_tables(w)
        nh[~self.valid] = -1
        hops[~self.valid] = -1
        return nh, hops

    # -------------------------------------------------------------------- export
    def to_networkx(self) -> nx.DiGraph:
        """The current graph as a ``networkx.DiGraph`` (nodes: slot ids with visits/order,
        edges: adjacency with transition counts and failure counts)."""
        g = nx.DiGraph()
        for i in self.valid.nonzero().squeeze(1).tolist():
            g.add_node(i, visits=float(self.visits[i]), order=int(self.order[i]))
        src, dst = self.adjacency.nonzero(as_tuple=True)
        for i, j in zip(src.tolist(), dst.tolist()):
            g.add_edge(i, j, count=float(self.counts[i, j]), failures=float(self.failures[i, j]))
        return g
