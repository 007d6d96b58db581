"""Random-action frames from generated mazes: the data of encoder pretraining.

SPTM collected its reachability data by uniform random actions (7 actions, each held for 4
tics) in 10,000-step episodes on 400 re-textured copies of its one training maze. We have a
maze generator (:func:`torchrl_sfl.envs.mazes.generate_maze`), so every maze here is a new
layout as well as a new set of wall, floor and ceiling textures, with landmark decorations:
:func:`maze_kwargs_for_seed` derives all of a maze's arguments from its seed, and
:func:`collect_frames` drives :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` on each of
them with uniform random actions over its 7-action set (action repeat = the env's
``frame_skip``, 4 tics) from a random free start, one texture variant per episode, and keeps
single frames with their episode id, time index, maze index and the true pose (the pose is for
diagnostics only; training never reads it).

**No evaluation map is ever in this data.** The data source takes maze *seeds*, never a
WAD: :func:`check_pretraining_source` refuses any path (SPTM's maps in ``shared/maps``, a
re-textured copy of one, any other WAD) with a ``ValueError``, and refuses maze seeds below
:data:`PRETRAIN_SEED_BASE`: seeds ``0..999`` are the generated mazes that the benchmarks and
examples evaluate on (``examples/sfl_vizdoom.py --maze-seed 0``, ``benchmarks/sfl_vizdoom.py``
and ``benchmarks/random_actions_vizdoom.py`` use seed 0), so pretraining mazes are
``>= 1000``.

Example:
    >>> kw = maze_kwargs_for_seed(1000)
    >>> kw["seed"], kw["objects"], 3 <= kw["rows"] <= 8
    (1000, True, True)
    >>> check_pretraining_source("../shared/maps/sptm/office2.wad_manymaps_test.wad")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: pretraining data comes from generated mazes only (maze seeds >= 1000), never from a WAD file: ...
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

__all__ = [
    "PRETRAIN_SEED_BASE",
    "EVALUATION_WADS",
    "FLOOR_FLATS",
    "CEILING_FLATS",
    "TEXTURE_POOLS",
    "pool_textures",
    "maze_arguments",
    "FrameDataset",
    "check_pretraining_source",
    "pretraining_seeds",
    "maze_kwargs_for_seed",
    "collect_frames",
]

#: Generated-maze seeds at or above this value are reserved for pretraining; seeds below it
#: are the mazes that benchmarks, examples and the place-recognition benchmark evaluate on.
PRETRAIN_SEED_BASE = 1000

#: File names of the evaluation maps (SPTM's maps in ``shared/maps/sptm``): Test-1
#: (deepmind_small), Test-2 (open_space_five), Test-4/Test-5 (office1), Test-6 (office2) and
#: the SGM-Map (the train maze, D3_battle_navigation_split). Named in the refusal message.
EVALUATION_WADS: frozenset[str] = frozenset(
    {
        "D3_battle_navigation_split.wad",
        "deepmind_small.wad_manymaps_test.wad",
        "office1.wad_manymaps_test.wad",
        "office2.wad_manymaps_test.wad",
        "open_space_five.wad_manymaps_test.wad",
    }
)
_EVAL_STEMS = tuple(name.split(".")[0].lower() for name in EVALUATION_WADS)

#: freedoom2 flats drawn for floors and ceilings (all present in the bundled IWAD).
FLOOR_FLATS: tuple[str, ...] = (
    "FLOOR0_1",
    "FLOOR0_3",
    "FLOOR0_6",
    "FLOOR1_1",
    "FLOOR4_8",
    "FLOOR5_1",
    "FLOOR7_1",
    "FLAT1",
    "FLAT5_1",
    "FLAT5_4",
    "FLAT14",
    "FLAT20",
)
CEILING_FLATS: tuple[str, ...] = (
    "CEIL1_1",
    "CEIL1_3",
    "CEIL3_1",
    "CEIL3_5",
    "CEIL4_1",
    "CEIL5_1",
    "FLAT1",
    "FLAT9",
    "FLAT18",
    "FLAT23",
)


def _wad_refusal(source) -> ValueError:
    text = os.fspath(source)
    name = Path(text).name
    where = ""
    parts = {p.lower() for p in Path(text).expanduser().resolve().parts}
    if name in EVALUATION_WADS or any(stem in name.lower() for stem in _EVAL_STEMS):
        where = ", one of SPTM's maps (Test-1..Test-6 and the SGM-Map are evaluation maps)"
    elif "maps" in parts and "shared" in parts:
        where = ", a file of shared/maps (evaluation maps)"
    return ValueError(
        f"pretraining data comes from generated mazes only (maze seeds >= {PRETRAIN_SEED_BASE}), never from a "
        f"WAD file: got {text!r}{where}. Pass maze seeds instead, e.g. pretraining_seeds(64)."
    )


def check_pretraining_source(source) -> int:
    """Check one entry of a pretraining data source; return it as a maze seed.

    Accepted: an integer maze seed ``>= PRETRAIN_SEED_BASE`` or a
    :class:`~torchrl_sfl.envs.mazes.Maze` generated with such a seed (its seed is returned).
    Refused: any path or WAD (``str``, ``os.PathLike``, ``bytes``), including SPTM's maps and
    any copy of them, and seeds below :data:`PRETRAIN_SEED_BASE` (evaluation mazes).

    Raises:
        ValueError: the source is refused; the message says why and what to pass instead.

    Example:
        >>> check_pretraining_source(1003)
        1003
        >>> check_pretraining_source(0)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: maze seed 0 is reserved for evaluation (seeds < 1000 are the mazes benchmarks and examples ...
    """
    from torchrl_sfl.envs.mazes import Maze

    if isinstance(source, (str, bytes, os.PathLike)):
        raise _wad_refusal(source.decode() if isinstance(source, bytes) else source)
    if isinstance(source, Maze):
        source = source.seed
    if isinstance(source, (bool, np.bool_)) or not isinstance(source, (int, np.integer)):
        raise ValueError(
            f"pretraining source {source!r} must be a maze seed (int >= {PRETRAIN_SEED_BASE}) or a "
            "generated Maze; WAD files are never accepted"
        )
    from torchrl_sfl.evaluation.place_recognition import HELD_OUT_MAZE

    if int(source) == HELD_OUT_MAZE["seed"]:
        raise ValueError(
            f"maze seed {int(source)} is the place-recognition benchmark's held-out maze "
            "(torchrl_sfl.evaluation.place_recognition.HELD_OUT_MAZE); pick another pretraining seed"
        )
    if source < PRETRAIN_SEED_BASE:
        raise ValueError(
            f"maze seed {int(source)} is reserved for evaluation (seeds < {PRETRAIN_SEED_BASE} are the "
            f"mazes benchmarks and examples evaluate on); pretraining mazes use seeds >= "
            f"{PRETRAIN_SEED_BASE}, e.g. pretraining_seeds(64)"
        )
    return int(source)


def pretraining_seeds(n: int, *, start: int = PRETRAIN_SEED_BASE) -> list[int]:
    """``n`` consecutive pretraining maze seeds from ``start`` (>= :data:`PRETRAIN_SEED_BASE`).

    Example:
        >>> pretraining_seeds(3), pretraining_seeds(2, start=1010)
        ([1000, 1001, 1002], [1010, 1011])
    """
    if n < 0:
        raise ValueError(f"n={n} must be >= 0")
    check_pretraining_source(start)
    return list(range(start, start + n))


#: Wall-texture pools of the pretraining mazes: ``"default"`` the maze generator's 32
#: (:data:`~torchrl_sfl.envs.mazes.DEFAULT_TEXTURES`); ``"freedoom2"`` every wall texture of
#: the IWAD bundled with vizdoom except the see-through (``MID*``) and sky (``*SKY*``) ones,
#: with floors and ceilings from all its flats but the sky. A Doom map draws its textures from
#: its IWAD: SPTM's test maps use 65-68 distinct names, 6-9 % of their texture slots in the
#: default 32 (``benchmarks/texture_coverage.py``).
TEXTURE_POOLS: tuple[str, ...] = ("default", "freedoom2")


def pool_textures(name: str) -> tuple[tuple[str, ...] | None, tuple[str, ...], tuple[str, ...]]:
    """``(wall textures or None for the generator's default, floor flats, ceiling flats)``
    of a pool of :data:`TEXTURE_POOLS`.

    Example:
        >>> walls, floors, ceilings = pool_textures("default")
        >>> walls is None, floors == FLOOR_FLATS
        (True, True)
    """
    if name == "default":
        return None, FLOOR_FLATS, CEILING_FLATS
    if name == "freedoom2":
        from torchrl_sfl.envs.wad import freedoom2_flats, freedoom2_textures

        walls = tuple(sorted(t for t in freedoom2_textures() if not t.startswith("MID") and "SKY" not in t))
        flats = tuple(sorted(f for f in freedoom2_flats() if "SKY" not in f))
        return walls, flats, flats
    raise ValueError(f"unknown texture pool {name!r}; choose one of {TEXTURE_POOLS}")


def maze_kwargs_for_seed(
    seed: int,
    *,
    rows: Sequence[int] = (3, 8),
    cols: Sequence[int] = (3, 8),
    cell_sizes: Sequence[float] = (96.0, 128.0, 160.0, 192.0),
    loops: Sequence[float] = (0.0, 0.5),
    texture_variants: int = 4,
    texture_pool: str = "default",
) -> dict:
    """The :func:`~torchrl_sfl.envs.mazes.generate_maze` arguments of pretraining maze ``seed``.

    Everything is drawn from ``seed``: rows and cols uniform in the inclusive ranges, a cell
    size from ``cell_sizes``, a loop fraction uniform in ``loops`` (wider cells and loops give
    open areas, as the evaluation maps have), floor and ceiling flats from
    :data:`FLOOR_FLATS` / :data:`CEILING_FLATS`, one landmark decoration per 3-8 cells, and
    ``texture_variants`` wall-texture variants (the maps ``MAP01..``); the wall textures come
    from the generator's own pool (:data:`~torchrl_sfl.envs.mazes.DEFAULT_TEXTURES`) or, with
    ``texture_pool="freedoom2"``, from the whole IWAD (:func:`pool_textures`; the result then
    names the pool, and :func:`maze_arguments` gives what ``generate_maze`` takes).

    Raises:
        ValueError: a seed below :data:`PRETRAIN_SEED_BASE`, or empty/inverted ranges.
    """
    seed = check_pretraining_source(seed)
    r_lo, r_hi = (int(v) for v in rows)
    c_lo, c_hi = (int(v) for v in cols)
    l_lo, l_hi = (float(v) for v in loops)
    if not (2 <= r_lo <= r_hi and 2 <= c_lo <= c_hi and 0.0 <= l_lo <= l_hi <= 1.0 and len(cell_sizes)):
        raise ValueError(
            f"bad maze ranges rows={tuple(rows)} cols={tuple(cols)} loops={tuple(loops)} "
            f"cell_sizes={tuple(cell_sizes)}: need 2 <= lo <= hi, 0 <= loops lo <= hi <= 1"
        )
    _, floors, ceilings = pool_textures(texture_pool)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    r, c = int(rng.integers(r_lo, r_hi + 1)), int(rng.integers(c_lo, c_hi + 1))
    extra = {} if texture_pool == "default" else {"texture_pool": texture_pool}
    return dict(
        rows=r,
        cols=c,
        cell_size=float(cell_sizes[int(rng.integers(len(cell_sizes)))]),
        loops=round(float(rng.uniform(l_lo, l_hi)), 3),
        seed=seed,
        texture_variants=int(texture_variants),
        objects=True,
        n_objects=max(1, (r * c) // int(rng.integers(3, 9))),
        floor_texture=floors[int(rng.integers(len(floors)))],
        ceiling_texture=ceilings[int(rng.integers(len(ceilings)))],
        **extra,
    )


def maze_arguments(kwargs: dict) -> dict:
    """The :func:`~torchrl_sfl.envs.mazes.generate_maze` arguments of a
    :func:`maze_kwargs_for_seed` result: a named ``texture_pool`` becomes its ``textures``.

    Example:
        >>> kw = maze_kwargs_for_seed(1000)
        >>> maze_arguments(kw) == kw
        True
    """
    kwargs = dict(kwargs)
    walls, _, _ = pool_textures(kwargs.pop("texture_pool", "default"))
    if walls is not None:
        kwargs["textures"] = walls
    return kwargs


@dataclass
class FrameDataset:
    """Single frames of random exploration with their episode, time, maze and pose.

    Frames are stored episode after episode (time counting up by one) and maze after maze,
    as :class:`~torchrl_sfl.pretraining.pairs.EpisodeIndex` needs.

    Attributes:
        frames: ``(N, C, H, W)`` uint8.
        episode: ``(N,)`` int64 episode id (unique over the dataset).
        time: ``(N,)`` int64 step index inside the episode (0 = the reset frame).
        maze: ``(N,)`` int64 index into ``maze_seeds``.
        pose: ``(N, 3)`` float32 true ``[x, y, angle]`` (diagnostics only).
        maze_seeds: the generated-maze seed of each maze index.
        description: how the data was made (seeds, maze arguments, steps, frame format).
    """

    frames: torch.Tensor
    episode: np.ndarray
    time: np.ndarray
    maze: np.ndarray
    pose: np.ndarray
    maze_seeds: list[int]
    description: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def index(self):
        """The :class:`~torchrl_sfl.pretraining.pairs.EpisodeIndex` of the frames."""
        from torchrl_sfl.pretraining.pairs import EpisodeIndex

        return EpisodeIndex.from_arrays(self.episode, self.time, self.maze)


def _frame_format(frame_channels: int, frame_size: Sequence[int]) -> dict:
    h, w = (int(v) for v in frame_size)
    if frame_channels not in (1, 3):
        raise ValueError(f"frame_channels={frame_channels} must be 1 (grayscale) or 3 (RGB)")
    if (h, w) not in ((120, 160), (60, 80)):
        raise ValueError(f"frame_size={(h, w)} must be (120, 160) or (60, 80) (the env's frame sizes)")
    return dict(grayscale=frame_channels == 1, downsample=120 // h)


def collect_frames(
    sources: Iterable,
    *,
    episodes_per_maze: int = 2,
    episode_steps: int = 1000,
    frame_channels: int = 1,
    frame_size: Sequence[int] = (60, 80),
    action_repeat: int = 4,
    maze_ranges: dict | None = None,
    seed: int = 0,
    first_episode: int = 0,
    progress=None,
) -> FrameDataset:
    """Uniform random actions on generated mazes; every frame stored (see the module doc).

    Each maze (a seed ``>= PRETRAIN_SEED_BASE``, made with :func:`maze_kwargs_for_seed`) gets
    ``episodes_per_maze`` episodes of ``episode_steps`` agent steps (``episode_steps + 1``
    frames with the reset frame), episode ``e`` on texture variant ``e % texture_variants``,
    from a uniformly random free start pose, actions uniform over the env's
    :data:`~torchrl_sfl.envs.vizdoom.ACTION_NAMES` each held for ``action_repeat`` tics, the
    landmark decorations kept (``remove_objects=False``).

    Args:
        sources: maze seeds (or generated :class:`~torchrl_sfl.envs.mazes.Maze` objects, whose
            seed is used); any path is refused (:func:`check_pretraining_source`).
        episodes_per_maze, episode_steps: episodes per maze and agent steps per episode.
        frame_channels, frame_size: 1 channel 60x80 (the CPU encoder's frames) or 3 channels
            120x160 (the paper's).
        action_repeat: tics per agent step (the env's ``frame_skip``; SPTM and SFL: 4).
        maze_ranges: keyword arguments of :func:`maze_kwargs_for_seed` (size ranges etc.).
        seed: seed of the actions, starts and engines (per episode: ``seed``, the maze seed and
            the episode number).
        first_episode: number of each maze's first episode here: ``collect_frames(seeds,
            episodes_per_maze=1, first_episode=2)`` gives each maze's third episode (new starts
            and actions, texture variant ``2 % texture_variants``), e.g. as held-out episodes.
        progress: a ``tqdm`` bar to advance by one per frame, or ``None``.

    Raises:
        ValueError: a refused source, no source, or bad counts.
    """
    from torchrl_sfl.envs.vizdoom import ACTION_NAMES, ViZDoomGoalEnv

    seeds = [check_pretraining_source(s) for s in sources]
    if not seeds:
        raise ValueError("no maze seeds given: pass at least one, e.g. pretraining_seeds(64)")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"maze seeds repeat: {seeds}")
    for name, v, low in (
        ("episodes_per_maze", episodes_per_maze, 1),
        ("episode_steps", episode_steps, 1),
        ("action_repeat", action_repeat, 1),
        ("first_episode", first_episode, 0),
    ):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f"{name}={v!r} must be an int >= {low}")
    fmt = _frame_format(frame_channels, frame_size)
    ranges = dict(maze_ranges or {})
    n_total = len(seeds) * episodes_per_maze * (episode_steps + 1)
    frames = torch.empty((n_total, frame_channels, *(int(v) for v in frame_size)), dtype=torch.uint8)
    pose = np.empty((n_total, 3), np.float32)
    n_act = len(ACTION_NAMES)
    mazes, t0, k = [], time.perf_counter(), 0
    for m, maze_seed in enumerate(seeds):
        kw = maze_kwargs_for_seed(maze_seed, **ranges)
        mazes.append(kw)
        for e in range(first_episode, first_episode + episodes_per_maze):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), maze_seed, e]))
            env = ViZDoomGoalEnv(
                maze_kwargs=maze_arguments(kw),
                map=f"MAP{e % kw['texture_variants'] + 1:02d}",
                remove_objects=False,
                random_start=True,
                frame_skip=action_repeat,
                max_steps=episode_steps + 1,
                seed=int(rng.integers(2**31)),
                **fmt,
            )
            try:
                td = env.reset()
                actions = torch.as_tensor(rng.integers(0, n_act, size=episode_steps))
                for t in range(episode_steps + 1):
                    if t:
                        td.set("action", actions[t - 1])
                        td = env.step(td)["next"]
                    frames[k] = td["pixels"]
                    pose[k] = td["pose"].numpy()
                    k += 1
                    if progress is not None:
                        progress.update(1)
            finally:
                env.close()
    wall = time.perf_counter() - t0
    per_ep = episode_steps + 1
    episode = np.repeat(np.arange(len(seeds) * episodes_per_maze, dtype=np.int64), per_ep)
    description = dict(
        source="generated mazes (torchrl_sfl.envs.mazes.generate_maze); no WAD, no evaluation map",
        maze_seeds=seeds,
        maze_kwargs=mazes,
        maze_ranges={k: list(v) if isinstance(v, (tuple, list)) else v for k, v in ranges.items()},
        episodes_per_maze=episodes_per_maze,
        first_episode=first_episode,
        episode_steps=episode_steps,
        frames=n_total,
        action_repeat=action_repeat,
        actions=f"uniform over {n_act} ({', '.join(ACTION_NAMES)})",
        frame_channels=frame_channels,
        frame_size=[int(v) for v in frame_size],
        seed=int(seed),
        collect_wall_s=round(wall, 2),
        frames_per_s=round(n_total / wall, 1) if wall > 0 else None,
    )
    return FrameDataset(
        frames=frames,
        episode=episode,
        time=np.tile(np.arange(per_ep, dtype=np.int64), len(seeds) * episodes_per_maze),
        maze=np.repeat(np.arange(len(seeds), dtype=np.int64), episodes_per_maze * per_ep),
        pose=pose,
        maze_seeds=seeds,
        description=description,
    )
