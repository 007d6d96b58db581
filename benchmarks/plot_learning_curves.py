"""Learning curves (a logged metric against env steps) from run directories, headless.

A thin wrapper of :mod:`torchrl_sfl.plotting.curves` with one ``--metric`` (default
``eval_success``, what ``examples/sfl_minigrid.py --eval-interval N`` logs); ``python -m
torchrl_sfl.plotting curves`` is the full command (every ``eval/success/<level>`` found by
default, several metrics, docs/plotting.md).

Reads the scalar logs that the examples write with torchrl's ``CSVLogger``: one file per
metric, ``<run>/log/scalars/<metric>.csv``, one ``step,value`` line per logged point and no
header. A log at ``<run>/scalars/<metric>.csv`` (CSVLogger's ``<log_dir>/<exp_name>/scalars/``,
as the MSS example writes it) is read too, and a metric may name a sub-path
(``eval/success_rate``, ``eval/success/easy``).

Runs are grouped by a label: the parent folder's name for a run folder named ``seed<k>``
(``runs/curves/<layout>/seed<k>`` gives the label ``<layout>``), ``<name>`` for a folder
``<name>_seed<k>``, the folder's own name otherwise. A folder that is no run itself stands
for all the runs below it. Each group gets one panel: every run as a thin line, their mean
(at the steps all of them logged) as a thick one.

    python benchmarks/plot_learning_curves.py runs/curves/fourroom runs/curves/multiroom-3 \\
        --metric eval_success --out docs/images/curves_minigrid.png --title "SFL on MiniGrid"
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_sfl.plotting import curves as _curves
from torchrl_sfl.plotting.curves import (  # noqa: F401  (the names this script has always offered)
    Series,
    _steps_label,
    find_runs,
    label_of,
    mean_curve,
    metric_file,
    plot_groups,
    read_scalar_csv,
)


def load_groups(paths: list[Path], metric: str) -> dict[str, dict[str, Series]]:
    """``{label: {run name: (steps, values)}}`` for the runs at or below ``paths``, in order;
    a path without a log of ``metric`` ends the command with a message naming it."""
    try:
        return _curves.load_groups(paths, metric)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="run folders, or folders holding them (e.g. runs/curves/fourroom with seed<k>/ inside)")
    p.add_argument("--metric", default="eval_success", help="the CSVLogger scalar to plot (default eval_success)")
    p.add_argument("--out", type=Path, required=True, help="the image to write, e.g. docs/images/curves_minigrid.png")
    p.add_argument("--title", default=None)
    p.add_argument("--scale", type=float, default=100.0, help="multiply values by this (default 100: fraction -> %%)")
    p.add_argument("--ylabel", default="success (%)")
    p.add_argument("--no-ylim", action="store_true", help="let the y axis fit the data instead of 0-100")
    args = p.parse_args(argv)
    groups = load_groups(args.runs, args.metric)
    out = plot_groups(groups, args.out, title=args.title, scale=args.scale, ylabel=args.ylabel,
                      ylim=None if args.no_ylim else (0, 100))
    for line in _curves.summary_lines({label: {args.metric: series} for label, series in groups.items()},
                                      scale=args.scale):
        print(line)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
