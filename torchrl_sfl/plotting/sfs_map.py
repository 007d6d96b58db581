"""SFS from one state to every place of the map (supplement figure 7 of Hoang et al., 2021).

``SFS(s, s')`` is the cosine similarity of the normalised state successor features of ``s``
and ``s'`` (:mod:`torchrl_sfl.landmarks.sfs`): high where ``s'`` is soon and often reached
from ``s`` by the random policy the SFs are learned for. The picture shades every place
``s'`` by its SFS to one source ``s``, computed now with the run's trained SF network:

* **MiniGrid**: every free cell, the agent facing ``heading`` (0: +x), doors as the layout
  starts (MultiRoom: closed). The source is a landmark (its stored observation), a cell
  ``x,y[,dir]``, or by default the task's start pose.
* **ViZDoom**: a grid of free positions every ``resolution`` map units, facing ``heading``
  degrees. With the oracle encoder (``--encoder oracle``) the observation is the pose itself
  and nothing is rendered; with a learned or pretrained encoder, which reads frames, an engine
  renders the stacked frames at each position (the first observation of an episode started
  there: one reset per position, about a millisecond each on a 3x3 maze). The source is a
  landmark, a position ``x,y[,angle]``, or by default the fixed-spawn start (else the first
  evaluation pair's start).

Landmark sources use their stored observation through the current network, not the stored
``graph.sf`` (refreshed only every ``N_update`` steps during training), so that source and
places are compared under the same network.

Example:
    >>> import numpy as np
    >>> grid = sfs_grid(np.array([[1.0, 2.0], [3.0, 1.0]]), np.array([0.5, -0.25]), (4, 3))
    >>> grid.shape, float(grid[1, 2]), float(grid[3, 1]), int(np.isnan(grid).sum())
    ((4, 3), 0.5, -0.25, 10)

Command::

    python -m torchrl_sfl.plotting sfs runs/sfl_minigrid --out sfs.png --source 1,1,0
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["SFSMap", "sfs_to_places", "sfs_grid", "plot_sfs_map", "sfs_figure_size"]

#: figure size (inches) and resolution of :func:`plot_sfs_map`
FIGSIZE = (6.5, 5.5)
DPI = 100


@dataclass
class SFSMap:
    """SFS from one source to many places.

    Attributes:
        places: ``(N, 2)`` positions (MiniGrid cells, ViZDoom map units).
        values: ``(N,)`` ``SFS(source, place)``.
        source: what the source is, in words (``"landmark 3"``, ``"cell (1, 1) facing 0"``).
        source_position: ``(2,)`` where the source is (NaN if unknown).
        heading: the heading every place was seen with.
    """

    places: np.ndarray
    values: np.ndarray
    source: str
    source_position: np.ndarray
    heading: float


def sfs_grid(places: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``(W, H)`` array indexed ``[x, y]`` holding each integer place's value (NaN elsewhere)."""
    grid = np.full(shape, np.nan)
    xy = np.asarray(places, float).round().astype(int).reshape(-1, 2)
    grid[xy[:, 0], xy[:, 1]] = np.asarray(values, float)
    return grid


def sfs_to_places(
    run,
    *,
    landmark: int | None = None,
    source: Sequence[float] | None = None,
    heading: float = 0,
    resolution: float = 32.0,
) -> SFSMap:
    """SFS from a source state to every place of the run's map, with its trained SF network.

    Args:
        run: a :class:`~torchrl_sfl.plotting.runs.TrainedRun`.
        landmark: the source is this landmark slot (its stored observation).
        source: the source is this place (MiniGrid ``(x, y[, dir])``, ViZDoom ``(x, y[, angle])``);
            default (neither given): the evaluation task's start pose.
        heading: the heading the places are seen with (MiniGrid 0..3, ViZDoom degrees).
        resolution: ViZDoom's place grid in map units (MiniGrid: every free cell).

    Returns:
        The :class:`SFSMap`.

    Raises:
        ValueError: both ``landmark`` and ``source``, a landmark slot that is not in use, or a
            source that is not a free place.
    """
    if landmark is not None and source is not None:
        raise ValueError("pass a source landmark or a source place, not both")
    world, graph = run.world, run.graph
    if landmark is not None:
        used = graph.valid.nonzero().squeeze(1).tolist()
        if not 0 <= int(landmark) < graph.capacity or not bool(graph.valid[int(landmark)]):
            raise ValueError(f"landmark {landmark} is not in use; this graph's landmarks are slots {used}")
        src_sf = run.state_sf(graph.obs[int(landmark)][None].clone())
        what = f"landmark {int(landmark)}"
        src_pos = run.landmark_positions()[int(landmark)]
    else:
        if source is None:
            source = list(world.default_task().start)
        source = list(source)
        src_heading = source[2] if len(source) > 2 else heading
        try:
            src_sf = run.state_sf(world.observations([source[:2]], heading=src_heading))
        except ValueError as e:
            raise ValueError(f"source {tuple(source)} is not a free place of {world.name}: {e}") from None
        unit = "cell" if world.kind == "minigrid" else "position"
        what = f"{unit} ({', '.join(f'{v:g}' for v in source[:2])}) facing {src_heading:g}"
        src_pos = np.asarray(source[:2], float)
    places = world.places() if world.kind == "minigrid" else world.places(resolution)
    if not places:
        raise ValueError(f"the map of {world.name} has no free place on a {resolution:g}-unit grid: use a finer "
                         "--resolution")
    sf = run.state_sf(world.observations(places, heading=heading))
    values = (sf @ src_sf[0]).cpu().numpy()
    return SFSMap(places=np.asarray(places, float), values=values, source=what,
                  source_position=np.asarray(src_pos, float), heading=float(heading))


