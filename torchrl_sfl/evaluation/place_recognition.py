"""Place recognition without RL: does a feature map find a view of the same place?

SFL links a goal view to the landmark whose features are most similar (Hoang et al. 2021,
section 3; in ViZDoom with SPTM's frozen retrieval features). Whether that works depends on
the features alone, and can be measured without training an agent: on one map, collect a
**memory** of views along a uniform-random-action trajectory, render **query** views at
random free poses near that trajectory, retrieve for every query its most similar memory
view, and compare the true positions.

The pieces are small pure functions:

* :func:`collect_memory` and :func:`sample_queries` drive a
  :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` and return :class:`Views`: single frames,
  frame stacks as indices into them, and the true pose of every view.
* :func:`extract_features` runs an extractor over views: any callable
  ``obs_uint8 (N, C, H, W) -> (N, D) float``, where ``C = frame_stack * channels`` as
  :func:`~torchrl_sfl.envs.vizdoom.make_vizdoom_env` stacks frames. An extractor with
  ``reads = "pose"`` (:class:`OracleExtractor`) gets the poses instead. Extractors here:
  :class:`OracleExtractor`, :func:`encoder_extractor` (any per-frame ViZDoom encoder, e.g. a
  random-init :class:`~torchrl_sfl.modules.vizdoom_encoder.ViZDoomEncoder` or the online
  encoder of a checkpoint, :func:`encoder_from_checkpoint`) and :class:`PixelExtractor`.
* :func:`similarity_matrix` (standardised dot product, as SFL compares SPTM features, or
  cosine), :func:`pairwise_distances` (geodesic on the map's free-space grid, or Euclidean)
  and :func:`place_recognition_scores` / :func:`scores_from_similarity` (fraction of queries
  whose retrieved view lies within ``radius``, median error, Spearman correlation).

Frame stacks: a memory view is the stack of the last ``frame_stack`` frames of the
trajectory, padded at an episode start with copies of its first frame (what ``CatFrames``
does in the env pipeline); a query is one frame repeated ``frame_stack`` times, as the env
builds goal observations (:class:`~torchrl_sfl.transforms.frames.GoalFrameStack`). So queries
compare to memory exactly as SFL's goals compare to its landmarks.

Example:
    >>> import torch
    >>> f = torch.eye(3)
    >>> pos = torch.tensor([[0.0, 0.0], [200.0, 0.0], [400.0, 0.0]])
    >>> s = place_recognition_scores(f, f, pos, pos)
    >>> s["within"], s["median_error"], s["distance"]
    (1.0, 0.0, 'euclidean')
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "GRAY_WEIGHTS",
    "HELD_OUT_MAZE",
    "OracleExtractor",
    "PixelExtractor",
    "Views",
    "collect_memory",
    "encoder_extractor",
    "encoder_from_checkpoint",
    "pretrained_extractor",
    "extract_features",
    "pairwise_distances",
    "place_recognition_scores",
    "sample_queries",
    "scores_from_similarity",
    "seen_heading_bound",
    "similarity_matrix",
    "to_frame_format",
]

#: The unseen generated maze of the benchmark (:func:`~torchrl_sfl.envs.mazes.generate_maze`
#: arguments). Its seed is used nowhere else; a pretraining data source must exclude it.
HELD_OUT_MAZE: dict = dict(rows=9, cols=9, cell_size=128.0, loops=0.2, seed=20_005)

#: RGB -> gray weights matching ViZDoom's ``GRAY8`` screen format (measured: within one
#: intensity level of the engine's own grayscale frames at the same poses).
GRAY_WEIGHTS: tuple[float, float, float] = (0.21, 0.72, 0.07)


# ----------------------------------------------------------------------------------------
# Views
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Views:
    """Views of one map: frames, frame stacks and true poses.

    Attributes:
        frames: ``(T, C, H, W)`` uint8 single frames as the env renders them.
        stacks: ``(N, frame_stack)`` int64 indices into ``frames``, oldest first: view ``i``
            is ``frames[stacks[i]]`` concatenated along channels.
        pose: ``(N, 3)`` float32 true pose ``[x, y, angle]`` of each view (of its newest frame).

    Example:
        >>> import torch
        >>> v = Views(torch.zeros(2, 1, 4, 4, dtype=torch.uint8), torch.tensor([[0, 0], [0, 1]]),
        ...           torch.zeros(2, 3))
        >>> len(v), v.frame_stack, v.observations().shape
        (2, 2, torch.Size([2, 2, 4, 4]))
    """

    frames: torch.Tensor
    stacks: torch.Tensor
    pose: torch.Tensor

    def __post_init__(self) -> None:
        if self.frames.ndim != 4 or self.frames.dtype != torch.uint8:
            raise ValueError(f"frames must be uint8 (T, C, H, W); got {self.frames.dtype} {tuple(self.frames.shape)}")
        if self.stacks.ndim != 2 or self.stacks.shape[1] < 1:
            raise ValueError(f"stacks must be (N, frame_stack) indices; got {tuple(self.stacks.shape)}")
        if self.pose.shape != (self.stacks.shape[0], 3):
            raise ValueError(f"pose must be (N, 3) with N = {self.stacks.shape[0]} views; got {tuple(self.pose.shape)}")
        if self.stacks.numel() and (int(self.stacks.min()) < 0 or int(self.stacks.max()) >= len(self.frames)):
            raise ValueError(f"stacks index frames outside 0..{len(self.frames) - 1}")

    def __len__(self) -> int:
        return int(self.stacks.shape[0])

    @property
    def frame_stack(self) -> int:
        return int(self.stacks.shape[1])

    def newest_frames(self) -> "Views":
        """The same views with each stack replaced by its newest frame repeated (a diagnostic:
        memory views built like queries)."""
        return Views(self.frames, self.stacks[:, -1:].repeat(1, self.frame_stack), self.pose)

    def observations(self, index: torch.Tensor | slice | None = None) -> torch.Tensor:
        """Stacked observations ``(n, frame_stack * C, H, W)`` uint8 of views ``index`` (all by default)."""
        st = self.stacks if index is None else self.stacks[index]
        obs = self.frames[st.reshape(-1)]
        return obs.reshape(st.shape[0], st.shape[1] * self.frames.shape[1], *self.frames.shape[2:])


def _base_env(env):
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    base = getattr(env, "base_env", env)
    if not isinstance(base, ViZDoomGoalEnv):
        raise ValueError(f"env must be a ViZDoomGoalEnv (or a TransformedEnv around one); got {type(env).__name__}")
    return base


def _check_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}={value!r} must be an int >= {minimum}")
    return int(value)


def _free_pose(geometry, cells: np.ndarray, grid, rng: np.random.Generator, player_radius: float):
    """A uniform pose in a uniformly chosen cell of ``cells``, at integer coordinates (as ``warp``)."""
    for _ in range(100):
        c = cells[rng.integers(len(cells))]
        centre = grid.cell_to_world(c)
        for _ in range(20):
            xy = centre + (rng.random(2) - 0.5) * grid.resolution
            x, y = float(math.trunc(xy[0])), float(math.trunc(xy[1]))
            if geometry.is_free(x, y, player_radius):
                return x, y, float(rng.uniform(0.0, 360.0))
    raise ValueError("found no free pose in 100 cells: the map's free space is too thin for the player")


def _stack_indices(episode_of: list[int], frame_stack: int) -> torch.Tensor:
    """``(T, frame_stack)`` indices of the last frames of each step within its episode, padded
    with the episode's first frame (as ``CatFrames`` pads at reset)."""
    idx = np.zeros((len(episode_of), frame_stack), np.int64)
    start = 0
    for t, ep in enumerate(episode_of):
        if t > 0 and ep != episode_of[t - 1]:
            start = t
        idx[t] = np.maximum(np.arange(t - frame_stack + 1, t + 1), start)
    return torch.from_numpy(idx)


