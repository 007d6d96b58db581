"""Free space of a map on a regular grid: cells, connected components, grid moves.

:class:`OccupancyGrid` is what :meth:`torchrl_sfl.envs.geometry.MapGeometry.occupancy`
returns; :func:`grid_adjacency` gives the 16-neighbourhood moves that the geodesic
distances of :class:`~torchrl_sfl.envs.geometry.MapGeometry` run on.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["OccupancyGrid", "grid_adjacency"]

# 16-neighbourhood: axis, diagonal and knight moves. The metric it induces overestimates a
# Euclidean straight line by at most 1/cos(13.3 deg) - 1 = 2.7% (worst direction).
_MOVES = [(0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1),
          (1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)]


@dataclass
class OccupancyGrid:
    """Free space of a map on a regular grid.

    ``free[iy, ix]`` is True when a player of collision half-size ``player_radius`` centred on
    the cell centre ``(x0 + (ix + 0.5) * resolution, y0 + (iy + 0.5) * resolution)`` is inside
    the map and touches no blocking wall. Row 0 is the lowest ``y`` (plot with
    ``origin="lower"`` and :attr:`extent`).
    """

    free: np.ndarray
    inside: np.ndarray
    origin: tuple[float, float]
    resolution: float
    player_radius: float
    _labels: np.ndarray | None = field(default=None, repr=False)
    _adj: list | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` for ``imshow(..., origin="lower", extent=...)``."""
        ny, nx = self.free.shape
        x0, y0 = self.origin
        return (x0, x0 + nx * self.resolution, y0, y0 + ny * self.resolution)

    def world_to_cell(self, xy: np.ndarray | Sequence[float]) -> np.ndarray:
        """Map positions ``(..., 2)`` (x, y) to integer cells ``(..., 2)`` (row iy, column ix)."""
        xy = np.asarray(xy, float)
        ix = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        iy = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([iy, ix], axis=-1)

    def cell_to_world(self, cells: np.ndarray | Sequence[int]) -> np.ndarray:
        """Cell indices ``(..., 2)`` (iy, ix) to the positions ``(..., 2)`` of the cell centres."""
        c = np.asarray(cells, float)
        x = self.origin[0] + (c[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (c[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def in_bounds(self, cells: np.ndarray) -> np.ndarray:
        ny, nx = self.free.shape
        return (cells[..., 0] >= 0) & (cells[..., 0] < ny) & (cells[..., 1] >= 0) & (cells[..., 1] < nx)

    def labels(self) -> np.ndarray:
        """Connected components of free cells (8-connected, no corner cutting); -1 = not free."""
        if self._labels is None:
            self._labels = _label_components(self.free)
        return self._labels

    def largest_component(self) -> np.ndarray:
        """Boolean mask of the largest connected free component."""
        lab = self.labels()
        if (lab >= 0).sum() == 0:
            return np.zeros_like(self.free)
        counts = np.bincount(lab[lab >= 0])
        return lab == int(np.argmax(counts))


def _label_components(free: np.ndarray) -> np.ndarray:
    ny, nx = free.shape
    lab = np.full(free.shape, -1, np.int64)
    flat_free = free.ravel().tolist()
    flat = lab.ravel()
    cur = 0
    for start in np.flatnonzero(free.ravel()).tolist():
        if flat[start] >= 0:
            continue
        flat[start] = cur
        q = deque([start])
        while q:
            i = q.popleft()
            y, x = divmod(i, nx)
            for dy, dx in _MOVES[:8]:
                yy, xx = y + dy, x + dx
                if 0 <= yy < ny and 0 <= xx < nx:
                    j = yy * nx + xx
                    if flat_free[j] and flat[j] < 0 and (
                            dy == 0 or dx == 0 or (flat_free[y * nx + xx] and flat_free[yy * nx + x])):
                        flat[j] = cur
                        q.append(j)
        cur += 1
    return lab


def grid_adjacency(grid: OccupancyGrid) -> list[list[tuple[int, float]]]:
    """Per flat cell index, the ``(neighbour, step length)`` moves allowed (cached on the grid).

    16-neighbourhood; a diagonal or knight move needs the cells it sweeps to be free too.
    """
    if getattr(grid, "_adj", None) is not None:
        return grid._adj
    free = grid.free
    ny, nx = free.shape
    pad = np.zeros((ny + 4, nx + 4), bool)
    pad[2:-2, 2:-2] = free

    def shifted(dy: int, dx: int) -> np.ndarray:
        return pad[2 + dy : 2 + dy + ny, 2 + dx : 2 + dx + nx]

    adj: list[list[tuple[int, float]]] = [[] for _ in range(ny * nx)]
    for dy, dx in _MOVES:
        ok = free & shifted(dy, dx)
        if dy and dx:
            if abs(dy) == 2:
                ok &= shifted(dy // 2, 0) & shifted(dy // 2, dx)
            elif abs(dx) == 2:
                ok &= shifted(0, dx // 2) & shifted(dy, dx // 2)
            else:
                ok &= shifted(0, dx) & shifted(dy, 0)
        w = grid.resolution * math.hypot(dy, dx)
        off = dy * nx + dx
        for a in np.flatnonzero(ok).tolist():
            adj[a].append((a + off, w))
    grid._adj = adj
    return adj
