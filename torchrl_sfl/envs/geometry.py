"""Map geometry for ViZDoom mazes: free space, wall-aware distances, rasterisation.

A :class:`MapGeometry` is a set of blocking wall segments in map units. It answers the
questions the SFL evaluation protocols ask of a map (Hoang et al. 2021, ViZDoom experiments
and supplement D; the random-spawn protocol is SGM's): where can the player stand (free space
shrunk by the player's collision box, on an :class:`~torchrl_sfl.envs.occupancy.OccupancyGrid`),
how far apart are two positions along a wall-aware path (the SGM random-spawn protocol bins
goals by path length < 200, 200-400, 400-600 units), and what does the map look like from
above (plots).

Geometry is read from the WAD file's map lumps by :mod:`torchrl_sfl.envs.wad` (Doom, Hexen
and UDMF maps; :meth:`MapGeometry.from_wad`).

A line blocks the player when it is one-sided, flagged blocking, or two-sided with a floor step
over 24 units or an opening under 56 units (the Doom player's step height and height).
The player collides as an axis-aligned square of half-side ``player_radius`` (16 for the Doom
player), so free space is computed with exactly that box, not a disc.

Example:
    >>> import numpy as np
    >>> square = np.array([[[0, 0], [0, 256]], [[0, 256], [256, 256]],
    ...                    [[256, 256], [256, 0]], [[256, 0], [0, 0]]], float)
    >>> geo = MapGeometry(square, one_sided=np.ones(4, bool))
    >>> geo.is_free(128, 128), geo.is_free(8, 128)
    (True, False)
    >>> round(geo.geodesic_distance((32, 32), (224, 32)), 1)
    192.0
"""

from __future__ import annotations

import heapq
import math
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy import ndimage

from torchrl_sfl.envs.occupancy import OccupancyGrid, _label_components, grid_adjacency
from torchrl_sfl.envs.wad import read_map

__all__ = [
    "MapGeometry",
    "OccupancyGrid",
    "visibility_shortest_paths",
]

