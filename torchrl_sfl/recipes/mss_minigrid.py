"""MSS (Mapping State Space) on MiniGrid, CleanRL style: the whole agent in one file.

Supplement C.6 / table 8 of Hoang et al. (2021): a UVFA Q(s, g) trained with DQN + HER
(reward 0 when the next state is the goal exactly, else -1), landmarks by farthest point
sampling over a random replay subset, a graph of clipped UVFA distances, and a planner-driven
epsilon-greedy policy. Where the paper is silent the presets follow the MSS authors' code
(docs/mss.md, "Departures"); ``--preset fourroom-legacy`` (or ``multiroom-legacy``) runs the
rules of the earlier MSS rows. Evaluation follows the paper's
MiniGrid protocol: fixed start and goal (given as the goal observation), 100 episodes,
the training episode limit as budget.

Run (about 3 minutes on a 2-core CPU):

    torchrl-sfl train --agent mss --layout fourroom --total-steps 30000 --seed 0
    torchrl-sfl train --agent mss --layout multiroom --num-rooms 2 --seed 0
    torchrl-sfl eval --agent mss --layout fourroom --seed 0      # evaluate the checkpoint again
    python examples/mss_minigrid.py ...                          # the same command

Every MSSConfig field is an option (``--lr 3e-4``, ``--planner-rule ours``; ``--help`` lists
them with the preset's default); ``--set lr=3e-4`` sets one too and wins over the option.
``--preset`` picks the preset (default: the layout's, ``fourroom`` or ``multiroom``).

Outputs: a progress bar (``--no-progress``: none), and in ``--log-dir/mss_<layout>_seed<seed>/``
a CSV log (torchrl CSVLogger: ``scalars/train/*.csv``, ``scalars/eval/success/<layout>.csv``,
``scalars/time/*.csv``; ``--logger wandb`` or ``tensorboard`` add their own folders),
``config.json`` and ``run.json`` (resolved config; command line, version, git commit),
``checkpoint.pt`` and ``result.json``, and a final success table (mean +- SE over the seeds
run, here one). The checkpoint (atomic and checksummed, the one before it kept as
``checkpoint.pt.prev``) is written every ``--checkpoint-interval`` env steps and at the end of
training; rerunning the same command resumes it (the RNGs and the episodes under way included,
so the resumed run is the uninterrupted one), its log continuing without repeated steps. A
resume must ask the same ``--layout``, ``--num-rooms``, ``--seed``, ``--preset`` and field overrides
(``--total-steps`` may grow; the overrides may change when nothing is left to train);
``--fresh`` starts over. SIGINT (Ctrl-C) or SIGTERM stops
training at the next batch with a checkpoint (anywhere else at once), closes the envs and
exits with status 130 or 143.

To change the agent, copy this file anywhere and run it (``python my_mss.py``): it only
imports the installed package.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import HardUpdate
from tqdm import tqdm

from torchrl_sfl.agents.checkpoint import (check_resume, delete_checkpoint, load_checkpoint,
                                           read_checkpoint_meta, save_checkpoint, trim_csv_log)
from torchrl_sfl.agents.config import format_overrides
from torchrl_sfl.agents.finite import check_finite
from torchrl_sfl.agents.mss import (MSS_PRESETS, MSS_RULES, MSSConfig, make_mss_env, make_mss_loss, make_mss_planner,
                                    make_mss_policy, mss_train_env, refresh_mss_landmarks)
from torchrl_sfl.agents.run_state import collection_state, load_collection_state, rng_state, set_rng_state
from torchrl_sfl.agents.shutdown import SignalStop, TrainingInterrupted, exit_interrupted
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation import Evaluator, Task, aggregate
from torchrl_sfl.modules.uvfa import UVFANetwork, make_uvfa_actor
from torchrl_sfl.recipes.options import (add_config_options, command_parser, config_overrides, explain,
                                         given_options, normalize_argv, override_items, set_overrides)
from torchrl_sfl.recipes.progress import EvalProgress
from torchrl_sfl.recipes.run_folder import (add_run_flags, close_logger, delete_logs, make_logger, parse_loggers,
                                            quiet_torchrl, write_keeping_previous, write_run_metadata)
from torchrl_sfl.transforms.her import ExactGoalReward, HERTransform

PROG = "python examples/mss_minigrid.py"


# ------------------------------------------------------------------------- command line
def build_parser(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False,
                 parents: tuple = ()) -> argparse.ArgumentParser:
    """The parser, with the defaults of the preset that ``argv``'s ``--preset`` (else ``--layout``) selects."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--layout", default="fourroom")
    pre.add_argument("--preset", default=None)
    known, _ = pre.parse_known_args(argv or [])
    layout = known.layout if known.layout in ("fourroom", "multiroom") else "fourroom"
    preset = known.preset if known.preset in MSS_PRESETS else layout

    what = "Evaluate a trained MSS checkpoint on MiniGrid again" if evaluate else __doc__.split("\n")[0]
    p = command_parser(prog, what + "\n" + "\n".join(__doc__.split("\n")[1:]), parents)
    p.add_argument("--layout", choices=["fourroom", "multiroom"], default="fourroom",
                   help="the maze and its table 8 column (default fourroom)")
    p.add_argument("--num-rooms", type=int, default=2, help="MultiRoom rooms (2..8)")
    p.add_argument("--seed", type=int, default=0, help="torch seed; MultiRoom layout_seed too")
    p.add_argument("--total-steps", type=int, default=30_000, help="training env steps (default 30000)")
    p.add_argument("--eval-episodes", type=int, default=100, help="evaluation episodes (paper 100)")
    p.add_argument("--log-dir", default="runs/mss_minigrid",
                   help="parent of the run folder mss_<layout>_seed<seed>/ (default runs/mss_minigrid)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--checkpoint-interval", type=int, default=10_000,
                   help="env steps between checkpoints (0: at the end of training only)")
    p.add_argument("--preset", default=None, choices=sorted(MSS_PRESETS),
                   help="MSS preset: table 8's column with the MSS authors' rules (fourroom, multiroom) or "
                        "with the earlier rules (*-legacy); default: the layout's")
    add_run_flags(p, evaluate=evaluate, out=None)
    add_config_options(p, MSSConfig, rules=MSS_RULES, defaults=dataclasses.asdict(MSS_PRESETS[preset]),
                       groups=(("supplement table 8 (MiniGrid columns)", "lr"),
                               ("not given by the paper: the MSS authors' code (map_planner)", "eps_plan_act"),
                               ("not given by the paper: our choices", "her_relabel_ratio")),
                       title=f"MSSConfig fields (defaults: preset {preset})")
    return p


