"""Learning curves: evaluation success (or any logged scalar) against env steps, headless.

Reads the scalar logs that the examples write with torchrl's ``CSVLogger``: one file per
metric, ``<run>/log/scalars/<metric>.csv``, one ``step,value`` line per logged point and no
header. A metric may name a sub-path: ``CSVLogger`` writes a nested name such as
``eval/success/easy`` as ``scalars/eval/success/easy.csv``. A log at
``<run>/scalars/<metric>.csv`` (CSVLogger's ``<log_dir>/<exp_name>/scalars/``, as the MSS
example writes it) is read too.

Metric names:

* ``eval/success/<level>``: the success rate of one evaluation level (TorchRL-style nested
  names; ``train/...`` and ``time/...`` scalars sit beside them);
* ``eval_success``: the success rate that ``examples/sfl_minigrid.py`` logs when
  ``--eval-interval N`` is set (one level, the layout's task);
* ``eval/success_rate``: the MSS example's success rate.

A metric may hold ``*`` (``eval/success/*``: every level found). By default
(:data:`DEFAULT_METRICS`) every ``eval/success/*`` level found is drawn; runs without one fall
back to ``eval_success``, then ``eval/success_rate``.

Runs are grouped by a label: the parent folder's name for a run folder named ``seed<k>``
(``runs/curves/<layout>/seed<k>`` gives the label ``<layout>``), ``<name>`` for a folder
``<name>_seed<k>``, the folder's own name otherwise. A folder that is no run itself stands
for all the runs below it. Each group gets one panel, each metric (level) one colour in it:
every run as a thin line, their mean (at the steps all of them logged) as a thick one.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> root = Path(tempfile.mkdtemp())
    >>> for k, v in ((0, "0.5"), (1, "1.0")):
    ...     f = root / "fourroom" / f"seed{k}" / "log" / "scalars" / "eval" / "success" / "easy.csv"
    ...     f.parent.mkdir(parents=True)
    ...     _ = f.write_text(f"1000,0.0\\n2000,{v}\\n")
    >>> curves = load_curves([root])
    >>> list(curves), list(curves["fourroom"])
    (['fourroom'], ['eval/success/easy'])
    >>> mean_curve(curves["fourroom"]["eval/success/easy"])
    ([1000, 2000], [0.0, 0.75])
    >>> plot_curves(curves, root / "curves.png").name
    'curves.png'

Command (``python -m torchrl_sfl.plotting curves``; ``benchmarks/plot_learning_curves.py`` is
the same with one ``--metric``)::

    python -m torchrl_sfl.plotting curves runs/curves/fourroom runs/curves/multiroom-3 \\
        --out docs/images/curves_minigrid.png --title "SFL on MiniGrid"
"""

from __future__ import annotations

import fnmatch
import os
import re
from pathlib import Path
from typing import Sequence

__all__ = [
    "DEFAULT_METRICS",
    "Series",
    "read_scalar_csv",
    "metric_file",
    "metric_names",
    "find_runs",
    "run_metrics",
    "label_of",
    "load_groups",
    "load_curves",
    "mean_curve",
    "plot_groups",
    "plot_curves",
    "curves_figure_size",
    "summary_lines",
]

#: ``(steps, values)`` of one run's metric, sorted by step.
Series = tuple[list[int], list[float]]
#: ``{group label: {metric: {run name: series}}}``
Curves = dict[str, dict[str, dict[str, Series]]]

#: The metrics drawn when none is asked, in order of preference: every evaluation level of the
#: TorchRL-style names, else the MiniGrid example's ``eval_success``, else the MSS example's.
DEFAULT_METRICS = ("eval/success/*", "eval_success", "eval/success_rate")

#: Figure size per panel (inches) and resolution of :func:`plot_curves`.
PANEL_SIZE = (4.2, 3.4)
DPI = 120


