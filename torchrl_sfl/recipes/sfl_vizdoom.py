"""Train and evaluate SFL on ViZDoom with features learned in-project.

Reads top to bottom: the environment (4 stacked frames, goal frame stacked 4 times), the
start-goal tasks of the chosen protocol, the per-frame encoder (by default a frozen siamese
branch pretrained in-project on generated mazes, shipped with the package, in place of SPTM's
frozen ResNet-18), the SF network, landmark graph and frontier policy, the training loop
(8 envs as the paper's 8 samplers), then the evaluation (success within 63 map units of the
goal inside the step budget, beside uniform random actions on the same tasks) and
ground-truth diagnostics of the landmark graph (landmark coverage of the map and
localisation error against the true poses).

    torchrl-sfl train --env vizdoom                      # demo: generated 5x5 maze, ~7-11 min
    torchrl-sfl train --env vizdoom --wad ../shared/maps/sptm/deepmind_small.wad_manymaps_test.wad \\
        --map map05 --protocol fixed --frames 200000     # Test-1, fixed spawn (disc protocol)
    torchrl-sfl train --env vizdoom --wad ../shared/maps/sptm/office2.wad_manymaps_test.wad \\
        --map map05 --protocol random --frames 2000000 --preset vizdoom-random --encoder paper
    torchrl-sfl train --env vizdoom --encoder cpu        # the CPU encoder learned online instead
    torchrl-sfl train --env vizdoom --encoder oracle     # diagnostic: features of the true pose
    torchrl-sfl train --env vizdoom --encoder pretrained --encoder-weights runs/pretrain_cpu/encoder.pt
    torchrl-sfl eval --env vizdoom                       # evaluate the trained checkpoints again
    python examples/sfl_vizdoom.py ...                   # the same command

Every SFLConfig field is an option (``--n-add 4000``; ``--help`` lists them with the preset's
default); ``--set n_add=4000`` sets one too and wins over the option.

``--encoder pretrained`` (the default of the ``vizdoom-cpu-*`` presets) uses a frozen siamese
branch pretrained on generated mazes (``python -m torchrl_sfl.pretraining``,
docs/pretraining.md), its features standardised per frame and concatenated over the 4 frames,
as SFL used SPTM's, with the fixed-feature agent settings
(:data:`~torchrl_sfl.agents.config.FIXED_FEATURE_AGENT_SETTINGS`). Without
``--encoder-weights`` it reads the weights shipped in the package
(:data:`~torchrl_sfl.pretraining.weights.SHIPPED_WEIGHTS`, made by
:data:`~torchrl_sfl.pretraining.weights.SHIPPED_COMMAND`); an installation without them reads
``<out>/pretrained/encoder.pt`` and, when that file is missing, pretrains it first (the ``cpu``
pretraining preset, about an hour on a 2-core CPU, with a progress bar).

``--encoder oracle`` replaces the image encoder by a fixed feature map of the ground-truth pose
(:class:`~torchrl_sfl.modules.OraclePoseEncoder`; the goal of each task is its goal pose). It
is privileged information that isolates the graph, SF and navigation path from representation
learning: its rows are "oracle features", never SFL's own results.

Outputs land in ``--out`` (default ``runs/sfl_vizdoom``), one folder per seed: ``log/`` (CSV
scalars ``train/*``, ``time/*``, ``eval/success/<level>``; ``--logger wandb`` or ``tensorboard``
add their own folders), ``config.json`` and ``run.json`` (resolved config; command line,
version, git commit), ``checkpoint.pt`` (atomic and checksummed, every 20K env steps and at the end, the one
before it kept as ``checkpoint.pt.prev``; rerunning resumes, its log continuing without repeated
steps), ``result.json``; and ``summary.json`` with the success table over seeds. A resume must
ask the same map, protocol, start, preset, encoder, seed, ``--num-envs`` and field overrides
(``--frames`` may grow); ``--fresh`` starts over with a new log.

SIGINT (Ctrl-C) or SIGTERM stops training at the next batch with a checkpoint (anywhere else
at once), closes every engine and exits with status 130 or 143 and a message; the same command
resumes. The engines ignore those signals (they are the command's to handle) and die with it
if it is killed (``kill -9``); temp folders of killed runs are deleted at the next start
(``torchrl_sfl.envs.engine_guard``).

To change the agent, copy this file anywhere and run it (``python my_sfl_vizdoom.py``): it only
imports the installed package.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from pathlib import Path

import torch

from torchrl_sfl.agents import (SFLConfig, SignalStop, TrainingInterrupted, check_resume,
                                delete_checkpoint, exit_interrupted, format_overrides, read_checkpoint_meta)
from torchrl_sfl.agents.config import PRESETS, SFL_FIELD_GROUPS, SFL_RULES
from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings, vizdoom_protocol
from torchrl_sfl.evaluation import Evaluator, aggregate
from torchrl_sfl.evaluation.pose_diagnostics import build_vizdoom_agent, make_vizdoom_eval_env, vizdoom_config
from torchrl_sfl.modules.oracle import ORACLE_ENCODER
from torchrl_sfl.modules.vizdoom_encoder import VIZDOOM_ENCODER_PRESETS
from torchrl_sfl.pretraining.encoder import PRETRAINED_ENCODER
from torchrl_sfl.pretraining.weights import weights_label
from torchrl_sfl.recipes.options import (add_config_options, command_parser, config_overrides, explain,
                                         given_options, normalize_argv, override_items)
from torchrl_sfl.recipes.progress import EvalProgress
from torchrl_sfl.recipes.run_folder import (add_run_flags, close_logger, delete_logs, log_config, make_logger,
                                            parse_loggers, quiet_torchrl, write_keeping_previous,
                                            write_run_metadata)

PROG = "python examples/sfl_vizdoom.py"

#: SFLConfig fields that are also this command's own flags (``--seed``: the first seed,
#: ``--num-envs``, ``--frames``): recorded under their flag, not as ``--set`` overrides
FLAG_FIELDS = ("seed", "num_envs", "total_frames")

#: the run arguments that may change when a finished run is only evaluated again
REEVALUATION_MAY_CHANGE = ("--set", "--num-envs")


# ------------------------------------------------------------------------- command line
def build_parser(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False,
                 parents: tuple = ()) -> argparse.ArgumentParser:
    """The parser, with the defaults of the preset that ``argv``'s ``--preset`` / ``--protocol`` select."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--protocol", default="fixed")
    known, _ = pre.parse_known_args(argv or [])
    preset = known.preset or f"vizdoom-cpu-{known.protocol}"
    if preset not in PRESETS or preset.startswith("minigrid"):
        preset = "vizdoom-cpu-fixed"  # (a bad --preset is refused, by name, once parsed)

    what = "Evaluate trained SFL checkpoints on ViZDoom again" if evaluate else __doc__.split("\n")[0]
    p = command_parser(prog, what + "\n" + "\n".join(__doc__.split("\n")[1:]), parents)
    p.add_argument("--wad", default=None, help="WAD file (default: generate a maze)")
    p.add_argument("--map", default=None, help="map in the WAD, e.g. map05")
    p.add_argument("--maze", default="5x5", help="generated maze size ROWSxCOLS (when no --wad)")
    p.add_argument("--maze-seed", type=int, default=0)
    p.add_argument("--protocol", default="fixed", choices=["fixed", "random"],
                   help="fixed spawn (train and test from one start) or random spawn")
    p.add_argument("--start", default=None, help="fixed-spawn start 'x,y,angle' (default: Test-1's "
                   "(128,-64,0) on deepmind_small, else the map's own spawn)")
    p.add_argument("--preset", default=None, help="SFLConfig preset (default vizdoom-cpu-<protocol>)")
    p.add_argument("--encoder", default=None,
                   choices=[*sorted(VIZDOOM_ENCODER_PRESETS), ORACLE_ENCODER, PRETRAINED_ENCODER],
                   help="encoder preset (default: pretrained, the shipped weights, for vizdoom-cpu-* presets, else "
                   "paper); pretrained: a frozen encoder pretrained on generated mazes (--encoder-weights); cpu: "
                   "the CPU encoder learned online by the time-contrastive loss; oracle: fixed features of the true "
                   "pose, a privileged diagnostic (rows are 'oracle features', not SFL)")
    p.add_argument("--encoder-weights", default=None,
                   help="weights of --encoder pretrained (python -m torchrl_sfl.pretraining writes DIR/encoder.pt); "
                   "default: the CPU weights shipped in the package, else <out>/pretrained/encoder.pt, pretrained "
                   "first when missing")
    p.add_argument("--seeds", type=int, default=1, help="number of training seeds (--seed, --seed + 1, ...)")
    p.add_argument("--pairs", type=int, default=50, help="start-goal pairs per difficulty (paper 50)")
    p.add_argument("--eval-envs", type=int, default=8,
                   help="envs evaluating start-goal pairs side by side (1: one episode at a time)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the learner")
    p.add_argument("--random-baseline", action=argparse.BooleanOptionalAction, default=True,
                   help="also evaluate uniform random actions on the same tasks (same env, budgets) and print "
                   "them beside SFL (default: on)")
    add_run_flags(p, evaluate=evaluate, out="runs/sfl_vizdoom")
    defaults = dataclasses.asdict(vizdoom_config(preset, seed=0, num_envs=8))
    add_config_options(p, SFLConfig, rules=SFL_RULES, defaults=defaults, groups=SFL_FIELD_GROUPS,
                       aliases={"total_frames": ["--frames"]},
                       notes={"frames_per_batch": "16 x num_envs", "feature_dim": "the encoder's",
                              "seed": "0: the first seed of --seeds"},
                       title=f"SFLConfig fields (defaults: preset {preset} and this command's)")
    return p


