"""``torchrl-sfl`` (also ``python -m torchrl_sfl``): one command for training, evaluation,
plots and pretraining.

    torchrl-sfl train --env minigrid                    # SFL on the FourRoom maze, the preset's budget
    torchrl-sfl train --env minigrid --layout multiroom --num-rooms 3 --n-add 4000
    torchrl-sfl train --env vizdoom --protocol random   # SFL on a generated ViZDoom maze
    torchrl-sfl train --agent mss --layout fourroom     # the MSS baseline
    torchrl-sfl eval --env minigrid --out runs/sfl_minigrid
    torchrl-sfl plot curves ...                         # torchrl_sfl.plotting's commands
    torchrl-sfl pretrain --preset cpu --out runs/pretrain_cpu
    torchrl-sfl sweep --storage runs/sweep --axis layout=fourroom,multiroom --axis seed=0,1,2 -- --frames 20000
    torchrl-sfl train --env minigrid --help             # every flag and config field

``train`` and ``eval`` run the recipes of :mod:`torchrl_sfl.recipes` (``examples/*.py`` run
the same): ``--agent sfl`` (default) with ``--env minigrid`` (default) or ``--env vizdoom``,
``--agent mss`` with ``--env minigrid``. ``eval`` trains nothing: it loads the run's checkpoint
and runs the paper's evaluation protocol again. ``plot`` forwards its arguments to
``python -m torchrl_sfl.plotting``, ``pretrain`` to ``python -m torchrl_sfl.pretraining``, ``sweep``
to ``python -m torchrl_sfl.sweep`` (a grid of ``train`` runs on Ray).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

import torchrl_sfl

__all__ = ["main", "RECIPES"]

#: (agent, env) -> the recipe module that ``train`` / ``eval`` run
RECIPES = {
    ("sfl", "minigrid"): "torchrl_sfl.recipes.sfl_minigrid",
    ("sfl", "vizdoom"): "torchrl_sfl.recipes.sfl_vizdoom",
    ("mss", "minigrid"): "torchrl_sfl.recipes.mss_minigrid",
}

COMMANDS = {
    "train": "train an agent (resuming the run's checkpoint) and evaluate it",
    "eval": "evaluate a trained run's checkpoint again (no training)",
    "plot": "figures from runs (python -m torchrl_sfl.plotting)",
    "pretrain": "pretrain the ViZDoom reachability encoder (python -m torchrl_sfl.pretraining)",
    "sweep": "a grid of train-and-evaluate runs on Ray, and their table over seeds (python -m torchrl_sfl.sweep)",
}


def _prog() -> str:
    """How this command was called: ``python -m torchrl_sfl`` or ``torchrl-sfl``."""
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return "python -m torchrl_sfl" if name in ("__main__.py", "-m", "") else "torchrl-sfl"


def _top_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                usage=f"{prog} {{{','.join(COMMANDS)}}} ... [-h]")
    p.add_argument("--version", action="version", version=f"torchrl-sfl {torchrl_sfl.__version__}")
    sub = p.add_subparsers(title="commands", dest="command", metavar="COMMAND")
    for name, what in COMMANDS.items():
        sub.add_parser(name, help=what, add_help=False)
    return p


def agent_parser() -> argparse.ArgumentParser:
    """``--agent`` and ``--env`` of ``train`` / ``eval`` (a parent of each recipe's parser)."""
    p = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    g = p.add_argument_group("agent and environment")
    g.add_argument("--agent", default="sfl", choices=["sfl", "mss"], help="SFL (default) or the MSS baseline")
    g.add_argument("--env", default="minigrid", choices=["minigrid", "vizdoom"],
                   help="MiniGrid mazes (default) or ViZDoom (SFL only)")
    return p


def _run(command: str, argv: list[str], prog: str) -> int:
    parent = agent_parser()
    pre = argparse.ArgumentParser(parents=[parent], add_help=False, allow_abbrev=False, prog=f"{prog} {command}")
    known, _ = pre.parse_known_args(argv)
    if (known.agent, known.env) not in RECIPES:
        print(f"{prog} {command}: --agent {known.agent} runs on --env minigrid only", file=sys.stderr)
        return 2
    recipe = importlib.import_module(RECIPES[known.agent, known.env])
    recipe.main(argv, prog=f"{prog} {command}", evaluate=command == "eval", parents=(parent,))
    return 0


def _plot(argv: list[str], prog: str) -> int:
    try:
        plotting = importlib.import_module("torchrl_sfl.plotting.__main__")
    except ModuleNotFoundError as e:
        if e.name in ("torchrl_sfl.plotting", "torchrl_sfl.plotting.__main__"):
            print(f"{prog} plot: this torchrl-sfl has no plotting command (torchrl_sfl/plotting/__main__.py is "
                  "missing); benchmarks/plot_learning_curves.py draws learning curves from a checkout",
                  file=sys.stderr)
            return 2
        if e.name == "matplotlib":
            print(f"{prog} plot needs matplotlib: pip install 'torchrl-sfl[plot]'", file=sys.stderr)
            return 2
        raise
    return int(plotting.main(argv) or 0)


def _pretrain(argv: list[str], prog: str) -> int:
    from torchrl_sfl.pretraining.__main__ import main as pretrain_main

    pretrain_main(argv, prog=f"{prog} pretrain")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``torchrl-sfl argv``; returns the exit status (argparse errors exit with 2)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = _prog()
    top = _top_parser(prog)
    if not argv or argv[0] in ("-h", "--help", "--version") or argv[0] not in COMMANDS:
        top.parse_args(argv[:1])  # help, version, or the unknown command's error (exit 2)
        top.print_help()
        return 2
    command, rest = argv[0], argv[1:]
    if command in ("train", "eval"):
        return _run(command, rest, prog)
    if command == "plot":
        return _plot(rest, prog)
    if command == "sweep":
        from torchrl_sfl.sweep.__main__ import main as sweep_main

        return sweep_main(rest, prog=f"{prog} sweep")
    return _pretrain(rest, prog)