def read_scalar_csv(path: str | os.PathLike) -> Series:
    """The ``(steps, values)`` of one CSVLogger scalar file, sorted by step.

    A step logged twice (a resumed run logs again from its checkpoint) keeps its last value.

    Raises:
        ValueError: a line that is not ``step,value``, named by file and line number.

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "eval_success.csv"
        >>> _ = f.write_text("2048,0.5\\n1024,0.0\\n2048,0.75\\n")
        >>> read_scalar_csv(f)
        ([1024, 2048], [0.0, 0.75])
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


def _scalar_dirs(run: Path) -> list[Path]:
    """Where a run's CSVLogger scalars may lie: ``run/log/scalars`` (the SFL examples) or ``run/scalars``."""
    return [run / "log" / "scalars", run / "scalars"]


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
            raise ValueError(f"{folder} holds {len(csvs)} metrics ({', '.join(c.stem for c in csvs)}): name one, "
                             f"e.g. --metric {name}/{csvs[0].stem}")
    return None


def metric_file(run: str | os.PathLike, metric: str) -> Path | None:
    """``run/log/scalars/<metric>.csv`` (the SFL recipes) or ``run/scalars/<metric>.csv`` (MSS),
    under ``metric``'s name or an older one (:func:`metric_names`); a metric naming a folder
    of one CSV (``eval/success`` of a MiniGrid run) is that CSV; ``None`` if none.

    Raises:
        ValueError: the metric names a folder of several CSVs (name one of them).
    """
    for name in metric_names(metric):
        for d in _scalar_dirs(Path(run)):
            f = _in_scalars(d, name)
            if f is not None:
                return f
    return None


def run_metrics(run: str | os.PathLike, pattern: str) -> list[str]:
    """The metrics of one run whose name matches ``pattern`` (``*`` matches within one name
    part: ``eval/success/*`` gives ``eval/success/easy``, not ``eval/success/easy/x``), in
    natural order.

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> for level in ("hard", "easy"):
        ...     f = run / "log" / "scalars" / "eval" / "success" / f"{level}.csv"
        ...     f.parent.mkdir(parents=True, exist_ok=True)
        ...     _ = f.write_text("1,0.5\\n")
        >>> run_metrics(run, "eval/success/*")
        ['eval/success/easy', 'eval/success/hard']
    """
    run = Path(run)
    if "*" not in pattern and "?" not in pattern:
        return [pattern] if metric_file(run, pattern) is not None else []
    found: set[str] = set()
    depth = pattern.count("/")
    for d in _scalar_dirs(run):
        if not d.is_dir():
            continue
        for f in d.rglob("*.csv"):
            name = f.relative_to(d).with_suffix("").as_posix()
            if name.count("/") == depth and fnmatch.fnmatchcase(name, pattern):
                found.add(name)
    return sorted(found, key=lambda m: _natural(Path(m)))


def _run_of(csv: Path, metric: str) -> Path:
    scalars = csv
    for _ in metric.split("/"):  # the metric may name a sub-path (the MSS example's "eval/success_rate")
        scalars = scalars.parent
    folder = scalars.parent
    return folder.parent if folder.name == "log" else folder


def find_runs(path: str | os.PathLike, metric: str) -> list[Path]:
    """The runs at or below ``path`` with a log of ``metric`` (a name, or a pattern with ``*``):
    the folders holding ``log/scalars/<metric>.csv`` (or ``scalars/<metric>.csv``), in natural
    order (seed2 before seed10)."""
    path = Path(path)
    glob = "*" in metric or "?" in metric
    # a plain name is also found under its older names, and as a folder of one CSV (metric_file)
    patterns = [metric] if glob else [p for n in metric_names(metric) for p in (n, n + "/*")]
    csvs = list(path.rglob("*.csv"))
    runs: set[Path] = set()
    for pattern in patterns:
        depth = pattern.count("/")
        for f in csvs:
            parts = f.with_suffix("").parts
            if len(parts) < depth + 2:
                continue
            name = "/".join(parts[len(parts) - depth - 1 :])
            if parts[len(parts) - depth - 2] != "scalars" or not fnmatch.fnmatchcase(name, pattern):
                continue
            runs.add(_run_of(f, name))
    if glob:
        return sorted((r for r in runs if run_metrics(r, metric)), key=_natural)
    return sorted((r for r in runs if metric_file(r, metric) is not None), key=_natural)


