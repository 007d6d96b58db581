"""The landmark graph of a trained run over its map (supplement figures 12-15 of Hoang et al., 2021).

Landmarks are drawn at their true positions (ground truth, kept for pictures only: MiniGrid's
agent cell in the stored observation, ViZDoom's recorded pose or the oracle's observation),
coloured by how often the agent was localised at them (``graph.visits``, log scale). Edges are
the graph's adjacency, drawn once per landmark pair (either direction), their width growing
with the transitions recorded between the two landmarks and their colour one of:

* ``"success"`` (default): the traversal success estimate ``N_s / (N_s + N_f)``, with ``N_s``
  the transitions recorded between the pair (``graph.counts``, both directions: random-step
  moves from one landmark's neighbourhood to the other's, which is what forms an edge) and
  ``N_f`` the failed traversals the navigation policy reported on it (``graph.failures``, both
  directions, as decayed by every edge formation: multiplied by 0.25 under the ``"remove"``
  failure rule, 0.25 subtracted under the authors' ``"penalty"`` rule). The graph counts no
  successful planned traversals, so this is an estimate of how reliable the edge has been, not
  a measured rate; 1.0 means no failure is on record.
* ``"transitions"``: ``N_s``; ``"failures"``: ``N_f``.

Under our failure rule (``rules="ours"``, every preset's: ``failure_rule="remove"``) an edge is
left out while its decayed failure count is at least ``max_failures`` (1), so the edges drawn
carry few failures by construction; ``cut=True`` (``--cut``) also draws, dotted, the landmark pairs with recorded
transitions and failures that are not edges now (mostly the ones the failure filter cut).

Optionally one evaluation episode is drawn on top (:mod:`torchrl_sfl.plotting.episode`): its
trajectory, its first plan through the graph, the start and the goal.

Example:
    >>> import torch
    >>> counts = torch.tensor([[0.0, 3.0, 0.0], [1.0, 0.0, 2.0], [0.0, 0.0, 0.0]])
    >>> failures = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]])
    >>> adjacency = counts > 0
    >>> stats = edge_statistics(counts, failures, adjacency)
    >>> stats["pairs"].tolist(), stats["transitions"].tolist(), stats["success"].tolist()
    ([[0, 1], [1, 2]], [4.0, 2.0], [1.0, 0.5])

Command::

    python -m torchrl_sfl.plotting graph runs/sfl_minigrid --out docs/images/graph_minigrid.png --episode
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

__all__ = ["EDGE_COLOURINGS", "edge_statistics", "cut_pair_statistics", "plot_graph", "graph_figure_size"]

#: what ``plot_graph(edge_color=...)`` may colour the edges by
EDGE_COLOURINGS = ("success", "transitions", "failures")
#: figure size (inches) and resolution of :func:`plot_graph`
FIGSIZE = (7.0, 7.0)
DPI = 100


def edge_statistics(counts: torch.Tensor, failures: torch.Tensor, adjacency: torch.Tensor) -> dict[str, np.ndarray]:
    """Per landmark pair with an edge in either direction: its transitions, failures and the
    success estimate ``transitions / (transitions + failures)`` (both directions summed).

    Args:
        counts: ``(C, C)`` transition counts (``graph.counts``).
        failures: ``(C, C)`` decayed failure counts (``graph.failures``).
        adjacency: ``(C, C)`` bool edges (``graph.adjacency``).

    Returns:
        ``pairs`` ``(E, 2)`` with ``i < j``, ``transitions``, ``failures`` and ``success``
        ``(E,)`` (NaN where a pair has neither).
    """
    adj = adjacency.bool()
    und = (adj | adj.T).triu(diagonal=1)
    i, j = und.nonzero(as_tuple=True)
    n_s = (counts[i, j] + counts[j, i]).double().cpu().numpy()
    n_f = (failures[i, j] + failures[j, i]).double().cpu().numpy()
    total = n_s + n_f
    with np.errstate(invalid="ignore", divide="ignore"):
        success = np.where(total > 0, n_s / np.where(total > 0, total, 1.0), np.nan)
    return {"pairs": torch.stack([i, j], 1).cpu().numpy().reshape(-1, 2), "transitions": n_s, "failures": n_f,
            "success": success}


def cut_pair_statistics(counts: torch.Tensor, failures: torch.Tensor,
                        adjacency: torch.Tensor) -> dict[str, np.ndarray]:
    """:func:`edge_statistics` of the landmark pairs that carry transitions and failures (either
    direction) but no edge in either direction.

    Example:
        >>> counts = torch.tensor([[0.0, 3.0], [0.0, 0.0]])
        >>> failures = torch.tensor([[0.0, 1.0], [0.0, 0.0]])
        >>> cut_pair_statistics(counts, failures, torch.zeros(2, 2, dtype=torch.bool))["success"].tolist()
        [0.75]
    """
    seen = (counts + counts.T > 0) & (failures + failures.T > 0)
    cut = seen & ~(adjacency.bool() | adjacency.bool().T)
    return edge_statistics(counts, failures, cut)


def graph_figure_size(*, dpi: int = DPI) -> tuple[int, int]:
    """``(width, height)`` in pixels of a :func:`plot_graph` picture."""
    return round(FIGSIZE[0] * dpi), round(FIGSIZE[1] * dpi)


def plot_graph(
    run,
    out: str | os.PathLike,
    *,
    edge_color: str = "success",
    episode=None,
    labels: bool = False,
    cut: bool = False,
    title: str | None = None,
    dpi: int = DPI,
) -> Path:
    """Draw a trained run's landmark graph over its map and write it to ``out``.

    Args:
        run: a :class:`~torchrl_sfl.plotting.runs.TrainedRun` (:func:`~torchrl_sfl.plotting.runs.load_run`).
        out: the image to write (PNG, or any format matplotlib writes); folders are made.
        edge_color: ``"success"``, ``"transitions"`` or ``"failures"`` (see the module docs).
        episode: an :class:`~torchrl_sfl.plotting.episode.EpisodeRecord` to draw on top (its
            trajectory, its first plan, start and goal), or ``None``.
        labels: write each landmark's slot next to it.
        cut: also draw (dotted, thin) the pairs with recorded transitions and failures that
            are not edges.
        title: the title (default: map, seed, env steps, landmarks and edges).
        dpi: resolution; the picture is :func:`graph_figure_size` pixels.

    Returns:
        ``out`` as a ``Path``.

    Raises:
        ValueError: an unknown ``edge_color``.

    Example:
        >>> from torchrl_sfl.plotting.runs import load_run
        >>> run = load_run("runs/sfl_minigrid")  # doctest: +SKIP
        >>> plot_graph(run, "graph.png", edge_color="transitions")  # doctest: +SKIP
        PosixPath('graph.png')
    """
    if edge_color not in EDGE_COLOURINGS:
        raise ValueError(f"edge_color={edge_color!r}: use one of {', '.join(EDGE_COLOURINGS)}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_sfl.plotting.maps import plot_landmark_graph, plot_trajectories

    g = run.graph
    pos = run.landmark_positions()
    stats = edge_statistics(g.counts, g.failures, g.adjacency)
    fig, ax = plt.subplots(figsize=FIGSIZE)
    start = goal = None
    if episode is not None:
        start, goal = list(episode.task.start), list(episode.task.goal)
    run.world.draw(ax, start=start if start is not None else True, goal=goal if goal is not None else True)
    values = {"success": stats["success"], "transitions": stats["transitions"], "failures": stats["failures"]}
    clim = (0.0, 1.0) if edge_color == "success" else None
    label = {"success": "edge success estimate N_s / (N_s + N_f)", "transitions": "transitions N_s",
             "failures": "failures N_f (decayed)"}[edge_color]
    ev = values[edge_color]
    if edge_color == "success":
        ev = np.where(np.isnan(ev), 1.0, ev)
    plot_landmark_graph(ax, pos, stats["pairs"], weights=stats["transitions"] if len(stats["pairs"]) else None,
                        edge_values=ev if len(stats["pairs"]) else None, edge_clim=clim, edge_label=label,
                        edge_cmap="RdYlGn" if edge_color == "success" else "viridis",
                        node_values=g.visits.cpu().numpy(), node_label="visits", node_log=True, cmap="Blues",
                        node_size=45.0, labels=labels, edge_colorbar="bottom", node_colorbar="right")
    if cut:
        _draw_cut_pairs(ax, g, pos, edge_color, clim)
    if episode is not None:
        plot_trajectories(ax, [episode.positions], colors=["tab:purple"], linewidth=2.0)
        plan = episode.first_plan
        if len(plan) > 1:
            p = pos[np.asarray(plan, int)]
            ax.plot(p[:, 0], p[:, 1], "--", color="black", lw=2.2, zorder=8, label="first plan")
            ax.plot(p[-1, 0], p[-1, 1], "o", ms=14, mfc="none", mec="black", mew=2, zorder=8)
        outcome = "reached the goal" if episode.success else "did not reach the goal"
        ax.plot([], [], "-", color="tab:purple", lw=2, label=f"episode: {episode.steps} steps, {outcome}")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, fontsize=7, frameon=False)
    fig.suptitle(title or run.describe(), fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def _draw_cut_pairs(ax, g, pos: np.ndarray, edge_color: str, clim) -> None:
    """Dotted segments for the landmark pairs with transitions and failures but no edge."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    stats = cut_pair_statistics(g.counts, g.failures, g.adjacency)
    pairs = stats["pairs"]
    if not len(pairs):
        return
    keep = np.isfinite(pos[pairs[:, 0]]).all(1) & np.isfinite(pos[pairs[:, 1]]).all(1)
    values = stats[edge_color][keep]
    lo, hi = clim if clim is not None else (float(values.min()), float(values.max()) + 1e-12)
    lc = LineCollection(pos[pairs[keep]], cmap="RdYlGn" if edge_color == "success" else "viridis",
                        norm=Normalize(lo, hi), linewidths=1.2, linestyles=":", alpha=0.9, zorder=5)
    lc.set_array(values)
    ax.add_collection(lc)
    ax.plot([], [], ":", color="grey", label=f"{int(keep.sum())} pairs with failures, not edges")