def resolve(args: argparse.Namespace) -> argparse.Namespace:
    """Put the command line's field overrides in ``args``: ``overrides`` (every field but this
    command's own flags), ``override_items`` (as ``--set`` spells them), and the flags'
    values ``seed``, ``num_envs`` and ``frames`` (``None``: the preset's), a ``--set`` winning
    over an option of the same field.

    Raises:
        ValueError: a bad ``--set`` item.
    """
    merged = config_overrides(args, SFLConfig, rules=SFL_RULES)
    args.override_items = override_items(args, SFLConfig, rules=SFL_RULES, exclude=FLAG_FIELDS)
    args.given = given_options(args, SFLConfig)
    args.overrides = {k: v for k, v in merged.items() if k not in FLAG_FIELDS}
    args.seed, args.num_envs = merged.get("seed", 0), merged.get("num_envs", 8)
    args.frames = merged.get("total_frames")
    return args


def parse_args(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False,
               parents: tuple = ()) -> argparse.Namespace:
    """The command line, checked before any engine starts (a bad value exits with status 2 and
    a message naming it)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser(argv, prog=prog, evaluate=evaluate, parents=parents)
    args = p.parse_args(normalize_argv(p, argv))
    args.evaluate, args.command, args.argv = evaluate, [*shlex.split(prog), *argv], argv
    args.fresh = getattr(args, "fresh", False)
    try:
        args.loggers = parse_loggers(args.logger)
        default_encoder(args)
        resolve(args)
        check_args(args)
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))  # exit 2 with the usage line, before any engine starts
    return args


def default_encoder(args: argparse.Namespace) -> None:
    """Without ``--encoder``, the ``vizdoom-cpu-*`` presets take the frozen ``pretrained``
    encoder with the weights shipped in the package
    (:data:`~torchrl_sfl.pretraining.weights.SHIPPED_WEIGHTS`; the online ``cpu`` encoder when
    an installation lacks them); other presets keep their own (``paper``)."""
    from torchrl_sfl.pretraining.weights import SHIPPED_WEIGHTS

    if args.encoder is not None:
        return
    preset = args.preset or f"vizdoom-cpu-{args.protocol}"
    if preset.startswith("vizdoom-cpu") and SHIPPED_WEIGHTS.is_file():
        args.encoder = PRETRAINED_ENCODER


def check_args(args: argparse.Namespace) -> None:
    """Refuse bad flags before any engine starts: counts, the start pose, the WAD, the preset
    (a MiniGrid preset is refused by name), the SFLConfig the run would train with (the field
    overrides applied), as :func:`~torchrl_sfl.evaluation.pose_diagnostics.vizdoom_config`
    builds it, and each seed's checkpoint (trained with the same flags; present, for an
    evaluation).

    Raises:
        ValueError: the first bad flag, named with its value and what is allowed.
        FileNotFoundError: ``--wad`` does not exist.
    """
    check_flags(args)
    weights = encoder_weights(args)
    pretrained = args.encoder == PRETRAINED_ENCODER
    if pretrained and args.evaluate and not weights.is_file():
        raise FileNotFoundError(f"--encoder pretrained: no weights at {weights} (the run's; pass --encoder-weights)")
    # weights still to be pretrained: check the run's other settings with the CPU frames they will have
    encoder = "cpu" if pretrained and not weights.is_file() else args.encoder
    env_kwargs, _, preset, encoder_preset = vizdoom_env_settings(
        protocol=args.protocol, wad=args.wad, map_name=args.map, maze=args.maze, maze_seed=args.maze_seed,
        preset=args.preset, encoder=encoder, encoder_weights=weights if pretrained and weights.is_file() else None)
    if pretrained:
        encoder_preset = PRETRAINED_ENCODER  # the weights may still be pretrained: the run's name is this one
    seeds = range(args.seed, args.seed + args.seeds)
    if args.evaluate:  # nothing is trained: each seed's checkpoint must be there; the shortest sets the length
        args.frames = min(checkpoint_frames(args, seed) for seed in seeds)
    config = make_config(args, preset, seed=args.seed, oracle=encoder_preset == ORACLE_ENCODER,
                         fixed_encoder=pretrained)
    if not args.fresh:  # each seed's resume asks its run's own flags (the checkpoint's meta, before any engine)
        for seed in seeds:
            check_resume(Path(args.out) / f"seed{seed}" / "checkpoint.pt",
                         run_args(args, seed, env_kwargs, preset, encoder_preset),
                         total_frames=config.total_frames, frames_per_batch=config.frames_per_batch,
                         evaluation_only=REEVALUATION_MAY_CHANGE)


def check_flags(args: argparse.Namespace) -> None:
    """The checks of :func:`check_args` that need no preset: counts, the start pose, the files."""
    for flag, value, low in (("--eval-envs", args.eval_envs, 1), ("--pairs", args.pairs, 1),
                             ("--seeds", args.seeds, 1), ("--threads", args.threads, 1)):
        if value is not None and value < low:
            raise ValueError(f"{flag} {value}: must be >= {low}")
    if args.start is not None:
        parts = args.start.split(",")
        try:
            [float(v) for v in parts]
        except ValueError:
            parts = None
        if parts is None or len(parts) != 3:
            raise ValueError(f"--start {args.start!r}: expected three numbers 'x,y,angle', e.g. --start 128,-64,0")
    if args.wad is not None and not Path(args.wad).expanduser().is_file():
        raise FileNotFoundError(f"--wad {args.wad!r}: no such file")
    if args.encoder_weights is not None and args.encoder != PRETRAINED_ENCODER:
        raise ValueError(f"--encoder-weights {args.encoder_weights!r} is for --encoder {PRETRAINED_ENCODER} only")
    if args.encoder_weights is not None and not Path(args.encoder_weights).expanduser().is_file():
        raise FileNotFoundError(f"--encoder-weights {args.encoder_weights!r}: no such file (make it with "
                                "python -m torchrl_sfl.pretraining --preset cpu --out DIR)")


def checkpoint_frames(args: argparse.Namespace, seed: int) -> int:
    """The env steps of a seed's checkpoint, which an evaluation needs.

    Raises:
        ValueError: there is none, with the command that makes it.
    """
    ckpt = Path(args.out) / f"seed{seed}" / "checkpoint.pt"
    if not ckpt.exists():
        raise ValueError(f"no checkpoint at {ckpt}: train it first (torchrl-sfl train --env vizdoom ... "
                         f"--out {args.out}), or pass the --out and --seed of a trained run")
    return int(read_checkpoint_meta(ckpt).get("frames") or 1)


def make_config(args: argparse.Namespace, preset: str, *, seed, oracle: bool = False,
                fixed_encoder: bool = False) -> SFLConfig:
    """The SFLConfig of one seed as :func:`~torchrl_sfl.evaluation.pose_diagnostics.vizdoom_config`
    builds it, an error about an option named by it."""
    try:
        return vizdoom_config(preset, seed=seed, num_envs=args.num_envs, total_frames=args.frames,
                              overrides=args.overrides, oracle=oracle, fixed_encoder=fixed_encoder)
    except ValueError as e:
        raise explain(e, args.given, "SFLConfig") from None


def encoder_weights(args: argparse.Namespace) -> Path:
    """The weights file of ``--encoder pretrained``: ``--encoder-weights``, else the weights
    shipped in the package, else ``<out>/pretrained/encoder.pt`` (pretrained first when missing)."""
    from torchrl_sfl.pretraining.weights import SHIPPED_WEIGHTS

    if args.encoder_weights is not None:
        return Path(args.encoder_weights).expanduser()
    if SHIPPED_WEIGHTS.is_file():
        return SHIPPED_WEIGHTS
    return Path(args.out) / "pretrained" / "encoder.pt"


def ensure_pretrained(args: argparse.Namespace) -> Path | None:
    """With ``--encoder pretrained`` and no weights file yet (no ``--encoder-weights`` and an
    installation without the shipped weights), pretrain one first (the ``cpu``
    pretraining preset on generated mazes, seeds >= 1000; a progress bar unless
    ``--no-progress``); returns the weights path (``None`` for other encoders)."""
    if args.encoder != PRETRAINED_ENCODER:
        return None
    path = encoder_weights(args)
    if not path.is_file():
        from torchrl_sfl.pretraining import PretrainConfig, pretrain

        print(f"no pretrained encoder at {path}: pretraining one (python -m torchrl_sfl.pretraining --preset cpu "
              f"--out {path.parent}; about an hour on a 2-core CPU)")
        res = pretrain(PretrainConfig.preset("cpu", threads=args.threads), out=path.parent,
                       progress=not args.no_progress)
        print(f"pretrained encoder: held-out pair accuracy {res.val_accuracy:.3f} (random init "
              f"{res.val_accuracy_init:.3f}), {res.path}")
    return path


def run_args(args: argparse.Namespace, seed: int, env_kwargs: dict, preset: str, encoder_preset: str) -> dict:
    """The flags that define one seed's run, as its checkpoints record them (the map, protocol,
    start, resolved presets, seed, envs and overrides): a resume must ask the same (``--frames``
    may change; so may the overrides and ``--num-envs`` when nothing is left to train)."""
    maze = env_kwargs.get("maze_kwargs")
    return {
        "--wad": env_kwargs.get("wad"),
        "--map": args.map if args.wad is not None else None,
        "--maze": f"{maze['rows']}x{maze['cols']}" if maze else None,
        "--maze-seed": maze["seed"] if maze else None,
        "--protocol": args.protocol,
        "--start": None if args.start is None else ",".join(f"{float(v):g}" for v in args.start.split(",")),
        "--preset": preset,
        "--encoder": encoder_preset,
        # the shipped file by its hash (a reinstalled package resumes), another file by its path
        "--encoder-weights": weights_label(encoder_weights(args)) if encoder_preset == PRETRAINED_ENCODER else None,
        "--seed": seed,
        "--num-envs": args.num_envs,
        "--set": format_overrides(args.overrides),
    }


# ------------------------------------------------------------------------------ protocol
def protocol(args):
    """The env settings, evaluation tasks (pairs seed 0: the same for every training seed),
    map geometry, map name, SFL preset and encoder preset that ``args`` select: the env is
    4 stacked frames with the goal frame stacked 4 times (supplement C.1); fixed spawn trains
    from the test start pose (Test-1: ``(128, -64, 0)``), not the map's own player spawn."""
    start = None if args.start is None else tuple(float(v) for v in args.start.split(","))
    weights = encoder_weights(args) if args.encoder == PRETRAINED_ENCODER else None
    return vizdoom_protocol(protocol=args.protocol, wad=args.wad, map_name=args.map, maze=args.maze,
                            maze_seed=args.maze_seed, start=start, preset=args.preset, encoder=args.encoder,
                            pairs=args.pairs, encoder_weights=weights, progress=not args.no_progress)


