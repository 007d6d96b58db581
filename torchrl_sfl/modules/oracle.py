"""Oracle features: a fixed feature map of the true pose (a diagnostic, not SFL).

:class:`OraclePoseEncoder` replaces the learned image encoder by radial basis functions of
the ground-truth pose ``[x, y, angle]`` that :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv`
reports under ``"pose"`` (and, for the goal of an evaluation task, ``"goal_pose"``). It is
**privileged information**: the agent is told where it is. With perfect features,
localisation is nearly perfect, so what remains of a gap to the paper lies in the landmark
graph, the SF learning and the navigation policy, isolated from representation learning.
Results obtained with it are "oracle features" rows, never SFL's own.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from torchrl_sfl.modules.encoders import fixed_norm

__all__ = ["ORACLE_ENCODER", "ORACLE_SETTINGS", "OraclePoseEncoder", "geodesic_rbf_table",
           "oracle_centers"]

#: The name that selects the oracle encoder where an encoder preset is chosen
#: (``examples/sfl_vizdoom.py --encoder oracle``).
ORACLE_ENCODER = "oracle"

#: The settings of the ``"oracle"`` encoder preset (:meth:`OraclePoseEncoder.from_geometry`
#: arguments): RBF centres every 80 units, a gaze block 80 units ahead and geodesic distances;
#: docs/ablations.md has the position-and-heading code it replaced (centres every 40 units,
#: straight-line distances, no gaze block).
ORACLE_SETTINGS = dict(spacing=80.0, gaze=80.0, geodesic=True)


def oracle_centers(geometry, spacing: float = 40.0) -> torch.Tensor:
    """RBF centres on a ``spacing``-unit grid over a map: the centres of the grid cells
    inside the map, and of the cells next to them (so that every reachable pose has centres
    around it), ``(K, 2)`` float32.

    Args:
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`.
        spacing: grid spacing in map units (> 0).

    Example:
        >>> from torchrl_sfl.envs.mazes import generate_maze
        >>> oracle_centers(generate_maze(rows=3, cols=3, seed=1).geometry).shape
        torch.Size([64, 2])
    """
    if not spacing > 0:
        raise ValueError(f"spacing={spacing} must be > 0 map units")
    grid = geometry.occupancy(float(spacing), 0.0)
    keep = grid.inside.copy()
    for axis in (0, 1):  # dilate by one cell along each axis, then diagonally through the second pass
        for shift in (1, -1):
            rolled = np.roll(keep, shift, axis=axis)
            edge = [slice(None)] * 2
            edge[axis] = 0 if shift == 1 else -1
            rolled[tuple(edge)] = False
            keep = keep | rolled
    iy, ix = np.nonzero(keep)
    x0, y0 = grid.origin
    xy = np.stack([x0 + (ix + 0.5) * spacing, y0 + (iy + 0.5) * spacing], axis=1)
    return torch.as_tensor(xy, dtype=torch.float32)


def geodesic_rbf_table(geometry, centers: torch.Tensor, sigma: float, *, resolution: float = 16.0,
                       player_radius: float = 16.0) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float]]:
    """RBFs of the *geodesic* distance (around walls) to each centre, tabulated per grid cell.

    On :meth:`MapGeometry.occupancy(resolution, player_radius) <torchrl_sfl.envs.geometry.MapGeometry.occupancy>`,
    every centre is snapped to its nearest free cell, Dijkstra's distances over the grid's
    16-neighbourhood moves (:func:`~torchrl_sfl.envs.occupancy.grid_adjacency`) are taken from
    it up to ``4 sigma``, and ``exp(-d^2 / (2 sigma^2))`` is stored per cell. A cell that is not
    free takes the row of its nearest free cell (a position against a wall reads the free
    space beside it).

    Returns:
        ``table`` ``(ny * nx, K)`` float32 (row ``iy * nx + ix``), ``free`` ``(ny, nx)`` bool and
        the grid's ``origin``.

    Example:
        >>> from torchrl_sfl.envs.mazes import generate_maze
        >>> geo = generate_maze(rows=3, cols=3, seed=1).geometry
        >>> table, free, origin = geodesic_rbf_table(geo, oracle_centers(geo, 80.0), 40.0)
        >>> table.shape[0] == free.numel(), bool((table >= 0).all() and (table <= 1).all())
        (True, True)
    """
    from scipy import ndimage
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    from torchrl_sfl.envs.occupancy import grid_adjacency

    grid = geometry.occupancy(float(resolution), float(player_radius))
    free = grid.free
    ny, nx = free.shape
    adj = grid_adjacency(grid)
    rows = np.repeat(np.arange(ny * nx), [len(a) for a in adj])
    cols = np.array([j for a in adj for j, _ in a], dtype=np.int64)
    vals = np.array([w for a in adj for _, w in a], dtype=float)
    graph = csr_matrix((vals, (rows, cols)), shape=(ny * nx, ny * nx))
    free_xy = grid.cell_to_world(np.argwhere(free))
    free_flat = np.flatnonzero(free.ravel())
    c = np.asarray(centers, float)
    nearest = free_flat[np.argmin(((c[:, None] - free_xy[None]) ** 2).sum(-1), axis=1)]
    dist = dijkstra(graph, indices=nearest, limit=4.0 * sigma)  # (K, ny * nx), inf beyond the limit
    table = np.exp(-np.minimum(dist, 1e6) ** 2 / (2.0 * sigma**2)).T  # (ny * nx, K)
    # a wall cell reads its nearest free cell
    _, (iy, ix) = ndimage.distance_transform_edt(~free, return_indices=True)
    table = table[(iy * nx + ix).ravel()]
    return torch.as_tensor(table, dtype=torch.float32), torch.as_tensor(free), grid.origin


class OraclePoseEncoder(nn.Module):
    """Fixed features of the true pose: an RBF grid over ``(x, y)`` plus a heading code.

    For a pose ``[x, y, angle_degrees]``, the position part holds
    ``exp(-|xy - c_k|^2 / (2 sigma^2))`` for every centre ``c_k`` and the heading part
    ``exp(kappa (cos(angle - h_j) - 1))`` for ``heading_bins`` headings ``h_j`` spread over
    360 degrees (``kappa = (heading_bins / pi)^2``, a width of about half a bin). Each part
    is scaled to unit norm, weighted by ``sqrt(1 - heading_weight)`` and
    ``sqrt(heading_weight)``, and the concatenation has norm ``out_norm``. Two poses' feature
    cosine is thus ``(1 - heading_weight) * position cosine + heading_weight * heading
    cosine``: 1 for equal poses, about 0 for positions many ``sigma`` apart and headings
    half a turn apart. The heading part lets ``psi(phi(s), a)`` tell turns and moves apart;
    its small weight keeps the SF similarity (localisation) about position.

    With ``gaze > 0`` the position part is split in two halves of equal weight: the RBFs of
    the position and the RBFs of the *gaze point*, ``gaze`` map units ahead along the
    heading (what the agent is facing, as a camera view would tell). A move forward then
    shifts the gaze block the way it shifts the position block, which makes the
    action-conditional SF ``psi(phi(s), a)`` easier to fit than from a position code and a
    separate heading code (``benchmarks/sf_fit_oracle.py --hops``).

    With ``geometry`` given (``geodesic=True`` in :meth:`from_geometry`) the RBFs are of the
    geodesic distance around walls (:func:`geodesic_rbf_table`, tabulated on a 16-unit grid)
    instead of the straight-line one, and the gaze point stops at the first wall along the
    heading: two poses on either side of a wall then have unrelated features, as two camera
    views would. With straight-line RBFs they look alike, and the agent is localised to
    landmarks behind walls.

    There is nothing to train (the centres are a buffer; no parameters), and the output is a
    deterministic function of the pose. Use it with ``SFLConfig.feature_train_frames=0``
    (no feature loss), ``obs_key="pose"`` and ``goal_key="goal_pose"``; the frame stack is
    irrelevant. A pose with a NaN entry (e.g. ``"goal_pose"`` of an episode without a goal)
    gives NaN features. The features are **privileged information** (the ground-truth
    pose): runs with them are "oracle features" rows, a diagnostic of the graph, SF and
    navigation path, never SFL itself.

    Args:
        centers: ``(K, 2)`` RBF centres in map units (:func:`oracle_centers`, or
            :meth:`from_geometry`).
        sigma: RBF width in map units (> 0).
        heading_bins: number of heading centres (>= 1).
        heading_weight: share of the squared feature norm given to the heading, in [0, 1).
        gaze: distance of the gaze point ahead in map units (>= 0; 0: no gaze block).
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry` for geodesic RBFs
            (``None``: straight-line distances).
        out_norm: L2 norm of the features (> 0; 10 as the learned encoders).

    Example:
        >>> import torch
        >>> enc = OraclePoseEncoder(torch.tensor([[0.0, 0.0], [40.0, 0.0], [0.0, 40.0]]), sigma=20.0)
        >>> enc.feature_dim, enc.obs_shape
        (11, (3,))
        >>> f = enc(torch.tensor([[0.0, 0.0, 90.0], [0.0, 0.0, 90.0], [40.0, 40.0, 270.0]]))
        >>> f.shape, bool(torch.equal(f[0], f[1])), round(float(f.norm(dim=-1)[0]), 4)
        (torch.Size([3, 11]), True, 10.0)
    """

    def __init__(
        self,
        centers: torch.Tensor,
        *,
        sigma: float = 20.0,
        heading_bins: int = 8,
        heading_weight: float = 0.1,
        gaze: float = 0.0,
        out_norm: float = 10.0,
        geometry=None,
    ) -> None:
        super().__init__()
        centers = torch.as_tensor(centers, dtype=torch.float32)
        if centers.ndim != 2 or centers.shape[1] != 2 or centers.shape[0] < 1:
            raise ValueError(f"centers must have shape (K, 2) with K >= 1; got {tuple(centers.shape)}")
        if not sigma > 0:
            raise ValueError(f"sigma={sigma} must be > 0 map units")
        if isinstance(heading_bins, bool) or not isinstance(heading_bins, int) or heading_bins < 1:
            raise ValueError(f"heading_bins={heading_bins!r} must be an int >= 1")
        if not 0.0 <= heading_weight < 1.0:
            raise ValueError(f"heading_weight={heading_weight} must be in [0, 1)")
        if not out_norm > 0:
            raise ValueError(f"out_norm={out_norm} must be > 0")
        if not gaze >= 0:
            raise ValueError(f"gaze={gaze} must be >= 0 map units (0: no gaze block)")
        self.register_buffer("centers", centers.clone())
        self.register_buffer("headings", torch.arange(heading_bins, dtype=torch.float32) * (2 * math.pi / heading_bins))
        self.sigma = float(sigma)
        self.kappa = (heading_bins / math.pi) ** 2
        self.heading_weight = float(heading_weight)
        self.gaze = float(gaze)
        self.out_norm = float(out_norm)
        self.geodesic = geometry is not None
        if self.geodesic:  # not persistent: rebuilt from the geometry, kept out of checkpoints
            table, free, origin = geodesic_rbf_table(geometry, centers, self.sigma, resolution=self._RES)
            self.register_buffer("table", table, persistent=False)
            self.register_buffer("free", free, persistent=False)
            self.origin = (float(origin[0]), float(origin[1]))

    _RES = 16.0  # grid resolution of the geodesic table (map units)

    def _cells(self, xy: torch.Tensor) -> torch.Tensor:
        """Rows of :attr:`table` of positions ``(N, 2)`` (clamped to the grid)."""
        ny, nx = self.free.shape
        ix = torch.floor((xy[:, 0] - self.origin[0]) / self._RES).long().clamp(0, nx - 1)
        iy = torch.floor((xy[:, 1] - self.origin[1]) / self._RES).long().clamp(0, ny - 1)
        return iy * nx + ix

    def _rbf(self, xy: torch.Tensor) -> torch.Tensor:
        if self.geodesic:
            out = self.table[self._cells(torch.nan_to_num(xy))]
            return torch.where(torch.isnan(xy).any(-1, keepdim=True), torch.full_like(out, float("nan")), out)
        return torch.exp(-(xy[:, None] - self.centers[None]).pow(2).sum(-1) / (2 * self.sigma**2))

    def _gaze_point(self, xy: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """The point ``gaze`` units ahead, or with geodesic RBFs the last free point before a wall."""
        direction = torch.cat([torch.cos(angle), torch.sin(angle)], dim=-1)
        if not self.geodesic:
            return xy + self.gaze * direction
        k = max(int(math.ceil(self.gaze / (self._RES / 2))), 1)
        steps = torch.linspace(0.0, self.gaze, k + 1, dtype=xy.dtype)  # (k + 1,) from the position
        pts = xy[:, None] + steps[None, :, None] * direction[:, None]  # (N, k + 1, 2)
        ok = self.free.reshape(-1)[self._cells(torch.nan_to_num(pts.reshape(-1, 2)))].reshape(pts.shape[:2])
        ok[:, 0] = True
        last = ok.long().cumprod(dim=1).sum(dim=1) - 1  # the last sample before the first wall
        return pts[torch.arange(len(pts)), last]

    @classmethod
    def from_geometry(cls, geometry, *, spacing: float = 40.0, sigma: float | None = None,
                      geodesic: bool = False, **kwargs) -> "OraclePoseEncoder":
        """The encoder with centres every ``spacing`` map units over the map
        (:func:`oracle_centers`) and ``sigma = spacing / 2`` unless given; ``geodesic=True``
        measures the RBFs' distances around the map's walls.

        Example:
            >>> from torchrl_sfl.envs.mazes import generate_maze
            >>> OraclePoseEncoder.from_geometry(generate_maze(rows=3, cols=3, seed=1).geometry).feature_dim
            72
        """
        return cls(oracle_centers(geometry, spacing), sigma=spacing / 2 if sigma is None else sigma,
                   geometry=geometry if geodesic else None, **kwargs)

    @property
    def feature_dim(self) -> int:
        """Width of the features: the number of centres plus ``heading_bins``."""
        return int(self.centers.shape[0] * (2 if self.gaze > 0 else 1) + self.headings.shape[0])

    @property
    def obs_shape(self) -> tuple[int]:
        """The shape of one observation: a pose ``(3,)``."""
        return (3,)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        """Features ``(*batch, feature_dim)`` of poses ``(*batch, 3)`` (x, y, angle in degrees)."""
        if pose.shape[-1] != 3:
            raise ValueError(f"OraclePoseEncoder expects poses [x, y, angle] (last dim 3); got {tuple(pose.shape)}")
        pose = pose.to(self.centers.dtype)
        batch = pose.shape[:-1]
        flat = pose.reshape(-1, 3)
        pos = self._rbf(flat[:, :2])
        angle = torch.deg2rad(flat[:, 2:3])
        head = torch.exp(self.kappa * (torch.cos(angle - self.headings[None]) - 1.0))
        w = self.heading_weight
        blocks = [pos] + ([self._rbf(self._gaze_point(flat[:, :2], angle))] if self.gaze > 0 else [])
        share = math.sqrt(1.0 / len(blocks))  # the position blocks split the position weight equally
        position = torch.cat([share * fixed_norm(b, 1.0) for b in blocks], dim=-1)
        feats = torch.cat([math.sqrt(1.0 - w) * position, math.sqrt(w) * fixed_norm(head, 1.0)], dim=-1)
        return (self.out_norm * feats).reshape(*batch, self.feature_dim)


def __getattr__(name: str):
    # ORACLE_AGENT_SETTINGS, the agent settings of the oracle rows: those of every fixed-feature
    # run, :data:`~torchrl_sfl.agents.config.FIXED_FEATURE_AGENT_SETTINGS` (the same dict), read
    # when asked for (torchrl_sfl.agents imports this package: no import at load time)
    if name == "ORACLE_AGENT_SETTINGS":
        from torchrl_sfl.agents.config import FIXED_FEATURE_AGENT_SETTINGS

        return FIXED_FEATURE_AGENT_SETTINGS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
