"""Train and evaluate SFL on MiniGrid (FourRoom 9x9 or MultiRoom-n).

Reads top to bottom: the command line (every SFLConfig field is an option), the environment,
the networks, the landmark graph and the frontier policy, the losses and the training loop,
then the paper's evaluation protocol (fixed start, the goal given as an observation, 100
episodes).

    torchrl-sfl train --env minigrid                          # FourRoom, the preset's budget
    torchrl-sfl train --env minigrid --layout multiroom --num-rooms 3 --frames 100000
    torchrl-sfl eval --env minigrid --out runs/sfl_minigrid   # evaluate a checkpoint again
    python examples/sfl_minigrid.py ...                       # the same command

Every SFLConfig field is an option (``--n-add 4000``; ``--help`` lists them with their type,
meaning and the preset's default); ``--set n_add=4000`` sets one too and wins over the option.

Outputs land in ``--out`` (default ``runs/sfl_minigrid``): ``log/`` (CSV scalars
``log/scalars/train/*.csv``, ``eval/success/<layout>.csv``, ``time/*.csv``; ``--logger wandb``
or ``tensorboard`` add their own folders), ``config.json`` (the resolved config),
``run.json`` (command line, version, git commit), ``checkpoint.pt`` (atomic and checksummed,
the one before it kept as ``checkpoint.pt.prev``; rerunning the same command resumes a killed
run, its log continuing without repeated steps) and ``result.json`` (success rate, env steps,
wall time). A resume must ask the same ``--layout``, ``--num-rooms``, ``--seed``,
``--num-envs`` and field overrides (``--frames`` and ``--eval-interval`` may change);
``--fresh`` starts over with a new log. A resumed run is the same run: the checkpoint holds
the RNGs and the episodes under way, so it ends as an uninterrupted one would.

SIGINT (Ctrl-C) or SIGTERM stops training at the next batch with a checkpoint (anywhere else
at once), closes every env and exits with status 130 or 143 and a message; the same command
resumes.

To change the agent, copy this file anywhere and run it (``python my_sfl.py``): it only
imports the installed package.
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import sys
import time
from pathlib import Path

import torch
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

from torchrl_sfl.agents import (
    SFLConfig,
    SFLTrainer,
    SignalStop,
    TrainingInterrupted,
    atomic_write_text,
    build_sfl_modules,
    check_resume,
    delete_checkpoint,
    exit_interrupted,
    format_overrides,
    read_checkpoint_meta,
)
from torchrl_sfl.agents.config import PRESETS, SFL_FIELD_GROUPS, SFL_RULES
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation import Evaluator, Task, aggregate
from torchrl_sfl.modules import MiniGridEncoder
from torchrl_sfl.recipes.options import (add_config_options, command_parser, config_overrides, explain,
                                         given_options, normalize_argv, override_items, set_overrides)
from torchrl_sfl.recipes.progress import EvalProgress
from torchrl_sfl.recipes.run_folder import (add_run_flags, close_logger, delete_logs, make_logger, parse_loggers,
                                            quiet_torchrl, write_keeping_previous, write_run_metadata)

PROG = "python examples/sfl_minigrid.py"

#: SFLConfig fields that are also this command's own flags (``--seed``, ``--num-envs``,
#: ``--eval-interval``, ``--frames``): recorded under their flag, not as ``--set`` overrides
FLAG_FIELDS = ("seed", "num_envs", "eval_interval", "total_frames")

#: the run arguments that may change when a finished run is only evaluated again
REEVALUATION_MAY_CHANGE = ("--set", "--num-envs")


# ------------------------------------------------------------------------- command line
def preset_name(layout: str) -> str:
    """The SFLConfig preset of a layout."""
    return "minigrid-multiroom" if layout == "multiroom" else "minigrid-fourroom"


def command_defaults(num_envs: int = 8) -> dict:
    """This command's settings over the preset's: 8 envs of 16 steps per batch, a checkpoint
    every 10K env steps, evaluations only at the end, seed 0."""
    return dict(seed=0, num_envs=num_envs, frames_per_batch=16 * num_envs, eval_interval=0,
                checkpoint_interval=10_000)


def build_parser(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False,
                 parents: tuple = ()) -> argparse.ArgumentParser:
    """The parser, with the defaults of the preset that ``argv``'s ``--layout`` selects."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--layout", default="fourroom")
    known, _ = pre.parse_known_args(argv or [])
    layout = known.layout if known.layout in ("fourroom", "fourroom13", "multiroom") else "fourroom"

    what = "Evaluate a trained SFL checkpoint on MiniGrid again" if evaluate else __doc__.split("\n")[0]
    p = command_parser(prog, what + "\n" + "\n".join(__doc__.split("\n")[1:]), parents)
    p.add_argument("--layout", default="fourroom", choices=["fourroom", "fourroom13", "multiroom"],
                   help="the maze (default fourroom; multiroom takes the minigrid-multiroom preset)")
    p.add_argument("--num-rooms", type=int, default=3, help="MultiRoom rooms (2..8)")
    p.add_argument("--eval-episodes", type=int, default=100, help="evaluation episodes (paper 100)")
    p.add_argument("--rebuild-graph", action="store_true",
                   help="form the graph's edges again with this run's config before the final evaluation "
                        "(evaluate a trained checkpoint under other edge filters, e.g. --edge-filter 5). "
                        "The rebuild also re-applies the failure filter to the failures recorded since the last "
                        "training rebuild, so it changes the edges even with no override: compare against a "
                        "--rebuild-graph run of the unchanged config")
    add_run_flags(p, evaluate=evaluate, out="runs/sfl_minigrid")
    defaults = {**PRESETS[preset_name(layout)], **command_defaults()}
    add_config_options(p, SFLConfig, rules=SFL_RULES, defaults=defaults, groups=SFL_FIELD_GROUPS,
                       aliases={"total_frames": ["--frames"]},
                       notes={"frames_per_batch": "16 x num_envs"},
                       title=f"SFLConfig fields (defaults: preset {preset_name(layout)} and this command's)")
    return p