# ------------------------------------------------------------------------------------ main
def features_label(encoder_preset: str) -> str:
    """How a result row is labelled: SFL with learned features, or the oracle diagnostic."""
    if encoder_preset == ORACLE_ENCODER:
        return "oracle features (true pose, privileged; a diagnostic, not SFL)"
    if encoder_preset == PRETRAINED_ENCODER:
        return "SFL (frozen features pretrained on generated mazes)"
    return "SFL (learned features)"


def build_agent(args, seed: int, env_kwargs: dict, encoder_preset: str, preset: str, geometry=None, logger=None):
    """The trainer (resuming ``<out>/seed<seed>/checkpoint.pt`` if there is one) and the
    eval-mode policy of one seed: the encoder, SF network, landmark graph and
    frontier-exploration policy (train) with its eval twin; the trainer runs 8 envs
    (SerialEnv), collector, replay, TCL + SF losses and graph upkeep, and also records every
    landmark's true pose for the diagnostics (the agent never sees it, except with the
    oracle encoder, whose features are the pose: ``geometry`` places its RBF centres)."""
    return build_vizdoom_agent(preset=preset, encoder_preset=encoder_preset, env_kwargs=env_kwargs, seed=seed,
                               out_dir=Path(args.out) / f"seed{seed}", num_envs=args.num_envs,
                               total_frames=args.frames, overrides=args.overrides, fresh=False,
                               progress=not args.no_progress, geometry=geometry, logger=logger,
                               encoder_weights=encoder_weights(args) if encoder_preset == PRETRAINED_ENCODER else None,
                               run_args=run_args(args, seed, env_kwargs, preset, encoder_preset))


