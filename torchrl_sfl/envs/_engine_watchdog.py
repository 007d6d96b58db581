"""Kill the ViZDoom engines and delete the temp folders of a process that died.

Run by :mod:`torchrl_sfl.envs.engine_guard` as ``python -I -S _engine_watchdog.py PARENT_PID``
(the standard library only: no package import, a few MB of memory). It reads lines from its
stdin, a pipe whose other end only the parent holds:

* ``engine PID START_TIME`` / ``release-engine PID START_TIME``: an engine to kill if the
  parent dies, or one the parent closed;
* ``dir PATH`` / ``release-dir PATH``: a temp folder to delete, or one already deleted.

End of file on the pipe (the parent exited, whatever the way, ``kill -9`` included) or a new
parent pid ends the watch: it sends SIGKILL to every engine still listed (after checking
its start time, so that a reused pid is left alone) and deletes every folder still listed.
It ignores SIGINT, SIGTERM and SIGHUP, which a terminal or ``kill -- -PGID`` sends to the
whole process group: the parent handles those and closes its engines itself.
"""

import os
import select
import shutil
import signal
import sys


def start_time(pid: int):
    """The start time of ``pid`` in clock ticks since boot (``/proc/PID/stat``), ``None`` if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            raw = f.read()
    except OSError:
        return None
    fields = raw[raw.rindex(b")") + 2 :].split()
    return None if fields[0] == b"Z" else int(fields[19])


def main() -> None:
    parent = int(sys.argv[1])
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    engines: dict = {}
    dirs: set = set()
    buf = b""
    while True:
        ready, _, _ = select.select([0], [], [], 1.0)
        if ready:
            data = os.read(0, 65536)
            if not data:
                break
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                word, _, rest = line.decode().partition(" ")
                if word == "engine":
                    pid, st = rest.split()
                    engines[int(pid)] = int(st)
                elif word == "release-engine":
                    engines.pop(int(rest.split()[0]), None)
                elif word == "dir":
                    dirs.add(rest)
                elif word == "release-dir":
                    dirs.discard(rest)
        if os.getppid() != parent:
            break
    for pid, st in engines.items():
        if start_time(pid) == st:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    for d in dirs:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
