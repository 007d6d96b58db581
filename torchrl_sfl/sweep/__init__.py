"""Sweeps on Ray: a grid of ``torchrl-sfl train`` runs (recipe x layouts or maps x seeds x any
config field), each cell a training-plus-evaluation trial in its own run folder, retried and
resumed from its checkpoint when its worker dies, and a success table over seeds at the end.

``torchrl-sfl sweep ...`` / ``python -m torchrl_sfl.sweep ...`` (see :mod:`torchrl_sfl.sweep.__main__`
and ``docs/sweep.md``). Ray is an optional dependency: ``pip install 'torchrl-sfl[ray]'``.
"""

from torchrl_sfl.sweep.grid import Cell, expand, load_grid, parse_axis
from torchrl_sfl.sweep.report import aggregate, to_markdown, write_curves, write_report
from torchrl_sfl.sweep.trial import Trial, prepare, run_trial

__all__ = ["Cell", "Trial", "aggregate", "expand", "load_grid", "parse_axis", "prepare", "run_trial", "to_markdown",
           "write_curves", "write_report"]
