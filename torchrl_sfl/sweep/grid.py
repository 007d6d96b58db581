"""The grid of a sweep: axes (any ``torchrl-sfl train`` flag) crossed into cells, each cell a
``torchrl-sfl train`` command line with its own deterministic run folder.

A grid is given by repeated ``--axis NAME=V1,V2`` flags, a grid file (JSON, or YAML when PyYAML
is installed), or both (an ``--axis`` replaces the file's axis of the same name)::

    {"axes": {"layout": ["fourroom", "multiroom"], "seed": [0, 1, 2], "n_add": [3000, 4000]},
     "args": ["--frames", "20000", "--eval-episodes", "20"]}

An axis ``NAME`` is the flag ``--NAME`` of ``torchrl-sfl train`` (underscores become dashes:
``n_add`` is ``--n-add``): ``agent`` and ``env`` choose the recipe, ``layout``, ``num_rooms``,
``seed``, ``preset``, ``protocol`` and every config field are options of the recipes. ``args``
(and what follows ``--`` on the command line) are passed to every cell unchanged.

Example:
    >>> cells = expand({"layout": ["fourroom", "multiroom"], "seed": [0, 1]}, ["--frames", "512"])
    >>> [c.name for c in cells][:2]  # doctest: +ELLIPSIS
    ['sfl-minigrid/layout=fourroom,seed=0-...', 'sfl-minigrid/layout=fourroom,seed=1-...']
    >>> cells[0].train_argv
    ['--layout', 'fourroom', '--seed', '0', '--frames', '512']
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["Cell", "expand", "load_grid", "parse_axis", "format_value", "RESERVED"]

#: flags a sweep sets itself (the run folder, a log without bars) or must never pass (``--fresh``
#: would throw a retried trial's checkpoint away; ViZDoom's ``--seeds``: use a ``seed`` axis)
RESERVED = ("--out", "--log-dir", "--fresh", "--seeds", "--no-progress", "--help", "-h")


def format_value(value: Any) -> str:
    """An axis value as the recipes read it: ``True`` -> ``true``, ``None`` -> ``none``,
    a list or tuple as a tuple literal (``(512, 256)``), anything else ``str``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, (list, tuple)):
        return repr(tuple(value))
    return str(value)


def parse_axis(text: str) -> tuple[str, list[str]]:
    """``--axis NAME=V1,V2,...`` as ``(name, values)`` (values kept as text; a value holding a
    comma, such as ``(512, 256)``, goes in a grid file).

    Raises:
        ValueError: no ``=``, an empty name or no value.

    Example:
        >>> parse_axis("seed=0,1,2")
        ('seed', ['0', '1', '2'])
    """
    name, sep, values = text.partition("=")
    name = name.strip().lstrip("-").replace("-", "_")
    items = [v.strip() for v in values.split(",") if v.strip()]
    if not sep or not name or not items:
        raise ValueError(f"--axis {text!r}: write NAME=V1,V2,... (e.g. --axis seed=0,1,2 or --axis layout=fourroom)")
    return name, items


def load_grid(path: str | Path) -> tuple[dict[str, list], list[str]]:
    """A grid file's ``axes`` (name -> list of values) and ``args`` (a list, or one string split
    as a shell would). JSON, or YAML (``.yaml`` / ``.yml``, needs PyYAML).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a mapping with ``axes`` (and optionally ``args``), or an unknown key.
    """
    import shlex

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--grid {path}: no such file")
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ModuleNotFoundError:
            raise ValueError(f"--grid {path}: reading YAML needs PyYAML (pip install pyyaml; Ray brings it), "
                             "or write the grid as JSON") from None
        data = yaml.safe_load(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"--grid {path}: not JSON ({e}); a .yaml / .yml file is read as YAML") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("axes", {}), Mapping):
        raise ValueError(f"--grid {path}: expected a mapping {{'axes': {{NAME: [values]}}, 'args': [...]}}")
    unknown = sorted(set(data) - {"axes", "args"})
    if unknown:
        raise ValueError(f"--grid {path}: unknown keys {unknown}; a grid file holds 'axes' and 'args'")
    axes = {str(k).lstrip("-").replace("-", "_"): (list(v) if isinstance(v, (list, tuple)) else [v])
            for k, v in data.get("axes", {}).items()}
    args = data.get("args", [])
    args = shlex.split(args) if isinstance(args, str) else [str(a) for a in args]
    return axes, args


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", text).strip("_") or "_"


