"""Clean shutdown: SIGINT and SIGTERM end a run with a checkpoint and every env closed.

:class:`SignalStop` turns SIGINT (Ctrl-C) and SIGTERM (``kill``, ``timeout``, a scheduler)
into one of two things, depending on where the run is:

* inside :meth:`SignalStop.deferring` (the training loop of
  :class:`~torchrl_sfl.agents.SFLTrainer` and of ``examples/mss_minigrid.py``), the first
  signal only records a stop request; the loop checks it at its next batch boundary, writes
  a checkpoint, closes its collector and envs and raises :class:`TrainingInterrupted`. A
  second signal raises at once (the way out of a loop that cannot reach its boundary);
* anywhere else (building the agent, the final evaluation), the signal raises
  :class:`TrainingInterrupted` at once, so that ``try``/``finally`` blocks close what is open
  (evaluation envs, ViZDoom engines) on the way out.

A command line reports the interruption with :func:`interrupted_message` and exits with
:attr:`TrainingInterrupted.exit_code`, ``128 + signal number`` (130 for SIGINT, 143 for
SIGTERM: what a shell reports for a process ended by that signal). Rerunning the same command
resumes from the checkpoint.

torchrl 0.15 has ``torchrl.checkpoint.StopOnSignal`` (a stop request checked at loop
boundaries); this package also supports torchrl 0.14, and needs the second mode (raise at
once outside the loop), so it keeps its own small handler.

Example:
    >>> import os, signal
    >>> with SignalStop() as stop:
    ...     with stop.deferring():
    ...         os.kill(os.getpid(), signal.SIGTERM)  # recorded, not raised
    ...         stop.requested, stop.signal_name
    (True, 'SIGTERM')
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import NoReturn

__all__ = ["SignalStop", "TrainingInterrupted", "exit_interrupted", "interrupted_message"]

#: the innermost installed :class:`SignalStop` first
_ACTIVE: list["SignalStop"] = []


class TrainingInterrupted(Exception):
    """A run was stopped by a signal (or :meth:`SignalStop.request`).

    Attributes:
        signal_name: ``"SIGINT"``, ``"SIGTERM"``, or ``"request"`` for a stop asked in code.
        frames: the env steps trained when it stopped (``None``: outside the training loop).
        checkpoint: the checkpoint that holds the state it stopped at (``None``: there is none).
    """

    def __init__(
        self, message: str, *, signal_name: str, frames: int | None = None, checkpoint: str | os.PathLike | None = None
    ) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.frames = None if frames is None else int(frames)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None

    @property
    def exit_code(self) -> int:
        """``128 + signal number`` (130 for SIGINT, 143 for SIGTERM; 1 for a stop asked in code)."""
        try:
            return 128 + int(signal.Signals[self.signal_name])
        except KeyError:
            return 1


class SignalStop:
    """SIGINT / SIGTERM handler: a stop request while :meth:`deferring`, else an exception at once.

    Used as a context manager, it installs itself for ``signals`` and restores the previous
    handlers on exit. Python accepts signal handlers in the main thread only: entered from
    another thread it installs nothing (stops can still be asked with :meth:`request`).

    Args:
        signals: the signals handled (default SIGINT and SIGTERM).

    Attributes:
        signal_name: the first signal received (``None``: none yet).
    """

    def __init__(self, signals: Collection[int] = (signal.SIGINT, signal.SIGTERM)) -> None:
        self.signals = tuple(signals)
        self.signal_name: str | None = None
        self._depth = 0
        self._previous: dict[int, object] = {}
        self._installed = False

    @staticmethod
    def active() -> "SignalStop | None":
        """The innermost installed :class:`SignalStop` of this process, if any."""
        return _ACTIVE[-1] if _ACTIVE else None

    @property
    def requested(self) -> bool:
        """Whether a stop was asked (a signal, or :meth:`request`)."""
        return self.signal_name is not None

    @property
    def installed(self) -> bool:
        """Whether its handlers are installed (entered in the main thread)."""
        return self._installed

    def request(self, name: str = "request") -> None:
        """Ask a stop from code, as a first signal would while deferring."""
        if self.signal_name is None:
            self.signal_name = name

    def __call__(self, signum: int, frame) -> None:
        name = signal.Signals(signum).name
        first = self.signal_name is None
        if first:
            self.signal_name = name
        if first and self._depth:
            return  # the loop checkpoints at its next batch boundary
        where = "again while the run was stopping" if not first else "outside the training loop"
        raise TrainingInterrupted(f"interrupted by {name} ({where})", signal_name=name)

    @contextlib.contextmanager
    def deferring(self) -> Iterator["SignalStop"]:
        """While inside, a first signal is only recorded (:attr:`requested`)."""
        self._depth += 1
        try:
            yield self
        finally:
            self._depth -= 1

    def __enter__(self) -> "SignalStop":
        if self.signals and threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._previous[s] = signal.signal(s, self)
            self._installed = True
            _ACTIVE.append(self)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        self._previous.clear()
        self._installed = False
        if self in _ACTIVE:
            _ACTIVE.remove(self)


def interrupted_message(error: TrainingInterrupted, checkpoint: str | os.PathLike | None, prog: str) -> str:
    """What a command prints when a signal stopped it: where it stopped, what its checkpoint
    holds, and that the same command resumes.

    Args:
        error: the interruption.
        checkpoint: the run's checkpoint path (``None``: the run keeps none).
        prog: the command's name, e.g. ``"sfl_minigrid.py"``.

    Example:
        >>> e = TrainingInterrupted("", signal_name="SIGTERM", frames=64)
        >>> interrupted_message(e, None, "run.py")
        'run.py: interrupted by SIGTERM at env step 64 (exit status 143); it keeps no checkpoint'
    """
    from torchrl_sfl.agents.checkpoint import read_checkpoint_meta

    where = f"at env step {error.frames}" if error.frames is not None else "outside the training loop"
    head = f"{prog}: interrupted by {error.signal_name} {where} (exit status {error.exit_code})"
    if checkpoint is None:
        return head + "; it keeps no checkpoint"
    path = Path(checkpoint)
    try:
        frames = read_checkpoint_meta(path).get("frames")
    except (OSError, ValueError):
        return head + f"; no checkpoint was written ({path}): rerun the same command to start again"
    return head + f"; checkpoint {path} holds env step {frames}. Rerun the same command to resume"


def exit_interrupted(error: TrainingInterrupted, checkpoint: str | os.PathLike | None, prog: str) -> NoReturn:
    """Print :func:`interrupted_message` to stderr and exit with ``error.exit_code`` (130, 143)."""
    print(interrupted_message(error, checkpoint, prog), file=sys.stderr, flush=True)
    raise SystemExit(error.exit_code) from None
