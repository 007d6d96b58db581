"""What every run folder holds beside its checkpoint: the resolved config, the command line,
the package version and git commit (``config.json``, ``run.json``), and its scalar logs.

Loggers are TorchRL's (:mod:`torchrl.record.loggers`): ``csv`` (the default; no network;
``<out>/log/scalars/<metric>.csv``), ``wandb`` (always offline: the run lives in
``<out>/wandb/``; ``wandb sync <out>/wandb/offline-run-*`` uploads it later) and
``tensorboard`` (``<out>/tensorboard/``). ``--logger csv,wandb`` writes both.

Metric names follow TorchRL's examples: ``train/<name>`` (losses, landmarks, edges, ...),
``eval/success/<level>`` (success rate of the evaluation tasks of one difficulty),
``time/<name>`` (``time/fps``: env steps per second of the training segment, ``time/train_s``),
every one at step = env steps.

Example:
    >>> import tempfile, json
    >>> from pathlib import Path
    >>> from torchrl_sfl.agents import SFLConfig
    >>> out = Path(tempfile.mkdtemp())
    >>> write_run_metadata(out, SFLConfig(), command=["torchrl-sfl", "train"])
    >>> json.loads((out / "config.json").read_text())["n_add"], json.loads((out / "run.json").read_text())["command"]
    (3000, 'torchrl-sfl train')
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shlex
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torchrl_sfl
from torchrl_sfl.agents.checkpoint import atomic_write_text
from torchrl_sfl.agents.trainer import metric_name

__all__ = ["LOGGERS", "FanOutLogger", "add_run_flags", "close_logger", "delete_logs", "git_commit", "log_config",
           "make_logger", "metric_name", "parse_loggers", "quiet_torchrl", "write_run_metadata"]

#: the ``--logger`` choices (a comma-separated list of them; ``none``: no scalar log)
LOGGERS = ("csv", "wandb", "tensorboard", "none")


def quiet_torchrl(verbose: bool = False) -> None:
    """Hide torchrl's INFO lines (``Initialized LazyTensorStorage ...``) unless ``verbose``."""
    logging.getLogger("torchrl").setLevel(logging.INFO if verbose else logging.WARNING)


def git_commit(path: str | os.PathLike | None = None) -> dict | None:
    """``{"commit": sha, "dirty": bool}`` of the git checkout the package at ``path`` (default:
    this package) is tracked in; ``None`` outside one (a pip install, no git)."""
    path = Path(path) if path is not None else Path(torchrl_sfl.__file__).resolve().parent

    def git(*cmd: str) -> str | None:
        try:
            proc = subprocess.run(["git", "-C", str(path), *cmd], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return proc.stdout.strip() if proc.returncode == 0 else None

    # tracked, not merely inside some repository (a venv folder inside a checkout holds an install)
    if git("ls-files", "--error-unmatch", "__init__.py") is None:
        return None
    sha = git("rev-parse", "HEAD")
    if not sha:
        return None
    status = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    return {"commit": sha, "dirty": bool(status)}


def _jsonable(config: Any) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def write_keeping_previous(text: str, path: str | os.PathLike) -> Path | None:
    """Write ``text`` to ``path`` atomically; an earlier file there with other content is kept
    first as ``history/<stem>-<its UTC write time><suffix>`` beside it (a re-evaluation under
    other settings must not erase the training run's ``result.json`` or ``config.json``).

    Returns:
        The kept copy, or ``None`` when there was nothing to keep.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> write_keeping_previous("a", d / "result.json") is None
        True
        >>> kept = write_keeping_previous("b", d / "result.json")
        >>> kept.parent.name, kept.read_text(), (d / "result.json").read_text()
        ('history', 'a', 'b')
    """
    path = Path(path)
    kept = None
    try:
        old = path.read_text() if path.exists() else None
    except OSError:
        old = None
    if old is not None and old != text:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(path.stat().st_mtime))
        history = path.parent / "history"
        history.mkdir(parents=True, exist_ok=True)
        kept = history / f"{path.stem}-{stamp}{path.suffix}"
        n = 1
        while kept.exists():
            kept, n = history / f"{path.stem}-{stamp}-{n}{path.suffix}", n + 1
        atomic_write_text(old, kept)
    atomic_write_text(text, path)
    return kept


def write_run_metadata(out: str | os.PathLike, config: Any, *, command: Sequence[str],
                       extra: dict | None = None) -> None:
    """Write ``<out>/config.json`` (the resolved config's fields) and ``<out>/run.json`` (the
    command line, the package version, the git commit or ``null``, versions, the start time;
    the records of earlier segments of a resumed run under ``"previous"``)."""
    import tensordict
    import torch
    import torchrl

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_keeping_previous(json.dumps(_jsonable(config), indent=2) + "\n", out / "config.json")
    git = git_commit()
    record = {
        "command": shlex.join(list(command)),
        "config_class": type(config).__name__,
        "argv": list(command),
        "cwd": os.getcwd(),
        "torchrl_sfl_version": torchrl_sfl.__version__,
        "git_commit": git["commit"] if git else None,
        "git_dirty": git["dirty"] if git else None,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        **(extra or {}),
    }
    path = out / "run.json"
    try:
        old = json.loads(path.read_text()) if path.exists() else None
    except (OSError, json.JSONDecodeError):
        old = None
    if isinstance(old, dict):
        record["previous"] = [*old.pop("previous", []), old]
    atomic_write_text(json.dumps(record, indent=2) + "\n", path)


