"""Checkpoint files: atomic writes, a format version, a checksum, and the previous one kept.

A checkpoint is one file, ``checkpoint.pt``, laid out as (format version 3)::

    torchrl-sfl checkpoint\\n
    format 0003 sha256 <64 hex digits> meta 0000000042 payload 00000000000012345678\\n
    <meta: a small JSON object, e.g. {"frames": 2560, "run_args": {...}}>
    <payload: the torch.save bytes of {"format_version": 3, ...}>

The SHA-256 covers the meta and the payload and is computed while they are written (no second
copy of the state in memory). :func:`load_checkpoint` checks the header, the lengths and the
checksum before ``torch.load``: a truncated file, flipped bytes or a file of another format
version is refused with a ``ValueError`` that names the file and the way out. A corrupt
checkpoint is never replaced silently by an older one; the message says whether the previous
checkpoint (``checkpoint.pt.prev``) is intact and how to resume from it.

:func:`save_checkpoint` writes to ``checkpoint.pt.tmp`` (flushed to disk), then moves the
current checkpoint to ``checkpoint.pt.prev`` (a hard link, so ``checkpoint.pt`` exists at
every moment) and the new file over ``checkpoint.pt`` with ``os.replace``: a run killed at
any point leaves a complete checkpoint behind (after its first one), and the one before it.

:func:`read_checkpoint_meta` reads the meta without the payload, so that a command can
compare its flags with the run it would resume before it builds anything.

Why not ``torchrl.checkpoint``: torchrl 0.15 ships ``Checkpoint`` / ``RunCheckpointer`` /
``StopOnSignal``, but this package also supports torchrl 0.14, which has none of them, and
``Checkpoint`` writes a directory (or a ZIP archive) of components with its own manifest,
while our examples, benchmarks and their users resume from a single ``checkpoint.pt`` file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "FORMAT_VERSION",
    "atomic_save",
    "atomic_write_text",
    "check_resume",
    "delete_checkpoint",
    "load_checkpoint",
    "previous_checkpoint",
    "read_checkpoint_meta",
    "run_args_differences",
    "save_checkpoint",
    "trim_csv_log",
    "verify_checkpoint",
]

#: Version of the checkpoint layout; bump it whenever a saved key changes meaning or goes.
#: 3: the checksummed header with a JSON meta (``frames``, ``run_args``), and ``run_args``.
FORMAT_VERSION = 3

MAGIC = b"torchrl-sfl checkpoint\n"
_HEADER = re.compile(rb"format (\d{4}) sha256 ([0-9a-f]{64}) meta (\d{10}) payload (\d{20})\n")
_HEADER_LEN = len(b"format 0000 sha256 " + b"0" * 64 + b" meta " + b"0" * 10 + b" payload " + b"0" * 20 + b"\n")
_CHUNK = 1 << 22  # bytes hashed per read


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file, then ``os.replace``: a killed run never leaves a
    truncated file behind (no checksum; checkpoints use :func:`save_checkpoint`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: str | os.PathLike) -> None:
    """:func:`atomic_save` for a text file (``result.json``, ``run.json``, benchmark records)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def previous_checkpoint(path: str | os.PathLike) -> Path:
    """Where :func:`save_checkpoint` keeps the checkpoint before ``path``: ``<path>.prev``."""
    path = Path(path)
    return path.with_name(path.name + ".prev")


class _HashingWriter:
    """A write-only file object that hashes and counts what goes through it."""

    def __init__(self, f) -> None:
        self.f, self.sha, self.size = f, hashlib.sha256(), 0

    def write(self, data) -> int:
        self.sha.update(data)
        self.size += len(data)
        return self.f.write(data)

    def flush(self) -> None:
        self.f.flush()


