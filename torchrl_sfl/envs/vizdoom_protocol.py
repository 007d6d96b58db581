"""The protocol of a ViZDoom run: env settings, map, presets and evaluation tasks.

:func:`vizdoom_protocol` turns the choices of a run (map or generated maze, fixed or random
spawn, SFL and encoder presets) into what training and evaluation need: the
:class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` keyword arguments, the start-goal tasks
(:mod:`torchrl_sfl.envs.tasks`), the map geometry and the preset names. Used by
``examples/sfl_vizdoom.py`` and ``benchmarks/sfl_vizdoom_diagnostics.py``; the two pieces
that need no ViZDoom, :func:`vizdoom_env_settings` and :func:`vizdoom_protocol_pairs`, can be
called on their own.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from torchrl_sfl.envs.tasks import (
    FIXED_SPAWN_BUDGETS,
    FIXED_SPAWN_START,
    RANDOM_SPAWN_BUDGETS,
    Pairs,
    Pose,
    fixed_spawn_pairs,
    fixed_start_ring_pairs,
    pairs_to_tasks,
    random_spawn_pairs,
)

__all__ = ["TEST1_MAP", "ViZDoomProtocol", "vizdoom_env_settings", "vizdoom_protocol_pairs", "vizdoom_protocol"]


#: Map name fragment of Test-1 (``deepmind_small``), whose fixed-spawn protocol has published discs.
TEST1_MAP = "deepmind_small"


class ViZDoomProtocol(NamedTuple):
    """What :func:`vizdoom_protocol` selects for one map and protocol.

    Attributes:
        env_kwargs: keyword arguments of :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv`
            (frame format, map or generated maze, spawn; ``default_start`` for fixed spawn).
        tasks: the evaluation tasks (:func:`pairs_to_tasks`), the same for every training seed.
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`.
        name: a short name of the map, e.g. ``"deepmind_small-map05"`` or ``"maze5x5-s0"``.
        preset: the :class:`~torchrl_sfl.agents.SFLConfig` preset name.
        encoder_preset: the :class:`~torchrl_sfl.modules.vizdoom_encoder.ViZDoomEncoder` preset name.
    """

    env_kwargs: dict
    tasks: list
    geometry: Any
    name: str
    preset: str
    encoder_preset: str


def vizdoom_env_settings(
    *,
    protocol: str = "fixed",
    wad: str | os.PathLike | None = None,
    map_name: str | None = None,
    maze: str = "5x5",
    maze_seed: int = 0,
    preset: str | None = None,
    encoder: str | None = None,
    encoder_weights: str | os.PathLike | None = None,
) -> tuple[dict, str, str, str]:
    """The env settings, map name, SFL preset and encoder preset of a ViZDoom run.

    Args:
        protocol: ``"fixed"`` (train and test from one start) or ``"random"`` spawn.
        wad: WAD file; ``None`` generates a maze of size ``maze``.
        map_name: map in the WAD, e.g. ``"map05"`` (``None``: the first).
        maze: generated maze size ``"ROWSxCOLS"`` (without ``wad``).
        maze_seed: seed of the generated maze.
        preset: SFLConfig preset (default ``"vizdoom-cpu-<protocol>"``).
        encoder: encoder preset (default ``"cpu"`` for the ``vizdoom-cpu-*`` presets, else
            ``"paper"``), or ``"oracle"`` (:class:`~torchrl_sfl.modules.OraclePoseEncoder`:
            features of the true pose, a privileged diagnostic; the frames are then the
            ``"cpu"`` preset's, the cheapest to render, and unused), or ``"pretrained"``
            (:class:`~torchrl_sfl.pretraining.FrozenStackEncoder`: a frozen siamese branch
            pretrained on generated mazes; its frame format is read from ``encoder_weights``).
        encoder_weights: the weights file of the ``"pretrained"`` encoder
            (``python -m torchrl_sfl.pretraining ... --out DIR`` writes ``DIR/encoder.pt``;
            ``None``: the shipped CPU weights,
            :data:`~torchrl_sfl.pretraining.weights.SHIPPED_WEIGHTS`).

    Returns:
        ``(env_kwargs, name, preset, encoder_preset)``: the frames follow the encoder preset
        (grayscale for one channel, downsampled from 120 rows to its frame size).

    Raises:
        ValueError: an unknown protocol or encoder preset, a preset that is not an SFL preset
            or is a MiniGrid one, or a maze size that is not ``ROWSxCOLS``.
        FileNotFoundError: ``encoder_weights`` does not exist (or, without it, the shipped
            weights are missing).

    Example:
        >>> env_kwargs, name, preset, encoder = vizdoom_env_settings(maze="3x4", maze_seed=2)
        >>> env_kwargs["maze_kwargs"], name, preset, encoder
        ({'rows': 3, 'cols': 4, 'seed': 2}, 'maze3x4-s2', 'vizdoom-cpu-fixed', 'cpu')
    """
    from torchrl_sfl.agents.config import PRESETS
    from torchrl_sfl.modules.oracle import ORACLE_ENCODER
    from torchrl_sfl.modules.vizdoom_encoder import VIZDOOM_ENCODER_PRESETS
    from torchrl_sfl.pretraining.encoder import PRETRAINED_ENCODER

    if protocol not in ("fixed", "random"):
        raise ValueError(f"protocol={protocol!r}: use 'fixed' or 'random'")
    preset = preset or f"vizdoom-cpu-{protocol}"
    if preset not in PRESETS or preset.startswith("minigrid"):
        what = "a MiniGrid preset" if preset.startswith("minigrid") else "not an SFL preset"
        raise ValueError(f"preset={preset!r} is {what}; a ViZDoom run takes one of "
                         f"{sorted(p for p in PRESETS if not p.startswith('minigrid'))}")
    if encoder is not None and encoder not in (ORACLE_ENCODER, PRETRAINED_ENCODER, *VIZDOOM_ENCODER_PRESETS):
        raise ValueError(f"unknown encoder preset {encoder!r}; choose one of "
                         f"{[*sorted(VIZDOOM_ENCODER_PRESETS), ORACLE_ENCODER, PRETRAINED_ENCODER]}")
    encoder_preset = encoder or ("cpu" if preset.startswith("vizdoom-cpu") else "paper")
    if encoder_preset == PRETRAINED_ENCODER:
        from torchrl_sfl.pretraining.weights import read_record, shipped_weights

        if encoder_weights is None:  # the CPU-size weights shipped in the package
            encoder_weights = shipped_weights()

        enc_cfg = read_record(encoder_weights)["net_kwargs"]
    else:
        enc_cfg = VIZDOOM_ENCODER_PRESETS["cpu" if encoder_preset == ORACLE_ENCODER else encoder_preset]
    env_kwargs = dict(grayscale=enc_cfg["frame_channels"] == 1, downsample=120 // enc_cfg["frame_size"][0],
                      random_start=protocol == "random")
    if wad is None:
        try:
            rows, cols = (int(v) for v in maze.lower().split("x"))
        except ValueError:
            rows = cols = 0
        if rows < 1 or cols < 1:
            raise ValueError(f"maze={maze!r}: expected ROWSxCOLS with two positive integers, e.g. '5x5'")
        env_kwargs["maze_kwargs"] = dict(rows=rows, cols=cols, seed=maze_seed)
        name = f"maze{rows}x{cols}-s{maze_seed}"
    else:
        env_kwargs["wad"] = str(Path(wad).expanduser().resolve())
        env_kwargs["map"] = map_name
        name = f"{Path(wad).name.split('.')[0]}-{map_name or 'first'}"
    return env_kwargs, name, preset, encoder_preset


def vizdoom_protocol_pairs(
    geometry,
    *,
    protocol: str,
    name: str,
    spawn: Sequence[float],
    start: Sequence[float] | None = None,
    pairs: int = 50,
    progress: bool = False,
) -> tuple[Pairs, dict[str, int], Pose | None]:
    """The start-goal pairs (pairs seed 0) and budgets of a protocol on a map.

    Random spawn: :func:`random_spawn_pairs`. Fixed spawn: the published discs
    (:func:`fixed_spawn_pairs`) on Test-1 from its start, else :func:`fixed_start_ring_pairs`
    from ``start`` (default: Test-1's :data:`FIXED_SPAWN_START` on Test-1, else ``spawn``).

    Args:
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`.
        protocol: ``"fixed"`` or ``"random"``.
        name: the map name (:func:`vizdoom_env_settings`); Test-1 when it holds :data:`TEST1_MAP`.
        spawn: the map's own player spawn ``[x, y, angle]``.
        start: fixed-spawn start ``[x, y, angle]``, or ``None`` for the default.
        pairs: start-goal pairs per difficulty (paper 50).
        progress: a progress bar while random-spawn pairs are drawn (one distance field per
            start: seconds to minutes on a large map).

    Returns:
        ``(pairs, budgets, default_start)``: ``default_start`` is the fixed-spawn start
        (where training resets start), ``None`` for random spawn.

    Example:
        >>> from torchrl_sfl.envs.mazes import generate_maze
        >>> geo = generate_maze(rows=5, cols=5, seed=0).geometry
        >>> p, budgets, start = vizdoom_protocol_pairs(geo, protocol="fixed", name="maze5x5-s0",
        ...                                            spawn=(48.0, 48.0, 0.0), pairs=2)
        >>> start, budgets == RANDOM_SPAWN_BUDGETS, [len(v) for v in p.values()]
        ((48.0, 48.0, 0.0), True, [2, 2, 2])
    """
    if protocol == "random":
        from tqdm.auto import tqdm

        with tqdm(total=pairs * len(RANDOM_SPAWN_BUDGETS), desc="start-goal pairs", unit="pair", leave=False,
                  disable=not progress) as bar:
            found = random_spawn_pairs(geometry, n_per_level=pairs, seed=0, on_pair=lambda _: bar.update(1))
        return found, RANDOM_SPAWN_BUDGETS, None
    test1_discs = TEST1_MAP in name and start is None  # the published discs need Test-1's own start
    if start is not None:
        start = tuple(float(v) for v in start)
    elif TEST1_MAP in name:
        start = FIXED_SPAWN_START
    else:
        start = tuple(float(v) for v in spawn)
    if test1_discs:
        return fixed_spawn_pairs(geometry, n_per_level=pairs, seed=0), FIXED_SPAWN_BUDGETS, start
    return fixed_start_ring_pairs(geometry, start, n_per_level=pairs, seed=0), RANDOM_SPAWN_BUDGETS, start


def vizdoom_protocol(
    *,
    protocol: str = "fixed",
    wad: str | os.PathLike | None = None,
    map_name: str | None = None,
    maze: str = "5x5",
    maze_seed: int = 0,
    start: Sequence[float] | None = None,
    preset: str | None = None,
    encoder: str | None = None,
    pairs: int = 50,
    encoder_weights: str | os.PathLike | None = None,
    progress: bool = False,
) -> ViZDoomProtocol:
    """Env settings, evaluation tasks, map geometry, map name, SFL preset and encoder preset
    of a ViZDoom map and protocol (as ``examples/sfl_vizdoom.py`` runs them).

    The map is probed once (a :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv`) for its
    geometry and player spawn; the pairs use seed 0, so every training seed meets the same
    tasks. Arguments as :func:`vizdoom_env_settings` and :func:`vizdoom_protocol_pairs`
    (``progress``: a progress bar while random-spawn pairs are drawn).

    Returns:
        A :class:`ViZDoomProtocol`; with fixed spawn its ``env_kwargs`` hold
        ``default_start`` (training resets start there).
    """
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    env_kwargs, name, preset, encoder_preset = vizdoom_env_settings(
        protocol=protocol, wad=wad, map_name=map_name, maze=maze, maze_seed=maze_seed, preset=preset,
        encoder=encoder, encoder_weights=encoder_weights)
    probe = ViZDoomGoalEnv(**env_kwargs)
    geometry = probe.geometry
    spawn = probe.reset()["pose"].tolist()
    probe.close()
    task_pairs, budgets, default_start = vizdoom_protocol_pairs(
        geometry, protocol=protocol, name=name, spawn=spawn, start=start, pairs=pairs, progress=progress)
    if default_start is not None:
        env_kwargs["default_start"] = default_start  # training resets start here
    return ViZDoomProtocol(env_kwargs, pairs_to_tasks(task_pairs, budgets), geometry, name, preset, encoder_preset)
