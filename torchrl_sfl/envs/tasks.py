"""Start-goal pairs for the ViZDoom evaluation protocols of SFL (paper section 5.2, supplement C.1).

Two protocols:

* **random spawn** (SGM's protocol; SFL Table 1): the start is a random free pose, the goal a
  random free position whose *wall-aware* (geodesic) distance from the start lies in
  ``[0, 200)``, ``[200, 400)`` or ``[400, 600)`` map units = easy / medium / hard, with step
  budgets 100 / 200 / 300 agent steps.
* **fixed spawn** (SFL Table 2, Test-1 = ``deepmind_small``): the start is fixed at
  ``(128, -64)`` facing angle 0 and goals are uniform in four discs per level (easy, medium,
  hard, hardest), budgets 100 / 200 / 300 / 400. On maps without published discs,
  :func:`fixed_start_ring_pairs` bins goals from a fixed start in the random-spawn rings.

Pairs are poses ``[x, y, angle_degrees]``; positions are integers because the ``warp`` cheat
that sets them truncates to integers. They are saved as JSON (see :func:`save_pairs`) and
turned into :class:`~torchrl_sfl.evaluation.Task` objects for the
:class:`~torchrl_sfl.evaluation.Evaluator`.

Example:
    >>> import numpy as np
    >>> from torchrl_sfl.envs.geometry import MapGeometry
    >>> w = np.array([[[0, 0], [0, 128]], [[0, 128], [1024, 128]], [[1024, 128], [1024, 0]],
    ...               [[1024, 0], [0, 0]]], float)
    >>> geo = MapGeometry(w, one_sided=np.ones(4, bool))
    >>> pairs = random_spawn_pairs(geo, n_per_level=2, seed=0, levels=("easy", "medium"))
    >>> [len(v) for v in pairs.values()]
    [2, 2]
    >>> tasks = pairs_to_tasks(pairs, RANDOM_SPAWN_BUDGETS)
    >>> tasks[0].difficulty, tasks[0].budget
    ('easy', 100)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "RANDOM_SPAWN_RINGS",
    "RANDOM_SPAWN_BUDGETS",
    "FIXED_SPAWN_START",
    "FIXED_SPAWN_DISCS",
    "FIXED_SPAWN_BUDGETS",
    "difficulty_of",
    "random_spawn_pairs",
    "fixed_spawn_pairs",
    "fixed_start_ring_pairs",
    "pairs_to_tasks",
    "save_pairs",
    "load_pairs",
    "load_tasks",
]

Pose = tuple[float, float, float]
Pairs = dict[str, list[tuple[Pose, Pose]]]

#: Geodesic distance rings [low, high) in map units per difficulty (SGM protocol).
RANDOM_SPAWN_RINGS: dict[str, tuple[float, float]] = {
    "easy": (0.0, 200.0), "medium": (200.0, 400.0), "hard": (400.0, 600.0),
}
#: Step budgets (agent steps) of the random-spawn protocol.
RANDOM_SPAWN_BUDGETS: dict[str, int] = {"easy": 100, "medium": 200, "hard": 300}
#: Fixed-spawn start pose on Test-1 (``deepmind_small``).
FIXED_SPAWN_START: Pose = (128.0, -64.0, 0.0)
#: Goal discs ``(x, y, radius)`` per difficulty on Test-1 (METHOD.md section 6).
FIXED_SPAWN_DISCS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "easy": ((200, -125, 100), (450, -325, 50), (0, -325, 50), (450, -50, 50)),
    "medium": ((700, -325, 50), (575, -50, 50), (-200, -325, 50), (-325, -125, 50)),
    "hard": ((700, -175, 50), (700, 190, 50), (-450, -300, 50), (-450, 190, 50)),
    "hardest": ((190, 100, 50), (-190, -50, 50), (-190, 190, 50), (64, 100, 50)),
}
#: Step budgets of the fixed-spawn protocol.
FIXED_SPAWN_BUDGETS: dict[str, int] = {"easy": 100, "medium": 200, "hard": 300, "hardest": 400}

_FORMAT = "torchrl_sfl.tasks/1"


def difficulty_of(distance: float, rings: Mapping[str, tuple[float, float]] | None = None) -> str | None:
    """Difficulty whose ring ``[low, high)`` holds ``distance`` (``None`` if none does).

    Example:
        >>> difficulty_of(199.9), difficulty_of(200.0), difficulty_of(599.0), difficulty_of(600.0)
        ('easy', 'medium', 'hard', None)
    """
    rings = RANDOM_SPAWN_RINGS if rings is None else rings
    if not (isinstance(distance, (int, float, np.floating, np.integer)) and distance >= 0):
        raise ValueError(f"distance={distance!r} must be a number >= 0 map units")
    for name, (lo, hi) in rings.items():
        if lo <= distance < hi:
            return name
    return None


def _check_n(n_per_level: int) -> None:
    if isinstance(n_per_level, bool) or not isinstance(n_per_level, int) or n_per_level < 1:
        raise ValueError(f"n_per_level={n_per_level!r} must be an int >= 1")


def _int_free_point(geometry, rng: np.random.Generator, cx: float, cy: float, half: float,
                    player_radius: float) -> tuple[float, float] | None:
    """A uniform integer point in the square ``(cx, cy) +- half`` that is free, or None."""
    for _ in range(8):
        x = float(math.trunc(cx + rng.uniform(-half, half)))
        y = float(math.trunc(cy + rng.uniform(-half, half)))
        if geometry.is_free(x, y, player_radius):
            return x, y
    return None


def random_spawn_pairs(
    geometry,
    *,
    n_per_level: int = 50,
    seed: int = 0,
    levels: Sequence[str] | None = None,
    rings: Mapping[str, tuple[float, float]] | None = None,
    player_radius: float = 16.0,
    resolution: float = 8.0,
    max_starts: int | None = None,
    metric: str = "geodesic",
    on_pair: Callable[[str], None] | None = None,
) -> Pairs:
    """Random-spawn start-goal pairs binned by geodesic distance (SGM protocol).

    Each draw picks a start position uniformly in the largest connected free component
    (:meth:`MapGeometry.sample_free`) with a uniform angle, computes one
    :meth:`MapGeometry.distance_field` from it, and then for every level that still needs
    pairs draws a goal uniformly among the free cells whose distance lies in the level's ring
    (uniform point inside the chosen cell, re-drawn until exactly free). So a start serves up
    to one pair per level; a level whose ring is empty around this start is skipped for it.
    The distance is the grid Dijkstra of ``geometry`` (16-neighbourhood at ``resolution``;
    at most ~2.7% over the true shortest path plus up to about one cell of snapping).

    Args:
        geometry: a :class:`~torchrl_sfl.envs.geometry.MapGeometry`.
        n_per_level: pairs per level (>= 1; paper 50).
        seed: RNG seed (same seed and geometry -> same pairs).
        levels: subset of ``rings`` to generate (default all).
        rings: ``{level: (low, high)}`` map units (default :data:`RANDOM_SPAWN_RINGS`).
        player_radius: clearance from walls of every pose (16 = the player).
        resolution: grid cell size of the distance field, map units.
        max_starts: give up after this many starts (default ``50 * n_per_level``).
        metric: ``"geodesic"`` (wall-aware path length, the protocol) or ``"euclidean"``
            (straight-line distance, goal uniform over the ring's area) or
            ``"euclidean_radial"`` (straight-line distance drawn uniformly in the ring and a
            uniform direction, as the SFL authors' env code samples goals; this favours
            goals near the ring's inner edge). Euclidean goals are still restricted to free
            positions reachable from the start. For checking how the choice changes difficulty.
        on_pair: called with the level of each pair found (e.g. a progress bar's update; one
            distance field per start makes large maps take a while).

    Returns:
        ``{level: [(start_pose, goal_pose), ...]}`` in the order of ``levels``.

    Raises:
        ValueError: bad arguments, or a ring that no start can reach within ``max_starts``
            (e.g. a map smaller than the ring).
    """
    rings, levels = _check_random_spawn_args(n_per_level, rings, levels, metric)
    max_starts = 50 * n_per_level if max_starts is None else max_starts
    rng = np.random.default_rng(seed)
    grid = geometry.occupancy(resolution, player_radius)
    out: Pairs = {lv: [] for lv in levels}
    starts = 0
    while any(len(out[lv]) < n_per_level for lv in levels):
        if starts >= max_starts:
            short = {lv: len(v) for lv, v in out.items() if len(v) < n_per_level}
            raise ValueError(
                f"only {short} pairs found for rings {[rings[lv] for lv in short]} after {starts} "
                "random starts: the map is too small or disconnected for these rings"
            )
        starts += 1
        sx, sy = geometry.sample_free(rng, 1, player_radius, resolution=resolution)[0]
        sx, sy = float(math.trunc(sx)), float(math.trunc(sy))
        if not geometry.is_free(sx, sy, player_radius):
            continue
        start = (sx, sy, float(round(rng.uniform(0.0, 360.0), 3)))
        field = geometry.distance_field((sx, sy), resolution=resolution, player_radius=player_radius)
        wanted = [(lv, rings[lv]) for lv in levels if len(out[lv]) < n_per_level]
        draw = _radial_goal if metric == "euclidean_radial" else _ring_goal
        if metric == "euclidean":
            centres = grid.cell_to_world(np.stack(np.indices(grid.shape), -1).reshape(-1, 2)).reshape(*grid.shape, 2)
            field = np.where(np.isfinite(field), np.hypot(centres[..., 0] - sx, centres[..., 1] - sy), np.inf)
        for lv, ring in wanted:
            goal = draw(geometry, rng, grid, field, start, ring, metric, player_radius, resolution)
            if goal is not None:
                out[lv].append((start, goal))
                if on_pair is not None:
                    on_pair(lv)
    return out


def _check_random_spawn_args(n_per_level, rings, levels, metric) -> tuple[dict, list]:
    """Check :func:`random_spawn_pairs`'s arguments; its rings and levels."""
    _check_n(n_per_level)
    if metric not in ("geodesic", "euclidean", "euclidean_radial"):
        raise ValueError(f"metric={metric!r} must be 'geodesic', 'euclidean' or 'euclidean_radial'")
    rings = dict(RANDOM_SPAWN_RINGS if rings is None else rings)
    for name, ring in rings.items():
        if len(ring) != 2 or not 0 <= ring[0] < ring[1]:
            raise ValueError(f"ring {name}={ring!r} must be (low, high) with 0 <= low < high")
    levels = list(rings) if levels is None else list(levels)
    unknown = [lv for lv in levels if lv not in rings]
    if unknown or not levels:
        raise ValueError(f"levels={levels!r}: each must be one of {list(rings)}")
    return rings, levels


def _radial_goal(geometry, rng, grid, field, start, ring, metric, player_radius, resolution) -> Pose | None:
    """A goal at a straight-line distance uniform in ``ring`` and a uniform direction, free
    and reachable from ``start`` (64 tries; ``metric="euclidean_radial"``)."""
    sx, sy = start[0], start[1]
    lo, hi = ring
    for _ in range(64):
        d, th = rng.uniform(lo, hi), rng.uniform(0.0, 2 * math.pi)
        x = float(math.trunc(sx + d * math.cos(th)))
        y = float(math.trunc(sy + d * math.sin(th)))
        if not (lo <= math.hypot(x - sx, y - sy) < hi) or not geometry.is_free(x, y, player_radius):
            continue
        if not np.isfinite(geometry.lookup(field, np.array((x, y)), resolution=resolution,
                                           player_radius=player_radius)):
            continue
        return (x, y, float(round(rng.uniform(0.0, 360.0), 3)))
    return None


def _ring_goal(geometry, rng, grid, field, start, ring, metric, player_radius, resolution) -> Pose | None:
    """A goal uniform among the free cells whose ``field`` distance lies in ``ring`` (a free
    integer point of the cell whose own distance is in the ring; 16 tries), or None."""
    sx, sy = start[0], start[1]
    lo, hi = ring
    cells = np.argwhere((field >= lo) & (field < hi) & grid.free)
    if len(cells) == 0:
        return None
    half = 0.5 * grid.resolution
    for _ in range(16):
        c = cells[rng.integers(len(cells))]
        cx, cy = grid.cell_to_world(c)
        xy = _int_free_point(geometry, rng, float(cx), float(cy), half, player_radius)
        if xy is None:
            continue
        if metric == "euclidean":
            d = math.hypot(xy[0] - sx, xy[1] - sy)
        else:
            d = float(geometry.lookup(field, np.array(xy), resolution=resolution, player_radius=player_radius))
        if lo <= d < hi:
            return (xy[0], xy[1], float(round(rng.uniform(0.0, 360.0), 3)))
    return None


def fixed_spawn_pairs(
    geometry,
    *,
    n_per_level: int = 50,
    seed: int = 0,
    start: Sequence[float] = FIXED_SPAWN_START,
    discs: Mapping[str, Sequence[Sequence[float]]] | None = None,
    player_radius: float = 16.0,
    max_tries: int = 10000,
) -> Pairs:
    """Fixed-spawn pairs: fixed start, goals uniform in the level's discs (Test-1 protocol).

    For each pair a disc of the level is chosen uniformly, a point uniform in its area
    (truncated to integers) is drawn until it is free for the player; the goal angle is
    uniform. The default start and discs are Test-1's (``deepmind_small``).

    Args:
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`.
        n_per_level: pairs per level (>= 1; paper 50).
        seed: RNG seed.
        start: ``[x, y, angle]`` (default :data:`FIXED_SPAWN_START`); must be free.
        discs: ``{level: [(x, y, r), ...]}`` (default :data:`FIXED_SPAWN_DISCS`).
        player_radius: clearance from walls.
        max_tries: rejection-sampling budget per pair.

    Raises:
        ValueError: a non-free start, a malformed disc, or a disc with no free point found.
    """
    _check_n(n_per_level)
    discs = FIXED_SPAWN_DISCS if discs is None else discs
    start = tuple(float(v) for v in start)
    if len(start) != 3:
        raise ValueError(f"start={start!r} must be [x, y, angle]")
    if not geometry.is_free(start[0], start[1], player_radius):
        raise ValueError(f"start={start!r} is not in free space (player_radius {player_radius})")
    rng = np.random.default_rng(seed)
    out: Pairs = {}
    for lv, ds in discs.items():
        ds = [tuple(float(v) for v in d) for d in ds]
        if not ds or any(len(d) != 3 or d[2] <= 0 for d in ds):
            raise ValueError(f"discs[{lv!r}]={ds!r} must be a non-empty list of (x, y, r > 0)")
        pairs = []
        for _ in range(n_per_level):
            for _t in range(max_tries):
                cx, cy, r = ds[rng.integers(len(ds))]
                rad, th = r * math.sqrt(rng.random()), rng.uniform(0.0, 2 * math.pi)
                x, y = float(math.trunc(cx + rad * math.cos(th))), float(math.trunc(cy + rad * math.sin(th)))
                if geometry.is_free(x, y, player_radius):
                    pairs.append((start, (x, y, float(round(rng.uniform(0.0, 360.0), 3)))))
                    break
            else:
                raise ValueError(f"no free goal found in discs[{lv!r}]={ds} after {max_tries} tries")
        out[lv] = pairs
    return out


def fixed_start_ring_pairs(
    geometry,
    start: Sequence[float],
    *,
    n_per_level: int,
    seed: int = 0,
    player_radius: float = 16.0,
) -> Pairs:
    """Fixed-spawn pairs on maps without published discs: goals binned by geodesic distance
    from the fixed start in the random-spawn rings (:data:`RANDOM_SPAWN_RINGS`: 0-200,
    200-400, 400-600 map units).

    Goals are drawn uniformly over the free 8-unit cells of a level's ring (centres truncated
    to integers, kept if free for the player) with a uniform angle; a ring with no cell is
    left out. Use :data:`RANDOM_SPAWN_BUDGETS` as budgets.

    Args:
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`.
        start: the fixed start ``[x, y, angle]``.
        n_per_level: pairs per level.
        seed: RNG seed.
        player_radius: clearance from walls.

    Example:
        >>> from torchrl_sfl.envs.mazes import generate_maze
        >>> geo = generate_maze(rows=5, cols=5, seed=0).geometry
        >>> pairs = fixed_start_ring_pairs(geo, (48.0, 48.0, 0.0), n_per_level=3)
        >>> {lv: len(ps) for lv, ps in pairs.items()}
        {'easy': 3, 'medium': 3, 'hard': 3}
    """
    rng = np.random.default_rng(seed)
    field = geometry.distance_field(start[:2], resolution=8.0, player_radius=player_radius)
    grid = geometry.occupancy(8.0, player_radius)
    out = {}
    for lv, (lo, hi) in RANDOM_SPAWN_RINGS.items():
        cells = np.argwhere((field >= lo) & (field < hi) & grid.free)
        pairs = []
        while cells.size and len(pairs) < n_per_level:
            cx, cy = grid.cell_to_world(cells[rng.integers(len(cells))])
            x, y = float(math.trunc(cx)), float(math.trunc(cy))
            if geometry.is_free(x, y, player_radius):
                pairs.append((tuple(start), (x, y, float(round(rng.uniform(0, 360), 3)))))
        if pairs:
            out[lv] = pairs
    return out


def pairs_to_tasks(pairs: Mapping[str, Sequence], budgets: Mapping[str, int]) -> list:
    """One :class:`~torchrl_sfl.evaluation.Task` per pair, level by level.

    Raises:
        ValueError: a level without a budget.
    """
    from torchrl_sfl.evaluation import Task

    tasks = []
    for lv, ps in pairs.items():
        if lv not in budgets:
            raise ValueError(f"no budget for difficulty {lv!r}; budgets has {list(budgets)}")
        for i, (s, g) in enumerate(ps):
            tasks.append(Task(start=tuple(s), goal=tuple(g), budget=int(budgets[lv]), difficulty=lv,
                              name=f"{lv}/{i}"))
    return tasks


def save_pairs(
    path: str | os.PathLike,
    pairs: Mapping[str, Sequence],
    budgets: Mapping[str, int],
    *,
    protocol: str = "random_spawn",
    meta: Mapping | None = None,
) -> Path:
    """Write pairs as JSON.

    Format (``"format": "torchrl_sfl.tasks/1"``)::

        {"format": "torchrl_sfl.tasks/1", "protocol": "random_spawn",
         "budgets": {"easy": 100, ...},
         "pairs": {"easy": [[[x, y, angle], [x, y, angle]], ...], ...},
         "meta": {...free-form: wad, map, seed...}}

    Each pair is ``[start_pose, goal_pose]``; every level in ``pairs`` needs a budget.
    """
    _validate(pairs, budgets, source="pairs")
    doc = {
        "format": _FORMAT,
        "protocol": str(protocol),
        "budgets": {lv: int(budgets[lv]) for lv in pairs},
        "pairs": {lv: [[list(map(float, s)), list(map(float, g))] for s, g in ps] for lv, ps in pairs.items()},
        "meta": dict(meta or {}),
    }
    path = Path(path)
    path.write_text(json.dumps(doc, indent=1))
    return path


def _validate(pairs, budgets, *, source: str) -> None:
    if not isinstance(pairs, Mapping) or not pairs:
        raise ValueError(f"{source}: 'pairs' is empty; expected {{difficulty: [[start, goal], ...]}}")
    if not isinstance(budgets, Mapping):
        raise ValueError(f"{source}: 'budgets' must map difficulty -> int, got {budgets!r}")
    for lv, ps in pairs.items():
        if lv not in budgets:
            raise ValueError(f"{source}: no budget for difficulty {lv!r} (budgets: {list(budgets)})")
        b = budgets[lv]
        if isinstance(b, bool) or not isinstance(b, int) or b < 1:
            raise ValueError(f"{source}: budget of {lv!r} is {b!r}; must be an int >= 1")
        if not isinstance(ps, Sequence) or len(ps) == 0:
            raise ValueError(f"{source}: difficulty {lv!r} has no pairs")
        for i, p in enumerate(ps):
            ok = isinstance(p, Sequence) and len(p) == 2 and all(
                isinstance(q, Sequence) and len(q) == 3
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in q)
                for q in p)
            if not ok:
                raise ValueError(
                    f"{source}: pair {lv}[{i}]={p!r} is malformed; expected [[x, y, angle], [x, y, angle]]")


def load_pairs(path: str | os.PathLike) -> tuple[Pairs, dict[str, int], dict]:
    """Read a file written by :func:`save_pairs`: ``(pairs, budgets, doc)``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: not JSON, wrong format tag, empty pairs, a level without a budget, or a
            malformed pair (the message names the level and index).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pair file {str(path)!r} does not exist")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"pair file {str(path)!r} is not valid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
        raise ValueError(f"pair file {str(path)!r}: expected 'format': {_FORMAT!r}")
    pairs, budgets = doc.get("pairs"), doc.get("budgets")
    _validate(pairs, budgets, source=f"pair file {str(path)!r}")
    out = {lv: [(tuple(map(float, s)), tuple(map(float, g))) for s, g in ps] for lv, ps in pairs.items()}
    return out, {lv: int(budgets[lv]) for lv in out}, doc


def load_tasks(path: str | os.PathLike) -> list:
    """:func:`load_pairs` then :func:`pairs_to_tasks` (the file's budgets)."""
    pairs, budgets, _ = load_pairs(path)
    return pairs_to_tasks(pairs, budgets)
