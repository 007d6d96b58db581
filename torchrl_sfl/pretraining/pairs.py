"""SPTM's training pairs: reachable (close in time) and unreachable (far in time) frames.

SPTM (Savinov et al. 2018) trains its reachability network on pairs of frames from random
exploration: a pair is *positive* when the two frames are 1 to 5 agent steps apart in the same
episode and *negative* when they are at least 25 steps apart in the same episode; pairs in
between are not used. This module draws such pairs from the index arrays of a frame store
(:class:`~torchrl_sfl.pretraining.data.FrameDataset`), with one option SPTM did not have:
negatives taken from another *maze* (its places cannot be reached at all). Frames of another
episode of the same maze are never negatives: a re-textured copy of a maze holds the same
places.

Everything here is a pure function of integer arrays and a ``numpy.random.Generator``:

* :class:`EpisodeIndex` holds, per frame, the bounds of its episode and of its maze. Frames
  must be stored episode after episode, each episode's time index counting up by one, and
  all episodes of a maze next to each other (what the data source writes).
* :func:`positive_pairs` and :func:`negative_pairs` draw an anchor uniformly among the frames
  that have at least one valid partner, then the partner uniformly among that anchor's valid
  partners (exactly, by counting them; no rejection).
* :func:`sample_pairs` mixes the two and shuffles; :func:`pair_labels` classifies any given
  pair by the same rules (1 positive, 0 negative, -1 neither), which the tests use as the
  reference.

Example:
    >>> import numpy as np
    >>> episodes = np.repeat([0, 1], 40)          # two episodes of 40 frames
    >>> times = np.tile(np.arange(40), 2)
    >>> index = EpisodeIndex.from_arrays(episodes, times)
    >>> a, b, y = sample_pairs(index, 8, np.random.default_rng(0))
    >>> bool((pair_labels(index, a, b) == y).all()), int(y.sum())
    (True, 4)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = [
    "EpisodeIndex",
    "SPTM_POSITIVE_GAP",
    "SPTM_NEGATIVE_GAP",
    "run_bounds",
    "positive_pairs",
    "negative_pairs",
    "sample_pairs",
    "pair_labels",
    "contrastive_batch",
    "heading_difference",
    "pose_pair_labels",
    "pose_contrastive_batch",
]

#: SPTM's positive pairs: 1 to 5 agent steps apart (inclusive) in the same episode.
SPTM_POSITIVE_GAP: tuple[int, int] = (1, 5)
#: SPTM's negative pairs: at least 25 agent steps apart in the same episode.
SPTM_NEGATIVE_GAP: int = 25


def run_bounds(ids: np.ndarray, name: str = "ids") -> tuple[np.ndarray, np.ndarray]:
    """Per element, the first index and one past the last index of its run of equal ids.

    Raises:
        ValueError: ``ids`` is not 1-D, or an id appears in two separate runs (the frames of
            one episode, or of one maze, are not stored together).

    Example:
        >>> run_bounds(np.array([4, 4, 7, 7, 7, 2]))
        (array([0, 0, 2, 2, 2, 5]), array([2, 2, 5, 5, 5, 6]))
    """
    ids = np.asarray(ids)
    if ids.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array; got shape {ids.shape}")
    n = len(ids)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    change = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    starts = np.concatenate([[0], change]).astype(np.int64)
    ends = np.concatenate([change, [n]]).astype(np.int64)
    run_ids = ids[starts]
    if len(np.unique(run_ids)) != len(run_ids):
        raise ValueError(
            f"{name}: an id appears in two separate runs; store the frames of each episode (and "
            "all episodes of one maze) next to each other"
        )
    lengths = ends - starts
    return np.repeat(starts, lengths), np.repeat(ends, lengths)


@dataclass(frozen=True)
class EpisodeIndex:
    """Per-frame episode and maze bounds of a frame store (see the module docstring).

    Attributes:
        start, end: first index and one past the last of the frame's episode, ``(N,)`` int64.
        group_start, group_end: the same for the frame's maze (its episode's bounds when no
            maze ids were given).
        has_groups: whether maze ids were given (needed for other-maze negatives).
    """

    start: np.ndarray
    end: np.ndarray
    group_start: np.ndarray
    group_end: np.ndarray
    has_groups: bool

    @property
    def n(self) -> int:
        """Number of frames."""
        return len(self.start)

    @classmethod
    def from_arrays(cls, episode_ids, times, maze_ids=None) -> "EpisodeIndex":
        """Build the index from per-frame episode ids, time indices and (optional) maze ids.

        Raises:
            ValueError: arrays of different lengths; an episode or a maze whose frames are
                not contiguous; an episode that spans two mazes; times that do not count up
                by one inside an episode.
        """
        episode_ids, times = np.asarray(episode_ids), np.asarray(times)
        if episode_ids.shape != times.shape:
            raise ValueError(f"episode_ids {episode_ids.shape} and times {times.shape} must have the same shape")
        start, end = run_bounds(episode_ids, "episode_ids")
        if len(times) > 1:
            same = start[1:] == start[:-1]
            bad = np.flatnonzero(same & (np.diff(times) != 1))
            if len(bad):
                i = int(bad[0])
                raise ValueError(
                    f"times must count up by one inside an episode; frames {i} and {i + 1} of "
                    f"episode {episode_ids[i]!r} have times {times[i]} and {times[i + 1]}"
                )
        if maze_ids is None:
            return cls(start, end, start, end, False)
        maze_ids = np.asarray(maze_ids)
        if maze_ids.shape != episode_ids.shape:
            raise ValueError(f"maze_ids {maze_ids.shape} must have the shape of episode_ids {episode_ids.shape}")
        gstart, gend = run_bounds(maze_ids, "maze_ids")
        if len(maze_ids) and (maze_ids[start] != maze_ids[end - 1]).any():
            raise ValueError("an episode spans two mazes (maze_ids change inside an episode)")
        return cls(start, end, gstart, gend, True)


def _as_gap(gap: Sequence[int]) -> tuple[int, int]:
    lo, hi = (int(v) for v in gap)
    if not 1 <= lo <= hi:
        raise ValueError(f"positive gap {tuple(gap)!r} must be (lo, hi) with 1 <= lo <= hi, e.g. (1, 5)")
    return lo, hi


def _draw_anchors(counts: np.ndarray, n: int, rng: np.random.Generator, what: str) -> np.ndarray:
    valid = np.flatnonzero(counts > 0)
    if len(valid) == 0:
        raise ValueError(
            f"no frame has a {what} partner: the episodes are too short for these gaps "
            "(make episodes longer, or lower the gaps)"
        )
    return valid[rng.integers(0, len(valid), size=n)]


def positive_pairs(
    index: EpisodeIndex, n: int, rng: np.random.Generator, *, gap: Sequence[int] = SPTM_POSITIVE_GAP
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` positive pairs ``(a, b)``: frames ``gap[0]..gap[1]`` steps apart in one episode.

    The anchor ``a`` is uniform over frames with at least one such partner; ``b`` is uniform
    over the anchor's partners, before or after it.

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.zeros(10, int), np.arange(10))
        >>> a, b = positive_pairs(idx, 100, np.random.default_rng(0), gap=(2, 3))
        >>> sorted(set(np.abs(a - b).tolist()))
        [2, 3]
    """
    lo, hi = _as_gap(gap)
    i = np.arange(index.n)
    left = np.clip(np.minimum(hi, i - index.start) - lo + 1, 0, None)
    right = np.clip(np.minimum(hi, index.end - 1 - i) - lo + 1, 0, None)
    a = _draw_anchors(left + right, n, rng, f"positive ({lo}-{hi} steps)")
    u = (rng.random(n) * (left[a] + right[a])).astype(np.int64)
    b = np.where(u < left[a], a - (lo + u), a + lo + (u - left[a]))
    return a, b