def label_of(run: str | os.PathLike) -> str:
    """The group of a run: ``<layout>`` for ``.../<layout>/seed<k>``, ``<name>`` for a folder
    ``<name>_seed<k>``, else the folder's own name.

    Example:
        >>> label_of("runs/curves/fourroom/seed3"), label_of("logs/mss_fourroom_seed1")
        ('fourroom', 'mss_fourroom')
    """
    run = Path(run).resolve()
    if re.fullmatch(r"seed\d+", run.name):
        return run.parent.name
    m = re.fullmatch(r"(.+?)[_-]seed\d+", run.name)
    return m.group(1) if m else run.name


def _no_log_error(path: Path, metrics: Sequence[str]) -> FileNotFoundError:
    if not path.exists():
        return FileNotFoundError(f"{path} does not exist: pass a run folder (the --out of examples/sfl_minigrid.py, "
                                 "or a seed<k> folder of examples/sfl_vizdoom.py) or a folder holding run folders")
    shown = " or ".join(repr(m) for m in metrics)
    files = " or ".join(f"log/scalars/{m}.csv" for m in metrics)
    return FileNotFoundError(
        f"no log of {shown} ({files}) at or below {path}: was the run trained with an evaluation interval "
        "(examples/sfl_minigrid.py --eval-interval N)? Pass --metric NAME to plot another scalar "
        "(the names are the paths of the CSV files under <run>/log/scalars/, without .csv)"
    )


def load_groups(paths: Sequence[str | os.PathLike], metric: str) -> dict[str, dict[str, Series]]:
    """``{label: {run name: (steps, values)}}`` of one metric for the runs at or below ``paths``, in order.

    Raises:
        FileNotFoundError: a path with no run logging ``metric`` (naming the path, the file
            looked for and the fix).
    """
    groups: dict[str, dict[str, Series]] = {}
    for path in paths:
        runs = find_runs(Path(path), metric)
        if not runs:
            raise _no_log_error(Path(path), [metric])
        for run in runs:
            group = groups.setdefault(label_of(run), {})
            name = run.name
            if name in group:  # the same label from two folders: keep both, distinguishable
                name = str(run)
            group[name] = read_scalar_csv(metric_file(run, run_metrics(run, metric)[0]))
    return groups


def load_curves(paths: Sequence[str | os.PathLike], metrics: Sequence[str] | None = None) -> Curves:
    """``{label: {metric: {run name: (steps, values)}}}`` for the runs at or below ``paths``.

    Args:
        paths: run folders, or folders holding them.
        metrics: metric names or patterns (``eval/success/*``), all drawn; ``None``: the first
            of :data:`DEFAULT_METRICS` that a path's runs log (every ``eval/success/*`` level,
            else ``eval_success``, else ``eval/success_rate``).

    Raises:
        FileNotFoundError: a path that does not exist or holds no run logging the metrics.

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp()) / "fourroom_seed0"
        >>> (run / "log" / "scalars").mkdir(parents=True)
        >>> _ = (run / "log" / "scalars" / "eval_success.csv").write_text("512,0.25\\n")
        >>> load_curves([run])
        {'fourroom': {'eval_success': {'fourroom_seed0': ([512], [0.25])}}}
    """
    curves: Curves = {}
    for path in paths:
        path = Path(path)
        choices = list(metrics) if metrics else list(DEFAULT_METRICS)
        found = False
        for pattern in choices:
            runs = find_runs(path, pattern)
            if not runs:
                continue
            found = True
            for run in runs:
                group = curves.setdefault(label_of(run), {})
                for metric in run_metrics(run, pattern):
                    series = group.setdefault(metric, {})
                    name = run.name if run.name not in series else str(run)
                    series[name] = read_scalar_csv(metric_file(run, metric))
            if not metrics:
                break  # the defaults: the first that this path logs
        if not found:
            raise _no_log_error(path, choices)
    return curves


def mean_curve(series: dict[str, Series]) -> Series:
    """The mean over runs at the steps every run logged (empty if they share none).

    Example:
        >>> mean_curve({"seed0": ([1, 2, 3], [0.0, 0.5, 1.0]), "seed1": ([2, 3], [1.0, 1.0])})
        ([2, 3], [0.75, 1.0])
    """
    common = set.intersection(*(set(steps) for steps, _ in series.values())) if series else set()
    steps = sorted(common)
    lookup = [dict(zip(s, v)) for s, v in series.values()]
    return steps, [sum(d[t] for d in lookup) / len(lookup) for t in steps]