def parse_args(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False,
               parents: tuple = ()) -> argparse.Namespace:
    """The command line, checked before any env is made (a bad value exits with status 2 and
    a message naming it)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser(argv, prog=prog, evaluate=evaluate, parents=parents)
    args = p.parse_args(normalize_argv(p, argv))
    args.evaluate, args.command = evaluate, [*shlex.split(prog), *argv]
    args.fresh = getattr(args, "fresh", False)
    try:
        args.loggers = parse_loggers(args.logger)
        check_args(args)
        cfg = make_config(args)
        if evaluate:  # nothing is trained: the checkpoint's env steps are the run's
            ckpt = checkpoint_path(args)
            if not ckpt.exists():
                raise ValueError(f"no checkpoint at {ckpt}: train one first (torchrl-sfl train --agent mss "
                                 f"--layout {args.layout} --seed {args.seed} --log-dir {args.log_dir})")
            args.total_steps = int(read_checkpoint_meta(ckpt).get("frames") or 0)
        if not args.fresh:  # a resume asks the run's own flags (the checkpoint's meta, read before any env)
            check_resume(checkpoint_path(args), run_args(args), total_frames=args.total_steps,
                         frames_per_batch=cfg.frames_per_batch, evaluation_only=("--set",))
    except ValueError as e:
        p.error(str(e))  # exit 2 with the usage line, before any env is made
    return args


def run_name(args: argparse.Namespace) -> str:
    return args.layout if args.layout == "fourroom" else f"multiroom{args.num_rooms}"


def checkpoint_path(args: argparse.Namespace) -> Path:
    """``--log-dir/mss_<layout>_seed<seed>/checkpoint.pt``, beside the run's CSV log."""
    return Path(args.log_dir) / f"mss_{run_name(args)}_seed{args.seed}" / "checkpoint.pt"