@dataclass(frozen=True)
class Cell:
    """One cell of the grid: its axis values and the fixed arguments of every cell.

    Attributes:
        values: axis name -> value, in the grid's axis order.
        args: the arguments every cell passes (``--frames 20000``).
    """

    values: tuple[tuple[str, Any], ...]
    args: tuple[str, ...] = ()

    @property
    def axes(self) -> dict[str, Any]:
        return dict(self.values)

    @property
    def agent(self) -> str:
        return str(self._flag_value("agent", "sfl"))

    @property
    def env(self) -> str:
        return str(self._flag_value("env", "minigrid"))

    @property
    def recipe(self) -> str:
        """``sfl-minigrid``, ``sfl-vizdoom``, ``mss-minigrid``."""
        return f"{self.agent}-{self.env}"

    def _flag_value(self, name: str, default: Any) -> Any:
        if name in self.axes:
            return self.axes[name]
        flag = "--" + name
        for i, a in enumerate(self.args):
            if a == flag and i + 1 < len(self.args):
                return self.args[i + 1]
            if a.startswith(flag + "="):
                return a.split("=", 1)[1]
        return default

    @property
    def train_argv(self) -> list[str]:
        """The ``torchrl-sfl train`` arguments of the cell, without its run folder."""
        argv = []
        for name, value in self.values:
            argv += ["--" + name.replace("_", "-"), format_value(value)]
        return argv + list(self.args)

    @property
    def key(self) -> str:
        """A hash of the cell's command line: the suffix that keeps folder names distinct."""
        return hashlib.sha1(json.dumps(self.train_argv).encode()).hexdigest()[:8]

    @property
    def name(self) -> str:
        """The run folder under the storage: ``<recipe>/<axis>=<value>,...-<key>`` (deterministic:
        the same cell always lands in the same folder, so a rerun finds its checkpoint)."""
        label = ",".join(f"{k}={_safe(format_value(v))}" for k, v in self.values if k not in ("agent", "env"))
        return f"{self.recipe}/{(label or 'default')[:150]}-{self.key}"

    def label(self, *, without: Sequence[str] = ()) -> str:
        """``layout=fourroom seed=0`` (for messages)."""
        return " ".join(f"{k}={format_value(v)}" for k, v in self.values if k not in without) or "(no axes)"


def expand(axes: Mapping[str, Sequence[Any]], args: Sequence[str] = ()) -> list[Cell]:
    """Every combination of the axes' values (the last axis varies fastest), as cells.

    Raises:
        ValueError: an axis without values, a repeated value, or a flag a sweep sets itself.
    """
    for name, values in axes.items():
        if not values:
            raise ValueError(f"axis {name!r} has no values")
        texts = [format_value(v) for v in values]
        if len(set(texts)) != len(texts):
            raise ValueError(f"axis {name!r} repeats a value: {texts}")
    flags = ["--" + n.replace("_", "-") for n in axes] + [a.split("=", 1)[0] for a in args if a.startswith("-")]
    bad = sorted({f for f in flags if f in RESERVED})
    if bad:
        raise ValueError(f"{', '.join(bad)}: set by the sweep itself (each cell's run folder is under --storage; "
                         "a retried trial resumes its checkpoint, so --fresh is refused; use a seed axis, not --seeds)")
    names = list(axes)
    return [Cell(tuple(zip(names, combo)), tuple(str(a) for a in args))
            for combo in itertools.product(*(list(axes[n]) for n in names))]