def _level_name(metric: str, metrics: Sequence[str]) -> str:
    """What the legend calls a metric: the level of ``eval/success/<level>``, else the name."""
    if len(metrics) == 1:
        return ""
    parts = metric.split("/")
    if len(parts) >= 3 and parts[0] == "eval" and parts[1] == "success":
        return "/".join(parts[2:])
    return metric


def curves_figure_size(n_panels: int, *, dpi: int = DPI) -> tuple[int, int]:
    """``(width, height)`` in pixels of a :func:`plot_curves` picture with ``n_panels`` groups.

    Example:
        >>> curves_figure_size(2)
        (1008, 408)
    """
    return round(PANEL_SIZE[0] * n_panels * dpi), round(PANEL_SIZE[1] * dpi)


def plot_curves(
    curves: Curves,
    out: str | os.PathLike,
    *,
    title: str | None = None,
    scale: float = 100.0,
    ylabel: str = "success (%)",
    ylim: tuple[float, float] | None = (0, 100),
    dpi: int = DPI,
) -> Path:
    """One panel per group, one colour per metric (level): a thin line per run, a thick mean.

    The picture is ``curves_figure_size(len(curves), dpi=dpi)`` pixels (matplotlib's Agg
    backend; nothing is shown).

    Args:
        curves: :func:`load_curves`'s result.
        out: the image to write (PNG, or any format matplotlib writes); folders are made.
        title: the figure's title.
        scale: values are multiplied by it (100: a fraction as a percentage).
        ylabel: the y axis label.
        ylim: the y range; ``None`` fits the data.
        dpi: resolution.

    Returns:
        ``out`` as a ``Path``.

    Raises:
        ValueError: ``curves`` is empty.
    """
    if not curves:
        raise ValueError("curves is empty: nothing to plot (load_curves finds the runs)")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    n = len(curves)
    fig, axes = plt.subplots(1, n, figsize=(PANEL_SIZE[0] * n, PANEL_SIZE[1]), squeeze=False, sharey=True)
    for ax, (label, by_metric) in zip(axes[0], curves.items()):
        metrics = list(by_metric)
        for k, (metric, series) in enumerate(by_metric.items()):
            color = f"C{k % 10}"
            for steps, values in series.values():
                ax.plot(steps, [scale * v for v in values], color=color, linewidth=0.8, alpha=0.35)
            m_steps, m_values = mean_curve(series)
            if m_steps:
                level = _level_name(metric, metrics)
                runs = f"mean of {len(series)} run{'s' if len(series) > 1 else ''}"
                ax.plot(m_steps, [scale * v for v in m_values], color=color, linewidth=2.5,
                        label=f"{level}: {runs}" if level else runs)
        if ax.get_legend_handles_labels()[0]:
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
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_groups(groups: dict[str, dict[str, Series]], out: str | os.PathLike, *, title: str | None = None,
                scale: float = 100.0, ylabel: str = "success (%)",
                ylim: tuple[float, float] | None = (0, 100)) -> Path:
    """:func:`plot_curves` of one metric (:func:`load_groups`'s result): one panel per group."""
    return plot_curves({label: {"metric": series} for label, series in groups.items()}, out, title=title,
                       scale=scale, ylabel=ylabel, ylim=ylim)


def summary_lines(curves: Curves, *, scale: float = 100.0) -> list[str]:
    """One line per group and metric: its runs and the mean's last point.

    Example:
        >>> summary_lines({"fourroom": {"eval_success": {"seed0": ([512], [0.25])}}})
        ['fourroom: 1 run, mean 25.0 at 512 env steps']
    """
    lines = []
    for label, by_metric in curves.items():
        for metric, series in by_metric.items():
            steps, mean = mean_curve(series)
            last = f"{scale * mean[-1]:.1f} at {steps[-1]} env steps" if steps else "no common steps"
            level = _level_name(metric, list(by_metric))
            name = f"{label} {level}" if level else label
            lines.append(f"{name}: {len(series)} run{'s' if len(series) > 1 else ''}, mean {last}")
    return lines
