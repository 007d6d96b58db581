"""Top-down pictures of maps: walls, free space, start/goal, landmarks, trajectories.

Every function draws onto a matplotlib ``Axes`` it is given (or a new one) and returns it, so
layers compose: :func:`plot_map` for a ViZDoom map (its :class:`MapGeometry`, positions in map
units ``(x, y)``) or :func:`plot_grid_map` for a MiniGrid layout (cells ``(x, y)``, ``y``
downwards as MiniGrid draws it), then :func:`plot_landmark_graph` for the SFL landmark graph
over it (supplement figures 12-15 show such graphs), :func:`plot_trajectories` for agent paths.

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
    >>> from torchrl_sfl.envs import MiniGridGoalEnv
    >>> ax = plot_grid_map(MiniGridGoalEnv(layout="fourroom"))
    >>> ax = plot_landmark_graph(ax, np.array([[1.0, 1.0], [2.0, 3.0]]), edges=[(0, 1)],
    ...                          edge_values=np.array([0.5]), node_values=np.array([3.0, 1.0]))
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from torchrl_sfl.envs.geometry import MapGeometry

__all__ = ["plot_map", "plot_grid_map", "plot_landmark_graph", "plot_trajectories"]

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


_GRID_DX = (1, 0, -1, 0)  # MiniGrid headings: 0 +x, 1 +y (down), 2 -x, 3 -y
_GRID_DY = (0, 1, 0, -1)


def plot_grid_map(
    env,
    *,
    ax=None,
    start: Sequence[int] | bool | None = True,
    goal: Sequence[int] | bool | None = True,
    values: np.ndarray | None = None,
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    value_label: str | None = None,
    title: str | None = None,
):
    """Draw a MiniGrid layout from above: walls, floor, doors, start and goal.

    Cells are unit squares centred on integer ``(x, y)``, ``y`` growing downwards (MiniGrid's
    own picture), so landmark and agent cells can be drawn over it at their grid coordinates.

    Args:
        env: a :class:`~torchrl_sfl.envs.MiniGridGoalEnv` (its ``wall_mask``, ``door_positions``,
            ``grid_shape``, ``default_start_pose`` and ``default_goal_pos`` are read).
        ax: matplotlib axes; a new figure when ``None``.
        start: ``(x, y[, dir])`` of the start (green circle, an arrow for the heading); ``True``
            takes the env's default start, ``None``/``False`` draws none.
        goal: ``(x, y)`` of the goal (red star); ``True``: the env's default goal.
        values: ``(W, H)`` values indexed ``[x, y]`` (e.g. SFS to a source state) shading the
            cells with ``cmap``; NaN cells stay plain floor. A colourbar labelled
            ``value_label`` is added.
        vmin, vmax: the colour range of ``values`` (default: their finite range).
        title: axes title.

    Returns:
        The axes.

    Example:
        >>> import matplotlib
        >>> matplotlib.use("Agg")
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> ax = plot_grid_map(env, title="FourRoom")
        >>> [float(v) for v in (*ax.get_xlim(), *ax.get_ylim())]
        [-0.5, 8.5, 8.5, -0.5]
    """
    import matplotlib.pyplot as plt  # noqa: PLC0415

    ax = _axes(ax)
    W, H = env.grid_shape
    walls = np.asarray(env.wall_mask, bool)  # [x, y]
    img = np.ones((H, W, 3)) * np.array([0.97, 0.96, 0.92])
    img[walls.T] = (0.30, 0.30, 0.32)
    doors = [tuple(int(v) for v in d) for d in getattr(env, "door_positions", ())]
    for x, y in doors:
        img[y, x] = (0.80, 0.62, 0.35)
    extent = (-0.5, W - 0.5, H - 0.5, -0.5)
    ax.imshow(img, origin="upper", extent=extent, interpolation="nearest")
    if values is not None:
        v = np.asarray(values, float)
        if v.shape != (W, H):
            raise ValueError(f"values has shape {v.shape}; expected the grid's (W, H) = {(W, H)}, indexed [x, y]")
        v = np.where(walls, np.nan, v)
        im = ax.imshow(np.ma.masked_invalid(v.T), origin="upper", extent=extent, interpolation="nearest",
                       cmap=cmap, vmin=vmin, vmax=vmax, zorder=1)
        plt.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label=value_label)
    ax.set_xticks(np.arange(-0.5, W, 1.0), minor=True)
    ax.set_yticks(np.arange(-0.5, H, 1.0), minor=True)
    ax.grid(which="minor", color="white", linewidth=0.4, alpha=0.6)
    ax.tick_params(which="minor", length=0)
    if start is True:
        start = env.default_start_pose
    if goal is True:
        goal = env.default_goal_pos
    if start is not None and start is not False:
        ax.plot(start[0], start[1], "o", color="tab:green", ms=10, mec="black", zorder=5, label="start")
        if len(start) > 2:
            d = int(start[2]) % 4
            ax.annotate("", xy=(start[0] + 0.45 * _GRID_DX[d], start[1] + 0.45 * _GRID_DY[d]),
                        xytext=(start[0], start[1]), arrowprops=dict(arrowstyle="->", color="black", lw=1.5),
                        zorder=5)
    if goal is not None and goal is not False:
        ax.plot(goal[0], goal[1], "*", color="tab:red", ms=16, mec="black", zorder=5, label="goal")
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cell)")
    ax.set_ylabel("y (cell)")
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
    edge_values: np.ndarray | None = None,
    edge_cmap: str = "RdYlGn",
    edge_clim: tuple[float, float] | None = (0.0, 1.0),
    edge_label: str | None = None,
    node_label: str | None = None,
    node_log: bool = False,
    path_color: str = "tab:red",
    edge_colorbar: str | None = "right",
    node_colorbar: str | None = "right",
):
    """Draw landmarks (nodes at map positions) and their edges over a map.

    Landmarks whose position is NaN (unknown) are left out, with their edges.

    Args:
        ax: axes (e.g. returned by :func:`plot_map`); a new one when ``None``.
        positions: ``(K, 2)`` landmark positions.
        edges: ``(E, 2)`` index pairs ``(i, j)``; drawn as segments.
        weights: ``(E,)`` edge values; line widths scale with ``weights / max(weights)``
            (e.g. transition counts).
        node_values: ``(K,)`` values colouring the nodes with ``cmap`` (e.g. visit counts), with
            a colourbar labelled ``node_label``; ``node_log`` spaces the colours logarithmically.
        path: landmark indices of a planned path, drawn on top in ``path_color``.
        labels: write each landmark's index next to it.
        edge_values: ``(E,)`` values colouring the edges with ``edge_cmap`` over ``edge_clim``
            (``None``: their range), with a colourbar labelled ``edge_label`` (e.g. a traversal
            success rate in [0, 1]); without it the edges are ``edge_color``.
        edge_colorbar, node_colorbar: where the colourbars go (``"right"``, ``"bottom"``, ...;
            ``None``: none).

    Returns:
        The axes.
    """
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.collections import LineCollection  # noqa: PLC0415
    from matplotlib.colors import LogNorm, Normalize  # noqa: PLC0415

    ax = _axes(ax)
    pos = np.asarray(positions, float).reshape(-1, 2)
    known = np.isfinite(pos).all(1)
    if edges is not None and len(edges):
        e = np.asarray(edges, int).reshape(-1, 2)
        if e.min() < 0 or e.max() >= len(pos):
            raise ValueError(f"edges index landmarks outside [0, {len(pos)}): got range [{e.min()}, {e.max()}]")
        keep = known[e[:, 0]] & known[e[:, 1]]
        lw = np.ones(len(e))
        if weights is not None:
            w = np.asarray(weights, float).reshape(-1)
            if len(w) != len(e):
                raise ValueError(f"weights has {len(w)} entries for {len(e)} edges")
            lw = 0.5 + 2.5 * w / max(float(w.max()), 1e-12)
        if edge_values is not None:
            ev = np.asarray(edge_values, float).reshape(-1)
            if len(ev) != len(e):
                raise ValueError(f"edge_values has {len(ev)} entries for {len(e)} edges")
            lo, hi = edge_clim if edge_clim is not None else (float(np.nanmin(ev)), float(np.nanmax(ev)))
            lc = LineCollection(pos[e[keep]], cmap=edge_cmap, norm=Normalize(lo, hi), linewidths=lw[keep],
                                alpha=0.9, zorder=6)
            lc.set_array(ev[keep])
            ax.add_collection(lc)
            if edge_colorbar:
                plt.colorbar(lc, ax=ax, fraction=0.046, pad=0.04 if edge_colorbar == "right" else 0.1,
                             label=edge_label, location=edge_colorbar)
        else:
            ax.add_collection(LineCollection(pos[e[keep]], colors=edge_color, linewidths=lw[keep], alpha=0.7,
                                             zorder=6))
    if node_values is not None:
        nv = np.asarray(node_values, float).reshape(-1)
        norm = None
        if node_log:
            top = max(float(np.nanmax(nv[known])) if known.any() else 1.0, 2.0)
            norm = LogNorm(1.0, top)
            nv = np.clip(nv, 1.0, None)
        sc = ax.scatter(pos[known, 0], pos[known, 1], c=nv[known], cmap=cmap, norm=norm, s=node_size,
                        edgecolors="black", linewidths=0.5, zorder=7)
        if node_colorbar:
            plt.colorbar(sc, ax=ax, fraction=0.046, pad=0.04 if node_colorbar == "right" else 0.1,
                         label=node_label, location=node_colorbar)
    else:
        ax.scatter(pos[known, 0], pos[known, 1], color=node_color, s=node_size, edgecolors="black",
                   linewidths=0.5, zorder=7)
    if path is not None and len(path) > 1:
        p = pos[np.asarray(path, int)]
        ax.plot(p[:, 0], p[:, 1], "-", color=path_color, lw=2.5, zorder=8)
    if labels:
        for i, (x, y) in enumerate(pos):
            if known[i]:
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