def preset_of(args: argparse.Namespace) -> str:
    """The run's preset: ``--preset``, else the layout's."""
    return args.preset or args.layout


def overrides_of(args: argparse.Namespace) -> list[str]:
    """The MSSConfig overrides of the command line, spelt ``FIELD=VALUE``."""
    return override_items(args, MSSConfig, rules=MSS_RULES)


def run_args(args: argparse.Namespace) -> dict:
    """The flags that define a run, as its checkpoints record them (``--total-steps`` may grow);
    field overrides only when there are some (checkpoints from before them record none). The
    preset is always recorded: checkpoints from before it ran the ``-legacy`` rules and are
    refused, rather than resumed under other rules."""
    out = {"--layout": args.layout, "--num-rooms": args.num_rooms if args.layout == "multiroom" else None,
           "--seed": args.seed, "--preset": preset_of(args)}
    sets = format_overrides(set_overrides(overrides_of(args), MSSConfig, rules=MSS_RULES))
    if sets:
        out["--set"] = sets
    return out


def check_args(args: argparse.Namespace) -> None:
    """Refuse bad flags before any env is made (a negative ``--total-steps`` would make the
    collector run without end).

    Raises:
        ValueError: the first bad flag, named with its value and what is allowed.
    """
    for flag, value, low in (("--total-steps", args.total_steps, 1), ("--eval-episodes", args.eval_episodes, 1),
                             ("--threads", args.threads, 1), ("--seed", args.seed, 0),
                             ("--checkpoint-interval", args.checkpoint_interval, 0)):
        if value < low:
            raise ValueError(f"{flag} {value}: must be >= {low}")
    if args.layout == "multiroom" and not 2 <= args.num_rooms <= 8:
        raise ValueError(f"--num-rooms {args.num_rooms}: MultiRoom takes 2..8 rooms")
    if args.preset is not None and not args.preset.startswith(args.layout):
        raise ValueError(f"--preset {args.preset} is not a preset of --layout {args.layout}")


def make_config(args: argparse.Namespace) -> MSSConfig:
    """The preset (default: the layout's table 8 column), then the ``--FIELD`` options, then ``--set``.

    Raises:
        ValueError: a field out of its rule (:data:`~torchrl_sfl.agents.mss.MSS_RULES`), named.
    """
    try:
        return dataclasses.replace(MSS_PRESETS[preset_of(args)], **config_overrides(args, MSSConfig, rules=MSS_RULES))
    except ValueError as e:
        raise explain(e, given_options(args, MSSConfig), "MSSConfig") from None


# ------------------------------------------------------------------------------- agent
# refresh_mss_landmarks (torchrl_sfl.agents.mss): FPS over a random replay subset (raw
# observations, or the UVFA's features per ``fps_space``), the planner's graph and the exploration goals


def dqn_update(rb, loss_fn, optim, target_update, cfg, steps: int = 0) -> dict:
    """One DQN step on a HER-relabelled batch; returns its figures. A non-finite loss or
    gradient norm stops training (NonFiniteError, naming it and the env step) before the step."""
    sample = rb.sample()  # HER-relabelled batch
    terms = loss_fn(sample)  # the TD term ("loss") and, per the config, the forward term
    loss = sum(v for k, v in terms.items() if k.startswith("loss"))
    check_finite("loss", loss, frames=steps, what="MSS training")
    optim.zero_grad()
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), cfg.grad_clip)
    check_finite("gradient of loss", norm, frames=steps, what="MSS training")
    optim.step()
    target_update.step()
    out = {"loss": loss.item(), "her_reached_frac": (sample["next", "reward"] == 0).float().mean().item()}
    if "loss_forward" in terms.keys():
        out["loss_forward"] = terms["loss_forward"].item()
    return out


