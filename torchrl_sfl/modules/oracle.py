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

__all__ = ["ORACLE_ENCODER", "OraclePoseEncoder", "oracle_centers"]

#: The name that selects the oracle encoder where an encoder preset is chosen
#: (``examples/sfl_vizdoom.py --encoder oracle``).
ORACLE_ENCODER = "oracle"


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
        out_norm: float = 10.0,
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
        self.register_buffer("centers", centers.clone())
        self.register_buffer("headings", torch.arange(heading_bins, dtype=torch.float32) * (2 * math.pi / heading_bins))
        self.sigma = float(sigma)
        self.kappa = (heading_bins / math.pi) ** 2
        self.heading_weight = float(heading_weight)
        self.out_norm = float(out_norm)

    @classmethod
    def from_geometry(cls, geometry, *, spacing: float = 40.0, sigma: float | None = None,
                      **kwargs) -> "OraclePoseEncoder":
        """The encoder with centres every ``spacing`` map units over the map
        (:func:`oracle_centers`) and ``sigma = spacing / 2`` unless given.

        Example:
            >>> from torchrl_sfl.envs.mazes import generate_maze
            >>> OraclePoseEncoder.from_geometry(generate_maze(rows=3, cols=3, seed=1).geometry).feature_dim
            72
        """
        return cls(oracle_centers(geometry, spacing), sigma=spacing / 2 if sigma is None else sigma, **kwargs)

    @property
    def feature_dim(self) -> int:
        """Width of the features: the number of centres plus ``heading_bins``."""
        return int(self.centers.shape[0] + self.headings.shape[0])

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
        d2 = (flat[:, None, :2] - self.centers[None]).pow(2).sum(-1)
        pos = torch.exp(-d2 / (2 * self.sigma**2))
        angle = torch.deg2rad(flat[:, 2:3])
        head = torch.exp(self.kappa * (torch.cos(angle - self.headings[None]) - 1.0))
        w = self.heading_weight
        feats = torch.cat([math.sqrt(1.0 - w) * fixed_norm(pos, 1.0), math.sqrt(w) * fixed_norm(head, 1.0)], dim=-1)
        return (self.out_norm * feats).reshape(*batch, self.feature_dim)
