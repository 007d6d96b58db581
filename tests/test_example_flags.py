"""The recipes (``examples/*.py``, ``torchrl-sfl train``) refuse bad flags, field options and
``--set`` values before any env or engine starts.

Each check raises a ``ValueError`` naming the flag (or the config field); the command line
turns that into argparse's exit status 2 with the message. The envs and the ViZDoom protocol
are replaced by functions that fail, so a check that came too late fails the test instead of
starting an engine.
"""

from __future__ import annotations

import re

import pytest

import torchrl_sfl.recipes.mss_minigrid as _mss
import torchrl_sfl.recipes.sfl_minigrid as _minigrid
import torchrl_sfl.recipes.sfl_vizdoom as _vizdoom


def _no_engine(*args, **kwargs):
    raise AssertionError("an env or engine was started before the flags were checked")


@pytest.fixture
def vizdoom_example(monkeypatch):
    monkeypatch.setattr(_vizdoom, "vizdoom_protocol", _no_engine)
    monkeypatch.setattr(_vizdoom, "build_vizdoom_agent", _no_engine)
    return _vizdoom


@pytest.fixture
def minigrid_example(monkeypatch):
    monkeypatch.setattr(_minigrid, "MiniGridGoalEnv", _no_engine)
    return _minigrid


@pytest.fixture
def mss_example(monkeypatch):
    monkeypatch.setattr(_mss, "MiniGridGoalEnv", _no_engine)
    return _mss


def _refused(recipe, argv, match, capsys) -> None:
    """``main(argv)`` exits with status 2 and ``match`` (a regex) in its message, starting nothing."""
    with pytest.raises(SystemExit) as info:
        recipe.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err


# ------------------------------------------------------------------------------ sfl_vizdoom
VIZDOOM_BAD = [
    (["--num-envs", "0"], r"--num-envs 0: SFLConfig\.num_envs=0 is invalid; expected a number of envs >= 1"),
    (["--eval-envs", "0"], r"--eval-envs 0: must be >= 1"),
    (["--pairs", "0"], r"--pairs 0: must be >= 1"),
    (["--seeds", "0"], r"--seeds 0: must be >= 1"),
    (["--seed", "-1"], r"--seed -1: SFLConfig\.seed=-1 is invalid"),
    (["--threads", "0"], r"--threads 0: must be >= 1"),
    (["--frames", "-10"], r"--total-frames -10: SFLConfig\.total_frames=-10 is invalid"),
    (["--start", "128,-64"], r"--start '128,-64': expected three numbers"),
    (["--start", "a,b,c"], r"--start 'a,b,c': expected three numbers"),
    (["--preset", "minigrid-fourroom"], r"preset='minigrid-fourroom' is a MiniGrid preset.*vizdoom-cpu-fixed"),
    (["--preset", "vizdoom-big"], r"preset='vizdoom-big' is not an SFL preset"),
    (["--maze", "5x"], r"maze='5x': expected ROWSxCOLS"),
    (["--set", "lr=abc"], r"SFLConfig\.lr='abc' must be a number"),
    (["--lr", "abc"], r"argument --lr: SFLConfig\.lr='abc' must be a number"),
    (["--set", "gamma=1.0"], r"SFLConfig\.gamma=1\.0 is invalid"),
    (["--gamma", "1.0"], r"--gamma 1\.0: SFLConfig\.gamma=1\.0 is invalid"),
    (["--set", "replay_size=0"], r"SFLConfig\.replay_size=0 is invalid"),
    (["--set", "n_steps=0"], r"SFLConfig\.n_steps=0 is invalid"),
    (["--set", "edge_filter=0"], r"SFLConfig\.edge_filter=0 is invalid"),
    (["--set", "top_k=none"], r"unknown SFLConfig fields \['top_k'\]"),
    (["--top-k", "3"], r"unrecognized arguments: --top-k 3"),
    (["--num-envs", "3", "--set", "frames_per_batch=100"], r"SFLConfig\.frames_per_batch=100 is invalid"),
    (["--encoder", "oracle", "--set", "feature_train_frames=1000"], r"oracle encoder is fixed"),
    (["--encoder", "cpu", "--encoder-weights", "w.pt"], r"--encoder-weights 'w.pt' is for --encoder pretrained only"),
    (["--encoder-weights", "w.pt"], r"--encoder-weights 'w.pt': no such file"),  # the default encoder reads it
    (["--encoder", "pretrained", "--feature-train-frames", "1000"], r"encoder is fixed \(pretrained and frozen\)"),
    (["--logger", "csv,nope"], r"--logger 'csv,nope': choose from csv, wandb, tensorboard, none"),
]


@pytest.mark.parametrize("argv,match", VIZDOOM_BAD, ids=[" ".join(a) for a, _ in VIZDOOM_BAD])
def test_vizdoom_example_refuses_each_bad_flag_before_the_engine_starts(vizdoom_example, capsys, argv, match):
    _refused(vizdoom_example, argv, match, capsys)


