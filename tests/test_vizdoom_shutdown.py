"""No ViZDoom engine outlives its run: a ViZDoom training stopped by SIGTERM or Ctrl-C (SIGINT to
the whole process group) checkpoints and closes every engine; killed with SIGKILL, its engines
die with it; killed together with its watchdog, its temp folders and orphaned engines are
reclaimed at the next env start. An error during evaluation closes the evaluation engines.

Each run trains on a generated 3x3 maze with 2 envs; its temp folders go to a private
``TMPDIR``, so that "no temp folder of that run remains" is checked exactly.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("vizdoom")
if not Path("/proc/self/task").is_dir():
    pytest.skip("the engine guard reads /proc (Linux)", allow_module_level=True)

from torchrl_sfl.agents import read_checkpoint_meta  # noqa: E402
from torchrl_sfl.envs import engine_guard  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ARGV = [
    "--maze",
    "3x3",
    "--maze-seed",
    "1",
    "--pairs",
    "1",
    "--num-envs",
    "2",
    "--eval-envs",
    "2",
    "--no-progress",
    "--set",
    "init_random_frames=64",
    "--set",
    "n_add=64",
    "--set",
    "n_update=64",
    "--set",
    "n_form_edges=64",
    "--set",
    "frames_per_update=32",
    "--set",
    "replay_size=512",
]


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _descendants(pid: int) -> dict[int, int]:
    """Every process below ``pid``, with its start time (so that a reused pid is not mistaken for it)."""
    found = {}
    for c in _children(pid):
        started = engine_guard.start_time(c)
        if started is not None:
            found[c] = started
            found.update(_descendants(c))
    return found


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def _still_running(procs: dict[int, int], timeout: float = 10.0) -> list[str]:
    """The processes of ``procs`` still running (not zombies) after up to ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while True:
        alive = [f"{p} ({_comm(p)})" for p, st in procs.items() if engine_guard.start_time(p) == st]
        if not alive or time.monotonic() > end:
            return alive
        time.sleep(0.05)


def _temp_folders(tmp: Path) -> list[str]:
    return sorted(p.name for p in tmp.glob(engine_guard.TEMP_PREFIX + "*"))


def _start_training(tmp_path: Path) -> tuple[subprocess.Popen, Path, Path, dict[int, int]]:
    """``sfl_vizdoom.py`` training in its own session (a process group, as a terminal's job);
    returns once training is under way, with the run's processes."""
    tmp, out = tmp_path / "tmp", tmp_path / "run"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), *ARGV, "--frames", "100000", "--out", str(out)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    log = out / "seed0" / "log" / "scalars" / "train" / "landmarks.csv"
    deadline = time.monotonic() + 300
    while not (log.exists() and log.read_text().count("\n") >= 2):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"training did not start: {proc.communicate()[1][-3000:]}")
        time.sleep(0.1)
    procs = _descendants(proc.pid)
    names = sorted(_comm(p) for p in procs)
    assert names.count("vizdoom") == 2, names  # the 2 training engines
    assert engine_guard.start_time(proc.pid) is not None
    assert len(_temp_folders(tmp)) == 2
    return proc, tmp, out, procs


@pytest.mark.parametrize("sig,to", [("SIGTERM", "parent"), ("SIGINT", "group")])
def test_a_signal_checkpoints_and_closes_every_engine_and_temp_folder(tmp_path, sig, to):
    proc, tmp, out, procs = _start_training(tmp_path)
    try:
        t0 = time.perf_counter()
        if to == "group":  # Ctrl-C: the terminal signals the whole process group, engines included
            os.killpg(proc.pid, getattr(signal, sig))
        else:
            proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=120)
        exit_s = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + getattr(signal, sig), err[-3000:]
    ckpt = out / "seed0" / "checkpoint.pt"
    frames = read_checkpoint_meta(ckpt)["frames"]
    assert f"interrupted by {sig} at env step {frames}" in err and "Rerun the same command to resume" in err
    assert _still_running(procs) == []
    assert _temp_folders(tmp) == []
    assert exit_s < 60, exit_s


