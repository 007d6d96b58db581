"""Random ViZDoom mazes written as UDMF WAD files by our own code.

SFL (Hoang et al. 2021) evaluates on SPTM's ViZDoom mazes, whose training maze was used with
many random wall-texture variants. This module makes mazes of the same kind from a seed:
a ``rows x cols`` grid of square cells, a perfect maze (randomised depth-first search, one
path between any two cells) with optionally a fraction of the remaining walls knocked out to
create loops, random freedoom2 wall textures per map variant, and optional decoration things
as visual landmarks. The result is a PWAD whose maps ``MAP01..MAPnn`` share one geometry and
differ in textures, plus the :class:`~torchrl_sfl.envs.geometry.MapGeometry` of that geometry.

Layout (map units, y up): cell ``(r, c)`` has its centre at ``((c + 0.5) * cell_size,
(r + 0.5) * cell_size)``; walls are solid blocks of ``wall_thickness`` centred on the cell
boundaries, so neighbouring cell centres are exactly ``cell_size`` apart. All open space is one
sector; each boundary between open space and a solid block is a one-sided blocking linedef with
the open side on its right (v1 -> v2). The engine builds BSP nodes itself when it loads a UDMF
map, so no node builder is needed.

Example:
    >>> maze = generate_maze(4, 5, seed=3, texture_variants=2)
    >>> maze.map_names
    ['MAP01', 'MAP02']
    >>> maze.cell_center(0, 0)
    (48.0, 48.0)
    >>> maze.bfs_steps((0, 0), (0, 0))
    0
    >>> import tempfile, pathlib
    >>> path = maze.write_wad(pathlib.Path(tempfile.mkdtemp()) / "maze.wad")
    >>> path.read_bytes()[:4]
    b'PWAD'
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from torchrl_sfl.envs.geometry import MapGeometry
from torchrl_sfl.envs.wad import freedoom2_flats, freedoom2_textures, write_wad

__all__ = ["generate_maze", "Maze", "DEFAULT_TEXTURES", "LANDMARK_THINGS"]

#: Wall textures of the freedoom2 IWAD (bundled with vizdoom) used by default: varied colours
#: and patterns so that texture variants look different.
DEFAULT_TEXTURES: tuple[str, ...] = (
    "STARTAN2", "BRICK1", "WOOD1", "STONE2", "TEKGREN2", "BROWN1", "METAL1", "MARBLE1",
    "BIGBRIK1", "BRICK7", "BRONZE1", "CEMENT1", "COMPBLUE", "CRATE1", "GRAY1", "ICKWALL1",
    "MODWALL1", "PANEL1", "PIPE2", "ROCK1", "SLADWALL", "STONE4", "SUPPORT3", "TEKWALL1",
    "WOOD3", "ASHWALL2", "BSTONE1", "GSTONE1", "BROWNGRN", "STARG1", "SP_ROCK1", "ZIMMER1",
)
#: Decoration things used as landmarks (Doom editor numbers; all solid, radius 16):
#: 32 red pillar, 35 candelabra, 44 blue torch, 31 green pillar.
LANDMARK_THINGS: tuple[int, ...] = (32, 35, 44, 31)
_THING_RADIUS = 16.0


def _fmt(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:.4f}"


@dataclass
class Maze:
    """A generated maze: passage layout, geometry, textures and WAD writer.

    Attributes:
        rows, cols: number of cells along y and x.
        cells: ``(2 * rows + 1, 2 * cols + 1)`` bool block grid, True = open. Cell ``(r, c)``
            is block ``(2r + 1, 2c + 1)``; block ``(2r + 1, 2c + 2)`` is the wall between
            ``(r, c)`` and ``(r, c + 1)``; even-even blocks are the always-solid pillars.
            Block row index grows with y.
        cell_size, wall_thickness, wall_height: sizes in map units.
        textures: per map variant, ``{(block row, block col): texture}`` for every solid block.
        objects: ``(M, 3)`` landmark things ``x, y, type`` (each against a wall face of a cell).
        start: player start ``(x, y, angle in degrees)``.
        seed: the generator seed.
    """

    rows: int
    cols: int
    cells: np.ndarray
    cell_size: float
    wall_thickness: float
    wall_height: float
    textures: list[dict[tuple[int, int], str]]
    objects: np.ndarray
    start: tuple[float, float, float]
    seed: int
    floor_texture: str = "FLOOR0_1"
    ceiling_texture: str = "CEIL1_1"
    light_level: int = 192
    _geometry: MapGeometry | None = field(default=None, repr=False)

    # -- layout ------------------------------------------------------------------------------
    @property
    def map_names(self) -> list[str]:
        """``["MAP01", ...]``, one map per texture variant."""
        return [f"MAP{i + 1:02d}" for i in range(len(self.textures))]

    def _check_cell(self, r: int, c: int) -> None:
        if not (0 <= r < self.rows and 0 <= c < self.cols):
            raise ValueError(f"cell ({r}, {c}) is outside the maze: rows in [0, {self.rows}), cols in [0, {self.cols})")

    def cell_center(self, r: int, c: int) -> tuple[float, float]:
        """Map position ``(x, y)`` of the centre of cell ``(r, c)``."""
        self._check_cell(r, c)
        return ((c + 0.5) * self.cell_size, (r + 0.5) * self.cell_size)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """Cell ``(r, c)`` containing map position ``(x, y)`` (clipped to the maze)."""
        r = int(np.clip(np.floor(y / self.cell_size), 0, self.rows - 1))
        c = int(np.clip(np.floor(x / self.cell_size), 0, self.cols - 1))
        return r, c

    def neighbours(self, r: int, c: int) -> list[tuple[int, int]]:
        """Cells reachable from ``(r, c)`` in one step (no wall in between)."""
        self._check_cell(r, c)
        out = []
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < self.rows and 0 <= cc < self.cols and self.cells[2 * r + 1 + dr, 2 * c + 1 + dc]:
                out.append((rr, cc))
        return out

    def bfs_steps_from(self, r: int, c: int) -> np.ndarray:
        """``(rows, cols)`` number of cell steps from ``(r, c)`` to every cell (-1 unreachable)."""
        d = np.full((self.rows, self.cols), -1, np.int64)
        d[r, c] = 0
        q = deque([(r, c)])
        while q:
            a = q.popleft()
            for b in self.neighbours(*a):
                if d[b] < 0:
                    d[b] = d[a] + 1
                    q.append(b)
        return d

    def bfs_steps(self, a: Sequence[int], b: Sequence[int]) -> int:
        """Number of cell-to-cell steps on the shortest passage path from cell ``a`` to ``b``."""
        self._check_cell(*b)
        return int(self.bfs_steps_from(*a)[tuple(b)])

    def graph(self):
        """The passage graph as a ``networkx.Graph`` over cells ``(r, c)``."""
        import networkx as nx  # noqa: PLC0415

        g = nx.Graph()
        g.add_nodes_from((r, c) for r in range(self.rows) for c in range(self.cols))
        for r in range(self.rows):
            for c in range(self.cols):
                for b in self.neighbours(r, c):
                    g.add_edge((r, c), b)
        return g

    # -- geometry ----------------------------------------------------------------------------
    def _block_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower/upper coordinates of the block columns (same along rows and columns)."""
        s, t = self.cell_size, self.wall_thickness
        n = 2 * max(self.rows, self.cols) + 1
        lo = np.array([(j // 2) * s + (t / 2 if j % 2 else -t / 2) for j in range(n)])
        hi = np.array([(j // 2) * s + t / 2 if j % 2 == 0 else (j // 2 + 1) * s - t / 2 for j in range(n)])
        return lo, hi

    def linedefs(self, variant: int = 0) -> tuple[np.ndarray, list[str]]:
        """Wall linedefs ``(L, 2, 2)`` (open side on the right) and their textures for ``variant``.

        Collinear boundary pieces with the same texture are merged into one linedef.
        """
        if not 0 <= variant < len(self.textures):
            raise ValueError(f"variant={variant} out of range [0, {len(self.textures)})")
        tex = self.textures[variant]
        lo, hi = self._block_bounds()
        open_ = self.cells
        nby, nbx = open_.shape
        runs: dict[tuple, list[tuple[int, str]]] = {}
        for i in range(nby):
            for j in range(nbx):
                if not open_[i, j]:
                    continue
                for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    ii, jj = i + di, j + dj
                    if open_[ii, jj]:
                        continue
                    # key: (axis, side, boundary index) ; position along the boundary
                    if di:
                        runs.setdefault(("h", di, i), []).append((j, tex[(ii, jj)]))
                    else:
                        runs.setdefault(("v", dj, j), []).append((i, tex[(ii, jj)]))
        segs, names = [], []
        for (axis, side, k), items in sorted(runs.items()):
            items.sort()
            start = 0
            while start < len(items):
                end = start
                while (end + 1 < len(items) and items[end + 1][0] == items[end][0] + 1
                       and items[end + 1][1] == items[start][1]):
                    end += 1
                a, b = items[start][0], items[end][0]
                name = items[start][1]
                if axis == "h":
                    y = lo[k] if side == -1 else hi[k]
                    x0, x1 = lo[a], hi[b]
                    # solid below (side -1): free above -> walk -x; solid above: walk +x
                    seg = ((x1, y), (x0, y)) if side == -1 else ((x0, y), (x1, y))
                else:
                    x = lo[k] if side == -1 else hi[k]
                    y0, y1 = lo[a], hi[b]
                    # solid to the left: free on +x -> walk +y; solid to the right: walk -y
                    seg = ((x, y0), (x, y1)) if side == -1 else ((x, y1), (x, y0))
                segs.append(seg)
                names.append(name)
                start = end + 1
        return np.asarray(segs, float), names

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the maze including its outer walls."""
        t = self.wall_thickness
        return (-t / 2, -t / 2, self.cols * self.cell_size + t / 2, self.rows * self.cell_size + t / 2)

    @property
    def geometry(self) -> MapGeometry:
        """The maze's :class:`MapGeometry` (walls plus the landmark things as solid obstacles)."""
        if self._geometry is None:
            segs, _ = self.linedefs(0)
            obst = np.concatenate([self.objects[:, :2], np.full((len(self.objects), 1), _THING_RADIUS)], 1)
            things = np.concatenate([
                np.array([[self.start[0], self.start[1], self.start[2], 1.0]]),
                np.stack([self.objects[:, 0], self.objects[:, 1], np.zeros(len(self.objects)),
                          self.objects[:, 2]], 1)]) if len(self.objects) else np.array(
                [[self.start[0], self.start[1], self.start[2], 1.0]])
            self._geometry = MapGeometry(segs, bbox=self.bbox, one_sided=np.ones(len(segs), bool),
                                         obstacles=obst, things=things)
        return self._geometry

    # -- WAD ---------------------------------------------------------------------------------
    def textmap(self, variant: int = 0) -> str:
        """UDMF ``TEXTMAP`` text (namespace ``zdoom``) of map variant ``variant``."""
        segs, names = self.linedefs(variant)
        verts: dict[tuple[float, float], int] = {}
        out = ['namespace = "zdoom";', ""]
        x, y, ang = self.start
        out.append(f"thing {{ x = {_fmt(x)}; y = {_fmt(y)}; type = 1; angle = {int(ang)}; "
                   "coop = true; single = true; dm = true; skill1 = true; skill2 = true; "
                   "skill3 = true; skill4 = true; skill5 = true; }")
        for ox, oy, typ in self.objects:
            out.append(f"thing {{ x = {_fmt(ox)}; y = {_fmt(oy)}; type = {int(typ)}; angle = 0; "
                       "coop = true; single = true; dm = true; skill1 = true; skill2 = true; "
                       "skill3 = true; skill4 = true; skill5 = true; }")
        vlines, llines, slines = [], [], []
        for k, ((x1, y1), (x2, y2)) in enumerate(segs):
            ids = []
            for p in ((x1, y1), (x2, y2)):
                if p not in verts:
                    verts[p] = len(verts)
                    vlines.append(f"vertex {{ x = {_fmt(p[0])}; y = {_fmt(p[1])}; }}")
                ids.append(verts[p])
            llines.append(f"linedef {{ v1 = {ids[0]}; v2 = {ids[1]}; sidefront = {k}; blocking = true; }}")
            slines.append(f'sidedef {{ sector = 0; texturemiddle = "{names[k]}"; }}')
        out += vlines + llines + slines
        out.append(f"sector {{ heightfloor = 0; heightceiling = {_fmt(self.wall_height)}; "
                   f'texturefloor = "{self.floor_texture}"; textureceiling = "{self.ceiling_texture}"; '
                   f"lightlevel = {int(self.light_level)}; }}")
        return "\n".join(out) + "\n"

    def write_wad(self, path: str | Path) -> Path:
        """Write the PWAD (maps ``MAP01..MAPnn``, UDMF) to ``path``; returns the path.

        Bytes depend only on the generator arguments (same seed -> identical file).
        """
        path = Path(path)
        if not path.parent.is_dir():
            raise FileNotFoundError(f"directory of {str(path)!r} does not exist")
        lumps = []
        for v, name in enumerate(self.map_names):
            lumps += [(name, b""), ("TEXTMAP", self.textmap(v).encode("ascii")), ("ENDMAP", b"")]
        return write_wad(path, lumps)


def _perfect_maze(rows: int, cols: int, rng: np.random.Generator) -> np.ndarray:
    """Randomised depth-first search (recursive backtracker) on the block grid."""
    open_ = np.zeros((2 * rows + 1, 2 * cols + 1), bool)
    seen = np.zeros((rows, cols), bool)
    r, c = int(rng.integers(rows)), int(rng.integers(cols))
    stack = [(r, c)]
    seen[r, c] = True
    open_[2 * r + 1, 2 * c + 1] = True
    while stack:
        r, c = stack[-1]
        nbrs = [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= r + dr < rows and 0 <= c + dc < cols and not seen[r + dr, c + dc]]
        if not nbrs:
            stack.pop()
            continue
        rr, cc = nbrs[int(rng.integers(len(nbrs)))]
        seen[rr, cc] = True
        open_[2 * rr + 1, 2 * cc + 1] = True
        open_[r + rr + 1, c + cc + 1] = True  # the wall block between the two cells
        stack.append((rr, cc))
    return open_


def _known_textures() -> frozenset[str]:
    """freedoom2 wall textures; without vizdoom installed, only :data:`DEFAULT_TEXTURES`."""
    try:
        return freedoom2_textures()
    except ImportError:
        return frozenset(DEFAULT_TEXTURES)


def _known_flats() -> frozenset[str]:
    try:
        return freedoom2_flats()
    except ImportError:
        return frozenset({"FLOOR0_1", "CEIL1_1", "FLAT5_1", "CEIL3_5", "FLOOR4_8", "FLAT1"})


def _check_textures(textures: Sequence[str] | None) -> tuple[str, ...]:
    known = _known_textures()
    if textures is None:
        return tuple(t for t in DEFAULT_TEXTURES if t in known)
    textures = tuple(str(t).upper() for t in textures)
    if len(textures) == 0:
        raise ValueError("textures is empty: give at least one freedoom2 wall texture name")
    bad = [t for t in textures if t not in known]
    if bad:
        raise ValueError(f"unknown wall texture(s) {bad}: not a freedoom2 wall texture; "
                         f"use e.g. {list(DEFAULT_TEXTURES[:6])} (see wad.freedoom2_textures())")
    return textures


def generate_maze(
    rows: int,
    cols: int,
    *,
    cell_size: float = 96.0,
    loops: float = 0.0,
    seed: int = 0,
    texture_variants: int = 1,
    objects: bool = True,
    wall_height: float = 128,
    wall_thickness: float = 16.0,
    textures: Sequence[str] | None = None,
    n_objects: int | None = None,
    floor_texture: str = "FLOOR0_1",
    ceiling_texture: str = "CEIL1_1",
) -> Maze:
    """Generate a random maze (deterministic in ``seed``).

    Args:
        rows, cols: number of cells (each >= 2).
        cell_size: distance between neighbouring cell centres, map units. The open width of a
            cell is ``cell_size - wall_thickness`` and must be >= 48 (the player is 32 wide).
        loops: fraction in [0, 1] of the walls left by the perfect maze that are removed
            (0 = perfect maze, one path between any two cells; 1 = no interior walls).
        seed: random seed for layout, textures and objects.
        texture_variants: number of maps ``MAP01..`` with the same geometry and independent
            random wall textures (1..99).
        objects: place landmark decorations (things 32/35/44/31) against cell walls, at most
            one per cell; needs ``cell_size - wall_thickness >= 72``.
        wall_height: floor-to-ceiling height.
        wall_thickness: thickness of the solid walls and pillars.
        textures: wall texture pool (freedoom2 names); default :data:`DEFAULT_TEXTURES`.
            Names are checked against the freedoom2 IWAD shipped with vizdoom (without vizdoom
            installed, against :data:`DEFAULT_TEXTURES` only).
        n_objects: number of landmark things; default ``max(1, rows * cols // 6)``, at most
            one per cell.
        floor_texture, ceiling_texture: freedoom2 flats.

    Raises:
        ValueError: on out-of-range sizes or unknown texture names (the message names them).

    Example:
        >>> m = generate_maze(3, 3, seed=0, loops=0.0, objects=False)
        >>> g = m.graph()
        >>> g.number_of_edges()  # a perfect maze is a spanning tree: cells - 1 passages
        8
    """
    _check_maze_size(rows, cols)
    rows, cols = int(rows), int(cols)
    pool = _check_maze_args(loops, cell_size, wall_thickness, texture_variants, wall_height, textures,
                            floor_texture, ceiling_texture)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0]))
    open_ = _perfect_maze(rows, cols, rng)
    if loops > 0:
        _remove_walls(open_, loops, rng)
    variants = [_wall_textures(open_, pool, np.random.default_rng(np.random.SeedSequence([int(seed), 1, v])))
                for v in range(texture_variants)]
    objs = np.zeros((0, 3))
    if objects:
        objs = _place_objects(open_, cell_size, wall_thickness, n_objects,
                              np.random.default_rng(np.random.SeedSequence([int(seed), 2])))
    start = ((0 + 0.5) * cell_size, (0 + 0.5) * cell_size, 0.0)
    return Maze(rows=rows, cols=cols, cells=open_, cell_size=float(cell_size),
                wall_thickness=float(wall_thickness), wall_height=float(wall_height),
                textures=variants, objects=objs, start=start, seed=int(seed),
                floor_texture=floor_texture.upper(), ceiling_texture=ceiling_texture.upper())


def _check_maze_size(rows, cols) -> None:
    for name, v in (("rows", rows), ("cols", cols)):
        if int(v) != v or v < 2 or v > 64:
            raise ValueError(f"{name}={v} must be an integer in [2, 64]")


def _check_maze_args(loops, cell_size, wall_thickness, texture_variants, wall_height, textures,
                     floor_texture, ceiling_texture) -> list[str]:
    """Check :func:`generate_maze`'s arguments; the wall texture pool."""
    if not 0.0 <= loops <= 1.0:
        raise ValueError(f"loops={loops} must be in [0, 1] (fraction of remaining walls removed)")
    if not 0 < wall_thickness:
        raise ValueError(f"wall_thickness={wall_thickness} must be > 0")
    if cell_size - wall_thickness < 48:
        raise ValueError(f"cell_size={cell_size} is too small for wall_thickness={wall_thickness}: "
                         f"cell_size - wall_thickness must be >= 48 map units")
    if not 1 <= texture_variants <= 99:
        raise ValueError(f"texture_variants={texture_variants} must be in [1, 99] (maps MAP01..MAP99)")
    if wall_height < 64:
        raise ValueError(f"wall_height={wall_height} must be >= 64 (the player is 56 tall)")
    pool = _check_textures(textures)
    flats = _known_flats()
    for nm, fl in (("floor_texture", floor_texture), ("ceiling_texture", ceiling_texture)):
        if fl.upper() not in flats:
            raise ValueError(f"{nm}={fl!r} is not a freedoom2 flat (e.g. 'FLOOR0_1', 'CEIL1_1')")
    return pool


def _remove_walls(open_: np.ndarray, loops: float, rng: np.random.Generator) -> None:
    """Open a ``loops`` fraction of the interior walls left by the perfect maze (in place)."""
    n_i, n_j = open_.shape
    walls = [(i, j) for i in range(1, n_i - 1) for j in range(1, n_j - 1)
             if (i + j) % 2 == 1 and not open_[i, j]]
    k = int(round(loops * len(walls)))
    for idx in rng.permutation(len(walls))[:k]:
        open_[walls[idx]] = True


def _wall_textures(open_: np.ndarray, pool: Sequence[str], trng: np.random.Generator) -> dict[tuple[int, int], str]:
    """One texture per solid block; pillars take the texture of an adjacent wall block."""
    solid = [(i, j) for i in range(open_.shape[0]) for j in range(open_.shape[1]) if not open_[i, j]]
    tex: dict[tuple[int, int], str] = {}
    for (i, j) in solid:
        if i % 2 == 0 and j % 2 == 0:
            continue
        tex[(i, j)] = pool[int(trng.integers(len(pool)))]
    for (i, j) in solid:
        if i % 2 == 0 and j % 2 == 0:
            adj = [tex[(i + di, j + dj)] for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0))
                   if (i + di, j + dj) in tex]
            tex[(i, j)] = adj[0] if adj else pool[int(trng.integers(len(pool)))]
    return tex


def _place_objects(open_: np.ndarray, cell_size: float, wall_thickness: float, n_objects: int | None,
                   orng: np.random.Generator) -> np.ndarray:
    """Landmark things ``(N, 3)`` (x, y, type) against wall faces, at most one per cell.

    Each stands 2 units in front of its face so the sprite is not clipped by the wall. Their
    collision box reaches to ``(cell_size - wall_thickness) / 2 - 34`` from the cell centre: the
    centre and the straight centre-to-centre paths through the cell stay free, the corridor is
    only narrowed.
    """
    rows, cols = (open_.shape[0] - 1) // 2, (open_.shape[1] - 1) // 2
    if cell_size - wall_thickness < 72:
        raise ValueError(f"objects=True needs cell_size - wall_thickness >= 72 (got cell_size={cell_size}, "
                         f"wall_thickness={wall_thickness}); pass objects=False for smaller cells")
    n = max(1, rows * cols // 6) if n_objects is None else int(n_objects)
    if n < 0:
        raise ValueError(f"n_objects={n_objects} must be >= 0")
    n = min(n, rows * cols)
    off = (cell_size - wall_thickness) / 2 - 2.0
    rows_out = []
    for k in orng.permutation(rows * cols)[:n]:
        r, c = divmod(int(k), cols)
        sides = [(dr, dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                 if not open_[2 * r + 1 + dr, 2 * c + 1 + dc]]
        if not sides:
            continue
        dr, dc = sides[int(orng.integers(len(sides)))]
        typ = LANDMARK_THINGS[int(orng.integers(len(LANDMARK_THINGS)))]
        rows_out.append(((c + 0.5) * cell_size + dc * off, (r + 0.5) * cell_size + dr * off, typ))
    return np.asarray(rows_out, float).reshape(-1, 3)