def add_run_flags(p: argparse.ArgumentParser, *, evaluate: bool, out: str | None) -> None:
    """The flags every recipe shares: output folder (unless ``out`` is ``None``), loggers,
    progress and log noise, ``--fresh`` (not for an evaluation)."""
    if out is not None:
        p.add_argument("--out", default=out, help=f"run folder (default {out})")
    p.add_argument("--logger", default="csv",
                   help="scalar loggers, comma-separated: csv (default; <out>/log/scalars/), wandb (offline, "
                        "<out>/wandb/; upload later with wandb sync), tensorboard (<out>/tensorboard/), or none")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--verbose", action="store_true", help="show torchrl's INFO messages")
    if not evaluate:
        p.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint: a new run, a new log")


def parse_loggers(text: str) -> list[str]:
    """``--logger csv,wandb`` as a list, checked: unknown names, ``none`` with others, and a
    missing package (wandb, tensorboard) are refused before anything starts.

    Raises:
        ValueError: naming the logger and the fix.
    """
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in LOGGERS]
    if bad or not kinds:
        raise ValueError(f"--logger {text!r}: choose from {', '.join(LOGGERS)} (comma-separated, e.g. csv,wandb)")
    if "none" in kinds and len(kinds) > 1:
        raise ValueError(f"--logger {text!r}: 'none' goes alone")
    import importlib.util

    for kind, module, extra in (("wandb", "wandb", "wandb"), ("tensorboard", "tensorboard", None)):
        if kind in kinds and importlib.util.find_spec(module) is None:
            fix = f"pip install 'torchrl-sfl[{extra}]'" if extra else f"pip install {module}"
            raise ValueError(f"--logger {kind} needs the {module} package, which is not installed: {fix}")
    return [] if kinds == ["none"] else kinds


class FanOutLogger:
    """Several TorchRL loggers as one: each scalar goes to all of them (``loggers``)."""

    def __init__(self, loggers: Sequence[Any]) -> None:
        self.loggers = list(loggers)

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        for lg in self.loggers:
            lg.log_scalar(name, value, step=step)

    def log_hparams(self, cfg: dict) -> None:
        for lg in self.loggers:
            lg.log_hparams(cfg)

    def __repr__(self) -> str:
        return f"FanOutLogger({self.loggers!r})"


def _wandb_id(out: Path) -> str:
    """The run's wandb id, kept in ``<out>/wandb/run_id`` so that a resumed run logs to the same run."""
    path = out / "wandb" / "run_id"
    if path.is_file() and path.read_text().strip():
        return path.read_text().strip()
    run_id = uuid.uuid4().hex[:12]
    atomic_write_text(run_id + "\n", path)
    return run_id


def make_logger(kinds: Sequence[str], out: str | os.PathLike, *, csv_dir: str | os.PathLike | None = None,
                csv_name: str = "log", name: str, config: Any = None):
    """The run's logger: TorchRL's ``CSVLogger`` / ``WandbLogger`` (offline) / ``TensorboardLogger``,
    one of them or a :class:`FanOutLogger` of several; ``None`` for no logger.

    Args:
        kinds: from :func:`parse_loggers`.
        out: the run folder (``wandb/`` and ``tensorboard/`` go inside it).

    Keyword Args:
        csv_dir, csv_name: ``CSVLogger(exp_name=csv_name, log_dir=csv_dir)`` (default: ``out``,
            ``"log"``: ``<out>/log/scalars/``).
        name: the run's name in wandb and TensorBoard.
        config: the resolved config, logged by wandb and TensorBoard (:func:`log_config`).
    """
    from torchrl.record.loggers import CSVLogger

    out = Path(out)
    loggers = []
    for kind in kinds:
        if kind == "csv":
            loggers.append(CSVLogger(exp_name=csv_name, log_dir=str(csv_dir if csv_dir is not None else out)))
        elif kind == "wandb":
            from torchrl.record.loggers import WandbLogger

            os.environ.setdefault("WANDB_SILENT", "true")
            loggers.append(WandbLogger(exp_name=name, offline=True, mode="offline", save_dir=str(out / "wandb"),
                                       id=_wandb_id(out), project="torchrl-sfl", log_env_packages=False))
        elif kind == "tensorboard":
            from torchrl.record.loggers import TensorboardLogger

            loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(out)))
    logger = None if not loggers else loggers[0] if len(loggers) == 1 else FanOutLogger(loggers)
    if config is not None:
        log_config(logger, config)
    return logger


def log_config(logger, config: Any) -> None:
    """Give wandb the resolved config (its run's ``config``) and TensorBoard a ``config`` text;
    a CSV log has it in ``config.json`` beside it."""
    fields = _jsonable(config)
    for lg in getattr(logger, "loggers", [logger] if logger is not None else []):
        kind = type(lg).__name__
        if kind == "WandbLogger":
            lg.log_hparams(fields)
        elif kind == "TensorboardLogger":
            lg.experiment.add_text("config", "```\n" + json.dumps(fields, indent=2) + "\n```")


def close_logger(logger) -> None:
    """Finish what a logger holds open: the wandb run (its offline files are complete after
    it) and TensorBoard's event writer (flushed and closed: its scalars are on disk after it)."""
    for lg in getattr(logger, "loggers", [logger] if logger is not None else []):
        kind = type(lg).__name__
        if kind == "WandbLogger":
            try:
                lg.experiment.finish()
            except Exception:  # a run that failed to start has nothing to finish
                pass
        elif kind == "TensorboardLogger":
            lg.experiment.close()


def delete_logs(out: str | os.PathLike, csv_folders: Sequence[str] = ("log",)) -> None:
    """``--fresh``: remove the scalar logs of an earlier run in ``out``: its CSV folders
    (``csv_folders``, relative to ``out``), ``wandb/`` and ``tensorboard/``."""
    out = Path(out)
    for sub in (*csv_folders, "wandb", "tensorboard"):
        shutil.rmtree(out / sub, ignore_errors=True)