def run_seed(args, seed: int, env_kwargs: dict, tasks, encoder_preset: str, preset: str, geometry) -> dict:
    """Train (or, for an evaluation, load) one seed, evaluate it, write its ``result.json``."""
    out = Path(args.out) / f"seed{seed}"
    if args.fresh:  # a new run: no checkpoint (nor the one kept before it), no log
        delete_checkpoint(out / "checkpoint.pt")
        delete_logs(out)
    name = f"sfl_vizdoom_{args.protocol}_seed{seed}"
    logger = make_logger(args.loggers, out, name=name)
    try:
        trainer, eval_policy = build_agent(args, seed, env_kwargs, encoder_preset, preset, geometry, logger)
        write_run_metadata(out, trainer.config, command=args.command,
                           extra={"evaluate_only": args.evaluate, "seed_folder": f"seed{seed}"})
        log_config(logger, trainer.config)
        return train_and_evaluate(args, seed, trainer, eval_policy, env_kwargs, tasks, encoder_preset, preset,
                                  geometry, logger)
    finally:
        close_logger(logger)


def train_and_evaluate(args, seed, trainer, eval_policy, env_kwargs, tasks, encoder_preset, preset, geometry,
                       logger) -> dict:
    graph, out = trainer.graph, trainer.checkpoint_path.parent
    trainer.train()
    # torchrl's SerialEnv.close() (the collector's shutdown) raises torch's thread count by its
    # number of envs: keep --threads for the evaluation and the next seed (on a busy 2-core
    # machine, 2 threads made the evaluation ~10x slower)
    torch.set_num_threads(args.threads)
    # training time summed over resumed segments (the checkpoint keeps it); NaN for a checkpoint
    # that did not record it, unless an earlier result.json of the same run did
    train_time = trainer.train_time
    prev = out / "result.json"
    if not math.isfinite(train_time) and prev.exists():
        old = json.loads(prev.read_text())
        if old.get("env_steps") == trainer.frames:
            train_time = old["train_wall_s"]
    train_fps = trainer.frames / train_time if train_time and math.isfinite(train_time) else float("nan")

    # --- evaluation: one episode per start-goal pair, eval-mode policy (goal = 4x goal frame,
    # or the goal pose with the oracle encoder)
    # (batched: each of the eval envs runs its own start-goal pair of the same budget)
    frame_stack = 1 if encoder_preset == ORACLE_ENCODER else 4
    eval_env = make_vizdoom_eval_env(env_kwargs=env_kwargs, seed=seed, eval_policy=eval_policy,
                                     num_envs=args.eval_envs, frame_stack=frame_stack)
    single_env = None
    try:  # the evaluation engines are closed whatever happens (an error, a signal)
        t1 = time.perf_counter()
        keys = dict(start_key=ViZDoomGoalEnv.start_key, goal_key=ViZDoomGoalEnv.goal_key)
        evaluator = Evaluator(eval_env, tasks, episodes_per_task=1, pack_tasks=args.eval_envs > 1, **keys)
        with EvalProgress(len(tasks), f"eval seed {seed}", enabled=not args.no_progress) as bar:
            res = evaluator.run(eval_policy, seed=seed, callback=bar)
        eval_time = time.perf_counter() - t1
        random_success = random_res = None
        if args.random_baseline:  # policy=None: uniform random actions from the action spec
            # random actions cost nothing to batch: with one more env the evaluator packs them
            # only if a packed step measures cheaper per episode step than a single env's
            if args.eval_envs > 1:
                single_env = make_vizdoom_eval_env(env_kwargs=env_kwargs, seed=seed, eval_policy=eval_policy,
                                                   num_envs=1, frame_stack=frame_stack)
            with EvalProgress(len(tasks), f"random actions seed {seed}", enabled=not args.no_progress) as bar:
                random_res = Evaluator(eval_env, tasks, episodes_per_task=1, pack_tasks=args.eval_envs > 1,
                                       single_env=single_env, **keys).run(None, seed=seed, callback=bar)
            random_success = random_res.difficulty_success_rates()
    finally:
        eval_env.close(raise_if_closed=False)
        if single_env is not None:
            single_env.close(raise_if_closed=False)
    torch.set_num_threads(args.threads)  # as after training: for the next seed
    if logger is not None and not args.evaluate:  # the final evaluation, at the run's last env step
        for level, v in res.difficulty_success_rates().items():
            logger.log_scalar(f"eval/success/{level}", v, step=trainer.frames)
        for level, v in (random_success or {}).items():
            logger.log_scalar(f"eval/random_actions_success/{level}", v, step=trainer.frames)
    result = {
        "seed": seed,
        "preset": preset,
        "encoder": encoder_preset,
        "features": features_label(encoder_preset),
        "success": res.difficulty_success_rates(),
        "random_actions_success": random_success,
        "env_steps": trainer.frames,
        "train_wall_s": round(train_time, 1) if math.isfinite(train_time) else None,
        "eval_wall_s": round(eval_time, 1),
        "train_fps": train_fps,
        "landmarks": int(graph.num_landmarks),
        "edges": int(graph.adjacency.sum()),
        **trainer.diagnostics(geometry),
        "last": dict(trainer.last_row),
    }
    # the final graph with true landmark positions, for plots (torchrl_sfl.plotting.maps)
    slots = graph.valid.nonzero().squeeze(1)
    result["graph"] = {
        "slots": slots.tolist(),
        "xy": [[round(float(v), 1) for v in xy] for xy in trainer.landmark_pose[slots]],
        "edges": graph.adjacency.nonzero().tolist(),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_keeping_previous(json.dumps(result, indent=2), out / "result.json")  # a killed run leaves no half file
    print(json.dumps({k: v for k, v in result.items() if k not in ("last", "graph")}))
    return {"result": result, "eval": res, "random_eval": random_res}


def side_by_side(table, random_table) -> str:
    """SFL's success per difficulty beside uniform random actions on the same tasks."""
    if random_table is None:
        return table.to_markdown()
    lines = ["| difficulty | tasks | seeds | SFL success % | random actions % |", "|---|---|---|---|---|"]
    for diff in table.difficulties:
        n_tasks = sum(t.difficulty == diff for t in table.tasks)
        lines.append(f"| {diff} | {n_tasks} | {len(table.seeds)} | {table.cell(diff)} | {random_table.cell(diff)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None, *, prog: str = PROG, evaluate: bool = False, parents: tuple = ()) -> dict:
    """Parse, train each seed (resuming its checkpoint; nothing with ``evaluate``), evaluate;
    returns ``summary.json``."""
    args = parse_args(argv, prog=prog, evaluate=evaluate, parents=parents)
    quiet_torchrl(args.verbose)
    torch.set_num_threads(args.threads)
    # SIGINT / SIGTERM: training stops at its next batch with a checkpoint (elsewhere at once);
    # every engine is closed on the way out, and the command exits with 130 / 143
    with SignalStop():
        seed = args.seed
        try:
            ensure_pretrained(args)
            env_kwargs, tasks, geometry, name, preset, encoder_preset = protocol(args)
            runs = []
            for seed in range(args.seed, args.seed + args.seeds):
                runs.append(run_seed(args, seed, env_kwargs, tasks, encoder_preset, preset, geometry))
        except TrainingInterrupted as e:
            exit_interrupted(e, Path(args.out) / f"seed{seed}" / "checkpoint.pt",
                             "sfl_vizdoom.py" if prog == PROG else prog)
    return summarise(args, runs, name, preset, encoder_preset)


def summarise(args, runs: list[dict], name: str, preset: str, encoder_preset: str) -> dict:
    """Print the success table over seeds (beside random actions) and write ``summary.json``."""
    table = aggregate([r["eval"] for r in runs])
    random_table = aggregate([r["random_eval"] for r in runs]) if args.random_baseline else None
    print(f"\n{name}, {args.protocol} spawn, preset {preset}, encoder {encoder_preset}: "
          f"{features_label(encoder_preset)}")
    print(side_by_side(table, random_table))
    summary = {
        "command": shlex.join(args.command),
        "argv": list(args.argv),  # the flags alone (benchmarks/sfl_vizdoom_diagnostics.py reads them)
        "map": name, "protocol": args.protocol, "preset": preset, "encoder": encoder_preset,
        "features": features_label(encoder_preset),
        "seeds": table.seeds, "success_mean": table.mean, "success_se": table.se,
        "random_actions_mean": random_table.mean if random_table else None,
        "random_actions_se": random_table.se if random_table else None,
        "env_steps": [r["result"]["env_steps"] for r in runs],
        "train_wall_s": [r["result"]["train_wall_s"] for r in runs],
        "runs": [r["result"] for r in runs],
    }
    Path(args.out).mkdir(parents=True, exist_ok=True)
    # atomic, and a summary of other seeds or settings (another --seed, an eval) is kept in history/
    write_keeping_previous(json.dumps(summary, indent=2, default=float), Path(args.out) / "summary.json")
    return summary


if __name__ == "__main__":
    main()