def save_checkpoint(state: dict, path: str | os.PathLike, *, meta: Mapping[str, Any] | None = None) -> None:
    """Write ``state`` (with this package's :data:`FORMAT_VERSION`) atomically, with a checksum,
    keeping the checkpoint it replaces as ``<path>.prev``.

    Args:
        state: what ``torch.save`` writes (the trainer's :meth:`~torchrl_sfl.agents.SFLTrainer.state_dict`).
        path: the checkpoint file.

    Keyword Args:
        meta: a small JSON-serialisable summary readable without the payload
            (:func:`read_checkpoint_meta`), e.g. ``{"frames": ..., "run_args": ...}``.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> save_checkpoint({"frames": 1}, d / "c.pt", meta={"frames": 1})
        >>> save_checkpoint({"frames": 2}, d / "c.pt", meta={"frames": 2})
        >>> load_checkpoint(d / "c.pt")["frames"], load_checkpoint(d / "c.pt.prev")["frames"]
        (2, 1)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    meta_bytes = json.dumps(dict(meta or {}), sort_keys=True).encode()
    try:
        with open(tmp, "wb") as f:
            f.write(MAGIC + b"\0" * _HEADER_LEN)  # the header is written once the checksum is known
            w = _HashingWriter(f)
            w.write(meta_bytes)
            torch.save({**state, "format_version": FORMAT_VERSION}, w)
            header = (
                f"format {FORMAT_VERSION:04d} sha256 {w.sha.hexdigest()} meta {len(meta_bytes):010d} "
                f"payload {w.size - len(meta_bytes):020d}\n"
            ).encode()
            assert len(header) == _HEADER_LEN
            f.seek(len(MAGIC))
            f.write(header)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if path.exists():  # keep the current one as .prev; path itself never goes missing
        prev = previous_checkpoint(path)
        prev_tmp = prev.with_name(prev.name + ".tmp")
        prev_tmp.unlink(missing_ok=True)
        try:
            os.link(path, prev_tmp)
        except OSError:  # a file system without hard links
            shutil.copy2(path, prev_tmp)
        os.replace(prev_tmp, prev)
    os.replace(tmp, path)


def _read_header(path: Path, f) -> tuple[int, str, int, int]:
    """``(version, sha256, meta length, payload length)`` of an open checkpoint, or a ``ValueError``."""
    head = f.read(len(MAGIC))
    if head != MAGIC:
        if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80":  # a plain torch.save file (zip or legacy pickle)
            raise _OldFormat(path)
        raise ValueError(
            f"checkpoint {path} is not a torchrl-sfl checkpoint, or its header is damaged (it does "
            f"not start with {MAGIC!r}){_what_to_do(path)}"
        )
    line = f.read(_HEADER_LEN)
    m = _HEADER.fullmatch(line)
    if m is None:
        version = re.match(rb"format (\d{4}) ", line)
        if version and int(version.group(1)) != FORMAT_VERSION:  # a later layout may change the header
            raise _version_error(path, int(version.group(1)))
        raise ValueError(f"checkpoint {path} has a damaged or truncated header{_what_to_do(path)}")
    return int(m.group(1)), m.group(2).decode(), int(m.group(3)), int(m.group(4))


class _OldFormat(ValueError):
    def __init__(self, path: Path) -> None:
        super().__init__(str(path))
        self.path = path


def _version_error(path: Path, version, *, plain: bool = False) -> ValueError:
    what = " (this file is a plain torch.save file, without the checksummed header)" if plain else ""
    return ValueError(
        f"checkpoint {path} has format version {version!r}, but this torchrl-sfl reads format version "
        f"{FORMAT_VERSION} only{what}; start a fresh run (--fresh, or another --out), or load it with the "
        "torchrl-sfl commit that wrote it"
    )


def _old_format_error(path: Path) -> ValueError:
    """A plain ``torch.save`` file (format version 2 or older): name its version if it loads."""
    try:
        state = torch.load(path, weights_only=False, map_location="cpu")
        version = state.get("format_version") if isinstance(state, dict) else None
    except Exception:  # only the message depends on it
        version = "unknown"
    return _version_error(path, version, plain=True)


def _verify(path: Path) -> tuple[int, int, int]:
    """Check the header, lengths and checksum; ``(version, meta length, payload offset)``."""
    with open(path, "rb") as f:
        version, digest, meta_len, payload_len = _read_header(path, f)
        if version != FORMAT_VERSION:
            raise _version_error(path, version)
        offset = len(MAGIC) + _HEADER_LEN
        expected = offset + meta_len + payload_len
        size = os.fstat(f.fileno()).st_size
        if size < expected:
            raise ValueError(
                f"checkpoint {path} is truncated: it has {size} of the {expected} bytes it was written "
                f"with (a write or a copy that was cut off){_what_to_do(path)}"
            )
        if size > expected:
            raise ValueError(
                f"checkpoint {path} is corrupt: it has {size - expected} bytes more than the {expected} "
                f"it was written with{_what_to_do(path)}"
            )
        sha = hashlib.sha256()
        while chunk := f.read(_CHUNK):
            sha.update(chunk)
        if sha.hexdigest() != digest:
            raise ValueError(
                f"checkpoint {path} is corrupt: its contents do not match the SHA-256 checksum written "
                f"with it (damaged on disk or in a copy){_what_to_do(path)}"
            )
    return version, meta_len, offset


def verify_checkpoint(path: str | os.PathLike) -> None:
    """Check a checkpoint's header, format version, length and checksum without loading it.

    Raises:
        FileNotFoundError: there is no such file.
        ValueError: another format version, a truncated file, or a checksum mismatch; the
            message names the file and what to do.
    """
    path = Path(path)
    try:
        _verify(path)
    except _OldFormat:
        raise _old_format_error(path) from None


def _what_to_do(path: Path) -> str:
    """The way out of a damaged checkpoint: its intact predecessor, or a fresh run."""
    prev = previous_checkpoint(path)
    if path.name.endswith(".prev") or not prev.exists():
        return "; delete it and start a fresh run (--fresh, or another --out)"
    try:
        _verify(prev)
    except (ValueError, OSError):
        return f"; the previous checkpoint {prev} is damaged too: delete both and start a fresh run (--fresh)"
    return (
        f"; the previous checkpoint {prev} is intact: to resume from it, move it over this one "
        f"(mv {prev} {path}), or start a fresh run (--fresh, or another --out)"
    )


def read_checkpoint_meta(path: str | os.PathLike) -> dict:
    """The meta a checkpoint was saved with (:func:`save_checkpoint`), read without the payload
    and without the checksum (:func:`load_checkpoint` checks both).

    Raises:
        ValueError: not a checkpoint of this format version, or a damaged header.
    """
    path = Path(path)
    with open(path, "rb") as f:
        try:
            version, _, meta_len, _ = _read_header(path, f)
        except _OldFormat:
            raise _old_format_error(path) from None
        if version != FORMAT_VERSION:
            raise _version_error(path, version)
        raw = f.read(meta_len)
    try:
        meta = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        meta = None
    if not isinstance(meta, dict):
        raise ValueError(f"checkpoint {path} is corrupt: its meta is not a JSON object{_what_to_do(path)}")
    return meta


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`, after checking its format version,
    length and checksum.

    A damaged checkpoint is refused, never replaced by ``<path>.prev`` behind the caller's back:
    the message says whether ``<path>.prev`` is intact and how to resume from it.

    Raises:
        FileNotFoundError: there is no such file.
        ValueError: another (or no) format version, a truncated file, or a checksum
            mismatch; the message names the file and how to go on (the previous checkpoint,
            a fresh run, or the torchrl-sfl commit that wrote it).
    """
    path = Path(path)
    try:
        _, meta_len, offset = _verify(path)
    except _OldFormat:
        raise _old_format_error(path) from None
    with open(path, "rb") as f:
        f.seek(offset + meta_len)
        state = torch.load(f, weights_only=False)
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        raise _version_error(path, state.get("format_version") if isinstance(state, dict) else None)
    return state


