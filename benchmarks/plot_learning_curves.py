"""Learning curves (a logged metric against env steps) from run directories, headless.

Reads the scalar logs that the recipes (``torchrl-sfl train``, ``examples/*.py``) write with
torchrl's ``CSVLogger``: one file per metric, ``<run>/log/scalars/<metric>.csv``, one
``step,value`` line per logged point and no header. Metric names hold folders, as in
TorchRL's examples: ``train/landmarks``, ``time/fps``, ``eval/success/<level>`` (the
evaluation's success rate at the env step of each evaluation during training, with
``--eval-interval N``, and of the final one). ``--metric eval/success`` (the default) takes the
one level a MiniGrid run logs; a run with several levels (ViZDoom's easy / medium / hard)
needs the level named. Logs of older runs, with flat names (``eval_success``,
``landmarks``), are read under either name. A log at ``<run>/scalars/<metric>.csv``
(CSVLogger's ``<log_dir>/<exp_name>/scalars/``, as the MSS recipe writes it) is read too.

Runs are grouped by a label: the parent folder's name for a run folder named ``seed<k>``
(``runs/curves/<layout>/seed<k>`` gives the label ``<layout>``), ``<name>`` for a folder
``<name>_seed<k>``, the folder's own name otherwise. A folder that is no run itself stands
for all the runs below it. Each group gets one panel: every run as a thin line, their mean
(at the steps all of them logged) as a thick one.

    python benchmarks/plot_learning_curves.py runs/curves/fourroom runs/curves/multiroom-3 \\
        --out docs/images/curves_minigrid.png --title "SFL on MiniGrid"
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

Series = tuple[list[int], list[float]]


def read_scalar_csv(path: Path) -> Series:
    """The ``(steps, values)`` of one CSVLogger scalar file, sorted by step.

    A step logged twice (a resumed run logs again from its checkpoint) keeps its last value.
    """
    points: dict[int, float] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            step, value = line.split(",")
            points[int(float(step))] = float(value)
        except ValueError:
            raise ValueError(f"{path}:{n}: expected 'step,value', got {line!r}") from None
    steps = sorted(points)
    return steps, [points[s] for s in steps]


def _natural(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.as_posix())]


def _steps_label(x: float, _pos=None) -> str:
    """Tick label of an env-step count: 120000 -> '120K', 2000000 -> '2M'."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}K" if abs(x) >= 1e3 else f"{x:g}"


def metric_names(metric: str) -> list[str]:
    """``metric`` and the names older runs logged it under (flat names before the ``train/``,
    ``time/`` and ``eval/`` folders), or the other way round.

    Example:
        >>> metric_names("eval/success/fourroom"), metric_names("landmarks")
        (['eval/success/fourroom', 'eval_success'], ['landmarks', 'train/landmarks'])
    """
    if metric == "eval_success":
        return [metric, "eval/success"]
    if metric == "eval/success" or metric.startswith("eval/success/"):
        return [metric, "eval_success"]
    if metric.startswith("train/"):
        return [metric, metric[len("train/"):]]
    if metric == "time/fps":
        return [metric, "fps"]
    if "/" not in metric:
        return [metric, "time/fps" if metric == "fps" else f"train/{metric}"]
    return [metric]


def _in_scalars(scalars: Path, name: str) -> Path | None:
    """``scalars/<name>.csv``, or the one CSV in the folder ``scalars/<name>/`` (one level)."""
    f = scalars / f"{name}.csv"
    if f.is_file():
        return f
    folder = scalars / name
    if folder.is_dir():
        csvs = sorted(folder.glob("*.csv"))
        if len(csvs) == 1:
            return csvs[0]
        if csvs:
            raise SystemExit(f"{folder} holds {len(csvs)} metrics ({', '.join(c.stem for c in csvs)}): name one, "
                             f"e.g. --metric {name}/{csvs[0].stem}")
    return None


def metric_file(run: Path, metric: str) -> Path | None:
    """``run/log/scalars/<metric>.csv`` (the SFL recipes) or ``run/scalars/<metric>.csv`` (MSS),
    under ``metric``'s name or an older one (:func:`metric_names`)."""
    for name in metric_names(metric):
        for scalars in (run / "log" / "scalars", run / "scalars"):
            f = _in_scalars(scalars, name)
            if f is not None:
                return f
    return None


