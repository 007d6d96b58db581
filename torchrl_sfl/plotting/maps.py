"""Top-down pictures of ViZDoom maps: walls, free space, start/goal, landmarks, trajectories.

Every function draws onto a matplotlib ``Axes`` it is given (or a new one) and returns it, so
layers compose: :func:`plot_map` for the map, then :func:`plot_landmark_graph` for the SFL
landmark graph over it (paper figures 5 and 10 show such graphs), :func:`plot_trajectories`
for agent paths. Positions are map units ``(x, y)``.

Example:
    >>> import matplotlib
    >>> matplotlib.use("Agg")
    >>> import numpy as np
    >>> from torchrl_sfl.envs.mazes import generate_maze
    >>> maze = generate_maze(4, 4, seed=0)
    >>> ax = plot_map(maze.geometry, start=maze.cell_center(0, 0), goal=maze.cell_center(3, 3),
    ...               goal_radius=63)
    >>> ax = plot_landmark_graph(ax, np.array([maze.cell_center(0, 0), maze.cell_center(1, 0)]),
    ...                          edges=[(0, 1)])
    >>> ax = plot_trajectories(ax, [np.array([maze.cell_center(0, 0), maze.cell_center(1, 0)])])
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from torchrl_sfl.envs.geometry import MapGeometry

__all__ = ["plot_map", "plot_landmark_graph", "plot_trajectories"]

_OBJECT_COLORS = {32: "tab:red", 35: "gold", 44: "tab:blue", 31: "tab:green"}


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt  # noqa: PLC0415  (optional dependency)

        _, ax = plt.subplots(figsize=(6, 6))
    return ax


def plot_map(
    geometry: MapGeometry,
    *,
    ax=None,
    resolution: float = 4.0,
    player_radius: float = 16.0,
    show_free: bool = True,
    wall_color: str = "black",
    start: Sequence[float] | None = None,
    start_angle: float | None = None,
    goal: Sequence[float] | None = None,
    goal_radius: float | None = None,
    objects: bool = True,
    distance_from: Sequence[float] | None = None,
    title: str | None = None,
):
    """Draw a map from above.

    Args:
        geometry: the map (e.g. ``maze.geometry`` or ``MapGeometry.from_wad(...)``).
        ax: matplotlib axes; a new figure when ``None``.
        resolution: grid resolution of the free-space shading (map units).
        player_radius: free space is shaded for a player of this collision half-size
            (0 shades the whole inside of the map).
        show_free: shade free space (light) against void and wall margins (grey).
        wall_color: colour of the wall segments.
        start: start position (green circle); ``start_angle`` (degrees) adds an arrow.
        goal: goal position (red star); ``goal_radius`` draws the success disc around it
            (63 map units in the SFL/SGM protocols).
        objects: draw the geometry's solid obstacles (landmark things) coloured by type.
        distance_from: shade free space by geodesic distance from this position instead.
        title: axes title.

    Returns:
        The axes.
    """
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.collections import LineCollection  # noqa: PLC0415

    ax = _axes(ax)
    if distance_from is not None:
        f = geometry.distance_field(distance_from, resolution=resolution, player_radius=player_radius)
        grid = geometry.occupancy(resolution, player_radius)
        img = np.ma.masked_invalid(np.where(np.isfinite(f), f, np.nan))
        im = ax.imshow(img, origin="lower", extent=grid.extent, cmap="viridis", interpolation="nearest")
        plt.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="geodesic distance (map units)")
    elif show_free:
        img, extent = geometry.rasterize(resolution, player_radius=player_radius)
        colours = np.array([[0.55, 0.55, 0.55], [0.97, 0.96, 0.92], [0.80, 0.80, 0.78]])
        ax.imshow(colours[img], origin="lower", extent=extent, interpolation="nearest")
    ax.add_collection(LineCollection(geometry.walls, colors=wall_color, linewidths=1.2))
    if objects and len(geometry.obstacles):
        types = {(round(x, 3), round(y, 3)): int(t) for x, y, _, t in geometry.things}
        for x, y, r in geometry.obstacles:
            c = _OBJECT_COLORS.get(types.get((round(x, 3), round(y, 3)), 0), "tab:purple")
            ax.add_patch(plt.Rectangle((x - r, y - r), 2 * r, 2 * r, color=c, alpha=0.9, zorder=3))
    if start is not None:
        ax.plot(*start[:2], "o", color="tab:green", ms=10, mec="black", zorder=5, label="start")
        if start_angle is not None:
            a = np.radians(start_angle)
            ax.annotate("", xy=(start[0] + 40 * np.cos(a), start[1] + 40 * np.sin(a)), xytext=start[:2],
                        arrowprops=dict(arrowstyle="->", color="tab:green", lw=2), zorder=5)
    if goal is not None:
        ax.plot(*goal[:2], "*", color="tab:red", ms=16, mec="black", zorder=5, label="goal")
        if goal_radius:
            ax.add_patch(plt.Circle(goal[:2], goal_radius, fill=False, ls="--", color="tab:red", zorder=4))
    xmin, ymin, xmax, ymax = geometry.bbox
    pad = 0.02 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (map units)")
    ax.set_ylabel("y (map units)")
    if title:
        ax.set_title(title)
    return ax


def plot_landmark_graph(
    ax,
    positions: np.ndarray,
    edges: Sequence[tuple[int, int]] | np.ndarray | None = None,
    *,
    weights: np.ndarray | None = None,
    node_values: np.ndarray | None = None,
    node_color: str = "tab:orange",
    edge_color: str = "tab:blue",
    cmap: str = "plasma",
    node_size: float = 30.0,
    path: Sequence[int] | None = None,
    labels: bool = False,
):
    """Draw landmarks (nodes at map positions) and their edges over a map.

    Args:
        ax: axes (e.g. returned by :func:`plot_map`); a new one when ``None``.
        positions: ``(K, 2)`` landmark positions.
        edges: ``(E, 2)`` index pairs ``(i, j)``; drawn as segments.
        weights: ``(E,)`` edge values; line widths scale with ``weights / max(weights)``
            (e.g. transition counts).
        node_values: ``(K,)`` values colouring the nodes with ``cmap`` (e.g. visit counts).
        path: landmark indices of a planned path, drawn on top in red.
        labels: write each landmark's index next to it.

    Returns:
        The axes.
    """
    from matplotlib.collections import LineCollection  # noqa: PLC0415

    ax = _axes(ax)
    pos = np.asarray(positions, float).reshape(-1, 2)
    if edges is not None and len(edges):
        e = np.asarray(edges, int).reshape(-1, 2)
        if e.min() < 0 or e.max() >= len(pos):
            raise ValueError(f"edges index landmarks outside [0, {len(pos)}): got range [{e.min()}, {e.max()}]")
        lw = 1.0
        if weights is not None:
            w = np.asarray(weights, float).reshape(-1)
            if len(w) != len(e):
                raise ValueError(f"weights has {len(w)} entries for {len(e)} edges")
            lw = 0.5 + 2.5 * w / max(float(w.max()), 1e-12)
        ax.add_collection(LineCollection(pos[e], colors=edge_color, linewidths=lw, alpha=0.7, zorder=6))
    if node_values is not None:
        sc = ax.scatter(pos[:, 0], pos[:, 1], c=np.asarray(node_values, float), cmap=cmap, s=node_size,
                        edgecolors="black", linewidths=0.5, zorder=7)
        import matplotlib.pyplot as plt  # noqa: PLC0415

        plt.colorbar(sc, ax=ax, fraction=0.046, pad=0.04)
    else:
        ax.scatter(pos[:, 0], pos[:, 1], color=node_color, s=node_size, edgecolors="black",
                   linewidths=0.5, zorder=7)
    if path is not None and len(path) > 1:
        p = pos[np.asarray(path, int)]
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:red", lw=2.5, zorder=8)
    if labels:
        for i, (x, y) in enumerate(pos):
            ax.annotate(str(i), (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7, zorder=9)
    return ax


def plot_trajectories(
    ax,
    trajectories: Sequence[np.ndarray],
    *,
    colors: Sequence[str] | None = None,
    alpha: float = 0.8,
    linewidth: float = 1.5,
    mark_ends: bool = True,
):
    """Draw agent trajectories, each a ``(T, 2)`` array of positions, over a map."""
    ax = _axes(ax)
    for k, traj in enumerate(trajectories):
        t = np.asarray(traj, float).reshape(-1, 2)
        c = colors[k % len(colors)] if colors else f"C{k % 10}"
        ax.plot(t[:, 0], t[:, 1], "-", color=c, alpha=alpha, lw=linewidth, zorder=6)
        if mark_ends and len(t):
            ax.plot(t[-1, 0], t[-1, 1], "x", color=c, ms=7, zorder=6)
    return ax