def _shown(key: str, value: Any) -> str:
    """A run argument as a command line spells it: ``--seed 3``, ``--set n_add=7``, ``no --set``."""
    if value is None or value == []:
        return f"no {key}"
    if isinstance(value, list):
        return " ".join(f"{key} {v}" for v in value)
    return f"{key} {value}"


def run_args_differences(saved: Mapping[str, Any], now: Mapping[str, Any], keys=None) -> tuple[str, str]:
    """The run arguments that differ between a checkpoint and this command, spelt as flags.

    Args:
        saved: the checkpoint's ``run_args`` (:func:`read_checkpoint_meta`).
        now: this command's.
        keys: the keys to compare (default: all of either).

    Returns:
        ``(saved flags, this command's flags)``, both empty when nothing differs.

    Example:
        >>> run_args_differences({"--seed": 0, "--set": ["n_add=7"]}, {"--seed": 1, "--set": ["n_add=7"]})
        ('--seed 0', '--seed 1')
    """
    keys = list(keys) if keys is not None else sorted(set(saved) | set(now))
    diff = [k for k in keys if saved.get(k) != now.get(k)]
    return ", ".join(_shown(k, saved.get(k)) for k in diff), ", ".join(_shown(k, now.get(k)) for k in diff)


def check_resume(
    path: str | os.PathLike,
    run_args: Mapping[str, Any],
    *,
    total_frames: int,
    frames_per_batch: int,
    evaluation_only: tuple[str, ...] = (),
) -> int:
    """Refuse to resume a checkpoint saved with other run arguments, before anything is built.

    Reads only the checkpoint's meta (:func:`read_checkpoint_meta`; the checksum is checked
    when the trainer loads it). While training is left (``total_frames`` minus the
    checkpoint's frames is at least ``frames_per_batch``), every run argument must match; a
    finished run, which is only evaluated again, may differ in the ``evaluation_only`` ones.
    The training length (``--frames``) is not a run argument: a run may be lengthened.

    Args:
        path: the checkpoint a command would resume (nothing is checked if it does not exist).
        run_args: this command's run arguments, as the trainer saves them.

    Keyword Args:
        total_frames: the env steps this command trains to.
        frames_per_batch: env steps per collected batch.
        evaluation_only: the run arguments that may change when nothing is left to train.

    Returns:
        The env steps of the checkpoint (0 when there is none).

    Raises:
        ValueError: naming each differing argument with its value in the checkpoint and in
            this command, and the way out (the same flags, ``--fresh`` or another ``--out``);
            or a checkpoint whose header is damaged or of another format version.
    """
    path = Path(path)
    if not path.exists():
        return 0
    meta = read_checkpoint_meta(path)
    frames, saved = int(meta.get("frames") or 0), meta.get("run_args") or {}
    if not frames or not saved:
        return frames
    now = json.loads(json.dumps(dict(run_args)))  # as the trainer stores them
    keys = sorted(set(saved) | set(now))
    finished = total_frames - frames < frames_per_batch
    if finished:
        keys = [k for k in keys if k not in evaluation_only]
    then, asked = run_args_differences(saved, now, keys)
    if then:
        what = "resume it" if not finished else "evaluate it again"
        raise ValueError(
            f"checkpoint {path} ({frames} env steps) was trained with {then}, but this command asks "
            f"{asked}: {what} with the same flags, or start over (--fresh, or another --out)"
        )
    return frames