def parse_args(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False,
               parents: tuple = ()) -> argparse.Namespace:
    """The command line, checked before any env is made: the flags, the config the run would
    train with, the loggers, and (unless ``--fresh``) that a checkpoint in ``--out`` was trained
    with the same run flags. A bad value exits with status 2 and a message naming it."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser(argv, prog=prog, evaluate=evaluate, parents=parents)
    args = p.parse_args(normalize_argv(p, argv))
    args.evaluate, args.command = evaluate, [*shlex.split(prog), *argv]
    args.fresh = getattr(args, "fresh", False)
    args.checkpoint_frames = None
    try:
        args.loggers = parse_loggers(args.logger)
        ckpt = Path(args.out) / "checkpoint.pt"
        if evaluate:  # nothing is trained: the checkpoint's env steps are the run's
            if not ckpt.exists():
                raise ValueError(f"no checkpoint at {ckpt}: train one first (torchrl-sfl train --env minigrid "
                                 f"--out {args.out}), or pass the --out of a trained run")
            args.checkpoint_frames = int(read_checkpoint_meta(ckpt).get("frames") or 0)
        config = make_config(args)  # the flags and the config, before any env is made
        if not args.fresh:  # a resume asks the run's own flags (the checkpoint's meta, read before any env)
            check_resume(ckpt, run_args(args, config), total_frames=config.total_frames,
                         frames_per_batch=config.frames_per_batch, evaluation_only=REEVALUATION_MAY_CHANGE)
    except ValueError as e:
        p.error(str(e))
    return args


def overrides_of(args: argparse.Namespace) -> list[str]:
    """The field overrides of the command line, spelt ``FIELD=VALUE`` (``--set`` items, then
    ``--FIELD`` options other than this command's own flags)."""
    return override_items(args, SFLConfig, rules=SFL_RULES, exclude=FLAG_FIELDS)


def run_args(args: argparse.Namespace, config: SFLConfig) -> dict:
    """The flags that define a run, as its checkpoints record them: a resume must ask the same
    (``--frames`` may change; so may the overrides and ``--num-envs`` when nothing is left to train)."""
    return {
        "--layout": args.layout,
        "--num-rooms": args.num_rooms if args.layout == "multiroom" else None,
        "--seed": config.seed,
        "--num-envs": config.num_envs,
        "--set": format_overrides({k: v for k, v in set_overrides(overrides_of(args), SFLConfig,
                                                                   rules=SFL_RULES).items() if k not in FLAG_FIELDS}),
    }


def make_config(args: argparse.Namespace) -> SFLConfig:
    """The run's SFLConfig: the layout's preset, this command's settings, the ``--FIELD``
    options, then ``--set``; a re-evaluation trains no further than its checkpoint.

    Raises:
        ValueError: a bad flag (counts, ``--num-rooms``) or an SFLConfig field out of its rule.
    """
    if args.eval_episodes < 1:
        raise ValueError(f"--eval-episodes {args.eval_episodes}: must be >= 1")
    if args.layout == "multiroom" and not 2 <= args.num_rooms <= 8:
        raise ValueError(f"--num-rooms {args.num_rooms}: MultiRoom takes 2..8 rooms")
    overrides = config_overrides(args, SFLConfig, rules=SFL_RULES)
    fields = {**command_defaults(overrides.get("num_envs", 8)), **overrides}
    if isinstance(fields["num_envs"], int) and "frames_per_batch" not in overrides:
        fields["frames_per_batch"] = 16 * fields["num_envs"]
    if args.checkpoint_frames is not None:  # evaluation only: nothing left to train
        fields["total_frames"] = max(args.checkpoint_frames, 1)
    try:
        config = SFLConfig.preset(preset_name(args.layout), **fields)
    except ValueError as e:
        raise explain(e, given_options(args, SFLConfig), "SFLConfig") from None
    if args.checkpoint_frames is not None and config.total_frames < config.frames_per_batch:
        config = SFLConfig.preset(preset_name(args.layout), **{**fields, "total_frames": config.frames_per_batch})
    return config


# --------------------------------------------------------------------------------- run
def main(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False, parents: tuple = ()) -> dict:
    """Parse, train (resuming a checkpoint; nothing with ``evaluate``), evaluate; returns ``result.json``."""
    args = parse_args(argv, prog=prog, evaluate=evaluate, parents=parents)
    quiet_torchrl(args.verbose)
    # SIGINT / SIGTERM: training stops at its next batch with a checkpoint (elsewhere at once);
    # every env is closed on the way out, and the command exits with 130 / 143
    with SignalStop():
        try:
            return run(args)
        except TrainingInterrupted as e:
            exit_interrupted(e, Path(args.out) / "checkpoint.pt", "sfl_minigrid.py" if prog == PROG else prog)


def run(args: argparse.Namespace) -> dict:
    # --- config: the layout's preset, the flags, then --set (checked before any env is made)
    config = make_config(args)
    torch.manual_seed(config.seed)
    torch.set_num_threads(1)  # small nets: one thread beats two fighting the env for 2 cores

    # --- environment: the paper's layouts; MultiRoom's layout is fixed by the seed
    if args.layout == "multiroom":
        env_fn = functools.partial(MiniGridGoalEnv, layout="multiroom", num_rooms=args.num_rooms,
                                   layout_seed=config.seed)
    else:
        env_fn = functools.partial(MiniGridGoalEnv, layout=args.layout)
    probe = env_fn()
    obs_shape = tuple(probe.observation_spec["pixels"].shape)
    budget = probe.max_steps
    task = Task(start=list(probe.default_start_pose), goal=list(probe.default_goal_pos), budget=budget,
                difficulty=layout_name(args))
    probe.close()

    # training is reward-free: with train_terminate_on_goal=False its episodes run on over the
    # goal cell (evaluation always ends there)
    train_env_fn = functools.partial(env_fn, terminate_on_goal=config.train_terminate_on_goal)

    # --- networks, landmark graph, frontier-exploration policy (train) and its eval twin
    encoder = MiniGridEncoder(grid_size=obs_shape[0], feature_dim=config.feature_dim)
    sf_model, graph, train_policy, eval_policy = build_sfl_modules(
        config, encoder=encoder, obs_shape=obs_shape, num_actions=MiniGridGoalEnv.num_actions
    )

    # --- evaluation: fixed start, goal observation, --eval-episodes episodes, 20 at a time
    n_eval = min(args.eval_episodes, 20)
    eval_env = TransformedEnv(SerialEnv(n_eval, env_fn), Compose(InitTracker(), eval_policy.make_primer()))
    try:  # closed whatever happens (an error, a signal)
        return train_and_evaluate(args, config, train_env_fn, sf_model, graph, train_policy, eval_policy, eval_env,
                                  task)
    finally:
        eval_env.close(raise_if_closed=False)


def layout_name(args: argparse.Namespace) -> str:
    """The layout as results name it: ``fourroom``, ``multiroom-3``."""
    return args.layout if args.layout != "multiroom" else f"multiroom-{args.num_rooms}"


def train_and_evaluate(args, config, train_env_fn, sf_model, graph, train_policy, eval_policy, eval_env, task) -> dict:
    """Train (resuming the checkpoint), evaluate with the paper's protocol, write ``result.json``."""
    evaluator = Evaluator(eval_env, [task], episodes_per_task=args.eval_episodes)

    def evaluate(trainer: SFLTrainer) -> dict:  # during training, every config.eval_interval env steps
        res = evaluator.run(eval_policy, seed=config.seed)
        return {f"eval/success/{d}": v for d, v in res.difficulty_success_rates().items()}

    # --- the run folder: config, command line and version; the loggers (CSV by default)
    out = Path(args.out)
    ckpt = out / "checkpoint.pt"
    if args.fresh:  # a new run: no checkpoint, no log, no record of the old one's overrides
        delete_checkpoint(ckpt)
        delete_logs(out)
        (out / "train_set.json").unlink(missing_ok=True)
    write_run_metadata(out, config, command=args.command, extra={"evaluate_only": args.evaluate})
    logger = make_logger(args.loggers, out, name=f"sfl_{layout_name(args)}_seed{config.seed}", config=config)
    try:
        return _train_and_evaluate(args, config, train_env_fn, sf_model, graph, train_policy, eval_policy,
                                   evaluator, evaluate, logger, out)
    finally:
        close_logger(logger)


def _train_and_evaluate(args, config, train_env_fn, sf_model, graph, train_policy, eval_policy, evaluator, evaluate,
                        logger, out: Path) -> dict:
    # --- training: collector + replay + SF/feature losses + graph maintenance
    try:  # a damaged checkpoint, or one of other buffer sizes, is refused by name
        trainer = SFLTrainer(
            config, env_fn=train_env_fn, sf_model=sf_model, graph=graph, policy=train_policy,
            eval_fn=evaluate, logger=logger, checkpoint_path=out / "checkpoint.pt",
            run_args=run_args(args, config), progress=not args.no_progress,
        )
    except ValueError as e:  # (the evaluation envs are closed on the way out)
        raise SystemExit(str(e)) from None
    frames_before = trainer.frames
    keep_train_set(trainer, config, args, out)
    history = trainer.train()
    train_time = trainer.train_time  # summed over the run's segments (the checkpoint keeps it)

    # --- final evaluation (the paper's protocol) and a success table
    if args.rebuild_graph:
        graph.rebuild()  # edges from the stored counts under the current filters
    with EvalProgress(args.eval_episodes, "eval", enabled=not args.no_progress) as bar:
        res = evaluator.run(eval_policy, seed=config.seed, callback=bar)
    if logger is not None and not args.evaluate and trainer._last["eval"] != trainer.frames:
        for d, v in res.difficulty_success_rates().items():  # (unless evaluated at this step already)
            logger.log_scalar(f"eval/success/{d}", v, step=trainer.frames)
    table = aggregate([res])
    print(table.to_markdown())
    result = write_result(args, config, res, trainer, graph, history, train_time, frames_before, out)
    print(json.dumps(result))
    return result


def keep_train_set(trainer: SFLTrainer, config: SFLConfig, args: argparse.Namespace, out: Path) -> None:
    """Record the overrides a run trains under (``result.json`` reports them; the checkpoint's
    run arguments, checked by :func:`parse_args`, make a resume ask the same)."""
    if trainer.frames == 0 and config.total_frames >= config.frames_per_batch:
        atomic_write_text(json.dumps(overrides_of(args)), out / "train_set.json")


def write_result(args, config, res, trainer, graph, history, train_time, frames_before, out: Path) -> dict:
    """``result.json``: success, env steps, training time and speed, graph size, overrides."""
    sets_file = out / "train_set.json"
    fps = [h["fps"] for h in history[-5:]] if history else [float("nan")]
    result = {
        "layout": layout_name(args),
        "seed": config.seed,
        "success": res.success_rate,
        "env_steps": trainer.frames,
        "train_wall_s": train_time,
        "train_fps": sum(fps) / len(fps),
        "landmarks": int(graph.num_landmarks),
        "edges": int(graph.adjacency.sum()),
    }
    if args.rebuild_graph:
        result["rebuilt_graph"] = True  # evaluated on a graph formed again after training
    prev = out / "result.json"
    old = json.loads(prev.read_text()) if prev.exists() else {}
    if sets_file.exists():  # the overrides it trained under (the benchmark checks them)
        result["train_set"] = json.loads(sets_file.read_text())
    elif "train_set" in old:
        result["train_set"] = old["train_set"]
    if trainer.frames == frames_before and old:
        # nothing left to train (a finished run evaluated again): keep the training figures
        result.update(train_wall_s=old["train_wall_s"], train_fps=old["train_fps"],
                      reevaluated_utc=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                      eval_set=overrides_of(args))
    out.mkdir(parents=True, exist_ok=True)
    write_keeping_previous(json.dumps(result, indent=2), out / "result.json")  # a killed run leaves no half file
    return result


if __name__ == "__main__":
    main()