def test_after_sigkill_no_engine_outlives_the_run(tmp_path):
    proc, tmp, _, procs = _start_training(tmp_path)
    try:
        proc.kill()  # SIGKILL of the training process only: nothing of it can run
        proc.wait()
        assert _still_running(procs) == []  # the watchdog killed the engines and left
        assert _temp_folders(tmp) == []  # and deleted the temp folders
    finally:
        for pid, st in procs.items():
            if engine_guard.start_time(pid) == st:
                os.kill(pid, signal.SIGKILL)


def test_engines_and_temp_folders_of_a_run_killed_with_its_watchdog_are_reclaimed_at_the_next_start(
    tmp_path, monkeypatch
):
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    proc, tmp, _, procs = _start_training(tmp_path)
    engines = {p: st for p, st in procs.items() if _comm(p) == "vizdoom"}
    try:
        for pid in procs:
            if pid not in engines:
                os.kill(pid, signal.SIGKILL)  # the watchdog (and any other helper) first,
        proc.kill()  # then the run: its engines are orphaned
        proc.wait()
        time.sleep(1.5)
        assert len(_still_running(engines, timeout=0)) == 2  # nothing could clean up
        assert len(_temp_folders(tmp)) == 2
        monkeypatch.setattr(tempfile, "tempdir", str(tmp))
        monkeypatch.chdir(tmp_path)
        env = ViZDoomGoalEnv(maze_kwargs=dict(rows=3, cols=3, seed=1))  # the next start reclaims them
        try:
            assert _still_running(engines) == []
            assert _temp_folders(tmp) == [Path(env._tmpdir).name]  # only its own
        finally:
            env.close()
        assert _temp_folders(tmp) == []
    finally:
        for pid, st in procs.items():
            if engine_guard.start_time(pid) == st:
                os.kill(pid, signal.SIGKILL)


def test_an_error_during_evaluation_closes_the_evaluation_engines(tmp_path, monkeypatch):
    import torch

    import torchrl_sfl.recipes.sfl_vizdoom as example  # what examples/sfl_vizdoom.py runs

    seen = []

    class Failing(example.Evaluator):
        def __init__(self, env, *args, **kwargs):
            super().__init__(env, *args, **kwargs)
            self._env = env

        def run(self, *args, **kwargs):
            self._env.reset()  # the engines start, as in a real evaluation
            seen.append(sorted(engine_guard.child_engines()))
            raise RuntimeError("evaluation failed")

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(example, "Evaluator", Failing)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    try:
        with pytest.raises(RuntimeError, match="evaluation failed"):
            example.main([*ARGV, "--frames", "64", "--out", str(tmp_path / "run")])
    finally:
        torch.set_num_threads(threads)
    assert len(seen) == 1 and len(seen[0]) == 2  # the 2 evaluation engines ran ...
    assert engine_guard.child_engines() == set()  # ... and were closed
    assert _temp_folders(tmp) == []


def test_an_error_in_the_random_baseline_closes_its_extra_engine_too(tmp_path, monkeypatch):
    # the random-action baseline runs with one more, unbatched eval env (pack="auto"): when it
    # fails, the two packed evaluation engines and that one are all closed
    import torch

    import torchrl_sfl.recipes.sfl_vizdoom as example  # what examples/sfl_vizdoom.py runs

    seen = []

    class FailingBaseline(example.Evaluator):
        def run(self, policy, *args, **kwargs):
            if policy is not None:
                return super().run(policy, *args, **kwargs)
            self.single_env.reset()  # the extra engine starts, as in a real evaluation
            seen.append(sorted(engine_guard.child_engines()))
            raise RuntimeError("baseline failed")

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(example, "Evaluator", FailingBaseline)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    try:
        with pytest.raises(RuntimeError, match="baseline failed"):
            example.main([*ARGV, "--frames", "64", "--out", str(tmp_path / "run")])
    finally:
        torch.set_num_threads(threads)
    assert len(seen) == 1 and len(seen[0]) == 3  # 2 packed evaluation engines and the single one ...
    assert engine_guard.child_engines() == set()  # ... all closed
    assert _temp_folders(tmp) == []
