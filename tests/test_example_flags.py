"""The examples refuse bad flags and ``--set`` values before any env or engine starts.

Each example's check raises a ``ValueError`` naming the flag (or the ``SFLConfig`` field);
its command line turns that into argparse's exit status 2 with the message. The envs and the
ViZDoom protocol are replaced by functions that fail, so a check that came too late fails
the test instead of starting an engine.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    """``examples/<name>.py`` as a module (the examples are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"_example_{name}", ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _id(changes: dict) -> str:
    """A test id from flag changes: ``num_envs=0``, ``set:lr=abc``."""
    return ",".join(f"set:{' '.join(v)}" if k == "set" else f"{k}={v}" for k, v in changes.items())


def _no_engine(*args, **kwargs):
    raise AssertionError("an env or engine was started before the flags were checked")


@pytest.fixture(scope="module")
def vizdoom_example():
    return _load("sfl_vizdoom")


@pytest.fixture(scope="module")
def minigrid_example():
    return _load("sfl_minigrid")


@pytest.fixture(scope="module")
def mss_example():
    return _load("mss_minigrid")


# ------------------------------------------------------------------------------ sfl_vizdoom
VIZDOOM_BAD = [
    ({"num_envs": 0}, r"--num-envs 0: must be >= 1"),
    ({"eval_envs": 0}, r"--eval-envs 0: must be >= 1"),
    ({"pairs": 0}, r"--pairs 0: must be >= 1"),
    ({"seeds": 0}, r"--seeds 0: must be >= 1"),
    ({"seed": -1}, r"--seed -1: must be >= 0"),
    ({"threads": 0}, r"--threads 0: must be >= 1"),
    ({"frames": -10}, r"--frames -10: must be >= 1"),
    ({"start": "128,-64"}, r"--start '128,-64': expected three numbers"),
    ({"start": "a,b,c"}, r"--start 'a,b,c': expected three numbers"),
    ({"preset": "minigrid-fourroom"}, r"preset='minigrid-fourroom' is a MiniGrid preset.*vizdoom-cpu-fixed"),
    ({"preset": "vizdoom-big"}, r"preset='vizdoom-big' is not an SFL preset"),
    ({"maze": "5x"}, r"maze='5x': expected ROWSxCOLS"),
    ({"set": ["lr=abc"]}, r"SFLConfig\.lr='abc' must be a number"),
    ({"set": ["gamma=1.0"]}, r"SFLConfig\.gamma=1\.0 is invalid"),
    ({"set": ["replay_size=0"]}, r"SFLConfig\.replay_size=0 is invalid"),
    ({"set": ["n_steps=0"]}, r"SFLConfig\.n_steps=0 is invalid"),
    ({"set": ["edge_filter=0"]}, r"SFLConfig\.edge_filter=0 is invalid"),
    ({"set": ["top_k=none"]}, r"unknown SFLConfig fields \['top_k'\]"),
    ({"num_envs": 3, "set": ["frames_per_batch=100"]}, r"SFLConfig\.frames_per_batch=100 is invalid"),
    ({"encoder": "oracle", "set": ["feature_train_frames=1000"]}, r"oracle encoder is fixed"),
    ({"encoder_weights": "w.pt"}, r"--encoder-weights 'w.pt' is for --encoder pretrained only"),
    ({"encoder": "pretrained", "set": ["feature_train_frames=1000"]}, r"encoder is fixed \(pretrained and frozen\)"),
]


@pytest.mark.parametrize("changes,match", VIZDOOM_BAD, ids=[_id(c) for c, _ in VIZDOOM_BAD])
def test_vizdoom_example_checks_each_flag(vizdoom_example, changes, match):
    args = vizdoom_example.parse_args([])
    vars(args).update(changes)
    with pytest.raises(ValueError, match=match):
        vizdoom_example.check_args(args)


def test_vizdoom_example_refuses_a_missing_wad(vizdoom_example, tmp_path):
    args = vizdoom_example.parse_args([])
    args.wad = str(tmp_path / "missing.wad")
    with pytest.raises(FileNotFoundError, match="missing.wad"):
        vizdoom_example.check_args(args)
    args = vizdoom_example.parse_args([])
    args.encoder, args.encoder_weights = "pretrained", str(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match=r"missing\.pt': no such file \(make it with python -m torchrl_sfl"):
        vizdoom_example.check_args(args)


@pytest.mark.parametrize("argv,match", [
    (["--pairs", "0"], "--pairs 0"),
    (["--eval-envs", "0"], "--eval-envs 0"),
    (["--preset", "minigrid-fourroom"], "MiniGrid preset"),
    (["--set", "lr=abc"], "SFLConfig.lr='abc'"),
], ids=["pairs=0", "eval_envs=0", "preset=minigrid-fourroom", "set:lr=abc"])
def test_vizdoom_example_exits_before_the_engine_starts(vizdoom_example, monkeypatch, capsys, argv, match):
    monkeypatch.setattr(vizdoom_example, "vizdoom_protocol", _no_engine)
    monkeypatch.setattr(vizdoom_example, "build_vizdoom_agent", _no_engine)
    with pytest.raises(SystemExit) as info:
        vizdoom_example.main(argv)
    assert info.value.code == 2
    assert match in capsys.readouterr().err


# ------------------------------------------------------------------------------ sfl_minigrid
MINIGRID_BAD = [
    ({"num_envs": 0}, r"--num-envs 0: must be >= 1"),
    ({"eval_episodes": 0}, r"--eval-episodes 0: must be >= 1"),
    ({"frames": 0}, r"--frames 0: must be >= 1"),
    ({"eval_interval": -1}, r"--eval-interval -1: must be >= 0"),
    ({"seed": -1}, r"--seed -1: must be >= 0"),
    ({"layout": "multiroom", "num_rooms": 9}, r"--num-rooms 9: MultiRoom takes 2..8 rooms"),
    ({"set": ["lr=abc"]}, r"SFLConfig\.lr='abc' must be a number"),
    ({"set": ["gamma=1.0"]}, r"SFLConfig\.gamma=1\.0 is invalid"),
    ({"set": ["target_update=0"]}, r"SFLConfig\.target_update=0 is invalid"),
    ({"set": ["checkpoint_interval=-1"]}, r"SFLConfig\.checkpoint_interval=-1 is invalid"),
    ({"frames": 64}, r"SFLConfig\.total_frames=64 is invalid; expected >= frames_per_batch=128"),
]


@pytest.mark.parametrize("changes,match", MINIGRID_BAD, ids=[_id(c) for c, _ in MINIGRID_BAD])
def test_minigrid_example_checks_each_flag(minigrid_example, changes, match):
    args = minigrid_example.parse_args([])
    vars(args).update(changes)
    with pytest.raises(ValueError, match=match):
        minigrid_example.make_config(args)


@pytest.mark.parametrize("argv,match", [
    (["--eval-episodes", "0"], "--eval-episodes 0"),
    (["--num-envs", "0"], "--num-envs 0"),
    (["--set", "top_k=none"], "unknown SFLConfig fields ['top_k']"),
    (["--set", "lr=abc"], "SFLConfig.lr='abc'"),
], ids=["eval_episodes=0", "num_envs=0", "set:top_k=none", "set:lr=abc"])
def test_minigrid_example_exits_before_an_env_is_made(minigrid_example, monkeypatch, capsys, argv, match):
    monkeypatch.setattr(minigrid_example, "MiniGridGoalEnv", _no_engine)
    with pytest.raises(SystemExit) as info:
        minigrid_example.main(argv)
    assert info.value.code == 2
    assert match in capsys.readouterr().err


# ------------------------------------------------------------------------------ mss_minigrid
MSS_BAD = [
    ({"total_steps": -10}, r"--total-steps -10: must be >= 1"),
    ({"total_steps": 0}, r"--total-steps 0: must be >= 1"),
    ({"eval_episodes": 0}, r"--eval-episodes 0: must be >= 1"),
    ({"threads": 0}, r"--threads 0: must be >= 1"),
    ({"seed": -1}, r"--seed -1: must be >= 0"),
    ({"layout": "multiroom", "num_rooms": 1}, r"--num-rooms 1: MultiRoom takes 2..8 rooms"),
    ({"checkpoint_interval": -1}, r"--checkpoint-interval -1: must be >= 0"),
]


@pytest.mark.parametrize("changes,match", MSS_BAD, ids=[_id(c) for c, _ in MSS_BAD])
def test_mss_example_checks_each_flag(mss_example, changes, match):
    args = mss_example.parse_args([])
    vars(args).update(changes)
    with pytest.raises(ValueError, match=match):
        mss_example.check_args(args)


def test_mss_example_exits_before_an_env_is_made(mss_example, monkeypatch, capsys):
    monkeypatch.setattr(mss_example, "MiniGridGoalEnv", _no_engine)
    with pytest.raises(SystemExit) as info:
        mss_example.main(["--total-steps", "-10"])  # the collector would run without end
    assert info.value.code == 2
    assert "--total-steps -10" in capsys.readouterr().err


# ------------------------------------------------------------------------ resuming a ViZDoom run
VIZDOOM_RESUME_CHANGED = [
    (["--num-envs", "4"], "--num-envs 2", "--num-envs 4"),
    (["--preset", "vizdoom-cpu-random"], "--preset vizdoom-cpu-fixed", "--preset vizdoom-cpu-random"),
    (["--set", "n_add=9"], "--set n_add=7", "--set n_add=9"),
    (["--maze", "5x5"], "--maze 3x3", "--maze 5x5"),
    (["--protocol", "random"], "--preset vizdoom-cpu-fixed, --protocol fixed",
     "--preset vizdoom-cpu-random, --protocol random"),
    (["--encoder", "oracle"], "--encoder cpu", "--encoder oracle"),
    (["--start", "48,48,90"], "no --start", "--start 48,48,90"),
]


@pytest.mark.parametrize("change,then,now", VIZDOOM_RESUME_CHANGED, ids=[c[0] for c, _, _ in VIZDOOM_RESUME_CHANGED])
def test_vizdoom_example_refuses_to_resume_under_other_flags_before_the_engine_starts(
        vizdoom_example, monkeypatch, capsys, tmp_path, change, then, now):
    from torchrl_sfl.agents import save_checkpoint
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

    monkeypatch.setattr(vizdoom_example, "vizdoom_protocol", _no_engine)
    monkeypatch.setattr(vizdoom_example, "build_vizdoom_agent", _no_engine)
    base = ["--maze", "3x3", "--num-envs", "2", "--frames", "640", "--out", str(tmp_path), "--set", "n_add=7"]
    args = vizdoom_example.parse_args(base)  # no checkpoint yet: nothing to compare
    env_kwargs, _, preset, encoder = vizdoom_env_settings(maze="3x3")
    ckpt = tmp_path / "seed0" / "checkpoint.pt"  # a checkpoint of that run at 64 env steps (its meta is read)
    save_checkpoint({}, ckpt, meta={"frames": 64, "run_args": vizdoom_example.run_args(args, 0, env_kwargs, preset,
                                                                                        encoder)})
    vizdoom_example.check_args(vizdoom_example.parse_args(base))  # the same flags resume
    vizdoom_example.check_args(vizdoom_example.parse_args(base + ["--frames", "2000"]))  # a longer run too
    with pytest.raises(SystemExit) as info:
        vizdoom_example.main(base + change)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"{ckpt} (64 env steps) was trained with {then}, but this command asks {now}: resume it" in err
    assert "--fresh" in err
    vizdoom_example.parse_args(base + change + ["--fresh"])  # --fresh starts over: nothing compared


def test_vizdoom_example_evaluates_a_finished_run_again_under_other_evaluation_flags(vizdoom_example, tmp_path):
    from torchrl_sfl.agents import save_checkpoint
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

    base = ["--maze", "3x3", "--num-envs", "2", "--frames", "640", "--out", str(tmp_path)]
    args = vizdoom_example.parse_args(base)
    env_kwargs, _, preset, encoder = vizdoom_env_settings(maze="3x3")
    ckpt = tmp_path / "seed0" / "checkpoint.pt"
    save_checkpoint({}, ckpt, meta={"frames": 640, "run_args": vizdoom_example.run_args(args, 0, env_kwargs, preset,
                                                                                         encoder)})
    vizdoom_example.parse_args(base + ["--set", "eps_eval=0.0", "--num-envs", "1", "--pairs", "3"])
    with pytest.raises(SystemExit):
        vizdoom_example.parse_args(base + ["--maze", "4x4"])  # another map is another run


def test_mss_example_stops_its_dqn_step_at_a_nan_loss(mss_example):
    import torch

    from torchrl_sfl.agents import MSSConfig, NonFiniteError

    class NoStep:  # the optimiser must not be reached
        def zero_grad(self):
            raise AssertionError("the optimiser was reached with a NaN loss")

    class Replay:
        def sample(self):
            return None

    def nan_loss(sample):
        return {"loss": torch.tensor(float("nan"), requires_grad=True)}

    with pytest.raises(NonFiniteError, match="loss is nan at env step 2048: MSS training stopped before the optimiser"):
        mss_example.dqn_update(Replay(), nan_loss, NoStep(), None, MSSConfig.fourroom(), 2048)
