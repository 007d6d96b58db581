"""Clean shutdown: SIGINT and SIGTERM end a run with a checkpoint, every env closed, an exit status
that says so, and the same command resumes; an error or a signal during evaluation closes the
evaluation envs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_sfl.agents import (
    SignalStop,
    TrainingInterrupted,
    interrupted_message,
    load_checkpoint,
    read_checkpoint_meta,
)

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    """The environment of a command run by a test: this checkout first on the path."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


def _logged_steps(path: Path) -> list[int]:
    return [int(line.split(",")[0]) for line in path.read_text().split()] if path.exists() else []


# ------------------------------------------------------------------------------ the handler
def test_a_signal_is_recorded_while_deferring_and_raises_elsewhere():
    before = signal.getsignal(signal.SIGTERM)
    with SignalStop() as stop:
        assert stop.installed and SignalStop.active() is stop
        with stop.deferring():
            os.kill(os.getpid(), signal.SIGTERM)
            assert stop.requested and stop.signal_name == "SIGTERM"  # recorded, the loop goes on
            with pytest.raises(TrainingInterrupted, match="SIGINT.*again while the run was stopping"):
                os.kill(os.getpid(), signal.SIGINT)  # a second signal: at once
    assert signal.getsignal(signal.SIGTERM) is before and SignalStop.active() is None
    with SignalStop():
        with pytest.raises(TrainingInterrupted, match="SIGINT.*outside the training loop") as info:
            os.kill(os.getpid(), signal.SIGINT)  # not deferring: at once
    assert info.value.exit_code == 130 and info.value.frames is None


def test_the_interruption_message_names_the_checkpoint_and_the_way_on(tmp_path):
    from torchrl_sfl.agents import save_checkpoint

    ckpt = tmp_path / "checkpoint.pt"
    e = TrainingInterrupted("", signal_name="SIGTERM", frames=64, checkpoint=ckpt)
    assert e.exit_code == 143
    assert interrupted_message(e, ckpt, "x.py") == (
        f"x.py: interrupted by SIGTERM at env step 64 (exit status 143); no checkpoint was written ({ckpt}): "
        "rerun the same command to start again"
    )
    save_checkpoint({}, ckpt, meta={"frames": 64})
    assert interrupted_message(e, ckpt, "x.py").endswith(
        f"checkpoint {ckpt} holds env step 64. Rerun the same command to resume"
    )
    assert TrainingInterrupted("", signal_name="request").exit_code == 1


# -------------------------------------------------------------------------- MiniGrid example
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_minigrid_example_checkpoints_on_a_signal_and_the_same_command_resumes(tmp_path, sig):
    out = tmp_path / "run"
    argv = ["--num-envs", "2", "--eval-episodes", "1", "--out", str(out), "--no-progress"]
    cmd = [sys.executable, str(ROOT / "examples" / "sfl_minigrid.py"), *argv]
    log = out / "log" / "scalars" / "train" / "landmarks.csv"
    proc = subprocess.Popen(
        [*cmd, "--frames", "200000"], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        while len(_logged_steps(log)) < 3:  # training is under way
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            time.sleep(0.1)
        t0 = time.perf_counter()
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=120)
        exit_s = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + getattr(signal, sig), err[-3000:]
    frames = read_checkpoint_meta(out / "checkpoint.pt")["frames"]
    assert frames == _logged_steps(log)[-1] > 0  # at the batch boundary after the last logged row
    assert (
        f"sfl_minigrid.py: interrupted by {sig} at env step {frames} (exit status {proc.returncode}); checkpoint "
        f"{out / 'checkpoint.pt'} holds env step {frames}. Rerun the same command to resume"
    ) in err
    assert exit_s < 60, exit_s
    trained_s = load_checkpoint(out / "checkpoint.pt")["train_time"]
    # the same command resumes it (here with a budget one batch past the checkpoint)
    done = subprocess.run([*cmd, "--frames", str(frames + 32)], env=_env(), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    assert result["env_steps"] == frames + 32
    steps = _logged_steps(log)
    assert steps == sorted(set(steps)) and steps[-1] == frames + 32  # each step logged once
    assert result["train_wall_s"] > trained_s > 0  # the training time of both segments


def _raising_evaluator(seen: list, *, signal_to_send=None):
    """An Evaluator whose final evaluation fails (or gets a signal); it records its env."""
    from torchrl_sfl.evaluation import Evaluator

    class Failing(Evaluator):
        def __init__(self, env, *args, **kwargs):
            super().__init__(env, *args, **kwargs)
            seen.append(env)

        def run(self, *args, **kwargs):
            if signal_to_send is not None:
                os.kill(os.getpid(), signal_to_send)  # the command's handler raises at once here
            raise RuntimeError("evaluation failed")

    return Failing


def test_an_error_or_a_signal_during_evaluation_closes_the_evaluation_envs(tmp_path, monkeypatch, capsys):
    import torch

    import torchrl_sfl.recipes.sfl_minigrid as example  # what examples/sfl_minigrid.py runs

    argv = [
        "--num-envs",
        "1",
        "--eval-episodes",
        "2",
        "--frames",
        "32",
        "--out",
        str(tmp_path / "run"),
        "--no-progress",
    ]
    threads = torch.get_num_threads()
    try:
        seen: list = []
        monkeypatch.setattr(example, "Evaluator", _raising_evaluator(seen))
        with pytest.raises(RuntimeError, match="evaluation failed"):
            example.main(argv)
        assert len(seen) == 1 and seen[0].is_closed
        seen.clear()
        monkeypatch.setattr(example, "Evaluator", _raising_evaluator(seen, signal_to_send=signal.SIGTERM))
        with pytest.raises(SystemExit) as info:
            example.main(argv)  # (the run is finished: only evaluated again)
        assert info.value.code == 143 and seen[0].is_closed
        err = capsys.readouterr().err
        assert "sfl_minigrid.py: interrupted by SIGTERM outside the training loop (exit status 143)" in err
        assert "holds env step 32. Rerun the same command to resume" in err
    finally:
        torch.set_num_threads(threads)