def collect_memory(env, steps: int, seed: int, *, frame_stack: int = 4, episodes: int = 1) -> Views:
    """Views and true poses along a uniform-random-action exploration trajectory.

    Each of ``episodes`` episodes starts at a uniform free pose of the map's largest free
    component (seeded) and takes uniform random actions over the env's seven actions; the
    ``steps`` views (the reset frame and the frame after every action) are split evenly
    between them. If the env ends an episode early (``max_steps``, or the map's own exit),
    the trajectory goes on from the pose it reached, as a new frame stack.

    Args:
        env: a :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` (a ``TransformedEnv`` around
            one is unwrapped: stacks are built here).
        steps: number of memory views (>= 1).
        seed: seed of the start poses and the actions.
        frame_stack: frames per view (>= 1; SFL 4).
        episodes: random starts (1 <= episodes <= steps).

    Returns:
        :class:`Views` with ``steps`` views.
    """
    from tensordict import TensorDict

    base = _base_env(env)
    steps = _check_count("steps", steps)
    frame_stack = _check_count("frame_stack", frame_stack)
    episodes = _check_count("episodes", episodes)
    if episodes > steps:
        raise ValueError(f"episodes={episodes} must be <= steps={steps} (every episode needs a view)")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    geo = base.geometry
    grid = geo.occupancy(8.0, base.player_radius)
    cells = np.argwhere(grid.largest_component())
    n_actions = int(base.action_spec.n)
    sizes = [steps // episodes + (1 if e < steps % episodes else 0) for e in range(episodes)]
    frames, poses, episode_of = [], [], []
    stack_id = 0
    for size in sizes:
        start = torch.tensor(_free_pose(geo, cells, grid, rng, base.player_radius), dtype=torch.float32)
        td = base.reset(TensorDict({base.start_key: start}, batch_size=[]))
        frames.append(td["pixels"])
        poses.append(td["pose"])
        episode_of.append(stack_id)
        for _ in range(size - 1):
            action = torch.tensor(int(rng.integers(n_actions)))
            nxt = base.step(TensorDict({"action": action}, batch_size=[]))["next"]
            frames.append(nxt["pixels"])
            poses.append(nxt["pose"])
            episode_of.append(stack_id)
            if bool(nxt["done"]):  # go on from here, as a new stack
                stack_id += 1
                td = base.reset(TensorDict({base.start_key: nxt["pose"].clone()}, batch_size=[]))
        stack_id += 1
    return Views(torch.stack(frames), _stack_indices(episode_of, frame_stack), torch.stack(poses).float())


def sample_queries(
    env,
    n: int,
    seed: int,
    *,
    frame_stack: int = 4,
    memory: Views | None = None,
    max_dist: float | None = None,
    resolution: float = 8.0,
    heading_jitter: float | None = None,
) -> tuple[Views, float]:
    """Query views rendered at random free poses (the env's goal frame at each pose).

    Positions are uniform over the free cells of the map's largest component on a
    ``resolution`` grid (then uniform within the cell, at integer coordinates, checked free
    for the player); the heading is uniform. With ``memory`` and ``max_dist`` only cells
    within ``max_dist`` map units (geodesic, on the grid) of a memory position are used, so
    that every query has a memory view nearby: the benchmark then measures recognition, not
    the coverage of the exploration trajectory (reported separately).

    With ``heading_jitter`` (degrees, with ``memory``) a query faces the way the memory view
    nearest to its position faced (straight-line distance), plus a uniform offset within
    ``+-heading_jitter``: a view of a place can only be recognised from views that saw the same
    things, and a short random trajectory sees most places from one or two headings only. The
    uniform heading (the default) asks for recognition whatever the memory saw.

    Each query is rendered by ``env.reset`` with the query pose as start and goal: its
    ``"goal_pixels"`` frame, repeated ``frame_stack`` times (as the env's goal observations).

    Args:
        env: a :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` (or a wrapper around one).
        n: number of queries (>= 1).
        seed: seed of the poses.
        frame_stack: copies of the frame per query (the memory's frame stack).
        memory: the memory the queries must lie near (optional).
        max_dist: reach in map units (> 0), with ``memory``.
        resolution: grid resolution of free space and reach (map units).
        heading_jitter: the queries' heading from the nearest memory view, within this many
            degrees (``None``: uniform).

    Returns:
        ``(queries, coverage)``: :class:`Views` of ``n`` queries and the fraction of the
        component's free cells that lie within reach (1.0 without ``memory``).
    """
    from tensordict import TensorDict

    base = _base_env(env)
    n = _check_count("n", n)
    frame_stack = _check_count("frame_stack", frame_stack)
    if (memory is None) != (max_dist is None):
        raise ValueError("pass memory=... and max_dist=... together (queries within max_dist of the memory)")
    if max_dist is not None and not max_dist > 0:
        raise ValueError(f"max_dist={max_dist!r} must be > 0 map units")
    if heading_jitter is not None and (memory is None or not 0 <= heading_jitter <= 180):
        raise ValueError(f"heading_jitter={heading_jitter!r} needs memory=... and a value in [0, 180] degrees")
    geo = base.geometry
    grid = geo.occupancy(float(resolution), base.player_radius)
    ok = grid.largest_component()
    total = int(ok.sum())
    if memory is not None:
        reach = _nearest_source_distance(grid, memory.pose[:, :2].numpy())
        ok = ok & (reach <= float(max_dist))
    cells = np.argwhere(ok)
    if len(cells) == 0:
        raise ValueError(f"no free cell lies within max_dist={max_dist} of the memory; raise max_dist")
    coverage = len(cells) / max(total, 1)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    turn = np.random.default_rng(np.random.SeedSequence([int(seed), 3]))  # its own stream: the same positions
    frames, poses = [], []
    for _ in range(n):
        x, y, heading = _free_pose(geo, cells, grid, rng, base.player_radius)
        if heading_jitter is not None:  # face as the nearest memory view did
            near = int(((memory.pose[:, :2] - torch.tensor([x, y])) ** 2).sum(-1).argmin())
            heading = (float(memory.pose[near, 2]) + turn.uniform(-heading_jitter, heading_jitter)) % 360.0
        pose = torch.tensor([x, y, heading], dtype=torch.float32)
        td = base.reset(TensorDict({base.start_key: pose, base.goal_key: pose}, batch_size=[]))
        frames.append(td["goal_pixels"])
        poses.append(td[base.goal_key])
    stacks = torch.arange(n).repeat_interleave(frame_stack).reshape(n, frame_stack)
    return Views(torch.stack(frames), stacks, torch.stack(poses).float()), coverage


# ----------------------------------------------------------------------------------------
# Distances
# ----------------------------------------------------------------------------------------
def _grid_graph(grid):
    """The grid's 16-neighbourhood moves as a sparse matrix (cached on the grid)."""
    g = getattr(grid, "_csr", None)
    if g is None:
        from scipy.sparse import csr_matrix

        from torchrl_sfl.envs.occupancy import grid_adjacency

        ny, nx = grid.free.shape
        adj = grid_adjacency(grid)
        rows = np.repeat(np.arange(ny * nx), [len(a) for a in adj])
        cols = np.array([j for a in adj for j, _ in a], dtype=np.int64)
        vals = np.array([w for a in adj for _, w in a], dtype=float)
        g = csr_matrix((vals, (rows, cols)), shape=(ny * nx, ny * nx))
        grid._csr = g
    return g


def _cells(grid, xy: np.ndarray) -> np.ndarray:
    """Flat free-cell index of positions ``(N, 2)``: the cell under each, or its nearest free cell."""
    nearest = getattr(grid, "_nearest_free", None)
    if nearest is None:
        from scipy import ndimage

        ny, nx = grid.free.shape
        _, (iy, ix) = ndimage.distance_transform_edt(~grid.free, return_indices=True)
        nearest = (iy * nx + ix).ravel()
        grid._nearest_free = nearest
    ny, nx = grid.free.shape
    c = grid.world_to_cell(np.asarray(xy, float).reshape(-1, 2))
    iy, ix = np.clip(c[:, 0], 0, ny - 1), np.clip(c[:, 1], 0, nx - 1)
    return nearest[iy * nx + ix]


def _nearest_source_distance(grid, xy: np.ndarray) -> np.ndarray:
    """Per grid cell, the geodesic distance to the nearest of positions ``xy`` (``(ny, nx)``)."""
    from scipy.sparse.csgraph import dijkstra

    src = np.unique(_cells(grid, xy))
    return dijkstra(_grid_graph(grid), indices=src, min_only=True).reshape(grid.free.shape)


def _positions(name: str, pos) -> torch.Tensor:
    p = torch.as_tensor(pos, dtype=torch.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"{name} must be (N, 2) positions or (N, 3) poses [x, y, angle]; got {tuple(p.shape)}")
    if not bool(torch.isfinite(p[:, :2]).all()):
        raise ValueError(f"{name} holds a non-finite position")
    return p[:, :2]


def pairwise_distances(
    query_pos, memory_pos, geometry=None, *, resolution: float = 8.0, player_radius: float = 16.0
) -> torch.Tensor:
    """Distances ``(Q, M)`` between query and memory positions, in map units.

    With ``geometry`` (a :class:`~torchrl_sfl.envs.geometry.MapGeometry`): the geodesic
    distance around walls, by Dijkstra over the 16-neighbourhood of
    :meth:`MapGeometry.occupancy(resolution, player_radius) <torchrl_sfl.envs.geometry.MapGeometry.occupancy>`
    (the metric of :meth:`~torchrl_sfl.envs.geometry.MapGeometry.distance_field` and of the
    oracle encoder's geodesic table) between the positions' cells (a position in a cell that
    is not free uses its nearest free cell), and never less than the straight-line distance
    (so that two positions in one cell are their true distance apart, not 0). Accurate to
    about a cell per end. ``inf`` where no path exists. Without ``geometry``: Euclidean.

    Args:
        query_pos: ``(Q, 2)`` positions or ``(Q, 3)`` poses.
        memory_pos: ``(M, 2)`` or ``(M, 3)``.
        geometry: the map's geometry, or ``None`` for straight-line distances.
        resolution, player_radius: the free-space grid (map units).

    Example:
        >>> import numpy as np
        >>> from torchrl_sfl.envs.geometry import MapGeometry
        >>> w = np.array([[[0, 0], [0, 64]], [[0, 64], [640, 64]], [[640, 64], [640, 0]], [[640, 0], [0, 0]]], float)
        >>> geo = MapGeometry(w, one_sided=np.ones(4, bool))
        >>> d = pairwise_distances([[20.0, 32.0]], [[620.0, 32.0], [30.0, 32.0]], geo)
        >>> d.tolist()
        [[600.0, 10.0]]
    """
    q, m = _positions("query_pos", query_pos), _positions("memory_pos", memory_pos)
    euclid = torch.cdist(q, m)
    if geometry is None:
        return euclid.float()
    from scipy.sparse.csgraph import dijkstra

    grid = geometry.occupancy(float(resolution), float(player_radius))
    qc, mc = _cells(grid, q.numpy()), _cells(grid, m.numpy())
    src, inv = np.unique(qc, return_inverse=True)
    field = dijkstra(_grid_graph(grid), indices=src)  # (U, ny * nx)
    geo = torch.from_numpy(field[inv.reshape(-1)][:, mc])
    return torch.maximum(geo, euclid).float()


# ----------------------------------------------------------------------------------------
# Similarity and scores
# ----------------------------------------------------------------------------------------
SIMILARITIES = ("dot", "cosine", "centred")


def _features(name: str, x) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 1:
        raise ValueError(f"{name} must be a non-empty (N, D) feature matrix; got {tuple(t.shape)}")
    t = t.double()
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} holds non-finite features (NaN or inf)")
    return t


