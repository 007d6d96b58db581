"""One cell of a sweep as a trial: its ``torchrl-sfl train`` command line, checked before
anything starts, its run folder, and :func:`run_trial`, what a Ray worker runs.

A trial runs the recipe in-process, through the very function ``torchrl-sfl train`` calls
(:func:`torchrl_sfl.cli.main`), in the cell's folder under the sweep's storage. The recipes
resume from their run folder's ``checkpoint.pt``, so a trial started again after its worker
died goes on from its last checkpoint (written every ``checkpoint_interval`` env steps), and its
log goes on without repeated steps. Each attempt is recorded in ``<cell>/trial.json`` (process
id, host, start time and the env steps of the checkpoint it resumed from); the recipe's output
goes to ``<cell>/trial.log``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from torchrl_sfl.agents.checkpoint import atomic_write_text
from torchrl_sfl.sweep.grid import Cell

__all__ = ["Trial", "TrialFailed", "TrialInterrupted", "prepare", "run_trial", "read_record", "PROG"]

#: how a trial calls the recipe (its ``run.json`` records this command)
PROG = "torchrl-sfl train"


class TrialInterrupted(RuntimeError):
    """The recipe stopped on SIGINT / SIGTERM after writing a checkpoint: the trial is retried."""


class TrialFailed(RuntimeError):
    """The recipe exited with an error status (not retried: it would fail again)."""


@dataclass(frozen=True)
class Trial:
    """A cell with its folders: ``cell_dir`` (trial.json, trial.log) and ``run_folder`` (the
    recipe's: checkpoint.pt, result.json, log/; the cell folder itself except for MSS and ViZDoom,
    whose recipes put it one level down)."""

    cell: Cell
    cell_dir: Path
    run_folder: Path
    argv: tuple[str, ...]

    @property
    def result_path(self) -> Path:
        return self.run_folder / "result.json"

    def status(self) -> str:
        """``done`` (its ``result.json`` exists and its record is of this command line),
        ``partial`` (a checkpoint to resume), ``new``."""
        record = read_record(self.cell_dir)
        if record.get("cell_argv") == self.cell.train_argv and self.result_path.is_file() and self._result_matches():
            return "done"
        return "partial" if (self.run_folder / "checkpoint.pt").exists() else "new"

    def _result_matches(self) -> bool:
        try:
            result = json.loads(self.result_path.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        seed = self.cell.axes.get("seed")
        return seed is None or str(result.get("seed")) == str(seed)

    def result(self) -> dict | None:
        """The run's ``result.json`` when the trial is done, else ``None``."""
        return json.loads(self.result_path.read_text()) if self.status() == "done" else None


def _recipe(cell: Cell):
    from torchrl_sfl.cli import RECIPES

    if (cell.agent, cell.env) not in RECIPES:
        choices = ", ".join(f"agent={a} env={e}" for a, e in RECIPES)
        raise ValueError(f"cell {cell.label()}: no recipe for agent={cell.agent} env={cell.env}; choose {choices}")
    return importlib.import_module(RECIPES[cell.agent, cell.env])


def _parse(module, argv: list[str]) -> argparse.Namespace:
    """The recipe's own parse (every check ``torchrl-sfl train`` makes before an env starts);
    its error message as a ``ValueError``."""
    from torchrl_sfl.cli import agent_parser

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return module.parse_args(argv, prog=PROG, parents=(agent_parser(),))
    except SystemExit:
        lines = [ln for ln in err.getvalue().strip().splitlines() if ln.strip()]
        raise ValueError(lines[-1] if lines else "refused by the recipe's parser") from None


def _flag_takes_no_value(module, argv: list[str], flag: str) -> bool:
    from torchrl_sfl.cli import agent_parser

    parser = module.build_parser(argv, prog=PROG, parents=(agent_parser(),))
    action = parser._option_string_actions.get(flag)
    return action is not None and action.nargs == 0


