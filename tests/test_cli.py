"""The ``torchrl-sfl`` command: typed options for every config field, refusals before any env
starts, ``--set`` beside ``--FIELD``, run folders (config, command line, version, git commit),
loggers and metric names, ``eval``, and the ``plot`` / ``pretrain`` forwarding."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch

import torchrl_sfl
import torchrl_sfl.recipes.mss_minigrid as mss_recipe
import torchrl_sfl.recipes.sfl_minigrid as minigrid_recipe
import torchrl_sfl.recipes.sfl_vizdoom as vizdoom_recipe
from torchrl_sfl import cli
from torchrl_sfl.agents import MSSConfig, SFLConfig
from torchrl_sfl.agents._validation import field_help
from torchrl_sfl.agents.config import PRESETS, SFL_FIELD_GROUPS
from torchrl_sfl.recipes.options import option_name
from torchrl_sfl.recipes.run_folder import git_commit

ROOT = Path(__file__).resolve().parents[1]


def _help(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 0
    return capsys.readouterr().out


def _no_env(*args, **kwargs):
    raise AssertionError("an env or engine was started before the command line was checked")


@pytest.fixture
def no_envs(monkeypatch):
    """Every recipe fails if it makes an env or engine."""
    monkeypatch.setattr(minigrid_recipe, "MiniGridGoalEnv", _no_env)
    monkeypatch.setattr(mss_recipe, "MiniGridGoalEnv", _no_env)
    monkeypatch.setattr(vizdoom_recipe, "vizdoom_protocol", _no_env)
    monkeypatch.setattr(vizdoom_recipe, "build_vizdoom_agent", _no_env)


# ------------------------------------------------------------------------------ --help
@pytest.mark.parametrize("cls", [SFLConfig, MSSConfig], ids=lambda c: c.__name__)
def test_every_config_field_has_a_one_line_meaning(cls):
    missing = [name for name, text in field_help(cls).items() if not text.strip()]
    assert not missing, f"{cls.__name__} fields without help text (described(default, help)): {missing}"
    assert all("\n" not in text for text in field_help(cls).values())


def test_the_help_sections_cover_sflconfig_in_order():
    names = [f.name for f in dataclasses.fields(SFLConfig)]
    firsts = [first for _, first in SFL_FIELD_GROUPS]
    assert names[0] == firsts[0] and [names.index(f) for f in firsts] == sorted(names.index(f) for f in firsts)


@pytest.mark.parametrize("argv,cls", [(["train"], SFLConfig), (["train", "--env", "vizdoom"], SFLConfig),
                                      (["train", "--agent", "mss"], MSSConfig), (["eval"], SFLConfig)],
                         ids=["minigrid", "vizdoom", "mss", "eval"])
def test_train_help_lists_every_field_with_its_type_meaning_and_default(capsys, argv, cls):
    text = " ".join(_help(capsys, [*argv, "--help"]).split())  # argparse wraps lines
    for f in dataclasses.fields(cls):
        assert f"{option_name(f.name)} " in text, f.name
        assert f"{field_help(cls)[f.name]} [{f.type}; default" in " ".join(text.split()), f.name
    assert "--set FIELD=VALUE" in text and "--agent {sfl,mss}" in text and "--logger" in text


def test_help_shows_the_preset_of_the_chosen_layout(capsys):
    def default_of(text: str, option: str) -> str:
        flat = " ".join(text.split())
        return flat.split(f"{option} VALUE ", 1)[1].split("default ", 1)[1].split("]", 1)[0]

    four = _help(capsys, ["train", "--help"])
    multi = _help(capsys, ["train", "--layout", "multiroom", "--help"])
    assert default_of(four, "--max-landmarks") == str(PRESETS["minigrid-fourroom"]["max_landmarks"]) == "20"
    assert default_of(multi, "--max-landmarks") == str(PRESETS["minigrid-multiroom"]["max_landmarks"]) == "30"
    assert default_of(four, "--num-envs") == "8" and default_of(four, "--frames-per-batch") == "16 x num_envs"
    vz = _help(capsys, ["train", "--env", "vizdoom", "--protocol", "random", "--help"])
    assert default_of(vz, "--max-landmarks") == str(PRESETS["vizdoom-cpu-random"]["max_landmarks"])
    mss = _help(capsys, ["train", "--agent", "mss", "--layout", "multiroom", "--help"])
    assert default_of(mss, "--batch-size") == "128"


# ------------------------------------------------------------------------- refusals
REFUSED = [
    (["train", "--lr", "abc"], "argument --lr: SFLConfig.lr='abc' must be a number; expected a learning rate > 0"),
    (["train", "--n-add", "4e3"], "argument --n-add: SFLConfig.n_add=4000.0 must be an integer"),
    (["train", "--set", "n_add=4e3"], "--set n_add=4e3: SFLConfig.n_add=4000.0 must be an integer"),
    (["train", "--set", "top_k=3"], "--set top_k=3: unknown SFLConfig fields ['top_k']"),
    (["train", "--top-k", "3"], "unrecognized arguments: --top-k 3"),
    (["train", "--gamma", "1.5"], "--gamma 1.5: SFLConfig.gamma=1.5 is invalid; expected a discount with 0 < gamma"),
    (["train", "--env", "vizdoom", "--delta-edge", "mean"], "--delta-edge 'mean': SFLConfig.delta_edge='mean' is "
                                                             "invalid; expected a number >= 0 or 'median'"),
    (["train", "--agent", "mss", "--hidden", "wide"], "argument --hidden: MSSConfig.hidden='wide' must be an integer"),
    (["train", "--agent", "mss", "--env", "vizdoom"], "--agent mss runs on --env minigrid only"),
    (["eval", "--out", "{tmp}/none"], "no checkpoint at {tmp}/none/checkpoint.pt: train one first"),
    (["eval", "--agent", "mss", "--log-dir", "{tmp}"], "no checkpoint at {tmp}/mss_fourroom_seed0/checkpoint.pt"),
    (["eval", "--env", "vizdoom", "--out", "{tmp}"], "no checkpoint at {tmp}/seed0/checkpoint.pt: train it first"),
    (["train", "--logger", "csv,tensorboard,wandb,mlflow"], "--logger 'csv,tensorboard,wandb,mlflow': choose from"),
]


@pytest.mark.parametrize("argv,message", REFUSED, ids=[" ".join(a) for a, _ in REFUSED])
def test_a_bad_command_line_is_refused_by_name_before_any_env_starts(no_envs, capsys, tmp_path, argv, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(SystemExit) as info:
        code = cli.main(argv)
        raise SystemExit(code)
    assert info.value.code == 2
    assert message.replace("{tmp}", str(tmp_path)) in capsys.readouterr().err


def test_field_options_and_set_agree(no_envs, tmp_path):
    out = str(tmp_path / "run")
    options = minigrid_recipe.parse_args(["--out", out, "--n-add", "4000", "--sf-hidden", "(256, 128)",
                                          "--delta-edge", "median", "--sf-center", "--eval-goal-steps", "none",
                                          "--seed", "3", "--frames", "4096", "--train_terminate_on_goal", "false"])
    sets = minigrid_recipe.parse_args(["--out", out, "--set", "n_add=4000", "--set", "sf_hidden=(256, 128)",
                                       "--set", "delta_edge=median", "--set", "sf_center=true",
                                       "--set", "eval_goal_steps=None", "--seed", "3", "--set", "total_frames=4096",
                                       "--set", "train_terminate_on_goal=False"])
    a, b = minigrid_recipe.make_config(options), minigrid_recipe.make_config(sets)
    assert a == b
    assert (a.n_add, a.sf_hidden, a.delta_edge, a.sf_center, a.eval_goal_steps, a.seed, a.total_frames,
            a.train_terminate_on_goal) == (4000, (256, 128), "median", True, None, 3, 4096, False)
    # the checkpoint records them alike: a run started with one spelling resumes with the other
    assert minigrid_recipe.run_args(options, a) == minigrid_recipe.run_args(sets, b)
    assert minigrid_recipe.run_args(options, a)["--set"] == [
        "delta_edge='median'", "eval_goal_steps=None", "n_add=4000", "sf_center=True", "sf_hidden=(256, 128)",
        "train_terminate_on_goal=False"]
    # --set is applied after the options; a lone width is a one-layer tuple
    both = minigrid_recipe.parse_args(["--out", out, "--n-add", "7", "--set", "n_add=8", "--sf-hidden", "64"])
    assert minigrid_recipe.make_config(both).n_add == 8 and minigrid_recipe.make_config(both).sf_hidden == (64,)
    # MSS and ViZDoom alike
    m1 = mss_recipe.parse_args(["--log-dir", out, "--lr", "3e-4", "--loss-function", "smooth_l1"])
    m2 = mss_recipe.parse_args(["--log-dir", out, "--set", "lr=3e-4", "--set", "loss_function=smooth_l1"])
    assert mss_recipe.make_config(m1) == mss_recipe.make_config(m2) != MSSConfig.fourroom()
    assert mss_recipe.run_args(m1) == mss_recipe.run_args(m2)
    assert "--set" not in mss_recipe.run_args(mss_recipe.parse_args(["--log-dir", out]))  # as checkpoints before
    v1 = vizdoom_recipe.parse_args(["--out", out, "--n-add", "400", "--num-envs", "2", "--frames", "640"])
    v2 = vizdoom_recipe.parse_args(["--out", out, "--set", "n_add=400", "--set", "num_envs=2", "--frames", "640"])
    assert (v1.overrides, v1.num_envs, v1.frames) == (v2.overrides, v2.num_envs, v2.frames) == ({"n_add": 400}, 2, 640)


# ------------------------------------------------------------------------ run folders
def test_git_commit_outside_a_checkout_is_none(tmp_path):
    (tmp_path / "__init__.py").write_text("")
    assert git_commit(tmp_path) is None
    here = git_commit()
    if here is not None:  # this test runs from a checkout (a pip install has none)
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        assert here["commit"] == head.strip() and isinstance(here["dirty"], bool)


def test_trimming_a_resumed_log_reaches_into_metric_folders_and_every_csv_logger(tmp_path):
    from torchrl.record.loggers import CSVLogger

    from torchrl_sfl.agents import trim_csv_log
    from torchrl_sfl.recipes.run_folder import FanOutLogger

    a = CSVLogger(exp_name="log", log_dir=str(tmp_path / "a"))
    b = CSVLogger(exp_name="log", log_dir=str(tmp_path / "b"))
    both = FanOutLogger([a, b])
    for step in (16, 32, 48):
        both.log_scalar("train/landmarks", step, step=step)
        both.log_scalar("eval/success/fourroom", 0.5, step=step)
    trim_csv_log(both, 32)
    both.log_scalar("train/landmarks", 48.0, step=48)  # the files reopen after the trim
    for root in (tmp_path / "a", tmp_path / "b"):
        assert (root / "log/scalars/train/landmarks.csv").read_text().split() == ["16,16.0", "32,32.0", "48,48.0"]
        assert (root / "log/scalars/eval/success/fourroom.csv").read_text().split() == ["16,0.5", "32,0.5"]


def test_eval_progress_counts_episodes_and_successes():
    from tensordict import TensorDict

    from torchrl_sfl.recipes.progress import EvalProgress

    succ = torch.tensor([[False, True, True], [False, False, False], [True, False, False]])
    mask = torch.tensor([[True, True, False], [True, True, True], [True, False, False]])
    rollout = TensorDict({("next", "success"): succ.unsqueeze(-1)}, batch_size=[3, 3])
    with EvalProgress(5, enabled=False) as bar:
        bar(["a", "b", None], rollout, mask)  # a padding env (None) is no episode
        assert (bar.episodes, bar.successes) == (2, 1)
        bar(["a", "b", "c"], rollout, mask)  # only 3 of the 5 episodes were left
        assert (bar.episodes, bar.successes) == (5, 3)


def test_wandb_logs_offline_inside_the_run_folder(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    from torchrl_sfl.recipes.run_folder import close_logger, make_logger, parse_loggers

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    logger = make_logger(parse_loggers("csv,wandb"), tmp_path, name="test", config=SFLConfig())
    logger.log_scalar("train/landmarks", 3.0, step=128)
    close_logger(logger)
    runs = list((tmp_path / "wandb").rglob("offline-run-*"))
    assert runs and all(r.is_dir() for r in runs)  # `wandb sync <run>` uploads it later
    assert (tmp_path / "log/scalars/train/landmarks.csv").read_text() == "128,3.0\n"
    run_id = (tmp_path / "wandb" / "run_id").read_text().strip()
    assert any(run_id in r.name for r in runs)  # a resumed run logs to the same wandb run


def test_tensorboard_logs_event_files_inside_the_run_folder(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchrl_sfl.recipes.run_folder import close_logger, make_logger, parse_loggers

    logger = make_logger(parse_loggers("csv,tensorboard"), tmp_path, name="test", config=SFLConfig())
    logger.log_scalar("eval/success/easy", 0.5, step=256)
    close_logger(logger)
    events = list((tmp_path / "tensorboard").rglob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    [point] = acc.Scalars("eval/success/easy")
    assert (point.step, point.value) == (256, 0.5)
    assert (tmp_path / "log/scalars/eval/success/easy.csv").read_text() == "256,0.5\n"


# --------------------------------------------------------------------------- a tiny run
def test_a_tiny_minigrid_run_end_to_end_and_eval_again(tmp_path):
    out = tmp_path / "run"
    argv = ["train", "--env", "minigrid", "--frames", "256", "--num-envs", "2", "--eval-episodes", "2",
            "--eval-interval", "128", "--n-add", "100", "--set", "init_random_frames=64", "--out", str(out)]
    proc = subprocess.run([sys.executable, "-m", "torchrl_sfl", *argv], capture_output=True, text=True,
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Initialized LazyTensorStorage" not in proc.stdout + proc.stderr  # torchrl's INFO lines: --verbose only
    assert "SFL:" in proc.stderr and "L=" in proc.stderr and "success=" in proc.stderr  # the progress bar
    result = json.loads((out / "result.json").read_text())
    assert result["env_steps"] == 256 and result["train_set"] == ["init_random_frames=64", "n_add=100"]

    # metric names as TorchRL's examples: train/..., time/..., eval/success/<level>, step = env steps
    scalars = out / "log" / "scalars"
    names = sorted(p.relative_to(scalars).as_posix() for p in scalars.rglob("*.csv"))
    assert {"train/landmarks.csv", "train/edges.csv", "train/loss_sf.csv", "time/fps.csv", "time/train_s.csv",
            "eval/success/fourroom.csv"} <= set(names)
    assert all(n.split("/")[0] in ("train", "time", "eval") for n in names), names
    assert [line.split(",")[0] for line in (scalars / "eval/success/fourroom.csv").read_text().split()] == ["128",
                                                                                                          "256"]
    assert (scalars / "train/landmarks.csv").read_text().split()[-1].startswith("256,")

    # the run folder: the resolved config, the command line, the version and the git commit
    config = json.loads((out / "config.json").read_text())
    assert SFLConfig(**config) == SFLConfig.preset("minigrid-fourroom", num_envs=2, frames_per_batch=32,
                                                   total_frames=256, eval_interval=128, checkpoint_interval=10_000,
                                                   n_add=100, init_random_frames=64)
    record = json.loads((out / "run.json").read_text())
    assert record["command"].startswith("python -m torchrl_sfl train --env minigrid --frames 256")
    assert record["argv"][3:] == argv and record["torchrl_sfl_version"] == torchrl_sfl.__version__
    assert record["config_class"] == "SFLConfig" and record["evaluate_only"] is False
    git = git_commit()
    assert record["git_commit"] == (git["commit"] if git else None)

    # eval: the checkpoint again, no training, under another evaluation setting; the log is left as it is
    log_before = {n: (scalars / n).read_text() for n in names}
    threads = torch.get_num_threads()
    try:
        assert cli.main(["eval", "--out", str(out), "--eval-episodes", "2", "--eps-eval", "0.0", "--no-progress"]) == 0
    finally:
        torch.set_num_threads(threads)
    again = json.loads((out / "result.json").read_text())
    assert again["env_steps"] == 256 and again["train_wall_s"] == result["train_wall_s"]
    assert again["eval_set"] == ["eps_eval=0.0"] and "reevaluated_utc" in again
    assert {n: (scalars / n).read_text() for n in names} == log_before
    record = json.loads((out / "run.json").read_text())
    assert record["evaluate_only"] is True and record["previous"][0]["evaluate_only"] is False
    # nothing is lost: the training run's result.json and config.json are kept under history/
    kept = {p.name.split("-")[0]: json.loads(p.read_text()) for p in (out / "history").iterdir()}
    assert kept["result"] == result and "eval_set" not in kept["result"]
    assert kept["config"] == config and json.loads((out / "config.json").read_text())["eps_eval"] == 0.0


# ----------------------------------------------------------------------- forwarding
def test_plot_forwards_its_arguments_or_says_what_is_missing(monkeypatch, capsys):
    seen = []
    fake = types.ModuleType("torchrl_sfl.plotting.__main__")
    fake.main = lambda argv=None: seen.append(argv) or 0
    monkeypatch.setitem(sys.modules, "torchrl_sfl.plotting.__main__", fake)
    assert cli.main(["plot", "curves", "runs/x", "--out", "c.png"]) == 0
    assert seen == [["curves", "runs/x", "--out", "c.png"]]

    def missing(name, *args, **kwargs):
        if name == "torchrl_sfl.plotting.__main__":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real(name, *args, **kwargs)

    import importlib

    real = importlib.import_module
    monkeypatch.setattr(cli.importlib, "import_module", missing)
    assert cli.main(["plot", "curves"]) == 2
    assert "has no plotting command (torchrl_sfl/plotting/__main__.py is missing)" in capsys.readouterr().err


def test_pretrain_forwards_to_the_pretraining_command(capsys):
    text = _help(capsys, ["pretrain", "--help"])
    assert "pretrain [-h] [--preset {cpu,paper}] --out OUT" in " ".join(text.split())
    assert "--no-progress" in text and "--verbose" in text


def test_sweep_forwards_to_the_sweep_command(capsys):
    text = _help(capsys, ["sweep", "--help"])
    assert "sweep --storage PATH [--grid FILE] [--axis NAME=V1,V2 ...]" in " ".join(text.split())
    assert "--max-retries" in text and "--dry-run" in text


def test_the_top_level_command_lists_its_subcommands(capsys):
    assert cli.main([]) == 2
    text = capsys.readouterr().out
    assert all(c in text for c in ("train", "eval", "plot", "pretrain", "sweep"))
    assert _help(capsys, ["--version"]).strip() == f"torchrl-sfl {torchrl_sfl.__version__}"
    with pytest.raises(SystemExit) as info:
        cli.main(["fit"])
    assert info.value.code == 2 and "invalid choice: 'fit'" in capsys.readouterr().err


def test_the_console_script_is_declared():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"] == {"torchrl-sfl": "torchrl_sfl.cli:main"}
    assert "wandb" in " ".join(project["optional-dependencies"]["wandb"])
    assert any(d.startswith("ray") for d in project["optional-dependencies"]["ray"])  # the sweep's extra
