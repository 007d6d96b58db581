"""ViZDoom engine processes that never outlive their parent, and temp folders reclaimed.

Each :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` starts an engine process (``vizdoom``,
about 18 MB) and keeps a private temp folder ``torchrl_sfl_vizdoom_*`` (the engine's
``_vizdoom.ini``, a generated maze's WAD). The env closes both in :meth:`close`. When the
parent cannot close them (``kill -9``, the OOM killer, a crash), this module does:

* **The engine dies with its parent** (Linux). ViZDoom starts the engine itself, so no
  parent-death signal (``prctl(PR_SET_PDEATHSIG)``) can be set in it. Instead each process
  that starts engines gets one small watchdog process (:mod:`torchrl_sfl.envs._engine_watchdog`,
  the standard library only, a few MB) that holds the read end of a pipe whose write end only
  the parent holds. When the parent dies, in whatever way, the pipe reaches end of file and
  the watchdog kills the engines still listed (SIGKILL, after checking each one's start
  time so that a reused pid is spared) and deletes the temp folders still listed, within
  about a second.
* **Signals meant for the parent stay there.** The engine is started with SIGINT, SIGTERM and
  SIGHUP blocked (the signal mask is inherited across ``fork`` and ``exec``), so that Ctrl-C in
  a terminal, or ``kill -- -PGID``, which reach the whole process group, leave the engines
  running while the parent checkpoints and closes them (:mod:`torchrl_sfl.agents.shutdown`).
  The engine still stops when its env closes it, and SIGKILL still kills it.
* **Temp folders of dead parents are reclaimed** on the next env start: each folder holds an
  ``owner`` file (the parent's pid, start time and pid namespace) and an ``engine`` file (the
  engine's pid and start time). :func:`make_engine_dir` deletes the folders whose owner is
  gone, after killing an engine still running from one of them (a watchdog killed with its
  parent, e.g. ``kill -9 -- -PGID``). Folders without an ``owner`` file (written before this
  module) are left alone.

Without ``/proc`` (not Linux) the engines are not watched and ownership is checked by pid only.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "TEMP_PREFIX",
    "child_engines",
    "engine_signals_blocked",
    "make_engine_dir",
    "reclaim_dead_dirs",
    "release_dir",
    "release_engine",
    "start_time",
    "watch_engine",
    "watchdog_pid",
]

#: the prefix of the env's temp folders
TEMP_PREFIX = "torchrl_sfl_vizdoom_"
_ENGINE_NAME = "vizdoom"
_BLOCKED = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None)
_LOCK = threading.Lock()
_WATCHDOG: dict = {}  # {"pid": owner pid, "proc": Popen} of this process


def start_time(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks since boot), ``None`` if it is gone, a
    zombie, or there is no ``/proc``."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields = raw[raw.rindex(b")") + 2 :].split()
    return None if fields[0] == b"Z" else int(fields[19])


def _pid_namespace() -> str:
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


def _alive(pid: int, started: int | None) -> bool:
    """Whether ``pid`` is the process that started at ``started`` (``None``: any process with that pid)."""
    if Path("/proc").is_dir():
        now = start_time(pid)
        return now is not None and (started is None or now == started)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_pid_file(path: Path) -> tuple[int, int | None, str] | None:
    try:
        parts = path.read_text().split()
        return int(parts[0]), (int(parts[1]) if parts[1] != "-" else None), (parts[2] if len(parts) > 2 else "")
    except (OSError, ValueError, IndexError):
        return None


def _write_pid_file(path: Path, pid: int) -> None:
    started = start_time(pid)
    path.write_text(f"{pid} {started if started is not None else '-'} {_pid_namespace()}\n")


def reclaim_dead_dirs(root: str | os.PathLike | None = None) -> list[Path]:
    """Delete the ``torchrl_sfl_vizdoom_*`` folders of ``root`` (default: the temp dir) whose owner
    process is gone, first killing an engine that still runs from one; returns them.

    Only this user's folders with an ``owner`` file written in this pid namespace are touched.
    """
    root = Path(root if root is not None else tempfile.gettempdir())
    removed, ns, uid = [], _pid_namespace(), os.getuid() if hasattr(os, "getuid") else None
    try:
        entries = [e for e in os.scandir(root) if e.name.startswith(TEMP_PREFIX) and e.is_dir(follow_symlinks=False)]
    except OSError:
        return removed
    for entry in entries:
        path = Path(entry.path)
        try:
            if uid is not None and entry.stat(follow_symlinks=False).st_uid != uid:
                continue
        except OSError:
            continue
        owner = _read_pid_file(path / "owner")
        if owner is None or owner[2] != ns or _alive(owner[0], owner[1]):
            continue
        engine = _read_pid_file(path / "engine")
        if engine is not None and engine[1] is not None and _is_engine(engine[0]) and _alive(*engine[:2]):
            with contextlib.suppress(OSError):
                os.kill(engine[0], signal.SIGKILL)
        shutil.rmtree(path, ignore_errors=True)
        removed.append(path)
    return removed


def make_engine_dir() -> str:
    """A new private temp folder for one env's engine, owned by this process (after reclaiming
    the folders of dead owners); the watchdog deletes it if this process dies."""
    reclaim_dead_dirs()
    path = tempfile.mkdtemp(prefix=TEMP_PREFIX)
    _write_pid_file(Path(path) / "owner", os.getpid())
    _tell(f"dir {path}")
    return path


def release_dir(path: str | os.PathLike) -> None:
    """Delete an env's temp folder and stop watching it."""
    shutil.rmtree(path, ignore_errors=True)
    _tell(f"release-dir {path}", start=False)


