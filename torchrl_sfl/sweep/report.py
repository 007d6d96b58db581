"""The table of a finished (or partly finished) sweep, read from its run folders.

Cells that differ only in their ``seed`` form one row per evaluation level (``fourroom``,
``multiroom-3``; ViZDoom's ``easy`` / ``medium`` / ``hard``): the success rate of each seed,
their mean and standard error over seeds (:func:`torchrl_sfl.evaluation.mean_se`, the papers'
``std(ddof=1) / sqrt(n)``; a single seed has no SE). Written as markdown and JSON.

Example:
    >>> from torchrl_sfl.sweep.grid import expand
    >>> cells = expand({"layout": ["fourroom"], "seed": [0, 1]})
    >>> rows = aggregate([(cells[0], {"layout": "fourroom", "seed": 0, "success": 0.5, "env_steps": 10}),
    ...                   (cells[1], {"layout": "fourroom", "seed": 1, "success": 0.7, "env_steps": 10})])
    >>> rows[0]["level"], round(rows[0]["mean"], 3), round(rows[0]["se"], 3), rows[0]["seeds"]
    ('fourroom', 0.6, 0.1, ['0', '1'])
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from torchrl_sfl.agents.checkpoint import atomic_write_text
from torchrl_sfl.evaluation import format_mean_se, mean_se
from torchrl_sfl.sweep.grid import Cell, format_value

__all__ = ["aggregate", "levels_of", "to_markdown", "write_report"]


def levels_of(result: dict) -> dict[str, float]:
    """Success per level of one run's ``result.json``: ViZDoom's ``success`` is a mapping of levels;
    MiniGrid's (SFL, MSS) one rate, of the level named by its ``layout``."""
    success = result.get("success")
    if isinstance(success, dict):
        return {str(k): float(v) for k, v in success.items()}
    return {str(result.get("layout", "success")): float(success)}


def _group(cell: Cell) -> tuple:
    return (cell.recipe, *((k, format_value(v)) for k, v in cell.values if k not in ("seed", "agent", "env")))


def aggregate(entries: Sequence[tuple[Cell, dict | None]]) -> list[dict]:
    """One row per (cells alike but for the seed, level): ``recipe``, ``axes``, ``level``,
    ``seeds``, ``success`` (per seed), ``mean``, ``se``, ``env_steps`` (per seed), ``missing``
    (the seeds without a result yet)."""
    groups: dict[tuple, dict] = {}
    for cell, result in entries:
        g = groups.setdefault(_group(cell), {"cell": cell, "runs": [], "missing": []})
        seed = format_value(cell.axes["seed"]) if "seed" in cell.axes else None
        if result is None:
            g["missing"].append(seed)
        else:
            g["runs"].append((seed if seed is not None else str(result.get("seed")), result))
    rows = []
    for key, g in groups.items():
        cell = g["cell"]
        axes = {k: format_value(v) for k, v in cell.values if k not in ("seed", "agent", "env")}
        levels = list(dict.fromkeys(lv for _, r in g["runs"] for lv in levels_of(r)))
        if not levels:
            rows.append({"recipe": cell.recipe, "axes": axes, "level": None, "seeds": [], "success": [],
                         "mean": float("nan"), "se": float("nan"), "env_steps": [], "missing": g["missing"]})
        for level in levels:
            runs = [(s, r) for s, r in g["runs"] if level in levels_of(r)]
            values = [levels_of(r)[level] for _, r in runs]
            mean, se = mean_se(values)
            rows.append({"recipe": cell.recipe, "axes": axes, "level": level, "seeds": [s for s, _ in runs],
                         "success": values, "mean": mean, "se": se,
                         "env_steps": [r.get("env_steps") for _, r in runs], "missing": g["missing"]})
    return rows


def to_markdown(rows: Sequence[dict]) -> str:
    """The rows as a markdown table (success in %, mean ± SE over seeds)."""
    axis_names = list(dict.fromkeys(k for r in rows for k in r["axes"]))
    head = ["recipe", *axis_names, "level", "seeds", "success % (mean ± SE)", "per seed %", "env steps",
            "missing seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        per_seed = ", ".join(f"{s}: {100 * v:.0f}" for s, v in zip(r["seeds"], r["success"])) or "-"
        steps = sorted({s for s in r["env_steps"] if s is not None})
        cells = [r["recipe"], *(r["axes"].get(k, "") for k in axis_names), r["level"] or "-", str(len(r["seeds"])),
                 format_mean_se(r["mean"], r["se"]) if r["seeds"] else "-", per_seed,
                 ", ".join(str(s) for s in steps) or "-", ", ".join(str(m) for m in r["missing"]) or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    return x


def write_report(storage: str | Path, entries: Sequence[tuple[Cell, dict | None]], *, folders: Sequence[str] = (),
                 extra: dict | None = None) -> tuple[Path, Path, str]:
    """Write ``<storage>/sweep_results.md`` and ``.json``; returns their paths and the markdown table."""
    storage = Path(storage)
    rows = aggregate(entries)
    table = to_markdown(rows)
    done = sum(r is not None for _, r in entries)
    md = (f"# Sweep results\n\n{done} of {len(entries)} trials finished; success in % of the evaluation episodes, "
          f"mean ± standard error over seeds (one value: no SE).\n\n{table}\n")
    storage.mkdir(parents=True, exist_ok=True)
    md_path, json_path = storage / "sweep_results.md", storage / "sweep_results.json"
    atomic_write_text(md, md_path)
    payload = {"rows": rows, "trials": [{"folder": f, "cell": c.axes, "done": r is not None}
                                        for f, (c, r) in zip(folders or [c.name for c, _ in entries], entries)],
               **(extra or {})}
    atomic_write_text(json.dumps(_jsonable(payload), indent=2, default=str) + "\n", json_path)
    return md_path, json_path, table


def write_curves(storage: str | Path, cells: Sequence[Cell]) -> Path | None:
    """``<storage>/sweep_curves.png``: learning curves of the grid, a panel per row group of the
    table (cells alike but for the seed), a thin line per seed and the mean, per evaluation
    level (:func:`torchrl_sfl.plotting.curves.load_curves` of each cell's run folder, drawn by
    ``plot_curves`` as ``torchrl-sfl plot curves`` draws them); None when no cell has logged an
    evaluation yet. Written to a temporary name first, then moved into place.
    """
    from torchrl_sfl.plotting.curves import load_curves, plot_curves

    storage = Path(storage)
    curves: dict = {}
    for cell in cells:
        try:
            found = load_curves([storage / cell.name])
        except FileNotFoundError:
            continue
        group = " ".join([cell.recipe, *(f"{k}={v}" for k, v in _group(cell)[1:])])
        seed = cell.label(without=[k for k in cell.axes if k != "seed"])
        for by_metric in found.values():
            for metric, series in by_metric.items():
                for values in series.values():
                    curves.setdefault(group, {}).setdefault(metric, {})[seed] = values
    if not curves:
        return None
    out = storage / "sweep_curves.png"
    plot_curves(curves, storage / ".sweep_curves.tmp.png", title=f"sweep {storage.name}").replace(out)
    return out