def similarity_matrix(query_feats, memory_feats, kind: str = "dot") -> torch.Tensor:
    """Similarities ``(Q, M)`` of query to memory features, as one matmul.

    ``"dot"``: the dot product of standardised features, divided by ``D``. Each feature is
    centred and scaled by its mean and standard deviation over the memory (the statistics of
    the data at hand, as SFL standardises SPTM's features by the moving statistics of their
    BatchNorm: mean-centred and scaled, not L2-normalised). A relative floor,
    ``1e-3 * mean variance``, keeps features that barely vary over the memory from dominating.
    ``"cosine"``: the cosine of the raw features (what the package's diagnostics call
    "encoder cosine"). ``"centred"``: the dot product of features centred by the memory's mean,
    not scaled (a diagnostic of what the per-feature scaling of ``"dot"`` does).

    Example:
        >>> import torch
        >>> similarity_matrix(torch.tensor([[1.0, 0.0]]), torch.tensor([[2.0, 0.0], [0.0, 1.0]]), "cosine")
        tensor([[1., 0.]], dtype=torch.float64)
    """
    q, m = _features("query_feats", query_feats), _features("memory_feats", memory_feats)
    if q.shape[1] != m.shape[1]:
        raise ValueError(
            f"query_feats have {q.shape[1]} features but memory_feats {m.shape[1]}; "
            "compute both with the same extractor"
        )
    if kind == "dot":
        mu = m.mean(0)
        var = m.var(0, unbiased=False)
        scale = (var + 1e-3 * var.mean() + 1e-12).sqrt()
        return ((q - mu) / scale) @ ((m - mu) / scale).T / q.shape[1]
    if kind == "cosine":
        return F.normalize(q, dim=1) @ F.normalize(m, dim=1).T
    if kind == "centred":
        mu = m.mean(0)
        return (q - mu) @ (m - mu).T / q.shape[1]
    raise ValueError(f"similarity={kind!r}: use one of {SIMILARITIES}")