def log_train(logger, stats: dict, run: dict, fps: float) -> None:
    """One row of training scalars at step = env steps (``train/...``, ``time/...``)."""
    if logger is None:
        return
    steps = run["steps"]
    for k, v in stats.items():
        logger.log_scalar(f"train/{k}", v, step=steps)
    logger.log_scalar("train/episodes", run["episodes"], step=steps)
    logger.log_scalar("train/updates", run["updates"], step=steps)
    logger.log_scalar("time/fps", fps, step=steps)
    logger.log_scalar("time/train_s", run["train_s"], step=steps)


def evaluate_and_report(make_env, policy, planner, logger, args, name, run: dict) -> dict:
    """The paper's evaluation protocol, a printed success table and ``result.json``."""
    # fixed start and goal observation, --eval-episodes episodes (100 in the paper)
    eval_env = make_env()
    try:  # closed whatever happens (an error, a signal)
        task = Task(start=list(eval_env.default_start_pose), goal=list(eval_env.default_goal_pos),
                    budget=eval_env.max_steps, difficulty=name)
        policy.eval()
        with EvalProgress(args.eval_episodes, "eval", enabled=not args.no_progress) as bar:
            result = Evaluator(eval_env, [task], episodes_per_task=args.eval_episodes).run(
                policy, seed=args.seed, callback=bar)
    finally:
        eval_env.close()
    table = aggregate([result])
    if logger is not None and not args.evaluate:
        logger.log_scalar(f"eval/success/{name}", result.success_rate, step=run["steps"])
    print(f"\nMSS {name}, seed {args.seed}: {run['steps']} env steps, {run['updates']} updates, "
          f"train {run['train_s']:.0f} s, landmarks {planner.n}")
    print(table.to_markdown())
    record = {"layout": name, "seed": args.seed, "success": result.success_rate, "env_steps": run["steps"],
              "updates": run["updates"], "train_wall_s": run["train_s"], "landmarks": planner.n,
              "preset": preset_of(args), "overrides": overrides_of(args)}
    write_keeping_previous(json.dumps(record, indent=2), checkpoint_path(args).parent / "result.json")
    return record


def save_run(ckpt: Path, agent: SimpleNamespace, run: dict, args, live=None) -> None:
    """Write the checkpoint: weights, optimiser, replay (with HER's counter), landmarks, counters;
    at a batch boundary (``live``: the collector and its env) also the RNGs and the episodes under way."""
    state = {"uvfa": agent.uvfa.state_dict(), "loss": agent.loss_fn.state_dict(), "optim": agent.optim.state_dict(),
             "target_counter": agent.target_update.counter, "replay": agent.rb.state_dict(),
             "planner": agent.planner.state_dict(), "goal_pool": agent.policy.goal_pool.clone(), "run": dict(run),
             "run_state": None if live is None else {"rng": rng_state(), "collection": collection_state(*live, 0)}}
    save_checkpoint(state, ckpt, meta={"frames": run["steps"], "run_args": run_args(args)})


def load_run(ckpt: Path, agent: SimpleNamespace, run: dict) -> dict | None:
    """Resume ``ckpt`` into ``agent`` and ``run``; returns its RNG and collection state."""
    sd = load_checkpoint(ckpt)  # a damaged file is refused by name
    agent.uvfa.load_state_dict(sd["uvfa"])
    agent.loss_fn.load_state_dict(sd["loss"])
    agent.optim.load_state_dict(sd["optim"])
    agent.target_update.counter = sd["target_counter"]
    agent.rb.load_state_dict(sd["replay"])
    agent.planner.load_state_dict(sd["planner"])
    agent.policy.set_goal_pool(sd["goal_pool"])
    run.update(sd["run"])
    return sd["run_state"]