def prepare(cell: Cell, storage: str | os.PathLike) -> Trial:
    """The cell's trial: its command line (the cell's flags, its run folder, no progress bars),
    checked with the recipe's parser (a bad value, or a checkpoint in the folder trained with
    other flags, is refused here, before anything starts).

    Raises:
        ValueError: naming the cell and the recipe's message.
    """
    module = _recipe(cell)
    cell_dir = Path(storage).resolve() / cell.name
    argv = []
    for name, value in cell.values:  # a flag that takes no value (--rebuild-graph): given when true
        flag = "--" + name.replace("_", "-")
        if _flag_takes_no_value(module, cell.train_argv, flag):
            if str(value).lower() not in ("false", "0", "none", ""):
                argv.append(flag)
        else:
            argv += [flag, Cell(((name, value),)).train_argv[1]]
    argv += list(cell.args) + ["--no-progress"]
    if cell.recipe == "mss-minigrid":
        argv += ["--log-dir", str(cell_dir)]
    elif cell.recipe == "sfl-vizdoom":
        argv += ["--out", str(cell_dir), "--seeds", "1"]
    else:
        argv += ["--out", str(cell_dir)]
    try:
        args = _parse(module, argv)
    except ValueError as e:
        raise ValueError(f"cell {cell.label()}: {e}") from None
    if cell.recipe == "mss-minigrid":
        run_folder = module.checkpoint_path(args).parent
    elif cell.recipe == "sfl-vizdoom":
        run_folder = cell_dir / f"seed{args.seed}"
    else:
        run_folder = cell_dir
    return Trial(cell=cell, cell_dir=cell_dir, run_folder=Path(run_folder), argv=tuple(argv))


def read_record(cell_dir: str | os.PathLike) -> dict:
    """``<cell>/trial.json`` (``{}`` when absent or unreadable)."""
    path = Path(cell_dir) / "trial.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def write_record(cell_dir: str | os.PathLike, record: dict) -> None:
    Path(cell_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_text(json.dumps(record, indent=2) + "\n", Path(cell_dir) / "trial.json")


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


def _resume_steps(checkpoint: Path) -> int:
    from torchrl_sfl.agents import read_checkpoint_meta

    if not checkpoint.exists():
        return 0
    try:
        return int(read_checkpoint_meta(checkpoint).get("frames") or 0)
    except Exception:  # a damaged checkpoint: the recipe says so (and falls back on the one kept before it)
        return -1


@contextlib.contextmanager
def _output_to(path: Path):
    """The process's stdout and stderr (file descriptors, so the recipe's and torchrl's too) appended to ``path``."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "ab", buffering=0) as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def run_trial(cell_dir: str, run_folder: str, argv: list[str], cell_argv: list[str]) -> dict:
    """Run one trial (on a Ray worker): record the attempt, run ``torchrl-sfl train argv``,
    return the run's ``result.json``.

    Raises:
        TrialInterrupted: the recipe stopped on a signal with a checkpoint (retried).
        TrialFailed: the recipe exited with another error status (see ``<cell>/trial.log``).
    """
    from torchrl_sfl.cli import main as cli_main

    cell_dir, run_folder = Path(cell_dir), Path(run_folder)
    cell_dir.mkdir(parents=True, exist_ok=True)
    record = read_record(cell_dir)
    if record.get("cell_argv") != list(cell_argv):  # the cell's flags (its folder may be mounted elsewhere)
        record = {"cell_argv": list(cell_argv), "attempts": []}
    record["argv"] = list(argv)
    resume = _resume_steps(run_folder / "checkpoint.pt")
    attempt = {"pid": os.getpid(), "host": socket.gethostname(), "started_utc": _now(), "resume_env_steps": resume}
    record["attempts"].append(attempt)
    record["status"] = "running"
    write_record(cell_dir, record)
    code: int | str | None = 0
    with _output_to(cell_dir / "trial.log"):
        where = f"resuming the checkpoint at {resume} env steps" if resume else "from the start"
        print(f"=== attempt {len(record['attempts'])} (pid {attempt['pid']} on {attempt['host']}, "
              f"{attempt['started_utc']}): {where}", flush=True)
        try:
            code = cli_main(["train", *argv])
        except SystemExit as e:  # the recipe's exit (interrupted: 130 / 143; a refused flag: 2)
            code = e.code
    attempt["finished_utc"] = _now()
    attempt["exit_status"] = code
    if code in (130, 143):
        record["status"] = "interrupted"
        write_record(cell_dir, record)
        raise TrialInterrupted(f"{cell_dir}: stopped by a signal (exit {code}) after a checkpoint; retried")
    if code not in (0, None):
        record["status"] = "failed"
        write_record(cell_dir, record)
        raise TrialFailed(f"{cell_dir}: torchrl-sfl train exited with {code!r}; see {cell_dir / 'trial.log'}")
    result = json.loads((run_folder / "result.json").read_text())
    record["status"] = "done"
    write_record(cell_dir, record)
    return result