def sfs_figure_size(*, dpi: int = DPI) -> tuple[int, int]:
    """``(width, height)`` in pixels of a :func:`plot_sfs_map` picture."""
    return round(FIGSIZE[0] * dpi), round(FIGSIZE[1] * dpi)


def plot_sfs_map(
    run,
    sfs_map: SFSMap,
    out: str | os.PathLike,
    *,
    landmarks: bool = True,
    cmap: str = "magma",
    title: str | None = None,
    dpi: int = DPI,
) -> Path:
    """Shade the run's map by SFS to the source and write it to ``out``.

    Args:
        run: the :class:`~torchrl_sfl.plotting.runs.TrainedRun` the map was computed for.
        sfs_map: :func:`sfs_to_places`'s result.
        out: the image to write; folders are made.
        landmarks: mark the landmarks (small white dots) too.
        cmap: the colour map (dark: low SFS, light: high).
        title: the title (default: the run and the source).
        dpi: resolution; the picture is :func:`sfs_figure_size` pixels.

    Returns:
        ``out`` as a ``Path``.

    Example:
        >>> from torchrl_sfl.plotting.runs import load_run
        >>> run = load_run("runs/sfl_minigrid")  # doctest: +SKIP
        >>> plot_sfs_map(run, sfs_to_places(run, landmark=0), "sfs.png")  # doctest: +SKIP
        PosixPath('sfs.png')
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    world = run.world
    v = sfs_map.values
    vmin, vmax = float(np.nanmin(v)), float(np.nanmax(v))
    label = "SFS(source, s')"
    fig, ax = plt.subplots(figsize=FIGSIZE)
    if world.kind == "minigrid":
        grid = sfs_grid(sfs_map.places, v, tuple(world.env.grid_shape))
        world.draw(ax, start=False, goal=False, values=grid, value_label=label, cmap=cmap, vmin=vmin, vmax=vmax)
    else:
        world.draw(ax)
        step = np.diff(np.unique(sfs_map.places[:, 0]))
        size = float(step.min()) if len(step) else 32.0
        from matplotlib.collections import PatchCollection
        from matplotlib.patches import Rectangle

        rects = [Rectangle((x - size / 2, y - size / 2), size, size) for x, y in sfs_map.places]
        pc = PatchCollection(rects, cmap=cmap, zorder=1.5)
        pc.set_array(v)
        pc.set_clim(vmin, vmax)
        ax.add_collection(pc)
        plt.colorbar(pc, ax=ax, fraction=0.046, pad=0.04, label=label)
    if landmarks:
        pos = run.landmark_positions()
        ok = np.isfinite(pos).all(1)
        ax.scatter(pos[ok, 0], pos[ok, 1], s=12, color="white", edgecolors="black", linewidths=0.4, zorder=6,
                   label="landmarks")
    if np.isfinite(sfs_map.source_position).all():
        ax.plot(*sfs_map.source_position, "X", color="tab:cyan", ms=14, mec="black", zorder=7, label="source")
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, fontsize=7, frameon=False)
    fig.suptitle(title or f"SFS from {sfs_map.source} ({world.name}, {run.frames} env steps)", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
