"""``torchrl-sfl sweep`` (also ``python -m torchrl_sfl.sweep``): a grid of training-plus-evaluation
runs on Ray, and their success table over seeds.

    torchrl-sfl sweep --storage runs/sweep --axis layout=fourroom,multiroom --axis seed=0,1,2 \\
        -- --frames 20000 --eval-episodes 20
    torchrl-sfl sweep --storage /shared/sweep --grid grid.yaml --address auto   # a running cluster
    torchrl-sfl sweep --storage runs/sweep --grid grid.json --dry-run           # the cells, their folders
    torchrl-sfl sweep --storage runs/sweep --grid grid.json --report            # the table and curves only

Each cell of the grid (every combination of the axes' values) is one ``torchrl-sfl train`` run
with the cell's flags and the arguments after ``--``, in its own folder
``<storage>/<recipe>/<axis>=<value>,...-<hash>`` (the same cell always gets the same folder).
Rerunning the command skips the finished cells and resumes the others from their checkpoints.
When the grid is done, ``<storage>/sweep_results.md`` and ``.json`` hold the table: per cell
and evaluation level, the success of each seed and their mean ± SE. Needs Ray
(``pip install 'torchrl-sfl[ray]'``) except for ``--dry-run`` and ``--report``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser", "load_trials"]


def build_parser(prog: str = "torchrl-sfl sweep") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False,
                                usage=f"{prog} --storage PATH [--grid FILE] [--axis NAME=V1,V2 ...] [options] "
                                      "[-- TRAIN ARGS]")
    p.add_argument("--storage", required=True,
                   help="folder of the trials' run folders and the results (local disk, or a filesystem every "
                        "node of the cluster mounts at the same path)")
    p.add_argument("--grid", help="grid file: JSON, or YAML (.yaml/.yml): {axes: {NAME: [values]}, args: [...]}")
    p.add_argument("--axis", action="append", default=[], metavar="NAME=V1,V2",
                   help="an axis of the grid (repeatable): NAME is a torchrl-sfl train flag without its dashes "
                        "(layout, seed, agent, env, n_add, ...); replaces the grid file's axis of that name")
    p.add_argument("--address", help="a running Ray cluster (auto, HOST:6379, ray://HOST:10001); default: "
                                     "$RAY_ADDRESS when set, else start a local instance on this machine")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: this machine's)")
    p.add_argument("--cpus-per-trial", type=float, default=1.0,
                   help="CPUs each trial asks of Ray (default 1; the recipes train on one thread)")
    p.add_argument("--max-retries", type=int, default=3,
                   help="how often a trial whose worker died runs again, from its checkpoint (default 3)")
    p.add_argument("--dry-run", action="store_true", help="list the cells, their folders and state; run nothing")
    p.add_argument("--report", action="store_true",
                   help="write the results table and curves from the run folders; run nothing")
    return p


def _split(argv: list[str]) -> tuple[list[str], list[str]]:
    if "--" in argv:
        i = argv.index("--")
        return argv[:i], argv[i + 1:]
    return argv, []


def load_trials(args: argparse.Namespace, train_args: list[str]):
    """The grid's trials, each checked with its recipe's parser (``ValueError`` naming the cell)."""
    from torchrl_sfl.sweep.grid import expand, load_grid, parse_axis
    from torchrl_sfl.sweep.trial import prepare

    axes, fixed = load_grid(args.grid) if args.grid else ({}, [])
    for text in args.axis:
        name, values = parse_axis(text)
        axes[name] = values
    if not axes:
        raise ValueError("no grid: give --grid FILE or --axis NAME=V1,V2 (e.g. --axis seed=0,1,2)")
    cells = expand(axes, [*fixed, *train_args])
    return [prepare(cell, args.storage) for cell in cells]


def main(argv: list[str] | None = None, *, prog: str = "torchrl-sfl sweep") -> int:
    """Run the sweep ``argv``; returns the exit status (0: every trial finished; 1: some failed;
    2: a bad command line, or no Ray)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    own, train_args = _split(argv)
    parser = build_parser(prog)
    args = parser.parse_args(own)
    if args.max_retries < 0 or args.cpus_per_trial <= 0 or (args.num_cpus is not None and args.num_cpus < 1):
        parser.error("--max-retries must be >= 0, --cpus-per-trial > 0, --num-cpus >= 1")
    try:
        trials = load_trials(args, train_args)
    except (ValueError, FileNotFoundError) as e:
        parser.error(str(e))
    storage = Path(args.storage).resolve()
    names = [t.cell.name for t in trials]
    if len(set(names)) != len(names):
        parser.error("two cells share a folder: an axis repeats a value")
    states = {t.cell.name: t.status() for t in trials}
    storage.mkdir(parents=True, exist_ok=True)
    (storage / "grid.json").write_text(json.dumps(
        {"command": [prog, *argv], "cells": [{"folder": t.cell.name, "axes": {k: str(v) for k, v in t.cell.values},
                                              "argv": list(t.argv)} for t in trials]}, indent=2) + "\n")
    todo = [t for t in trials if states[t.cell.name] != "done"]
    print(f"{len(trials)} trials in {storage}: {len(trials) - len(todo)} done, "
          f"{sum(states[t.cell.name] == 'partial' for t in todo)} to resume, "
          f"{sum(states[t.cell.name] == 'new' for t in todo)} to start", flush=True)
    if args.dry_run:
        for t in trials:
            print(f"  {states[t.cell.name]:8s} {t.cell.name}")
        return 0
    failed = {}
    if todo and not args.report:
        from torchrl_sfl.sweep.runner import run_trials

        count = [len(trials) - len(todo)]
        t0 = time.perf_counter()

        def progress(t, result, error) -> None:
            count[0] += 1
            label = t.cell.label(without=("agent", "env"))
            head = f"[{count[0]}/{len(trials)} {time.perf_counter() - t0:.0f} s] {t.cell.recipe} {label}"
            if error is None:
                rates = ", ".join(f"{k} {100 * v:.0f}%" for k, v in _levels(result).items())
                print(f"{head}: success {rates}, {result.get('env_steps')} env steps", flush=True)
            else:
                failed[t.cell.name] = error
                print(f"{head}: FAILED ({error}); its log: {t.cell_dir / 'trial.log'}", flush=True)

        try:
            run_trials(todo, address=args.address, num_cpus=args.num_cpus, cpus_per_trial=args.cpus_per_trial,
                       max_retries=args.max_retries, report=progress)
        except ModuleNotFoundError as e:
            if e.name != "ray":
                raise
            print(f"{prog}: {e}", file=sys.stderr)
            return 2
    from torchrl_sfl.sweep.report import write_curves, write_report

    entries = [(t.cell, t.result()) for t in trials]
    md, js, table = write_report(storage, entries, folders=names, extra={"failed": failed})
    png = write_curves(storage, [t.cell for t in trials])
    print(table)
    print(f"written: {md}, {js}" + (f", {png}" if png else ""))
    missing = [t.cell.name for t, (_, r) in zip(trials, entries) if r is None]
    if missing and not args.report:
        print(f"{len(missing)} trials did not finish: {', '.join(missing)}; the same command resumes them",
              file=sys.stderr)
        return 1
    return 0


def _levels(result: dict) -> dict:
    from torchrl_sfl.sweep.report import levels_of

    return levels_of(result)


if __name__ == "__main__":
    raise SystemExit(main())