def _spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation of two 1-D tensors (scipy's, average ranks for ties)."""
    from scipy.stats import spearmanr

    if x.numel() < 2 or bool((x == x[0]).all()) or bool((y == y[0]).all()):
        return float("nan")  # a constant has no rank order
    return float(spearmanr(x.numpy(), y.numpy()).statistic)


def scores_from_similarity(sim, distances, radius: float = 96.0, *, max_pairs: int = 1_000_000, seed: int = 0) -> dict:
    """Retrieval scores from a similarity matrix and the true distances of the same pairs.

    For every query the memory view of highest similarity is retrieved (the first of ties).
    Works for any pairwise score, e.g. a reachability classifier's probabilities.

    Args:
        sim: ``(Q, M)`` similarities (higher = more alike).
        distances: ``(Q, M)`` true distances (map units; ``inf`` = unreachable).
        radius: success radius (> 0 map units).
        max_pairs: the rank correlation uses at most this many pairs (a seeded uniform
            subsample beyond it).
        seed: seed of that subsample.

    Returns:
        ``within``: fraction of queries whose retrieved view lies within ``radius``;
        ``median_error``: median distance of the retrieved view; ``spearman``: Spearman
        correlation of similarity against distance over the (finite) query-memory pairs,
        negative when similar views are near (-1: perfectly ordered); ``bound_within``:
        fraction of queries with *some* memory view within ``radius`` (the best any
        features can do); ``chance_within``: the expected ``within`` of a uniformly random
        retrieval (the mean fraction of memory views within ``radius`` of a query);
        ``retrieved``: ``(Q,)`` index of each query's retrieved view.

    Example:
        >>> import torch
        >>> d = torch.tensor([[0.0, 100.0, 200.0], [100.0, 0.0, 100.0]])
        >>> s = scores_from_similarity(-d, d)
        >>> s["within"], s["median_error"], s["spearman"]
        (1.0, 0.0, -1.0)
    """
    s = torch.as_tensor(sim, dtype=torch.float64)
    d = torch.as_tensor(distances, dtype=torch.float64)
    if s.ndim != 2 or s.shape[0] < 1 or s.shape[1] < 1:
        raise ValueError(f"sim must be a non-empty (Q, M) matrix; got {tuple(s.shape)}")
    if d.shape != s.shape:
        raise ValueError(f"distances {tuple(d.shape)} must have the shape of sim {tuple(s.shape)} (queries x memory)")
    if not radius > 0:
        raise ValueError(f"radius={radius!r} must be > 0 map units")
    if bool(torch.isnan(s).any()) or bool(torch.isnan(d).any()):
        raise ValueError("sim and distances must not hold NaN")
    best = s.argmax(1)
    err = d.gather(1, best[:, None]).squeeze(1)
    ok = torch.isfinite(d).reshape(-1)
    x, y = s.reshape(-1)[ok], d.reshape(-1)[ok]
    if x.numel() > max_pairs:
        g = torch.Generator().manual_seed(int(seed))
        pick = torch.randperm(x.numel(), generator=g)[:max_pairs]
        x, y = x[pick], y[pick]
    return {
        "within": float((err <= radius).double().mean()),
        "median_error": float(np.median(err.numpy())),
        "spearman": _spearman(x, y),
        "bound_within": float((d.min(1).values <= radius).double().mean()),
        "chance_within": float((d <= radius).double().mean()),
        "retrieved": best,
    }


def seen_heading_bound(query_pose, memory_pose, distances, radius: float = 96.0, window: float = 45.0) -> float:
    """Fraction of queries with a memory view within ``radius`` *and* within ``window`` degrees
    of the query's heading: the views whose place the memory saw from about the same side.

    ``bound_within`` asks only for a nearby memory view; one facing the other way shows other
    walls, and a single frame cannot be matched to it by what it shows. With the default 45
    degrees (half the env's 90-degree field of view) the two views share at least half of
    the field. NaN when either side has no headings (``(N, 2)`` positions).

    Example:
        >>> import torch
        >>> q = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 180.0]])
        >>> m = torch.tensor([[10.0, 0.0, 350.0]])
        >>> seen_heading_bound(q, m, torch.tensor([[10.0], [10.0]]))
        0.5
    """
    qp, mp = torch.as_tensor(query_pose, dtype=torch.float64), torch.as_tensor(memory_pose, dtype=torch.float64)
    if qp.ndim != 2 or mp.ndim != 2 or qp.shape[1] < 3 or mp.shape[1] < 3:
        return float("nan")
    dh = torch.remainder(qp[:, None, 2] - mp[None, :, 2] + 180.0, 360.0) - 180.0
    d = torch.as_tensor(distances, dtype=torch.float64)
    return float(((d <= radius) & (dh.abs() <= window)).any(1).double().mean())


def place_recognition_scores(
    query_feats,
    memory_feats,
    query_pos,
    memory_pos,
    geometry=None,
    radius: float = 96.0,
    *,
    similarity: str = "dot",
    distances=None,
    resolution: float = 8.0,
    player_radius: float = 16.0,
    seen_heading: float = 45.0,
) -> dict:
    """How well features retrieve, for each query view, a memory view of the same place.

    Args:
        query_feats: ``(Q, D)`` features of the queries.
        memory_feats: ``(M, D)`` features of the memory views.
        query_pos: ``(Q, 2)`` positions or ``(Q, 3)`` poses of the queries.
        memory_pos: ``(M, 2)`` or ``(M, 3)`` of the memory views.
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`: distances are
            geodesic (:func:`pairwise_distances`); ``None``: Euclidean.
        radius: success radius in map units (the target: 96).
        similarity: ``"dot"`` (standardised dot product), ``"cosine"`` or ``"centred"``
            (:func:`similarity_matrix`).
        distances: precomputed ``(Q, M)`` distances (e.g. one :func:`pairwise_distances` for
            several extractors); then ``geometry`` only names the metric reported.
        resolution, player_radius: the free-space grid of geodesic distances.
        seen_heading: the heading window of ``bound_seen_within`` (degrees either side).

    Returns:
        :func:`scores_from_similarity`'s entries, ``bound_seen_within``
        (:func:`seen_heading_bound`, NaN without headings), ``distance`` (``"geodesic"`` or
        ``"euclidean"``), ``similarity``, ``n_queries``, ``n_memory`` and ``radius``.

    Raises:
        ValueError: feature widths that differ, row counts that do not match the positions,
            non-finite values, an unknown similarity or a radius <= 0.

    Example:
        >>> import torch
        >>> f = torch.eye(4)
        >>> pos = torch.arange(4.0)[:, None] * torch.tensor([[100.0, 0.0]])
        >>> s = place_recognition_scores(f[[1, 0, 2, 3]], f, pos, pos, similarity="cosine")
        >>> s["within"], s["median_error"]
        (0.5, 50.0)
    """
    q, m = _features("query_feats", query_feats), _features("memory_feats", memory_feats)
    qp, mp = _positions("query_pos", query_pos), _positions("memory_pos", memory_pos)
    if len(qp) != len(q):
        raise ValueError(f"query_pos has {len(qp)} rows but query_feats {len(q)}: one position per query")
    if len(mp) != len(m):
        raise ValueError(f"memory_pos has {len(mp)} rows but memory_feats {len(m)}: one position per memory view")
    if distances is None:
        distances = pairwise_distances(qp, mp, geometry, resolution=resolution, player_radius=player_radius)
    elif tuple(torch.as_tensor(distances).shape) != (len(q), len(m)):
        raise ValueError(
            f"distances {tuple(torch.as_tensor(distances).shape)} must be (queries, memory) = {(len(q), len(m))}"
        )
    out = scores_from_similarity(similarity_matrix(q, m, similarity), distances, radius)
    out["bound_seen_within"] = seen_heading_bound(query_pos, memory_pos, distances, radius, seen_heading)
    out.update(
        distance="euclidean" if geometry is None else "geodesic",
        similarity=similarity,
        n_queries=len(q),
        n_memory=len(m),
        radius=float(radius),
    )
    return out


# ----------------------------------------------------------------------------------------
# Extractors
# ----------------------------------------------------------------------------------------
def to_frame_format(obs: torch.Tensor, *, frame_stack: int, channels: int, size: Sequence[int]) -> torch.Tensor:
    """Convert stacked uint8 frames ``(N, frame_stack * C, H, W)`` to another frame format.

    RGB to gray uses :data:`GRAY_WEIGHTS` (ViZDoom's ``GRAY8``); halving the size takes every
    second pixel, as :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` does with
    ``downsample=2``; other sizes use area interpolation. Output uint8
    ``(N, frame_stack * channels, *size)``.

    Example:
        >>> import torch
        >>> to_frame_format(torch.zeros(2, 12, 120, 160, dtype=torch.uint8), frame_stack=4, channels=1,
        ...                 size=(60, 80)).shape
        torch.Size([2, 4, 60, 80])
    """
    if obs.ndim != 4 or obs.shape[1] % frame_stack:
        raise ValueError(
            f"obs must be (N, frame_stack * C, H, W) with frame_stack={frame_stack}; got {tuple(obs.shape)}"
        )
    n, kc, h, w = obs.shape
    c = kc // frame_stack
    if c not in (1, 3) or channels not in (1, 3) or (c == 1 and channels == 3):
        raise ValueError(f"cannot convert {c}-channel frames to {channels} channels (RGB -> gray only)")
    x = obs.reshape(n * frame_stack, c, h, w)
    th, tw = int(size[0]), int(size[1])
    if (th, tw) == (h // 2, w // 2) and h % 2 == 0 and w % 2 == 0:
        x = x[:, :, ::2, ::2]
    if channels == 1 and c == 3:
        wts = torch.tensor(GRAY_WEIGHTS, dtype=torch.float32).reshape(1, 3, 1, 1)
        x = (x.float() * wts).sum(1, keepdim=True).round().clamp(0, 255).to(torch.uint8)
    if tuple(x.shape[-2:]) != (th, tw):
        x = F.interpolate(x.float(), size=(th, tw), mode="area").round().clamp(0, 255).to(torch.uint8)
    return x.reshape(n, frame_stack * channels, th, tw)


class OracleExtractor:
    """The oracle pose encoder as an extractor: features of the *true* pose (privileged).

    :class:`~torchrl_sfl.modules.oracle.OraclePoseEncoder` with the settings of the oracle
    runs (:data:`~torchrl_sfl.modules.oracle.ORACLE_SETTINGS`: RBFs every 80 units, a gaze
    block, geodesic distances) over ``geometry``. ``reads = "pose"``: :func:`extract_features`
    hands it poses ``(N, 3)``, not frames. An upper reference for learned features, not one of them.
    """

    reads = "pose"

    def __init__(self, geometry, **settings) -> None:
        from torchrl_sfl.modules.oracle import ORACLE_SETTINGS, OraclePoseEncoder

        self.encoder = OraclePoseEncoder.from_geometry(geometry, **{**ORACLE_SETTINGS, **settings})

    @torch.no_grad()
    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        return self.encoder(pose.float())


class PixelExtractor:
    """Raw pixels: every frame of the stack turned gray, area-downsampled to ``size``, flattened
    and scaled to [0, 1] (standardisation is left to :func:`similarity_matrix`'s ``"dot"``).

    Example:
        >>> import torch
        >>> PixelExtractor(size=(15, 20))(torch.zeros(3, 12, 120, 160, dtype=torch.uint8)).shape
        torch.Size([3, 1200])
    """

    reads = "pixels"

    def __init__(self, *, size: Sequence[int] = (30, 40), frame_stack: int = 4) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.frame_stack = _check_count("frame_stack", frame_stack)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        c = obs.shape[1] // self.frame_stack
        n = obs.shape[0]
        x = obs.reshape(n * self.frame_stack, c, *obs.shape[-2:]).float()
        if c == 3:
            x = (x * torch.tensor(GRAY_WEIGHTS).reshape(1, 3, 1, 1)).sum(1, keepdim=True)
        x = F.interpolate(x, size=self.size, mode="area")
        return (x / 255.0).reshape(n, -1)


def encoder_extractor(
    encoder: torch.nn.Module, *, device: str | torch.device = "cpu", batch_size: int = 256
) -> Callable[[torch.Tensor], torch.Tensor]:
    """An extractor from a ViZDoom frame-stack encoder (eval mode, no gradients).

    ``encoder`` takes ``(N, frame_stack * frame_channels, *frame_size)`` stacks, as
    :class:`~torchrl_sfl.modules.vizdoom_encoder.ViZDoomEncoder` does (its attributes
    ``frame_stack``, ``frame_channels`` and ``frame_size`` give the format; views in another
    format are converted by :func:`to_frame_format`).
    """
    encoder = encoder.to(device).eval()
    k, c, size = encoder.frame_stack, encoder.frame_channels, tuple(encoder.frame_size)

    @torch.no_grad()
    def extract(obs: torch.Tensor) -> torch.Tensor:
        outs = []
        for i in range(0, obs.shape[0], batch_size):
            x = obs[i : i + batch_size]
            if tuple(x.shape[1:]) != (k * c, *size):
                x = to_frame_format(x, frame_stack=k, channels=c, size=size)
            outs.append(encoder(x.to(device)).float().cpu())
        return torch.cat(outs)

    extract.reads = "pixels"
    return extract


def pretrained_extractor(
    path: str | Path, *, device: str | torch.device = "cpu", batch_size: int = 256
) -> Callable[[torch.Tensor], torch.Tensor]:
    """An extractor from a pretrained encoder's weights file (``python -m torchrl_sfl.pretraining``
    writes ``encoder.pt``): the frozen :class:`~torchrl_sfl.pretraining.encoder.FrozenStackEncoder`
    SFL uses, each frame embedded and standardised, 4 frames concatenated; views in another
    frame format are converted by :func:`to_frame_format`. The file's hash is checked on load.
    """
    from torchrl_sfl.pretraining.encoder import FrozenStackEncoder

    encoder = FrozenStackEncoder.from_file(path, device=device)
    k = encoder.frame_stack
    c, h, w = encoder.embedding.frame_shape

    @torch.no_grad()
    def extract(obs: torch.Tensor) -> torch.Tensor:
        outs = []
        for i in range(0, obs.shape[0], batch_size):
            x = obs[i : i + batch_size]
            if tuple(x.shape[1:]) != (k * c, h, w):
                x = to_frame_format(x, frame_stack=k, channels=c, size=(h, w))
            outs.append(encoder(x).float().cpu())
        return torch.cat(outs)

    extract.reads = "pixels"
    return extract


def encoder_from_checkpoint(path: str | Path) -> torch.nn.Module:
    """The online encoder of an SFL checkpoint written by ``examples/sfl_vizdoom.py``.

    The trainer's checkpoint (:meth:`~torchrl_sfl.agents.trainer.SFLTrainer.state_dict`)
    holds the SF model's state under ``"sf_model"``; its ``encoder.*`` entries are the
    encoder. The :data:`~torchrl_sfl.modules.vizdoom_encoder.VIZDOOM_ENCODER_PRESETS` entry
    whose weights fit them exactly is rebuilt and loaded.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: another checkpoint format version, an oracle-encoder run (its features are
            the true pose, not an image encoder), or weights no preset fits.
    """
    from torchrl_sfl.agents.checkpoint import load_checkpoint
    from torchrl_sfl.modules.vizdoom_encoder import VIZDOOM_ENCODER_PRESETS, ViZDoomEncoder

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"checkpoint {str(path)!r} does not exist; pass the seed folder's checkpoint.pt of "
            "an examples/sfl_vizdoom.py run"
        )
    sd = load_checkpoint(path)
    model = sd.get("sf_model")
    if not isinstance(model, dict):
        raise ValueError(f"{path} holds no 'sf_model' state: not an SFL trainer checkpoint")
    enc = {k[len("encoder.") :]: v for k, v in model.items() if k.startswith("encoder.")}
    if "centers" in enc:
        raise ValueError(
            f"{path} is an oracle-encoder run: its features are the true pose; use the 'oracle' extractor instead"
        )
    problems = []
    for name in VIZDOOM_ENCODER_PRESETS:
        encoder = ViZDoomEncoder.preset(name)
        want = encoder.state_dict()
        if set(want) == set(enc) and all(want[k].shape == enc[k].shape for k in want):
            encoder.load_state_dict(enc)
            return encoder.eval()
        problems.append(name)
    raise ValueError(
        f"the encoder weights in {path} fit no ViZDoomEncoder preset (tried {problems}); "
        "was it trained with another encoder?"
    )


def extract_features(
    extractor: Callable[[torch.Tensor], torch.Tensor], views: Views, *, batch_size: int = 512
) -> torch.Tensor:
    """Features ``(N, D)`` float of all views: ``extractor(obs_uint8)`` over the stacked
    observations in chunks of ``batch_size``, or ``extractor(pose)`` if its ``reads`` is ``"pose"``."""
    if getattr(extractor, "reads", "pixels") == "pose":
        return torch.as_tensor(extractor(views.pose)).float()
    outs = []
    for i in range(0, len(views), batch_size):
        obs = views.observations(slice(i, i + batch_size))
        f = torch.as_tensor(extractor(obs))
        if f.ndim != 2 or f.shape[0] != obs.shape[0]:
            raise ValueError(
                f"the extractor returned {tuple(f.shape)} for {obs.shape[0]} observations; "
                "it must return (N, D) features"
            )
        outs.append(f.float())
    return torch.cat(outs)