def find_runs(path: Path, metric: str) -> list[Path]:
    """The runs at or below ``path`` with a log of ``metric``: the folders holding
    ``log/scalars/`` (or ``scalars/``) with that metric, in natural order (seed2 before seed10)."""
    path = Path(path)
    folders = [path / "scalars"] if (path / "scalars").is_dir() else []
    runs = set()
    for scalars in [*folders, *path.rglob("scalars")]:
        if not scalars.is_dir():
            continue
        run = scalars.parent.parent if scalars.parent.name == "log" else scalars.parent
        if metric_file(run, metric) is not None:
            runs.add(run)
    return sorted(runs, key=_natural)


def label_of(run: Path) -> str:
    """The group of a run: ``<layout>`` for ``.../<layout>/seed<k>``, ``<name>`` for a folder
    ``<name>_seed<k>``, else the folder's own name."""
    run = run.resolve()
    if re.fullmatch(r"seed\d+", run.name):
        return run.parent.name
    m = re.fullmatch(r"(.+?)[_-]seed\d+", run.name)
    return m.group(1) if m else run.name


def load_groups(paths: list[Path], metric: str) -> dict[str, dict[str, Series]]:
    """``{label: {run name: (steps, values)}}`` for the runs at or below ``paths``, in order."""
    groups: dict[str, dict[str, Series]] = {}
    for path in paths:
        runs = find_runs(Path(path), metric)
        if not runs:
            raise SystemExit(f"no log of {metric!r} (log/scalars/{metric}.csv) at or below {path}: "
                             "is it a run folder, and does its run log that metric?")
        for run in runs:
            group = groups.setdefault(label_of(run), {})
            name = run.name
            if name in group:  # the same label from two folders: keep both, distinguishable
                name = str(run)
            group[name] = read_scalar_csv(metric_file(run, metric))
    return groups


def mean_curve(series: dict[str, Series]) -> Series:
    """The mean over runs at the steps every run logged (empty if they share none)."""
    common = set.intersection(*(set(steps) for steps, _ in series.values())) if series else set()
    steps = sorted(common)
    lookup = [dict(zip(s, v)) for s, v in series.values()]
    return steps, [sum(d[t] for d in lookup) / len(lookup) for t in steps]


def plot_groups(groups: dict[str, dict[str, Series]], out: Path, *, title: str | None = None,
                scale: float = 100.0, ylabel: str = "success (%)", ylim: tuple[float, float] | None = (0, 100)) -> Path:
    """One panel per group (thin line per run, thick mean), written to ``out`` (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    n = len(groups)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False, sharey=True)
    for ax, (label, series) in zip(axes[0], groups.items()):
        for steps, values in series.values():
            ax.plot(steps, [scale * v for v in values], color="tab:blue", linewidth=0.8, alpha=0.35)
        m_steps, m_values = mean_curve(series)
        if m_steps:
            ax.plot(m_steps, [scale * v for v in m_values], color="tab:blue", linewidth=2.5,
                    label=f"mean of {len(series)} run{'s' if len(series) > 1 else ''}")
            ax.legend(loc="lower right", fontsize=8)
        ax.set_title(label)
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(FuncFormatter(_steps_label))
        ax.grid(alpha=0.3)
        if ylim is not None:
            ax.set_ylim(*ylim)
    axes[0][0].set_ylabel(ylabel)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="run folders, or folders holding them (e.g. runs/curves/fourroom with seed<k>/ inside)")
    p.add_argument("--metric", default="eval/success",
                   help="the CSVLogger scalar to plot (default eval/success: the evaluation success of a run's "
                        "one level; older runs' eval_success too)")
    p.add_argument("--out", type=Path, required=True, help="the image to write, e.g. docs/images/curves_minigrid.png")
    p.add_argument("--title", default=None)
    p.add_argument("--scale", type=float, default=100.0, help="multiply values by this (default 100: fraction -> %%)")
    p.add_argument("--ylabel", default="success (%)")
    p.add_argument("--no-ylim", action="store_true", help="let the y axis fit the data instead of 0-100")
    args = p.parse_args(argv)
    groups = load_groups(args.runs, args.metric)
    out = plot_groups(groups, args.out, title=args.title, scale=args.scale, ylabel=args.ylabel,
                      ylim=None if args.no_ylim else (0, 100))
    for label, series in groups.items():
        steps, mean = mean_curve(series)
        last = f"{args.scale * mean[-1]:.1f} at {steps[-1]} env steps" if steps else "no common steps"
        print(f"{label}: {len(series)} run{'s' if len(series) > 1 else ''}, mean {last}")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
