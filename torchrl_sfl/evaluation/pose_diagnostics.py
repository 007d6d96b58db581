"""Ground-truth diagnostics of a landmark graph on ViZDoom: where the landmarks truly are.

:class:`PoseDiagnosticsTrainer` is an :class:`~torchrl_sfl.agents.SFLTrainer` that also
remembers the true pose of every landmark (from the candidate step it was taken from) and
the localisation error of the localised training steps. The agent never sees poses (the
env's ``"pose"`` entry): they only measure landmark coverage of the map and localisation
error afterwards (:meth:`PoseDiagnosticsTrainer.diagnostics`). Used by
``examples/sfl_vizdoom.py``.
"""

from __future__ import annotations

import collections

import numpy as np
import torch

from torchrl_sfl.agents import SFLTrainer

__all__ = ["PoseDiagnosticsTrainer"]


class PoseDiagnosticsTrainer(SFLTrainer):
    """SFLTrainer that also remembers the true pose of every landmark (from the candidate
    step it was taken from) and the poses of localised steps. The agent never sees poses;
    they only measure coverage and localisation error afterwards. They are saved in every
    checkpoint (``extra_state_dict``), so that a resumed run keeps them.

    The collected batches need a ``"pose"`` entry (``[x, y, angle]``, as
    :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` gives). Landmarks are matched to their
    candidate step by a hash of the observation.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        C = self.graph.capacity
        self.landmark_pose = torch.full((C, 2), float("nan"))
        self._order_seen = torch.full((C,), -1, dtype=torch.long)
        self._cand_pose: collections.OrderedDict = collections.OrderedDict()
        self._loc_err: collections.deque = collections.deque(maxlen=20_000)
        g = torch.Generator().manual_seed(12345)
        self._hash_w = torch.randint(1, 2**20, (int(np.prod(self.graph.obs_shape)),), generator=g)
        sd = getattr(self, "_pending_poses", None)  # restored from the resumed checkpoint
        side = None if self.checkpoint_path is None else self.checkpoint_path.with_name("checkpoint_poses.pt")
        if sd is None and side is not None and side.exists():  # runs of 2026-12-15 kept them beside it
            old = torch.load(side, weights_only=False)
            sd = old if old.get("frames") == self.frames else None
        if sd:
            self.landmark_pose, self._order_seen = sd["landmark_pose"], sd["order_seen"]
            self._cand_pose = collections.OrderedDict(sd["cand_pose"])
            self._loc_err.extend(sd["loc_err"])

    def extra_state_dict(self) -> dict:
        return {"poses": {"landmark_pose": self.landmark_pose, "order_seen": self._order_seen,
                          "cand_pose": list(self._cand_pose.items()), "loc_err": list(self._loc_err)}}

    def load_extra_state(self, state: dict) -> None:
        # runs inside SFLTrainer.__init__, before this class's attributes exist: keep it
        self._pending_poses = state.get("poses")

    def _hash(self, obs: torch.Tensor) -> list[int]:
        return (obs.flatten(1).long() * self._hash_w).sum(1).tolist()

    def update_graph(self, batch) -> None:
        c = self.config
        obs = batch.get(self.obs_key).transpose(0, 1).flatten(0, 1)
        pose = batch.get("pose").transpose(0, 1).flatten(0, 1)[:, :2]
        cand = (batch.get("landmark_sfs") < c.delta_add).transpose(0, 1).flatten()
        if not bool(self.graph.valid.any()):
            cand[0] = True  # the first landmark is seeded from the first step
        for h, p in zip(self._hash(obs[cand]), pose[cand]):
            self._cand_pose[h] = p
        while len(self._cand_pose) > 4 * self.graph.cand_obs.shape[0]:
            self._cand_pose.popitem(last=False)
        # localisation error of this batch against the landmark poses known so far
        lm = batch.get("landmark").transpose(0, 1).flatten()
        loc = batch.get("localized").transpose(0, 1).flatten() & (lm >= 0)
        if loc.any():
            d = (pose[loc] - self.landmark_pose[lm[loc]]).norm(dim=1)
            self._loc_err.extend(d[torch.isfinite(d)].tolist())
        super().update_graph(batch)
        g = self.graph
        new = g.valid & (g.order != self._order_seen)
        for i in new.nonzero().squeeze(1).tolist():
            p = self._cand_pose.get(self._hash(g.obs[i : i + 1])[0])
            self.landmark_pose[i] = p if p is not None else float("nan")
            self._order_seen[i] = g.order[i]

    def diagnostics(self, geometry, radius: float = 96.0) -> dict:
        """Landmark coverage (fraction of free 16-unit cells within ``radius`` map units of a
        landmark) and localisation error (distance of a localised step to its landmark)."""
        ok = self.graph.valid & torch.isfinite(self.landmark_pose).all(1)
        grid = geometry.occupancy(16.0, 16.0)
        cells = np.argwhere(grid.free)
        xy = torch.as_tensor(np.stack([grid.cell_to_world(c) for c in cells]), dtype=torch.float32)
        lp = self.landmark_pose[ok]
        cov = float((torch.cdist(xy, lp).min(1).values <= radius).float().mean()) if lp.numel() else float("nan")
        err = torch.tensor(list(self._loc_err)) if self._loc_err else torch.tensor([float("nan")])
        return {
            "landmarks_with_pose": int(ok.sum()),
            f"coverage_r{int(radius)}": cov,
            "loc_err_median": float(err.median()),
            f"loc_within_r{int(radius)}": float((err <= radius).float().mean()),
        }
