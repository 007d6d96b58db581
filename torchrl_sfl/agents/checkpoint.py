"""Checkpoint files: atomic writes and a format version.

A checkpoint is one ``torch.save`` file holding ``{"format_version": FORMAT_VERSION, ...}``
(the trainer's state, see :meth:`~torchrl_sfl.agents.trainer.SFLTrainer.state_dict`).
Loading a file of another format version is refused with a message naming the fix, rather
than patched up by compatibility shims.

Why not ``torchrl.checkpoint``: torchrl 0.15 ships ``Checkpoint`` / ``RunCheckpointer`` /
``StopOnSignal``, but this package also supports torchrl 0.14, which has none of them, and
``Checkpoint`` writes a directory (or a ZIP archive) of components with its own manifest,
while our examples, benchmarks and their users resume from a single ``checkpoint.pt`` file.
The hand-written save below is a dozen lines (``torch.save`` to a temporary file, then
``os.replace``), so we keep it rather than guarding two code paths on the torchrl version.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

__all__ = ["FORMAT_VERSION", "atomic_save", "atomic_write_text", "save_checkpoint", "load_checkpoint"]

#: Version of the checkpoint layout; bump it whenever a saved key changes meaning or goes.
FORMAT_VERSION = 2


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file, then ``os.replace``: a killed run never leaves a
    truncated checkpoint behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: str | os.PathLike) -> None:
    """:func:`atomic_save` for a text file (``result.json``, benchmark records)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_checkpoint(state: dict, path: str | os.PathLike) -> None:
    """Write ``state`` atomically with this package's :data:`FORMAT_VERSION`."""
    atomic_save({**state, "format_version": FORMAT_VERSION}, path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`; refuse another format version.

    Raises:
        ValueError: the file carries another (or no) format version; the message says how
            to go on (start afresh, or write to another output directory).
    """
    state = torch.load(path, weights_only=False)
    version = state.get("format_version") if isinstance(state, dict) else None
    if version != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {path} has format version {version!r}, but this torchrl-sfl reads format version "
            f"{FORMAT_VERSION} only; start a fresh run (--fresh, or another --out), or load it with the "
            "torchrl-sfl commit that wrote it"
        )
    return state
