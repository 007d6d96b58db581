"""A trained run read back from its folder: checkpoint, SF network, landmark graph, map.

:func:`load_run` reads ``<run>/checkpoint.pt`` with the package's checkpoint loader
(:func:`~torchrl_sfl.agents.checkpoint.load_checkpoint`: format version and checksum
checked), rebuilds the SF model, the landmark graph and the evaluation policy from the
config saved in it (:func:`~torchrl_sfl.agents.build_sfl_modules`), loads their weights and
buffers, and builds the run's world (:mod:`torchrl_sfl.plotting.worlds`) from the run
arguments the checkpoint records. Nothing is trained and no replay is built.

Run folders: the ``--out`` folder of ``examples/sfl_minigrid.py``, or a ``seed<k>`` folder
of ``examples/sfl_vizdoom.py`` (``--out`` holds one per seed). The checkpoint file itself
may be given too.

Example:
    >>> import tempfile
    >>> load_run(tempfile.mkdtemp())  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    FileNotFoundError: ... holds no checkpoint.pt ...
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["TrainedRun", "find_checkpoint", "load_run"]

_HOW = ("a run folder is the --out folder of examples/sfl_minigrid.py, or a seed<k> folder of "
        "examples/sfl_vizdoom.py (its --out holds one per seed)")


def find_checkpoint(path: str | os.PathLike) -> Path:
    """The checkpoint of a run folder (``<path>/checkpoint.pt``), or ``path`` if it is a file.

    Raises:
        FileNotFoundError: no such folder, or no ``checkpoint.pt`` in it; the message names the
            path, what is missing and what to pass instead (the ``seed<k>`` folders found
            below it, or how a run folder is made).
    """
    path = Path(path)
    if path.is_file():
        return path
    if not path.exists():
        raise FileNotFoundError(f"run folder {path} does not exist; {_HOW}")
    ckpt = path / "checkpoint.pt"
    if ckpt.is_file():
        return ckpt
    below = sorted({p.parent for p in [*path.glob("*/checkpoint.pt"), *path.glob("*/*/checkpoint.pt")]})
    if below:
        hint = f"; it holds runs: pass one of {', '.join(str(p) for p in below[:6])}"
    elif (path / "checkpoint.pt.prev").is_file():
        hint = (f"; only the previous checkpoint {path / 'checkpoint.pt.prev'} is there: copy it to "
                f"{ckpt} (cp {path / 'checkpoint.pt.prev'} {ckpt}) to draw that state")
    else:
        hint = (f"; {_HOW}, written at the end of training and every checkpoint interval (train one, e.g. "
                f"python examples/sfl_minigrid.py --frames 20000 --out {path})")
    raise FileNotFoundError(f"{path} holds no checkpoint.pt{hint}")


@dataclass
class TrainedRun:
    """A trained SFL run, rebuilt from its checkpoint for pictures.

    Attributes:
        folder: the run folder.
        checkpoint_path: its checkpoint.
        frames: env steps trained.
        config: the :class:`~torchrl_sfl.agents.SFLConfig` it trained with.
        run_args: the run arguments the checkpoint records (the example's flags).
        sf_model: the SF model (encoder and SF network), in eval mode.
        graph: the landmark graph, as saved.
        eval_policy: the evaluation-mode frontier policy over them.
        world: the run's :class:`~torchrl_sfl.plotting.worlds.MiniGridWorld` or
            :class:`~torchrl_sfl.plotting.worlds.ViZDoomWorld`.
        obs_key: the observation the encoder reads.
        extra: the trainer's extra state (``PoseDiagnosticsTrainer``: the landmarks' true poses).
        result: the run's ``result.json`` (empty if there is none).
    """

    folder: Path
    checkpoint_path: Path
    frames: int
    config: Any
    run_args: dict
    sf_model: torch.nn.Module
    graph: Any
    eval_policy: Any
    world: Any
    obs_key: str = "pixels"
    extra: dict = field(default_factory=dict)
    result: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """``"minigrid"`` or ``"vizdoom"``."""
        return self.world.kind

    @property
    def seed(self) -> int:
        """The run's seed (its evaluation seed in the examples)."""
        return int(self.config.seed)

    def landmark_positions(self) -> np.ndarray:
        """``(C, 2)`` true position of every landmark slot (NaN: unused or unknown)."""
        return self.world.landmark_positions(self.graph, self.extra)

    def state_sf(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalised state SFs of observations, as the graph and the policy use them."""
        return self.sf_model.state_sf(obs)

    def describe(self) -> str:
        """One line: map, env steps, landmarks and edges."""
        return (f"{self.world.name}, seed {self.seed}, {self.frames} env steps, {int(self.graph.num_landmarks)} "
                f"landmarks, {int(self.graph.adjacency.sum())} edges")


def _config(saved: dict, path: Path):
    from torchrl_sfl.agents import SFLConfig

    fields = {f.name for f in dataclasses.fields(SFLConfig)}
    unknown = sorted(set(saved) - fields)
    if unknown:
        raise ValueError(f"checkpoint {path} holds SFLConfig fields {unknown} that this torchrl-sfl does not know: "
                         "draw it with the torchrl-sfl commit that wrote it")
    cfg = dict(saved)
    if isinstance(cfg.get("sf_hidden"), list):
        cfg["sf_hidden"] = tuple(cfg["sf_hidden"])
    return SFLConfig(**cfg)


def _encoder(kind: str, run_args: dict, world, obs_shape: tuple, feature_dim: int):
    """The run's encoder (weights are loaded afterwards) and ``(obs_key, goal_key, obs_dtype, frame_stack)``."""
    if kind == "minigrid":
        from torchrl_sfl.modules import MiniGridEncoder

        return MiniGridEncoder(grid_size=obs_shape[0], feature_dim=feature_dim), ("pixels", "goal_pixels",
                                                                                  torch.uint8, 1)
    from torchrl_sfl.evaluation.pose_diagnostics import vizdoom_encoder
    from torchrl_sfl.pretraining.weights import resolve_weights

    weights = run_args.get("--encoder-weights")
    choice = vizdoom_encoder(run_args.get("--encoder") or "cpu", world.geometry,
                             weights=resolve_weights(weights) if weights else None)
    return choice.encoder, (choice.obs_key, choice.goal_key, choice.obs_dtype, choice.frame_stack)


def load_run(path: str | os.PathLike) -> TrainedRun:
    """Rebuild a trained run from its folder (or its ``checkpoint.pt``) for pictures.

    Args:
        path: the run folder (see the module docs) or its checkpoint file.

    Returns:
        The :class:`TrainedRun`: SF model, graph and evaluation policy with the checkpoint's
        weights and buffers, and the run's world.

    Raises:
        FileNotFoundError: no such folder, no checkpoint in it (see :func:`find_checkpoint`), or
            a file the run needs (its WAD, its pretrained encoder weights) has moved.
        ValueError: a damaged checkpoint or one of another format version (named by
            :func:`~torchrl_sfl.agents.checkpoint.load_checkpoint`, with the way out), a
            checkpoint that is no SFL trainer's, or one without the run arguments of the
            examples.
    """
    from torchrl_sfl.agents import build_sfl_modules, load_checkpoint
    from torchrl_sfl.plotting.worlds import world_from_run_args

    ckpt = find_checkpoint(path)
    folder = ckpt.parent
    sd = load_checkpoint(ckpt)  # format version and checksum checked
    missing = [k for k in ("config", "sf_model", "graph") if k not in sd]
    if missing:
        raise ValueError(f"checkpoint {ckpt} holds no {', '.join(missing)}: it is not an SFL trainer's checkpoint "
                         "(examples/sfl_minigrid.py or examples/sfl_vizdoom.py; the MSS example's cannot be drawn "
                         "as a landmark graph)")
    config = _config(sd["config"], ckpt)
    run_args = dict(sd.get("run_args") or {})
    if not run_args:
        raise ValueError(f"checkpoint {ckpt} records no run arguments, so its map is unknown: draw the checkpoints "
                         "of examples/sfl_minigrid.py or examples/sfl_vizdoom.py (format 3 records their flags)")
    kind = "minigrid" if "--layout" in run_args else "vizdoom"
    graph_sd = sd["graph"]
    obs_shape = tuple(graph_sd["obs"].shape[1:])
    world = world_from_run_args(run_args)
    encoder, (obs_key, goal_key, _, frame_stack) = _encoder(kind, run_args, world, obs_shape, config.feature_dim)
    if kind == "vizdoom":  # the world renders what the encoder reads
        world = world_from_run_args(run_args, obs_key=obs_key, frame_stack=frame_stack)
    if kind == "minigrid":
        from torchrl_sfl.envs import MiniGridGoalEnv

        num_actions = MiniGridGoalEnv.num_actions
    else:
        from torchrl_sfl.envs.vizdoom import ACTION_NAMES

        num_actions = len(ACTION_NAMES)
    sf_model, graph, _, eval_policy = build_sfl_modules(config, encoder=encoder, obs_shape=obs_shape,
                                                        num_actions=num_actions, obs_key=obs_key,
                                                        obs_dtype=graph_sd["obs"].dtype, goal_key=goal_key)
    try:
        sf_model.load_state_dict(sd["sf_model"])
        graph.load_state_dict(graph_sd)
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise ValueError(f"checkpoint {ckpt}: its weights do not fit the networks its config and run arguments "
                         f"build ({first}); draw it with the torchrl-sfl commit that wrote it") from None
    sf_model.eval()
    result_file = folder / "result.json"
    result = json.loads(result_file.read_text()) if result_file.is_file() else {}
    return TrainedRun(folder=folder, checkpoint_path=ckpt, frames=int(sd.get("frames", 0)), config=config,
                      run_args=run_args, sf_model=sf_model, graph=graph, eval_policy=eval_policy, world=world,
                      obs_key=obs_key, extra=dict(sd.get("extra") or {}), result=result)
