"""``python -m torchrl_sfl.pretraining``: pretrain the siamese reachability encoder.

    python -m torchrl_sfl.pretraining --preset cpu --out runs/pretrain_cpu
    python -m torchrl_sfl.pretraining --preset cpu --out /tmp/pt --mazes 4 --steps 500 --episode-steps 300
    python -m torchrl_sfl.pretraining --preset paper --out runs/pretrain_paper --steps 20000 --device cuda

Writes ``OUT/encoder.pt`` (weights, config, data source, SHA-256 of the weights),
``OUT/encoder.json`` (the same record without tensors), ``OUT/config.json`` and
``OUT/run.json`` (command line, version, git commit), and prints a JSON summary. The
data are random-action frames from generated mazes with seeds >= 1000 only (no WAD, no
evaluation map); docs/pretraining.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from torchrl_sfl.pretraining.train import PRETRAIN_PRESETS, PretrainConfig, pretrain

#: command-line flags that set a PretrainConfig field directly: flag -> (field, type)
_FLAGS = {
    "--net": ("net", str),
    "--steps": ("steps", int),
    "--mazes": ("mazes", int),
    "--val-mazes": ("val_mazes", int),
    "--episodes-per-maze": ("episodes_per_maze", int),
    "--episode-steps": ("episode_steps", int),
    "--batch-size": ("batch_size", int),
    "--lr": ("lr", float),
    "--val-pairs": ("val_pairs", int),
    "--eval-interval": ("eval_interval", int),
    "--seed": ("seed", int),
    "--device": ("device", str),
    "--threads": ("threads", int),
    "--texture-variants": ("texture_variants", int),
    "--texture-pool": ("texture_pool", str),
    "--other-maze-negatives": ("other_maze_negatives", float),
    "--first-seed": ("first_seed", int),
    "--held-out": ("held_out", str),
    "--objective": ("objective", str),
    "--contrastive-mazes": ("contrastive_mazes", int),
    "--temperature": ("temperature", float),
    "--positives": ("positives", str),
    "--pose-radius": ("pose_radius", float),
    "--pose-heading": ("pose_heading", float),
    "--negative-radius": ("negative_radius", float),
}


def command_flags(config: dict) -> str:
    """The flags of this command that make ``config`` (a weights record's config): ``--preset``
    and every field that differs from that preset, e.g. ``--preset cpu --steps 10000``.

    Example:
        >>> from dataclasses import asdict
        >>> command_flags(asdict(PretrainConfig.preset("cpu", steps=500, objective="infonce")))
        '--preset cpu --steps 500 --objective infonce'
    """
    net = config.get("net", "cpu")
    preset = next((k for k, v in PRETRAIN_PRESETS.items() if v.get("net") == net), "cpu")
    base = dataclasses.asdict(PretrainConfig.preset(preset))
    parts = [f"--preset {preset}"]
    for flag, (name, _) in _FLAGS.items():
        if name in config and name not in ("device", "threads") and config[name] != base[name]:
            parts.append(f"{flag} {config[name]:g}" if isinstance(config[name], float) else f"{flag} {config[name]}")
    for name in ("maze_rows", "maze_cols"):
        if name in config and tuple(config[name]) != tuple(base[name]):
            parts.append(f"--{name.replace('_', '-')} {','.join(map(str, config[name]))}")
    return " ".join(parts)


def parse_args(argv=None, *, prog: str = "python -m torchrl_sfl.pretraining") -> tuple[argparse.Namespace,
                                                                                     PretrainConfig]:
    p = argparse.ArgumentParser(
        prog=prog,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="cpu", choices=sorted(PRETRAIN_PRESETS), help="network and data sizes")
    p.add_argument("--out", required=True, help="output folder (encoder.pt, encoder.json)")
    for flag, (name, typ) in _FLAGS.items():
        p.add_argument(flag, type=typ, default=None, dest=name, help=f"PretrainConfig.{name}")
    p.add_argument("--maze-rows", default=None, help="row range LO,HI of the generated mazes")
    p.add_argument("--maze-cols", default=None, help="column range LO,HI of the generated mazes")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--verbose", action="store_true", help="show torchrl's INFO messages")
    args = p.parse_args(argv)
    overrides = {name: getattr(args, name) for name, _ in _FLAGS.values() if getattr(args, name) is not None}
    try:
        for flag in ("maze_rows", "maze_cols"):
            v = getattr(args, flag)
            if v is not None:
                overrides[flag] = tuple(int(x) for x in v.split(","))
        config = PretrainConfig.preset(args.preset, **overrides)
    except ValueError as e:
        p.error(str(e))
    return args, config


def main(argv=None, *, prog: str = "python -m torchrl_sfl.pretraining") -> dict:
    import logging

    import shlex

    from torchrl_sfl.recipes.run_folder import write_run_metadata

    args, config = parse_args(argv, prog=prog)
    logging.getLogger("torchrl").setLevel(logging.INFO if args.verbose else logging.WARNING)
    # the run folder: the resolved config, the command line, the version and the git commit
    write_run_metadata(args.out, config, command=[*shlex.split(prog), *(sys.argv[1:] if argv is None else argv)])
    res = pretrain(config, out=args.out, progress=not args.no_progress)
    summary = dict(
        command=prog + " " + " ".join(sys.argv[1:] if argv is None else argv),
        weights=str(res.path),
        weights_sha256=res.weights_sha256,
        val_accuracy_init=round(res.val_accuracy_init, 4),
        val_accuracy=round(res.val_accuracy, 4),
        val_auc_init=round(res.val_auc_init, 4),
        val_auc=round(res.val_auc, 4),
        train_frames=res.train_frames,
        val_frames=res.val_frames,
        collect_s=round(res.collect_s, 1),
        train_s=round(res.train_s, 1),
        frames_per_s=round(res.frames_per_s, 1),
        steps_per_s=round(res.steps_per_s, 2),
        device=str(next(res.net.parameters()).device),
    )
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