def test_vizdoom_example_refuses_a_missing_wad(vizdoom_example, tmp_path, capsys):
    _refused(vizdoom_example, ["--wad", str(tmp_path / "missing.wad")], "missing.wad': no such file", capsys)
    _refused(vizdoom_example, ["--encoder", "pretrained", "--encoder-weights", str(tmp_path / "missing.pt")],
             r"missing\.pt': no such file \(make it with python -m torchrl_sfl", capsys)


# ------------------------------------------------------------------------------ sfl_minigrid
MINIGRID_BAD = [
    (["--num-envs", "0"], r"--num-envs 0: SFLConfig\.num_envs=0 is invalid; expected a number of envs >= 1"),
    (["--eval-episodes", "0"], r"--eval-episodes 0: must be >= 1"),
    (["--frames", "0"], r"--total-frames 0: SFLConfig\.total_frames=0 is invalid"),
    (["--eval-interval", "-1"], r"--eval-interval -1: SFLConfig\.eval_interval=-1 is invalid"),
    (["--seed", "-1"], r"--seed -1: SFLConfig\.seed=-1 is invalid"),
    (["--seed", "1.5"], r"argument --seed: SFLConfig\.seed=1\.5 must be an integer"),
    (["--layout", "multiroom", "--num-rooms", "9"], r"--num-rooms 9: MultiRoom takes 2\.\.8 rooms"),
    (["--set", "lr=abc"], r"SFLConfig\.lr='abc' must be a number"),
    (["--lr", "abc"], r"argument --lr: SFLConfig\.lr='abc' must be a number"),
    (["--sf-center", "maybe"], r"argument --sf-center: SFLConfig\.sf_center='maybe' must be True or False"),
    (["--set", "gamma=1.0"], r"SFLConfig\.gamma=1\.0 is invalid"),
    (["--set", "target_update=0"], r"SFLConfig\.target_update=0 is invalid"),
    (["--set", "checkpoint_interval=-1"], r"SFLConfig\.checkpoint_interval=-1 is invalid"),
    (["--set", "top_k=none"], r"unknown SFLConfig fields \['top_k'\]"),
    (["--set", "n_ad=3"], r"unknown SFLConfig fields \['n_ad'\] \(n_ad: did you mean n_add"),
    (["--n-ad", "3"], r"unrecognized arguments: --n-ad 3"),  # no abbreviations: --n-ad is not --n-add
    (["--set", "n_add"], r"--set 'n_add': expected FIELD=VALUE"),
    (["--frames", "64"], r"SFLConfig\.total_frames=64 is invalid; expected >= frames_per_batch=128"),
    (["--logger", "bogus"], r"--logger 'bogus': choose from"),
]


@pytest.mark.parametrize("argv,match", MINIGRID_BAD, ids=[" ".join(a) for a, _ in MINIGRID_BAD])
def test_minigrid_example_refuses_each_bad_flag_before_an_env_is_made(minigrid_example, capsys, argv, match):
    _refused(minigrid_example, argv, match, capsys)


# ------------------------------------------------------------------------------ mss_minigrid
MSS_BAD = [
    (["--total-steps", "-10"], r"--total-steps -10: must be >= 1"),  # the collector would run without end
    (["--total-steps", "0"], r"--total-steps 0: must be >= 1"),
    (["--eval-episodes", "0"], r"--eval-episodes 0: must be >= 1"),
    (["--threads", "0"], r"--threads 0: must be >= 1"),
    (["--seed", "-1"], r"--seed -1: must be >= 0"),
    (["--layout", "multiroom", "--num-rooms", "1"], r"--num-rooms 1: MultiRoom takes 2\.\.8 rooms"),
    (["--checkpoint-interval", "-1"], r"--checkpoint-interval -1: must be >= 0"),
    (["--lr", "-1"], r"--lr -1: MSSConfig\.lr=-1 is invalid"),
    (["--batch-size", "8.5"], r"argument --batch-size: MSSConfig\.batch_size=8\.5 must be an integer"),
    (["--set", "loss_function=l3"], r"MSSConfig\.loss_function='l3' is invalid; expected 'l2', 'l1' or 'smooth_l1'"),
    (["--set", "foo=1"], r"unknown MSSConfig fields \['foo'\]"),
    (["--buffer-size", "10"], r"MSSConfig\.buffer_size=10 is invalid; expected >= batch_size=256"),
]


@pytest.mark.parametrize("argv,match", MSS_BAD, ids=[" ".join(a) for a, _ in MSS_BAD])
def test_mss_example_refuses_each_bad_flag_before_an_env_is_made(mss_example, capsys, argv, match):
    _refused(mss_example, argv, match, capsys)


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
    base = ["--maze", "3x3", "--num-envs", "2", "--frames", "640", "--out", str(tmp_path), "--set", "n_add=7",
            "--encoder", "cpu"]  # (the resume rules; the default encoder's run_args: test_shipped_weights.py)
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

    base = ["--maze", "3x3", "--num-envs", "2", "--frames", "640", "--out", str(tmp_path), "--encoder", "cpu"]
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