def train(args, agent: SimpleNamespace, make_env, run: dict, ckpt: Path, logger, resume: dict | None) -> None:
    """The training loop, from ``run["steps"]`` to ``--total-steps``: a checkpoint every
    ``--checkpoint-interval`` env steps, at the end, and at a stop by SIGINT / SIGTERM."""
    cfg, rb, planner = agent.cfg, agent.rb, agent.planner
    # InitTracker + primers for the per-episode goals; with train_terminate_on_goal=False (the
    # presets) a training episode runs its full length over the evaluation goal
    env = make_mss_env(mss_train_env(make_env, cfg))
    env.set_seed(args.seed)
    # no total_frames: a collector at its total closes its env before the last batch (saved after it)
    collector = Collector(env, agent.policy, frames_per_batch=cfg.frames_per_batch, total_frames=-1)
    exact = load_collection_state(collector, env, (resume or {}).get("collection"))
    if resume is not None:
        set_rng_state(resume["rng"])
    # a collector numbers trajectories from 0: after an inexact resume, shift its ids past the replay's
    offset = 0 if exact or not len(rb) else int(rb.storage[: len(rb)]["collector", "traj_ids"].max()) + 1
    t0, train_s0, steps0, stats = time.perf_counter(), run["train_s"], run["steps"], run.get("stats", {})
    bar = tqdm(total=args.total_steps, initial=run["steps"], desc=f"MSS {run_name(args)}", unit="step",
               disable=args.no_progress)
    stop = SignalStop.active()
    try:
        with stop.deferring() if stop is not None else contextlib.nullcontext():
            for batch in collector:
                flat = batch.reshape(-1)
                if offset:
                    flat["collector", "traj_ids"] += offset
                rb.extend(flat)
                run["steps"] += flat.shape[0]
                run["episodes"] += int(flat["next", "done"].sum())
                if run["steps"] >= run["next_refresh"]:
                    refresh_mss_landmarks(rb, agent.uvfa, planner, agent.policy, cfg)
                    run["next_refresh"] = run["steps"] + cfg.landmark_interval
                if run["steps"] > cfg.warmup_steps and len(rb) >= cfg.batch_size:
                    run["debt"] += flat.shape[0] * cfg.updates_per_step
                    while run["debt"] >= 1:
                        stats = dqn_update(rb, agent.loss_fn, agent.optim, agent.target_update, cfg, run["steps"])
                        run["updates"], run["debt"] = run["updates"] + 1, run["debt"] - 1
                bar.update(flat.shape[0])
                if stats:
                    bar.set_postfix(loss=f"{stats['loss']:.3f}", landmarks=planner.n)
                elapsed = time.perf_counter() - t0
                run.update(stats=stats, train_s=train_s0 + elapsed)
                if run["steps"] >= run["next_log"]:
                    log_train(logger, stats, run, (run["steps"] - steps0) / max(elapsed, 1e-9))
                    run["next_log"] += 1000
                done = run["steps"] >= args.total_steps
                due = args.checkpoint_interval and run["steps"] - run["last_ckpt"] >= args.checkpoint_interval
                if done or due or (stop is not None and stop.requested):
                    run["last_ckpt"] = run["steps"]
                    save_run(ckpt, agent, run, args, live=(collector, env))
                if stop is not None and stop.requested:
                    raise TrainingInterrupted(f"training stopped by {stop.signal_name} at env step {run['steps']}",
                                              signal_name=stop.signal_name, frames=run["steps"], checkpoint=ckpt)
                if done:
                    break
    finally:
        bar.close()
        collector.shutdown()