def negative_pairs(
    index: EpisodeIndex,
    n: int,
    rng: np.random.Generator,
    *,
    min_gap: int = SPTM_NEGATIVE_GAP,
    other_maze_fraction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` negative pairs ``(a, b)``: at least ``min_gap`` steps apart in one episode (SPTM),
    or, for a fraction ``other_maze_fraction`` of them, ``b`` from another maze.

    Same-episode negatives: the anchor is uniform over frames with a partner ``min_gap`` or
    more steps away, the partner uniform over those. Other-maze negatives: the anchor is
    uniform over all frames and the partner uniform over the frames of the other mazes (this
    needs an index built with ``maze_ids`` and at least two mazes).

    Raises:
        ValueError: ``min_gap < 1``, a fraction outside [0, 1], or other-maze negatives
            without maze ids or with a single maze.

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.zeros(30, int), np.arange(30))
        >>> a, b = negative_pairs(idx, 50, np.random.default_rng(0), min_gap=25)
        >>> bool((np.abs(a - b) >= 25).all())
        True
    """
    if int(min_gap) < 1:
        raise ValueError(f"min_gap={min_gap} must be >= 1 step")
    if not 0.0 <= other_maze_fraction <= 1.0:
        raise ValueError(f"other_maze_fraction={other_maze_fraction} must be in [0, 1]")
    min_gap = int(min_gap)
    n_other = int(round(n * other_maze_fraction))
    n_same = n - n_other
    i = np.arange(index.n)
    parts_a, parts_b = [], []
    if n_same:
        left = np.clip(i - min_gap - index.start + 1, 0, None)
        right = np.clip(index.end - i - min_gap, 0, None)
        a = _draw_anchors(left + right, n_same, rng, f"negative (>= {min_gap} steps)")
        u = (rng.random(n_same) * (left[a] + right[a])).astype(np.int64)
        parts_a.append(a)
        parts_b.append(np.where(u < left[a], index.start[a] + u, a + min_gap + (u - left[a])))
    if n_other:
        if not index.has_groups:
            raise ValueError("other-maze negatives need maze ids: build the EpisodeIndex with maze_ids=...")
        others = index.n - (index.group_end - index.group_start)
        a = _draw_anchors(others, n_other, rng, "other-maze (a second maze)")
        v = (rng.random(n_other) * others[a]).astype(np.int64)
        gs, gl = index.group_start[a], index.group_end[a] - index.group_start[a]
        parts_a.append(a)
        parts_b.append(np.where(v < gs, v, v + gl))
    if not parts_a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(parts_a), np.concatenate(parts_b)


def sample_pairs(
    index: EpisodeIndex,
    n: int,
    rng: np.random.Generator,
    *,
    positive_fraction: float = 0.5,
    positive_gap: Sequence[int] = SPTM_POSITIVE_GAP,
    negative_gap: int = SPTM_NEGATIVE_GAP,
    other_maze_fraction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` shuffled pairs ``(a, b, label)``, ``round(n * positive_fraction)`` positives
    (label 1) and the rest negatives (label 0); SPTM balanced them (0.5).

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.zeros(60, int), np.arange(60))
        >>> a, b, y = sample_pairs(idx, 10, np.random.default_rng(1))
        >>> a.shape, int(y.sum())
        ((10,), 5)
    """
    if not 0.0 <= positive_fraction <= 1.0:
        raise ValueError(f"positive_fraction={positive_fraction} must be in [0, 1]")
    n_pos = int(round(n * positive_fraction))
    pa, pb = (
        positive_pairs(index, n_pos, rng, gap=positive_gap) if n_pos else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    )
    na, nb = negative_pairs(index, n - n_pos, rng, min_gap=negative_gap, other_maze_fraction=other_maze_fraction)
    a, b = np.concatenate([pa, na]), np.concatenate([pb, nb])
    y = np.concatenate([np.ones(len(pa), np.int64), np.zeros(len(na), np.int64)])
    perm = rng.permutation(len(a))
    return a[perm], b[perm], y[perm]


def pair_labels(
    index: EpisodeIndex,
    a: np.ndarray,
    b: np.ndarray,
    *,
    positive_gap: Sequence[int] = SPTM_POSITIVE_GAP,
    negative_gap: int = SPTM_NEGATIVE_GAP,
) -> np.ndarray:
    """The label the rules give each pair: 1 positive, 0 negative, -1 neither.

    Positive: same episode, ``positive_gap[0] <= |a - b| <= positive_gap[1]``. Negative: same
    episode and ``|a - b| >= negative_gap``, or (with maze ids) different mazes. Neither:
    the gap in between, or another episode of the same maze.

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.zeros(40, int), np.arange(40))
        >>> pair_labels(idx, np.array([0, 0, 0]), np.array([3, 10, 30])).tolist()
        [1, -1, 0]
    """
    lo, hi = _as_gap(positive_gap)
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    same_ep = index.start[a] == index.start[b]
    other_maze = index.has_groups & (index.group_start[a] != index.group_start[b])
    gap = np.abs(a - b)
    out = np.full(a.shape, -1, np.int64)
    out[same_ep & (gap >= lo) & (gap <= hi)] = 1
    out[(same_ep & (gap >= negative_gap)) | other_maze] = 0
    return out


def contrastive_batch(
    index: EpisodeIndex,
    groups: int,
    per_group: int,
    rng: np.random.Generator,
    *,
    positive_gap: Sequence[int] = SPTM_POSITIVE_GAP,
    negative_gap: int = SPTM_NEGATIVE_GAP,
) -> tuple[np.ndarray, np.ndarray]:
    """``groups * per_group`` positive pairs ``(a, b)`` whose cross pairs are all negatives.

    The batch of an in-batch-negatives (InfoNCE) objective: every frame of the batch other
    than an anchor's own partner must be a valid negative for that anchor, by the rules of
    :func:`pair_labels`. ``groups`` distinct mazes are drawn (episodes when the index has no
    maze ids), one episode of each; the episode is cut into ``per_group`` equal segments and
    one anchor is drawn inside each, far enough from the segment's ends that anchors and their
    partners (``positive_gap`` steps before or after) of different segments lie at least
    ``negative_gap`` steps apart. So half of each anchor's negatives are far frames of its own
    episode (SPTM's hard negatives) and the rest come from other mazes.

    Returns:
        ``(a, b)``, each ``(groups * per_group,)`` int64, maze after maze.

    Raises:
        ValueError: fewer mazes than ``groups``, or no episode long enough for ``per_group``
            segments (each needs ``2 * (ceil((negative_gap - 1) / 2) + positive_gap[1]) + 1``
            frames).

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.repeat([0, 1, 2], 200), np.tile(np.arange(200), 3),
        ...                                maze_ids=np.repeat([0, 1, 2], 200))
        >>> a, b = contrastive_batch(idx, 2, 4, np.random.default_rng(0))
        >>> labels = pair_labels(idx, np.repeat(np.r_[a, b], 16), np.tile(np.r_[a, b], 16))
        >>> a.shape, bool((pair_labels(idx, a, b) == 1).all()), int((labels == 1).sum())
        ((8,), True, 16)
    """
    lo, hi = _as_gap(positive_gap)
    groups, per_group, negative_gap = int(groups), int(per_group), int(negative_gap)
    if groups < 1 or per_group < 1:
        raise ValueError(f"groups={groups} and per_group={per_group} must be >= 1")
    if negative_gap <= hi:
        raise ValueError(f"negative_gap={negative_gap} must exceed positive_gap[1]={hi}")
    margin = -(-(negative_gap - 1) // 2) + hi
    seg_min = 2 * margin + 1
    ep_start = np.unique(index.start)
    ep_len = index.end[ep_start] - ep_start
    ep_maze = index.group_start[ep_start]
    ok = ep_len >= per_group * seg_min
    mazes = np.unique(ep_maze[ok])
    if len(mazes) < groups:
        raise ValueError(
            f"a contrastive batch of {groups} mazes x {per_group} anchors needs {groups} mazes with an episode of "
            f">= {per_group * seg_min} frames; found {len(mazes)} (use fewer groups or anchors, or longer episodes)"
        )
    chosen = rng.choice(mazes, size=groups, replace=False)
    a = np.empty((groups, per_group), np.int64)
    for g, maze in enumerate(chosen):
        cand = np.flatnonzero(ok & (ep_maze == maze))
        e = cand[rng.integers(0, len(cand))]
        seg = ep_len[e] // per_group
        first = ep_start[e] + np.arange(per_group) * seg + margin  # each segment's first admissible anchor
        a[g] = first + rng.integers(0, seg - 2 * margin, size=per_group)
    a = a.reshape(-1)
    gap = rng.integers(lo, hi + 1, size=len(a))
    sign = np.where(rng.random(len(a)) < 0.5, -1, 1)
    return a, a + sign * gap


def heading_difference(h1, h2) -> np.ndarray:
    """Absolute difference of headings in degrees, in ``[0, 180]``.

    Example:
        >>> heading_difference(np.array([350.0, 10.0]), np.array([10.0, 200.0])).tolist()
        [20.0, 170.0]
    """
    return np.abs((np.asarray(h1, np.float64) - np.asarray(h2, np.float64) + 180.0) % 360.0 - 180.0)


def pose_pair_labels(
    index: EpisodeIndex,
    pose: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    *,
    positive_radius: float = 32.0,
    positive_heading: float = 30.0,
    negative_radius: float = 96.0,
) -> np.ndarray:
    """Pose rules for a pair: 1 positive, 0 negative, -1 neither (the reference of
    :func:`pose_contrastive_batch`).

    Positive: two distinct frames of one episode within ``positive_radius`` map units of each
    other (straight line) and ``positive_heading`` degrees of heading, however far apart in
    time (a revisit counts). Negative: one episode and more than ``negative_radius`` units
    apart (straight line, so at least as far by any path), or different mazes. Neither:
    anything else, including every pair from two episodes of the same maze (the same places
    under another texture variant).

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.zeros(3, int), np.arange(3))
        >>> pose = np.array([[0.0, 0, 0], [10, 0, 20], [200, 0, 0]], np.float32)
        >>> pose_pair_labels(idx, pose, np.array([0, 0, 0, 1]), np.array([1, 2, 0, 0])).tolist()
        [1, 0, -1, 1]
    """
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    pose = np.asarray(pose, np.float64)
    same_ep = index.start[a] == index.start[b]
    other_maze = index.has_groups & (index.group_start[a] != index.group_start[b])
    dist = np.linalg.norm(pose[a, :2] - pose[b, :2], axis=-1)
    dh = heading_difference(pose[a, 2], pose[b, 2])
    out = np.full(a.shape, -1, np.int64)
    out[same_ep & (a != b) & (dist <= positive_radius) & (dh <= positive_heading)] = 1
    out[(same_ep & (dist > negative_radius)) | other_maze] = 0
    return out


def pose_contrastive_batch(
    index: EpisodeIndex,
    pose: np.ndarray,
    groups: int,
    per_group: int,
    rng: np.random.Generator,
    *,
    positive_radius: float = 32.0,
    positive_heading: float = 30.0,
    negative_radius: float = 96.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``groups * per_group`` pose-positive pairs ``(a, b)`` whose cross pairs are all
    negatives by :func:`pose_pair_labels`: the batch of the ``positives="pose"`` InfoNCE.

    SPTM's temporal rule calls two frames 25 or more steps apart unreachable even when the
    random walk has come back to the same place (on the generated mazes about one such
    "negative" in six lies within 96 map units), and it never shows the network a place seen
    again later. Pretraining mazes are ours, so their frames' true poses can define the pairs
    instead: a partner is any other frame of the anchor's episode within ``positive_radius``
    units and ``positive_heading`` degrees, drawn uniformly; the anchors of one episode are
    drawn one by one in a random order, each kept only if it lies more than
    ``negative_radius + 2 * positive_radius`` units from every anchor kept so far, so every
    anchor and partner lies more than ``negative_radius`` units from every other pair's.
    Mazes are visited in a random order, one random episode of each, taking up to
    ``per_group`` anchors from each until the batch is full; when small mazes give fewer, the
    others give more.

    Returns:
        ``(a, b)``, each ``(groups * per_group,)`` int64.

    Raises:
        ValueError: the poses do not match the index, or the mazes cannot supply the batch.

    Example:
        >>> idx = EpisodeIndex.from_arrays(np.repeat([0, 1], 50), np.tile(np.arange(50), 2),
        ...                                maze_ids=np.repeat([0, 1], 50))
        >>> xy = np.tile(np.c_[np.arange(50) * 10.0, np.zeros(50), np.zeros(50)], (2, 1))
        >>> a, b = pose_contrastive_batch(idx, xy, 2, 2, np.random.default_rng(0))
        >>> cross = pose_pair_labels(idx, xy, np.repeat(np.r_[a, b], 8), np.tile(np.r_[a, b], 8))
        >>> a.shape, bool((pose_pair_labels(idx, xy, a, b) == 1).all()), int((cross == 1).sum())
        ((4,), True, 8)
    """
    groups, per_group = int(groups), int(per_group)
    if groups < 1 or per_group < 1:
        raise ValueError(f"groups={groups} and per_group={per_group} must be >= 1")
    pose = np.asarray(pose, np.float64)
    if pose.shape != (index.n, 3):
        raise ValueError(f"pose must be (frames, 3) = ({index.n}, 3) [x, y, angle]; got {pose.shape}")
    if not (positive_radius > 0 and 0 < positive_heading <= 180 and negative_radius > 0):
        raise ValueError(
            f"positive_radius={positive_radius} and negative_radius={negative_radius} must be > 0 and "
            f"positive_heading={positive_heading} in (0, 180] degrees"
        )
    need = groups * per_group
    sep = negative_radius + 2.0 * positive_radius
    ep_start = np.unique(index.start)
    ep_maze = index.group_start[ep_start]
    states = []  # per maze, in a random order: [episode start, episode end, scan order, next, kept]
    for maze in rng.permutation(np.unique(ep_maze)):
        eps = ep_start[ep_maze == maze]
        s = int(eps[rng.integers(0, len(eps))])
        e = int(index.end[s])
        states.append([s, e, rng.permutation(e - s), 0, []])
    a_out: list[int] = []
    b_out: list[int] = []
    quota = per_group
    while True:  # each maze up to `quota` anchors; raise the quota while mazes still have frames
        scanned = False
        for st in states:
            s, e, order, _, kept = st
            xy, hd = pose[s:e, :2], pose[s:e, 2]
            while len(kept) < quota and st[3] < len(order) and len(a_out) < need:
                c = int(order[st[3]])
                st[3] += 1
                scanned = True
                if kept and (np.linalg.norm(xy[kept] - xy[c], axis=-1) <= sep).any():
                    continue
                ok = (np.linalg.norm(xy - xy[c], axis=-1) <= positive_radius) & (
                    heading_difference(hd, hd[c]) <= positive_heading
                )
                ok[c] = False
                partners = np.flatnonzero(ok)
                if len(partners) == 0:
                    continue
                kept.append(c)
                a_out.append(s + c)
                b_out.append(s + int(partners[rng.integers(0, len(partners))]))
            if len(a_out) == need:
                return np.asarray(a_out, np.int64), np.asarray(b_out, np.int64)
        if not scanned:
            break
        quota += per_group
    raise ValueError(
        f"the mazes supply only {len(a_out)} of the {need} anchors a pose batch needs ({groups} x {per_group}), "
        f"each more than {sep:.0f} units from the others of its episode: use fewer anchors per maze "
        "(more contrastive_mazes), more mazes, or a smaller negative_radius"
    )
