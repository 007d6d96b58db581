"""Train and evaluate SFL on MiniGrid (FourRoom 9x9 or MultiRoom-n).

Reads top to bottom: the environment, the networks, the landmark graph and the frontier
policy, the losses and the training loop, then the paper's evaluation protocol (fixed
start, the goal given as an observation, 100 episodes).

    python examples/sfl_minigrid.py                          # FourRoom, small default
    python examples/sfl_minigrid.py --layout multiroom --num-rooms 3 --frames 100000

Outputs land in ``--out`` (default ``runs/sfl_minigrid``): ``log/`` (CSV scalars),
``checkpoint.pt`` (atomic and checksummed, the one before it kept as ``checkpoint.pt.prev``;
rerunning the same command resumes a killed run, its log continuing without repeated steps)
and ``result.json`` (success rate, env steps, wall time). A resume must ask the same
``--layout``, ``--num-rooms``, ``--seed``, ``--num-envs`` and ``--set`` (``--frames`` may
grow); ``--fresh`` starts over with a new log. A resumed run is the same run: the checkpoint
holds the RNGs and the episodes under way, so it ends as an uninterrupted one would.

SIGINT (Ctrl-C) or SIGTERM stops training at the next batch with a checkpoint (anywhere else
at once), closes every env and exits with status 130 or 143 and a message; the same command
resumes.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import time
from pathlib import Path

import torch
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv
from torchrl.record.loggers import CSVLogger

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
    parse_overrides,
)
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation import Evaluator, Task, aggregate
from torchrl_sfl.modules import MiniGridEncoder


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layout", default="fourroom", choices=["fourroom", "fourroom13", "multiroom"])
    p.add_argument("--num-rooms", type=int, default=3, help="MultiRoom rooms (2..8)")
    p.add_argument("--frames", type=int, default=None, help="training env steps (default: preset's)")
    p.add_argument("--seed", type=int, default=0, help="training seed; MultiRoom layout seed too")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--eval-interval", type=int, default=0, help="frames between evaluations (0: end only)")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--out", default="runs/sfl_minigrid")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    p.add_argument("--rebuild-graph", action="store_true",
                   help="form the graph's edges again with this run's config before the final evaluation "
                        "(evaluate a trained checkpoint under other edge filters, e.g. --set edge_filter=5). "
                        "The rebuild also re-applies the failure filter to the failures recorded since the last "
                        "training rebuild, so it changes the edges even with no --set: compare against a "
                        "--rebuild-graph run of the unchanged config")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an SFLConfig field, e.g. --set frames_per_update=8 (repeatable)")
    args = p.parse_args(argv)
    try:
        config = make_config(args)  # the flags and the config, before any env is made
        if not args.fresh:  # a resume asks the run's own flags (the checkpoint's meta, read before any env)
            check_resume(Path(args.out) / "checkpoint.pt", run_args(args), total_frames=config.total_frames,
                         frames_per_batch=config.frames_per_batch, evaluation_only=REEVALUATION_MAY_CHANGE)
    except ValueError as e:
        p.error(str(e))
    return args


#: the run arguments that may change when a finished run is only evaluated again
REEVALUATION_MAY_CHANGE = ("--set", "--num-envs")


def run_args(args: argparse.Namespace) -> dict:
    """The flags that define a run, as its checkpoints record them: a resume must ask the same
    (``--frames`` may change; so may ``--set`` and ``--num-envs`` when nothing is left to train)."""
    return {
        "--layout": args.layout,
        "--num-rooms": args.num_rooms if args.layout == "multiroom" else None,
        "--seed": args.seed,
        "--num-envs": args.num_envs,
        "--set": format_overrides(parse_overrides(args.set)),
    }


def make_config(args: argparse.Namespace) -> SFLConfig:
    """The run's SFLConfig: the layout's preset, the flags, then ``--set``.

    Raises:
        ValueError: a bad flag (counts, ``--num-rooms``) or an SFLConfig field out of its rule.
    """
    for flag, value, low in (("--num-envs", args.num_envs, 1), ("--eval-episodes", args.eval_episodes, 1),
                             ("--frames", args.frames, 1), ("--eval-interval", args.eval_interval, 0),
                             ("--seed", args.seed, 0)):
        if value is not None and value < low:
            raise ValueError(f"{flag} {value}: must be >= {low}")
    if args.layout == "multiroom" and not 2 <= args.num_rooms <= 8:
        raise ValueError(f"--num-rooms {args.num_rooms}: MultiRoom takes 2..8 rooms")
    overrides = dict(seed=args.seed, num_envs=args.num_envs, frames_per_batch=16 * args.num_envs,
                     eval_interval=args.eval_interval, checkpoint_interval=10_000)
    if args.frames is not None:
        overrides["total_frames"] = args.frames
    overrides.update(parse_overrides(args.set))
    return SFLConfig.preset("minigrid-multiroom" if args.layout == "multiroom" else "minigrid-fourroom", **overrides)


def keep_train_set(trainer: SFLTrainer, config: SFLConfig, args: argparse.Namespace, out: Path) -> None:
    """Record the --set overrides a run trains under (``result.json`` reports them; the
    checkpoint's run arguments, checked by :func:`parse_args`, make a resume ask the same)."""
    if trainer.frames == 0 and config.total_frames >= config.frames_per_batch:
        atomic_write_text(json.dumps(list(args.set)), out / "train_set.json")


def write_result(args, res, trainer, graph, history, train_time, frames_before, out: Path) -> dict:
    """``result.json``: success, env steps, training time and speed, graph size, overrides."""
    sets_file = out / "train_set.json"
    fps = [h["fps"] for h in history[-5:]] if history else [float("nan")]
    result = {
        "layout": args.layout if args.layout != "multiroom" else f"multiroom-{args.num_rooms}",
        "seed": args.seed,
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
                      eval_set=list(args.set))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(json.dumps(result, indent=2), out / "result.json")  # a killed run leaves no half file
    return result


def main(argv=None) -> dict:
    args = parse_args(argv)
    # SIGINT / SIGTERM: training stops at its next batch with a checkpoint (elsewhere at once);
    # every env is closed on the way out, and the command exits with 130 / 143
    with SignalStop():
        try:
            return run(args)
        except TrainingInterrupted as e:
            exit_interrupted(e, Path(args.out) / "checkpoint.pt", "sfl_minigrid.py")


def run(args: argparse.Namespace) -> dict:
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small nets: one thread beats two fighting the env for 2 cores

    # --- config: the layout's preset, the flags, then --set (checked before any env is made)
    config = make_config(args)

    # --- environment: the paper's layouts; MultiRoom's layout is fixed by the seed
    if args.layout == "multiroom":
        env_fn = functools.partial(MiniGridGoalEnv, layout="multiroom", num_rooms=args.num_rooms, layout_seed=args.seed)
    else:
        env_fn = functools.partial(MiniGridGoalEnv, layout=args.layout)
    probe = env_fn()
    obs_shape = tuple(probe.observation_spec["pixels"].shape)
    budget = probe.max_steps
    task = Task(start=list(probe.default_start_pose), goal=list(probe.default_goal_pos), budget=budget,
                difficulty=args.layout)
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


def train_and_evaluate(args, config, train_env_fn, sf_model, graph, train_policy, eval_policy, eval_env, task) -> dict:
    """Train (resuming the checkpoint), evaluate with the paper's protocol, write ``result.json``."""
    evaluator = Evaluator(eval_env, [task], episodes_per_task=args.eval_episodes)

    def evaluate(trainer: SFLTrainer) -> dict:
        res = evaluator.run(eval_policy, seed=args.seed)
        return {"eval_success": res.success_rate}

    # --- training: collector + replay + SF/feature losses + graph maintenance
    out = Path(args.out)
    ckpt = out / "checkpoint.pt"
    if args.fresh:  # a new run: no checkpoint, no log, no record of the old one's overrides
        delete_checkpoint(ckpt)
        shutil.rmtree(out / "log", ignore_errors=True)
        (out / "train_set.json").unlink(missing_ok=True)
    logger = CSVLogger(exp_name="log", log_dir=str(out))
    try:  # a damaged checkpoint, or one of other buffer sizes, is refused by name
        trainer = SFLTrainer(
            config, env_fn=train_env_fn, sf_model=sf_model, graph=graph, policy=train_policy,
            eval_fn=evaluate, logger=logger, checkpoint_path=ckpt, run_args=run_args(args),
            progress=not args.no_progress,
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
    res = evaluator.run(eval_policy, seed=args.seed)
    table = aggregate([res])
    print(table.to_markdown())
    result = write_result(args, res, trainer, graph, history, train_time, frames_before, out)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