# --------------------------------------------------------------------------------- run
def main(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False, parents: tuple = ()) -> dict:
    """Parse, train (resuming a checkpoint; nothing with ``evaluate``), evaluate; returns ``result.json``."""
    args = parse_args(argv, prog=prog, evaluate=evaluate, parents=parents)
    quiet_torchrl(args.verbose)
    # SIGINT / SIGTERM: training stops at its next batch with a checkpoint (elsewhere at once);
    # the envs are closed on the way out, and the command exits with 130 / 143
    with SignalStop():
        try:
            return run_mss(args)
        except TrainingInterrupted as e:
            exit_interrupted(e, checkpoint_path(args), "mss_minigrid.py" if prog == PROG else prog)


def run_mss(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    # ---- environment and hyperparameters (the preset, the --FIELD options, then --set)
    cfg = make_config(args)
    if args.layout == "fourroom":
        def make_env():
            return MiniGridGoalEnv(layout="fourroom")
    else:
        def make_env():
            return MiniGridGoalEnv(layout="multiroom", num_rooms=args.num_rooms, layout_seed=args.seed)

    probe = make_env()
    obs_shape, num_actions = tuple(probe.observation_spec["pixels"].shape), probe.num_actions
    probe.close()
    name = run_name(args)
    ckpt = checkpoint_path(args)
    if args.fresh:  # a new run: no checkpoint, no log
        delete_checkpoint(ckpt)
        delete_logs(ckpt.parent, csv_folders=("scalars", "texts", "videos"))
    write_run_metadata(ckpt.parent, cfg, command=args.command, extra={"evaluate_only": args.evaluate})
    logger = make_logger(args.loggers, ckpt.parent, csv_dir=args.log_dir, csv_name=f"mss_{name}_seed{args.seed}",
                         name=f"mss_{name}_seed{args.seed}", config=cfg)
    try:
        return train_and_evaluate(args, cfg, make_env, obs_shape, num_actions, name, ckpt, logger)
    finally:
        close_logger(logger)


def train_and_evaluate(args, cfg, make_env, obs_shape, num_actions, name, ckpt, logger) -> dict:
    # ---- UVFA Q(s, g) and DQN loss (the target clamp and the forward term of the MSS
    # authors' code, per the config) with a hard-updated target network
    uvfa = UVFANetwork(obs_shape[0], num_actions=num_actions, feature_dim=cfg.feature_dim, hidden=cfg.hidden)
    actor = make_uvfa_actor(uvfa, goal_key="mss_goal")  # trained on the behaviour goal
    loss_fn = make_mss_loss(actor, cfg)
    target_update = HardUpdate(loss_fn, value_network_update_interval=cfg.target_update_interval)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.lr)

    # ---- replay buffer with HER: future goals <= her_future_limit steps ahead, same trajectory
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    rb.append_transform(HERTransform(
        ExactGoalReward(obs_ndim=3), storage=rb.storage, strategy="future",
        future_limit=cfg.her_future_limit, relabel_ratio=cfg.her_relabel_ratio,
        observation_key="pixels", goal_key="mss_goal",
    ))

    # ---- landmarks, planner (its rule per the config) and the MSS policy
    planner = make_mss_planner(cfg, obs_shape)
    policy = make_mss_policy(uvfa, planner, cfg)
    agent = SimpleNamespace(cfg=cfg, uvfa=uvfa, loss_fn=loss_fn, optim=optim, target_update=target_update, rb=rb,
                            planner=planner, policy=policy)

    # ---- training loop (resuming the checkpoint if there is one)
    run = {"steps": 0, "updates": 0, "debt": 0.0, "next_refresh": cfg.warmup_steps, "next_log": 1000,
           "episodes": 0, "train_s": 0.0, "last_ckpt": 0, "stats": {}}
    resume = load_run(ckpt, agent, run) if ckpt.exists() else None
    trim_csv_log(logger, run["steps"])  # rows logged after the checkpoint by a killed run
    if run["steps"] < args.total_steps:
        train(args, agent, make_env, run, ckpt, logger, resume)
    refresh_mss_landmarks(rb, uvfa, planner, policy, cfg)

    return evaluate_and_report(make_env, policy, planner, logger, args, name, run)


if __name__ == "__main__":
    main()