def _is_engine(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip() == _ENGINE_NAME
    except OSError:
        return not Path("/proc").is_dir()


def child_engines() -> set[int]:
    """The pids of this process's child ``vizdoom`` engine processes (empty without ``/proc``)."""
    me, found = os.getpid(), set()
    tasks = Path(f"/proc/{me}/task")
    try:
        for task in tasks.iterdir():
            with contextlib.suppress(OSError, ValueError):
                found.update(int(p) for p in (task / "children").read_text().split())
    except OSError:
        return set()
    return {p for p in found if _is_engine(p)}


@contextlib.contextmanager
def engine_signals_blocked() -> Iterator[None]:
    """Block SIGINT, SIGTERM and SIGHUP in this thread while an engine starts: the engine
    inherits the mask and leaves those signals to its parent."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _BLOCKED)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def watch_engine(pid: int, tmpdir: str | os.PathLike) -> int | None:
    """Record engine ``pid`` in its temp folder and with this process's watchdog; returns its
    start time (``None`` without ``/proc``)."""
    started = start_time(pid)
    _write_pid_file(Path(tmpdir) / "engine", pid)
    if started is not None:
        _tell(f"engine {pid} {started}")
    return started


def release_engine(pid: int, started: int | None) -> None:
    """After the env closed engine ``pid``: kill it if it still runs, and stop watching it."""
    if started is not None and _alive(pid, started):
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    if started is not None:
        _tell(f"release-engine {pid} {started}", start=False)


def _tell(line: str, *, start: bool = True) -> None:
    """Send one line to this process's watchdog, starting it first (Linux only)."""
    if not Path("/proc").is_dir():
        return
    with _LOCK:
        proc = _WATCHDOG.get("proc") if _WATCHDOG.get("pid") == os.getpid() else None  # a fork starts its own
        if proc is None or proc.poll() is not None:
            if not start:
                return
            proc = _start_watchdog()
            if proc is None:
                return
        try:
            proc.stdin.write((line + "\n").encode())
            proc.stdin.flush()
        except OSError:
            pass


def _start_watchdog() -> subprocess.Popen | None:
    script = Path(__file__).with_name("_engine_watchdog.py")
    try:
        with engine_signals_blocked():  # the watchdog ignores them; blocked from its first instruction on
            proc = subprocess.Popen(
                [sys.executable, "-I", "-S", str(script), str(os.getpid())],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                close_fds=True,
            )
    except OSError:
        return None
    _WATCHDOG.update(pid=os.getpid(), proc=proc)
    return proc


def watchdog_pid() -> int | None:
    """The pid of this process's watchdog, if it runs."""
    proc = _WATCHDOG.get("proc") if _WATCHDOG.get("pid") == os.getpid() else None
    return proc.pid if proc is not None and proc.poll() is None else None