def delete_checkpoint(path: str | os.PathLike) -> None:
    """Delete a checkpoint, the previous one kept beside it and a left-over temporary file."""
    path = Path(path)
    for p in (
        path,
        previous_checkpoint(path),
        path.with_name(path.name + ".tmp"),
        previous_checkpoint(path).with_name(previous_checkpoint(path).name + ".tmp"),
    ):
        p.unlink(missing_ok=True)


def trim_csv_log(logger, step: float) -> None:
    """Drop the rows past ``step`` (logged after the resumed checkpoint by a run that was
    killed) and a last line cut off mid-write from every CSV file of torchrl's ``CSVLogger``,
    ``scalars/**/*.csv`` (nested metric names such as ``train/loss_sf`` are folders), so that
    a resumed run continues its log without repeated steps. A logger holding several
    (``loggers``, e.g. :class:`~torchrl_sfl.recipes.run_folder.FanOutLogger`) has each of its
    CSV loggers trimmed; any other logger: nothing is done.
    """
    from torchrl.record.loggers import CSVLogger

    for lg in getattr(logger, "loggers", [logger]):
        if not isinstance(lg, CSVLogger):
            continue
        exp = lg.experiment
        for f in sorted((Path(exp.log_dir) / "scalars").rglob("*.csv")):
            lines = f.read_text().splitlines(keepends=True)
            keep = [line for line in lines if line.endswith("\n") and _csv_step(line) <= step]
            if len(keep) == len(lines):
                continue
            for name in [n for n in exp.files if Path(n).resolve() == f.resolve()]:  # reopened at the next row
                exp.files.pop(name).close()
            atomic_write_text("".join(keep), f)


def _csv_step(line: str) -> float:
    """The step of a ``step,value`` CSV line (``inf`` when it does not parse: the line is dropped)."""
    try:
        return float(line.split(",", 1)[0])
    except ValueError:
        return float("inf")