# ----------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------
class MapGeometry:
    """Blocking walls of a map, with free-space and geodesic-distance queries.

    Args:
        walls: ``(N, 2, 2)`` wall segments ``[[x1, y1], [x2, y2]]`` in map units.
        bbox: ``(xmin, ymin, xmax, ymax)``; defaults to the walls' bounding box.
        one_sided: ``(N,)`` bool; True for walls with the map on their right side only
            (Doom's one-sided linedefs, open side on the right of v1 -> v2). Used to tell the
            inside of the map from the void (outside the map and inside solid pillars). With
            ``None`` every wall is two-sided and only the space connected to the map border is
            outside.
        obstacles: ``(M, 3)`` solid things ``x, y, radius`` (square, like Doom's collision).
        things: ``(T, 4)`` ``x, y, angle, type`` of the map's things (informational).
        reachable_from: ``(x, y)``: free space is only the part a player can walk to from this
            point (so the inside of a solid pillar drawn as a sector closed by impassable
            two-sided lines, or a closed-off room, is not free). :meth:`from_wad` sets the map's
            player-1 start. None: every inside point counts.

    Example:
        >>> import numpy as np
        >>> walls = np.array([[[0, 0], [0, 128]], [[0, 128], [512, 128]],
        ...                   [[512, 128], [512, 0]], [[512, 0], [0, 0]]], float)
        >>> geo = MapGeometry(walls, one_sided=np.ones(4, bool))
        >>> grid = geo.occupancy(resolution=8.0)
        >>> grid.free.shape, int(grid.free.sum())
        ((16, 64), 720)
    """

    def __init__(
        self,
        walls: np.ndarray,
        *,
        bbox: Sequence[float] | None = None,
        one_sided: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
        things: np.ndarray | None = None,
        reachable_from: Sequence[float] | None = None,
    ) -> None:
        walls = np.asarray(walls, float)
        if walls.ndim != 3 or walls.shape[1:] != (2, 2):
            raise ValueError(f"walls must have shape (N, 2, 2), got {walls.shape}")
        if len(walls) == 0:
            raise ValueError("walls is empty: a map needs at least one blocking wall")
        self.walls = walls
        self.one_sided = (np.zeros(len(walls), bool) if one_sided is None
                          else np.asarray(one_sided, bool).reshape(len(walls)))
        self.obstacles = (np.zeros((0, 3)) if obstacles is None
                          else np.asarray(obstacles, float).reshape(-1, 3))
        self.things = np.zeros((0, 4)) if things is None else np.asarray(things, float).reshape(-1, 4)
        if bbox is None:
            pts = walls.reshape(-1, 2)
            bbox = (pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max())
        bbox = tuple(float(b) for b in bbox)
        if len(bbox) != 4 or bbox[2] <= bbox[0] or bbox[3] <= bbox[1]:
            raise ValueError(f"bbox={bbox} must be (xmin, ymin, xmax, ymax) with xmax > xmin, ymax > ymin")
        self.bbox: tuple[float, float, float, float] = bbox  # type: ignore[assignment]
        if reachable_from is not None:
            reachable_from = tuple(float(v) for v in np.asarray(reachable_from, float).reshape(-1))
            if len(reachable_from) != 2 or not all(math.isfinite(v) for v in reachable_from):
                raise ValueError(f"reachable_from={reachable_from} must be a finite point (x, y)")
        self.reachable_from: tuple[float, float] | None = reachable_from  # type: ignore[assignment]
        self._reach: tuple[np.ndarray, np.ndarray, tuple[float, float]] | None = None
        self._grids: dict[tuple[float, float], OccupancyGrid] = {}
        self._fields: dict[tuple, np.ndarray] = {}

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_wad(cls, path: str | Path, map_name: str = "MAP01") -> "MapGeometry":
        """Read the blocking lines of ``map_name`` from a WAD (Doom, Hexen or UDMF map).

        The bounding box is that of the map's vertices (as a map editor reports it).

        Raises:
            FileNotFoundError: missing WAD. ValueError: unknown map name.
        """
        data = read_map(path, map_name)
        walls, one_sided = data.blocking_walls()
        v = data.vertices
        bbox = (v[:, 0].min(), v[:, 1].min(), v[:, 0].max(), v[:, 1].max())
        starts = data.things[data.things[:, 3] == 1] if len(data.things) else data.things
        geo = cls(walls, bbox=bbox, one_sided=one_sided, things=data.things,
                  reachable_from=tuple(starts[0, :2]) if len(starts) else None)
        geo.source = (str(path), map_name.upper())
        return geo

    # -- point queries ---------------------------------------------------------------------
    def _inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Inside-the-map test by casting a ray to +x and looking at the first wall hit."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        w = self.walls
        x1, y1, x2, y2 = w[:, 0, 0], w[:, 0, 1], w[:, 1, 0], w[:, 1, 1]
        out = np.zeros(np.broadcast(x, y).shape, bool)
        xf, yf, of = np.broadcast_to(x, out.shape).ravel(), np.broadcast_to(y, out.shape).ravel(), out.ravel()
        # group by y value (a grid has few distinct rows)
        uy, inv = np.unique(yf, return_inverse=True)
        for k, yy in enumerate(uy):
            cross = ((y1 <= yy) & (yy < y2)) | ((y2 <= yy) & (yy < y1))
            idx = np.flatnonzero(cross)
            sel = np.flatnonzero(inv == k)
            if len(idx) == 0:
                continue
            t = (yy - y1[idx]) / (y2[idx] - y1[idx])
            xi = x1[idx] + t * (x2[idx] - x1[idx])
            order = np.argsort(xi)
            xi, idx = xi[order], idx[order]
            pos = np.searchsorted(xi, xf[sel], side="right")
            hit = pos < len(xi)
            j = idx[np.minimum(pos, len(xi) - 1)]
            # a one-sided wall going up (dy > 0) has its open (right) side towards +x
            going_up = y2[j] > y1[j]
            inside_here = ~self.one_sided[j] | ~going_up
            of[sel] = hit & inside_here
        return out.reshape(np.broadcast(x, y).shape) if out.ndim else of[0]

    def _touches_wall(self, x: np.ndarray, y: np.ndarray, r: float) -> np.ndarray:
        """True where the open square of half-side ``r`` at (x, y) meets a wall or obstacle.

        Touching is not a collision (as in Doom's ``P_CheckPosition``).
        """
        x = np.asarray(x, float)[..., None]
        y = np.asarray(y, float)[..., None]
        w = self.walls
        x1, y1, x2, y2 = w[:, 0, 0], w[:, 0, 1], w[:, 1, 0], w[:, 1, 1]
        nx_, ny_ = y1 - y2, x2 - x1
        hit = ((np.minimum(x1, x2) < x + r) & (np.maximum(x1, x2) > x - r)
               & (np.minimum(y1, y2) < y + r) & (np.maximum(y1, y2) > y - r)
               & (np.abs(nx_ * (x - x1) + ny_ * (y - y1)) < r * (np.abs(nx_) + np.abs(ny_))))
        res = hit.any(-1)
        if len(self.obstacles):
            o = self.obstacles
            res |= ((np.abs(x - o[:, 0]) < r + o[:, 2]) & (np.abs(y - o[:, 1]) < r + o[:, 2])).any(-1)
        return res

    #: Cell size (map units) of the raster that :meth:`reachable` reads.
    REACH_RESOLUTION = 8.0

    def _reach_mask(self) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """(reachable, open, origin) on a :attr:`REACH_RESOLUTION` raster (cached).

        ``open`` cells are inside the map and crossed by no blocking wall; walls are drawn as
        the cells they cross, a 4-connected barrier, so the 4-connected component of open
        cells that holds :attr:`reachable_from` is the space a player can walk to from there.
        """
        if self._reach is None:
            h = self.REACH_RESOLUTION
            xmin, ymin, xmax, ymax = self.bbox
            xs = xmin + (np.arange(int(math.ceil((xmax - xmin) / h))) + 0.5) * h
            ys = ymin + (np.arange(int(math.ceil((ymax - ymin) / h))) + 0.5) * h
            if self.one_sided.any():
                inside = self._inside(*np.meshgrid(xs, ys))
            else:
                inside = self._border_outside(xs, ys)
            open_ = inside & ~self._wall_mask(xs, ys, 0.5 * h * (1 + 1e-9))
            lab, _ = ndimage.label(open_)
            c = np.floor((np.asarray(self.reachable_from) - (xmin, ymin)) / h).astype(int)[::-1]
            cy, cx = np.clip(c[0], 0, len(ys) - 1), np.clip(c[1], 0, len(xs) - 1)
            if not open_[cy, cx]:  # the point lies on a wall's cells: its nearest open cell
                fy, fx = np.nonzero(open_)
                if len(fy) == 0:
                    raise ValueError("the map has no open space to reach")
                k = int(np.argmin((fy - cy) ** 2 + (fx - cx) ** 2))
                cy, cx = fy[k], fx[k]
            self._reach = (lab == lab[cy, cx], open_, (xmin, ymin))
        return self._reach

    def reachable(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | bool:
        """Whether a player could walk from :attr:`reachable_from` to ``(x, y)`` (True
        everywhere when it is None), read from a :attr:`REACH_RESOLUTION`-unit raster.

        A point on a cell that a wall crosses counts when a cell next to it is reachable.
        """
        xa, ya = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        if self.reachable_from is None:
            out = np.ones(xa.shape, bool)
            return out if out.ndim else bool(out)
        reach, open_, (x0, y0) = self._reach_mask()
        h = self.REACH_RESOLUTION
        ny, nx = reach.shape
        ix = np.floor((xa - x0) / h).astype(np.int64)
        iy = np.floor((ya - y0) / h).astype(np.int64)
        inb = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        ixc, iyc = np.clip(ix, 0, nx - 1), np.clip(iy, 0, ny - 1)
        out = inb & reach[iyc, ixc]
        crossed = inb & ~open_[iyc, ixc]
        if crossed.any():
            near = ndimage.binary_dilation(reach, structure=np.ones((3, 3), bool))
            out |= crossed & near[iyc, ixc]
        return out if out.ndim else bool(out)

    def is_free(self, x: float, y: float, player_radius: float = 16.0) -> bool:
        """Whether a player (square of half-side ``player_radius``) fits at ``(x, y)`` (exact),
        at a point it can walk to (:meth:`reachable`)."""
        if self.one_sided.any():
            inside = bool(self._inside(np.float64(x), np.float64(y)))
        else:  # unoriented walls: outside = connected to the border, read from an 8-unit grid
            grid = self.occupancy(8.0, 0.0)
            c = grid.world_to_cell(np.array([x, y], float))
            inside = bool(grid.in_bounds(c)) and bool(grid.inside[c[0], c[1]])
        return (inside and not bool(self._touches_wall(np.float64(x), np.float64(y), float(player_radius)))
                and bool(self.reachable(x, y)))

    # -- occupancy ---------------------------------------------------------------------------
    def occupancy(self, resolution: float = 8.0, player_radius: float = 16.0) -> OccupancyGrid:
        """Rasterise free space on a grid of ``resolution`` map units (cached per arguments)."""
        if not resolution > 0:
            raise ValueError(f"resolution={resolution} must be > 0 map units")
        if not player_radius >= 0:
            raise ValueError(f"player_radius={player_radius} must be >= 0")
        key = (float(resolution), float(player_radius))
        if key in self._grids:
            return self._grids[key]
        xmin, ymin, xmax, ymax = self.bbox
        nx = int(math.ceil((xmax - xmin) / resolution))
        ny = int(math.ceil((ymax - ymin) / resolution))
        xs = xmin + (np.arange(nx) + 0.5) * resolution
        ys = ymin + (np.arange(ny) + 0.5) * resolution
        X, Y = np.meshgrid(xs, ys)
        inside = self._border_outside(xs, ys) if not self.one_sided.any() else self._inside(X, Y)
        r = float(player_radius)
        blocked = self._wall_mask(xs, ys, r)
        for ox, oy, orad in self.obstacles:
            blocked |= (np.abs(X - ox) < r + orad) & (np.abs(Y - oy) < r + orad)
        if self.reachable_from is not None:
            inside = inside & self.reachable(X, Y)
        free = inside & ~blocked
        grid = OccupancyGrid(free=free, inside=inside, origin=(xmin, ymin),
                             resolution=float(resolution), player_radius=r)
        self._grids[key] = grid
        return grid

    def _wall_mask(self, xs: np.ndarray, ys: np.ndarray, r: float) -> np.ndarray:
        """``[len(ys), len(xs)]`` cells whose centre's open box of half-side ``r`` meets a wall."""
        x0, y0 = xs[0], ys[0]
        h = xs[1] - xs[0] if len(xs) > 1 else 1.0
        ny, nx = len(ys), len(xs)
        blocked = np.zeros((ny, nx), bool)
        for (x1, y1), (x2, y2) in self.walls:
            ix0 = max(int(math.floor((min(x1, x2) - r - x0) / h)) - 1, 0)
            ix1 = min(int(math.ceil((max(x1, x2) + r - x0) / h)) + 2, nx)
            iy0 = max(int(math.floor((min(y1, y2) - r - y0) / h)) - 1, 0)
            iy1 = min(int(math.ceil((max(y1, y2) + r - y0) / h)) + 2, ny)
            if ix0 >= ix1 or iy0 >= iy1:
                continue
            cx = xs[ix0:ix1][None, :]
            cy = ys[iy0:iy1][:, None]
            nxv, nyv = y1 - y2, x2 - x1
            hit = ((min(x1, x2) < cx + r) & (max(x1, x2) > cx - r)
                   & (min(y1, y2) < cy + r) & (max(y1, y2) > cy - r)
                   & (np.abs(nxv * (cx - x1) + nyv * (cy - y1)) < r * (abs(nxv) + abs(nyv))))
            blocked[iy0:iy1, ix0:ix1] |= hit
        return blocked

    def _border_outside(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Inside mask for walls without orientation: all but the space connected to the border.

        Walls are drawn as the cells they cross (a 4-connected barrier), so the flood fill
        from the border cannot leak through a closed outline.
        """
        h = xs[1] - xs[0] if len(xs) > 1 else 1.0
        open_ = ~self._wall_mask(xs, ys, 0.5 * h * (1 + 1e-9))
        lab = _label_components(open_)
        border = set(np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]])).tolist()) - {-1}
        outside = np.isin(lab, list(border)) if border else np.zeros_like(open_)
        return ~outside

    # -- distances ---------------------------------------------------------------------------
    def _snap(self, grid: OccupancyGrid, p: Sequence[float]) -> tuple[int, int]:
        """Nearest free cell to position ``p`` (the cell under it when free)."""
        c = grid.world_to_cell(np.asarray(p, float))
        if grid.in_bounds(c) and grid.free[c[0], c[1]]:
            return int(c[0]), int(c[1])
        fy, fx = np.nonzero(grid.free)
        if len(fy) == 0:
            raise ValueError("the map has no free space at this resolution/player_radius")
        centres = grid.cell_to_world(np.stack([fy, fx], -1))
        k = int(np.argmin(((centres - np.asarray(p, float)) ** 2).sum(-1)))
        return int(fy[k]), int(fx[k])

    _adjacency = staticmethod(grid_adjacency)

    def _dijkstra(self, grid: OccupancyGrid, src: tuple[int, int], dst: tuple[int, int] | None = None):
        """Grid shortest paths from ``src``: full Dijkstra, or A* (Euclidean heuristic) to ``dst``."""
        ny, nx = grid.shape
        adj = self._adjacency(grid)
        dist = [math.inf] * (ny * nx)
        parent = [-1] * (ny * nx)
        s = src[0] * nx + src[1]
        dist[s] = 0.0
        if dst is None:
            heap = [(0.0, s)]
            while heap:
                d, i = heapq.heappop(heap)
                if d > dist[i]:
                    continue
                for j, w in adj[i]:
                    nd = d + w
                    if nd < dist[j]:
                        dist[j] = nd
                        parent[j] = i
                        heapq.heappush(heap, (nd, j))
            return dist, parent
        # A*: the 16-neighbour metric is >= the Euclidean distance, so the heuristic is consistent
        ty, tx = dst
        t = ty * nx + tx
        h = grid.resolution
        heap3 = [(h * math.hypot(src[0] - ty, src[1] - tx), 0.0, s)]
        while heap3:
            _, d, i = heapq.heappop(heap3)
            if d > dist[i]:
                continue
            if i == t:
                break
            for j, w in adj[i]:
                nd = d + w
                if nd < dist[j]:
                    dist[j] = nd
                    parent[j] = i
                    jy, jx = divmod(j, nx)
                    heapq.heappush(heap3, (nd + h * math.hypot(jy - ty, jx - tx), nd, j))
        return dist, parent

    def distance_field(self, p: Sequence[float], *, resolution: float = 8.0,
                       player_radius: float = 16.0) -> np.ndarray:
        """Geodesic distance from ``p`` to every cell of :meth:`occupancy` (``inf`` if unreachable).

        Dijkstra on the free cells with a 16-neighbourhood (axis, diagonal and knight moves,
        no corner cutting). Relative to the exact shortest path of the player's box
        (:meth:`geodesic_distance`) it is longer by at most 2.7% (the metric's worst direction)
        plus about one cell per bend (free space is quantised to cell centres) and up to a cell
        for snapping ``p`` to its cell; straight axis-aligned runs are exact. Use it to bin many
        goals by distance from one start; results are cached per start cell (64 fields).

        Example:
            >>> import numpy as np
            >>> w = np.array([[[0, 0], [0, 64]], [[0, 64], [640, 64]], [[640, 64], [640, 0]],
            ...               [[640, 0], [0, 0]]], float)
            >>> geo = MapGeometry(w, one_sided=np.ones(4, bool))
            >>> f = geo.distance_field((20, 36))
            >>> grid = geo.occupancy()
            >>> iy, ix = grid.world_to_cell((620, 36))
            >>> float(f[iy, ix])
            600.0
        """
        grid = self.occupancy(resolution, player_radius)
        src = self._snap(grid, p)
        return self._field_and_parent(grid, src)[0]

    def _field_and_parent(self, grid: OccupancyGrid, src: tuple[int, int]):
        key = (grid.resolution, grid.player_radius, src)
        if key not in self._fields:
            dist, parent = self._dijkstra(grid, src)
            f = np.asarray(dist, float).reshape(grid.shape)
            f.flags.writeable = False
            if len(self._fields) >= 64:
                self._fields.pop(next(iter(self._fields)))
            self._fields[key] = (f, parent)
        return self._fields[key]

    def lookup(self, field_: np.ndarray, xy: np.ndarray, *, resolution: float = 8.0,
               player_radius: float = 16.0) -> np.ndarray:
        """Values of a :meth:`distance_field` at positions ``xy`` (``inf`` outside the grid)."""
        grid = self.occupancy(resolution, player_radius)
        cells = grid.world_to_cell(np.asarray(xy, float))
        ok = grid.in_bounds(cells)
        out = np.full(cells.shape[:-1], np.inf)
        out[ok] = field_[cells[ok][..., 0], cells[ok][..., 1]]
        return out

    def _line_of_sight(self, grid: OccupancyGrid, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(int(math.ceil(np.abs(b - a).max() / (grid.resolution * 0.25))), 1)
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        cells = grid.world_to_cell(a[None] + t * (b - a)[None])
        if not grid.in_bounds(cells).all():
            return False
        if not grid.free[cells[:, 0], cells[:, 1]].all():
            return False
        # consecutive samples that change row and column must not cut a blocked corner
        d = np.abs(np.diff(cells, axis=0)).sum(-1) == 2
        if d.any():
            c0, c1 = cells[:-1][d], cells[1:][d]
            if not (grid.free[c0[:, 0], c1[:, 1]] & grid.free[c1[:, 0], c0[:, 1]]).all():
                return False
        return True

    def segment_free(self, a: Sequence[float], b: Sequence[float], player_radius: float = 16.0) -> bool:
        """Whether the player's box, moved in a straight line from ``a`` to ``b``, touches no wall.

        Exact (separating-axis test of the segment against each wall or obstacle grown by the
        box); touching is allowed. Both end points are assumed to be inside the map.
        """
        r = float(player_radius)
        ax, ay = float(a[0]), float(a[1])
        bx, by = float(b[0]), float(b[1])
        w = self.walls
        x1, y1, x2, y2 = w[:, 0, 0], w[:, 0, 1], w[:, 1, 0], w[:, 1, 1]
        eps = 1e-6
        sep = (np.maximum(x1, x2) + r <= min(ax, bx) + eps) | (np.minimum(x1, x2) - r >= max(ax, bx) - eps)
        sep |= (np.maximum(y1, y2) + r <= min(ay, by) + eps) | (np.minimum(y1, y2) - r >= max(ay, by) - eps)
        nx_, ny_ = y1 - y2, x2 - x1
        scale = np.hypot(nx_, ny_)
        ext = r * (np.abs(nx_) + np.abs(ny_))
        wa = nx_ * x1 + ny_ * y1
        pa, pb = nx_ * ax + ny_ * ay, nx_ * bx + ny_ * by
        sep |= (np.minimum(pa, pb) >= wa + ext - eps * scale) | (np.maximum(pa, pb) <= wa - ext + eps * scale)
        mx, my = ay - by, bx - ax
        if mx or my:
            s2 = math.hypot(mx, my)
            ext2 = r * (abs(mx) + abs(my))
            pp = mx * ax + my * ay
            p1, p2 = mx * x1 + my * y1, mx * x2 + my * y2
            sep |= (np.minimum(p1, p2) - ext2 >= pp - eps * s2) | (np.maximum(p1, p2) + ext2 <= pp + eps * s2)
        if not sep.all():
            return False
        if len(self.obstacles):
            o = self.obstacles
            h = o[:, 2] + r
            sep = (o[:, 0] + h <= min(ax, bx) + eps) | (o[:, 0] - h >= max(ax, bx) - eps)
            sep |= (o[:, 1] + h <= min(ay, by) + eps) | (o[:, 1] - h >= max(ay, by) - eps)
            if mx or my:
                pc = mx * o[:, 0] + my * o[:, 1]
                ext3 = h * (abs(mx) + abs(my))
                sep |= (pc - ext3 >= pp - eps * s2) | (pc + ext3 <= pp + eps * s2)
            if not sep.all():
                return False
        return True

    def _corner_points(self, r: float) -> np.ndarray:
        """Vertices of the walls grown by the player's box (where taut paths bend), free only."""
        key = ("corners", float(r))
        if key not in self._fields:
            d = r + 1e-3
            ends = self.walls.reshape(-1, 2)
            pts = [ends + np.array(o) * d for o in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
            if len(self.obstacles):
                o = self.obstacles
                for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                    pts.append(o[:, :2] + np.stack([sx * (o[:, 2] + d), sy * (o[:, 2] + d)], 1))
            pts = np.unique(np.concatenate(pts).round(6), axis=0)
            keep = np.concatenate([~self._touches_wall(c[:, 0], c[:, 1], r)
                                   for c in np.array_split(pts, max(1, len(pts) // 256))])
            self._fields[key] = pts[keep]
        return self._fields[key]

    def geodesic_path(self, p: Sequence[float], q: Sequence[float], *, resolution: float = 8.0,
                      player_radius: float = 16.0, exact: bool = True) -> np.ndarray:
        """Wall-aware shortest path ``(K, 2)`` from ``p`` to ``q`` (empty if unreachable).

        1. Shortest grid path on the occupancy grid (16-neighbourhood): read from a cached
           :meth:`distance_field` of ``p`` when there is one, else by A* search.
        2. String pulling on the grid: from each kept waypoint the path jumps to the farthest
           following grid waypoint reachable along a straight segment through free cells.
           This removes the grid metric's bias; what remains is the free-space quantisation
           (the path bends up to about half a cell too far from each corner).
        3. With ``exact=True``, each bend is moved onto the nearest vertex of the walls grown by
           the player's box (within 3 cells) when that shortens the path, and the path is
           string-pulled again with the exact :meth:`segment_free` test. Every segment of the
           result is then collision-free for the player's box, and a path bending around
           isolated corners is the exact shortest path (see ``docs/geometry.md``).
        """
        grid = self.occupancy(resolution, player_radius)
        src, dst = self._snap(grid, p), self._snap(grid, q)
        key = (grid.resolution, grid.player_radius, src)
        if key in self._fields:
            _, parent = self._fields[key]
        else:
            _, parent = self._dijkstra(grid, src, dst)
        nx = grid.shape[1]
        i, s = dst[0] * nx + dst[1], src[0] * nx + src[1]
        if i != s and parent[i] < 0:
            return np.zeros((0, 2))
        chain = [i]
        while chain[-1] != s:
            chain.append(parent[chain[-1]])
        cells = np.array([divmod(c, nx) for c in reversed(chain)])
        pts = grid.cell_to_world(cells)
        pts = np.concatenate([np.asarray(p, float)[None], pts, np.asarray(q, float)[None]])
        out = [pts[0]]
        k = 0
        while k < len(pts) - 1:
            # advance along the grid path while the shortcut from pts[k] stays in free cells
            j = k + 1
            while j + 1 < len(pts) and self._line_of_sight(grid, pts[k], pts[j + 1]):
                j += 1
            out.append(pts[j])
            k = j
        if not exact or len(out) <= 2:
            return np.asarray(out)
        return self._refine(out, float(player_radius), 3.0 * grid.resolution)

    def _refine(self, pts: list[np.ndarray], r: float, radius: float) -> np.ndarray:
        corners = self._corner_points(r)
        bent = [pts[0]]
        for i in range(1, len(pts) - 1):
            prev, cur, nxt = bent[-1], pts[i], pts[i + 1]
            near = corners[np.abs(corners - cur).max(1) <= radius]
            cost_cur = math.dist(prev, cur) + math.dist(cur, nxt)
            best = cur
            if len(near):
                cost = np.linalg.norm(near - prev, axis=1) + np.linalg.norm(near - nxt, axis=1)
                for k in np.argsort(cost):
                    if cost[k] >= cost_cur - 1e-9:
                        break
                    if self.segment_free(prev, near[k], r) and self.segment_free(near[k], nxt, r):
                        best = near[k]
                        break
            bent.append(best)
        bent.append(pts[-1])
        out = [bent[0]]
        k = 0
        while k < len(bent) - 1:
            j = k + 1
            while j + 1 < len(bent) and self.segment_free(bent[k], bent[j + 1], r):
                j += 1
            out.append(bent[j])
            k = j
        return np.asarray(out)

    def geodesic_distance(self, p: Sequence[float], q: Sequence[float], *, resolution: float = 8.0,
                          player_radius: float = 16.0, exact: bool = True) -> float:
        """Length of :meth:`geodesic_path` from ``p`` to ``q`` (``inf`` if unreachable)."""
        path = self.geodesic_path(p, q, resolution=resolution, player_radius=player_radius, exact=exact)
        if len(path) == 0:
            return math.inf
        return float(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())

    # -- sampling and plots ---------------------------------------------------------------------
    def sample_free(self, rng: np.random.Generator | int | None, n: int, player_radius: float = 16.0,
                    *, resolution: float = 8.0) -> np.ndarray:
        """``n`` uniform positions ``(n, 2)`` in the largest connected free component.

        Each sample is a uniform point of a uniformly chosen free cell, re-drawn until
        :meth:`is_free` confirms it exactly.
        """
        if n < 0:
            raise ValueError(f"n={n} must be >= 0")
        rng = np.random.default_rng(rng)
        grid = self.occupancy(resolution, player_radius)
        comp = np.argwhere(grid.largest_component())
        if len(comp) == 0:
            raise ValueError("the map has no free space at this resolution/player_radius")
        out = np.zeros((n, 2))
        for k in range(n):
            c = comp[rng.integers(len(comp))]
            centre = grid.cell_to_world(c)
            out[k] = centre  # free by construction; used if 20 jittered draws all fail
            for _ in range(20):
                xy = centre + (rng.random(2) - 0.5) * grid.resolution
                if self.is_free(xy[0], xy[1], player_radius):
                    out[k] = xy
                    break
        return out

    def rasterize(self, resolution: float = 4.0, *, player_radius: float = 0.0) -> tuple[np.ndarray, tuple]:
        """Top-down picture: ``(image [ny, nx] uint8, extent)``; 0 void, 1 free, 2 near a wall.

        ``extent`` is ``(xmin, xmax, ymin, ymax)`` for ``imshow(img, origin="lower", extent=...)``.
        With ``player_radius > 0`` the cells the player cannot reach next to walls are marked 2.
        """
        grid = self.occupancy(resolution, player_radius)
        img = np.zeros(grid.shape, np.uint8)
        img[grid.inside] = 2
        img[grid.free] = 1
        return img, grid.extent


def visibility_shortest_paths(geometry: "MapGeometry", pairs, player_radius: float = 16.0) -> np.ndarray:
    """Exact shortest paths of the player's box between point pairs, by brute force.

    Builds the visibility graph over every free corner of the grown walls (networkx) and
    runs Dijkstra per pair. Quadratic in the number of corners: a reference for tests and
    accuracy benchmarks of :meth:`MapGeometry.geodesic_distance`, not for the hot path.

    Returns:
        ``(len(pairs),)`` path lengths in map units (``inf`` when unreachable raises
        ``networkx.NetworkXNoPath``).
    """
    import networkx as nx

    r = player_radius
    corners = np.array([c for c in geometry._corner_points(r) if geometry.is_free(*c, r)])
    g = nx.Graph()
    for i in range(len(corners)):
        for j in range(i + 1, len(corners)):
            if geometry.segment_free(corners[i], corners[j], r):
                g.add_edge(i, j, weight=float(np.linalg.norm(corners[i] - corners[j])))
    out = []
    for p, q in pairs:
        h = g.copy()
        for name, pt in (("p", p), ("q", q)):
            h.add_node(name)
            for i, c in enumerate(corners):
                if geometry.segment_free(pt, c, r):
                    h.add_edge(name, i, weight=float(np.linalg.norm(np.subtract(pt, c))))
        if geometry.segment_free(p, q, r):
            h.add_edge("p", "q", weight=math.dist(p, q))
        out.append(nx.shortest_path_length(h, "p", "q", weight="weight"))
    return np.array(out)
