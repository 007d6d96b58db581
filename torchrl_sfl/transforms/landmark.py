"""Localisation against the landmark graph, as a TorchRL transform."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Transform

from torchrl_sfl.landmarks.graph import LandmarkGraph
from torchrl_sfl.landmarks.sfs import masked_sfs, window_median
from torchrl_sfl.landmarks.sfs import state_sf as _state_sf
from torchrl_sfl.modules.successor import SuccessorFeatureModel

__all__ = ["LandmarkGraphTransform"]


class LandmarkGraphTransform(Transform):
    """Localise every step against a :class:`LandmarkGraph` (Algorithm 2, lines 1-3).

    From the successor features of the current observation (computed here by
    ``sf_model`` or read from ``sf_key``) it writes, per environment:

    * ``"sf"``: ``psi(s, .)`` of shape ``(A, d)`` (when ``sf_model`` is given),
    * ``"state_sf"``: the normalised state SF ``psi(s) / |psi(s)|``,
    * ``"landmark"``: ``argmax_l S_l`` where ``S`` is the SFS to every landmark, or its
      median over the last ``window`` steps (supplement D.1; W=8 in ViZDoom, 1 in MiniGrid),
    * ``"sfs"``: ``S`` itself, ``(C,)`` per environment (-1 in unused slots), which the
      frontier policy's SFS reach rule reads,
    * ``"landmark_sfs"``: ``max_l S_l``; ``"localized"``: ``max_l S_l > delta_local``
      (``delta_local=None`` localises every step to the argmax, our reading of the
      MiniGrid setting ``delta_local = 1``),
    * ``"landmark_from"``: the last landmark the agent was localised at *before* this step
      (-1 if none), so that the learner can count transitions ``landmark_from -> landmark``,
    * the per-environment state carried to the next step: ``"landmark_last"`` and, for
      ``window > 1``, the SFS history ``"sfs_history"`` and its length ``"sfs_count"``.

    :meth:`transform_observation_spec` declares all of them (:meth:`output_spec_dict`).
    The transform works in two places:

    * inside an env (``TransformedEnv(env, Compose(InitTracker(), LandmarkGraphTransform(...)))``):
      ``_step`` reads the previous state from the root tensordict, ``_reset`` starts it
      afresh for the environments being reset;
    * as a module at the head of a policy (``forward``), which is what multi-process
      collectors need so that workers see the learner's graph and SF weights. There the
      state is read from and written to the root, reset on ``"is_init"``, and carried
      between steps by the env's ``TensorDictPrimer`` (see :meth:`state_spec`).

    Both give the same outputs for the same observations and episode starts.

    Args:
        graph: the landmark graph (read only).
        sf_model: maps observations to ``psi(s, .)``; if ``None`` the SFs are read from
            ``sf_key``.
        in_key: observation key.
        sf_key: key of ``psi(s, .)``.
        window: SFS median window W.
        delta_local: localisation threshold (``None``: always localise).
        median_rule: how the window's median is taken (:func:`~torchrl_sfl.landmarks.sfs.window_median`):
            ``"lower"`` (ours) or ``"authors"`` (true median, the last value while the window fills).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sfl.landmarks import LandmarkGraph
        >>> g = LandmarkGraph(capacity=3, obs_shape=(2,), sf_dim=2)
        >>> _ = g.add(torch.zeros(2, 2, dtype=torch.uint8), torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
        >>> t = LandmarkGraphTransform(g, in_key="obs")
        >>> td = TensorDict({"sf": torch.tensor([[[0.9, 0.1]]]), "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
        >>> t(td)["landmark"]
        tensor([0])
        >>> sorted(t.output_spec_dict())
        ['landmark', 'landmark_from', 'landmark_last', 'landmark_sfs', 'localized', 'sfs', 'state_sf']
    """

    def __init__(
        self,
        graph: LandmarkGraph,
        sf_model: SuccessorFeatureModel | None = None,
        *,
        in_key: str = "pixels",
        sf_key: str = "sf",
        window: int = 1,
        delta_local: float | None = None,
        median_rule: str = "lower",
    ) -> None:
        if window < 1:
            raise ValueError(f"window={window} must be >= 1")
        if delta_local is not None and not -1.0 <= delta_local <= 1.0:
            raise ValueError(f"delta_local={delta_local} must be in [-1, 1] or None")
        super().__init__(in_keys=[in_key], out_keys=[])
        self.graph = graph
        self.sf_model = sf_model
        self.in_key = in_key
        self.sf_key = sf_key
        self.window = window
        self.delta_local = delta_local
        if median_rule not in ("lower", "authors"):
            raise ValueError(f"median_rule={median_rule!r}: use 'lower' or 'authors'")
        self.median_rule = median_rule

    # ------------------------------------------------------------------ core
    def _compute(self, obs_td: TensorDictBase, prev: TensorDictBase | None, fresh: torch.Tensor | None) -> dict:
        if self.sf_model is not None:
            model = self.sf_model
            was = model.training
            model.eval()
            try:
                with torch.no_grad():
                    sf = model(obs_td.get(self.in_key))
                    if hasattr(model, "used_sf"):  # centred SFs (SuccessorFeatureModel(center=True))
                        sf = model.used_sf(sf)
            finally:
                model.train(was)
        else:
            sf = obs_td.get(self.sf_key)
        B = sf.shape[0]
        ssf = _state_sf(sf)
        graph = self.graph
        S = masked_sfs(ssf, graph.sf, graph.valid)  # (B, C), -inf for empty slots (graph.localize's SFS)
        device = S.device
        fresh = torch.ones(B, dtype=torch.bool, device=device) if fresh is None else fresh.reshape(B).to(device)
        last = prev.get("landmark_last", None) if prev is not None else None
        none = torch.full((B,), -1, dtype=torch.long, device=device)
        last = none if last is None else torch.where(fresh, none, last.reshape(B).to(device))
        out = {"state_sf": ssf, "landmark_from": last.clone()}
        if self.sf_model is not None:
            out[self.sf_key] = sf
        if self.window > 1:
            hist, count = self._next_history(prev, S, fresh)
            agg = window_median(hist, count, rule=self.median_rule).masked_fill(~graph.valid, float("-inf"))
            out["sfs_history"] = hist
            out["sfs_count"] = count
        else:
            agg = S
        best, idx = agg.max(dim=1)
        finite = torch.isfinite(best)
        localized = graph.valid.any().expand(B) if self.delta_local is None else best > self.delta_local
        idx = torch.where(finite, idx, none)
        best = torch.where(finite, best, torch.full_like(best, -1.0))
        localized = localized & (idx >= 0)
        out["sfs"] = agg.nan_to_num(nan=-1.0, posinf=-1.0, neginf=-1.0)  # -1 wherever not finite
        out["landmark"] = idx
        out["landmark_sfs"] = best
        out["localized"] = localized
        out["landmark_last"] = torch.where(localized, idx, last)
        return out

    def _next_history(self, prev: TensorDictBase | None, S: torch.Tensor,
                      fresh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """This step's ``(B, W, C)`` SFS history (``S`` appended, most recent last) and ``(B,)``
        number of valid entries (1 at an episode start).

        A new tensor each step, not the carried one updated in place: a rollout keeps the
        tensordicts of earlier steps, whose histories must not change.
        """
        B, C = S.shape
        hist = prev.get("sfs_history", None) if prev is not None else None
        count = prev.get("sfs_count", None) if prev is not None else None
        if hist is None:
            hist = torch.zeros(B, self.window, C, device=S.device)
            count = torch.zeros(B, dtype=torch.long, device=S.device)
        hist = torch.cat([hist[:, 1:].to(S.device), S.unsqueeze(1)], dim=1)
        hist[:, -1].clamp_min_(-1.0)  # unused slots (-inf) enter the history as -1
        count = count.reshape(B).to(S.device)
        count = torch.where(fresh, torch.ones_like(count), (count + 1).clamp_max(self.window))
        return hist, count

    @staticmethod
    def _write(td: TensorDictBase, out: dict) -> TensorDictBase:
        for k, v in out.items():
            td.set(k, v)
        return td

    # ------------------------------------------------------------ env usage
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        fresh = torch.zeros(next_tensordict.shape[0] if next_tensordict.batch_dims else 1, dtype=torch.bool)
        return self._localize(next_tensordict, tensordict, fresh)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        fresh = None if reset is None else reset.reshape(-1)
        return self._localize(tensordict_reset, tensordict, fresh)

    def _localize(self, obs_td: TensorDictBase, prev: TensorDictBase | None, fresh) -> TensorDictBase:
        unbatched = obs_td.batch_dims == 0
        if unbatched:
            obs_td = obs_td.unsqueeze(0)
            prev = prev.unsqueeze(0) if prev is not None and prev.batch_dims == 0 else prev
        out = self._compute(obs_td, prev, fresh)
        if unbatched:
            out = {k: v.squeeze(0) for k, v in out.items()}
            obs_td = obs_td.squeeze(0)
        return self._write(obs_td, out)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # a stateless call would localise every step as an episode start: refuse it
        raise RuntimeError(
            "LandmarkGraphTransform carries state between steps: use it inside a TransformedEnv "
            "(_step/_reset) or call it as a module (forward, with 'is_init' and the primed state)"
        )

    # --------------------------------------------------------- module usage
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get("is_init", None)
        fresh = None if is_init is None else is_init.reshape(tensordict.shape[0] if tensordict.batch_dims else 1)
        return self._localize(tensordict, tensordict, fresh)

    # ---------------------------------------------------------------- specs
    def state_spec(self, batch_shape: torch.Size = torch.Size([])) -> Composite:
        """Specs of the per-environment state to prime (``TensorDictPrimer``) when the
        transform runs inside a policy."""
        C = self.graph.capacity
        spec = {"landmark_last": Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long)}
        if self.window > 1:
            spec["sfs_history"] = Unbounded(shape=(*batch_shape, self.window, C))
            spec["sfs_count"] = Bounded(0, self.window, shape=batch_shape, dtype=torch.long)
        return Composite(spec, shape=batch_shape)

    def output_spec_dict(self, batch_shape: torch.Size = torch.Size([])) -> dict:
        """Specs of every entry the transform writes, the carried state included.

        ``"landmark_sfs"`` is a cosine similarity, in ``[-1, 1]`` up to rounding (a state
        equal to a landmark may give ``1 + 1e-7``), hence unbounded.
        """
        C = self.graph.capacity
        d = self.graph.sf_dim
        specs = {
            "state_sf": Unbounded(shape=(*batch_shape, d)),
            "landmark": Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long),
            "landmark_from": Bounded(-1, C - 1, shape=batch_shape, dtype=torch.long),
            "landmark_sfs": Unbounded(shape=batch_shape),
            "sfs": Unbounded(shape=(*batch_shape, C)),
            "localized": Categorical(2, shape=batch_shape, dtype=torch.bool),
        }
        if self.sf_model is not None:
            specs[self.sf_key] = Unbounded(shape=(*batch_shape, self.sf_model.num_actions, d))
        for k, v in self.state_spec(batch_shape).items():
            specs[k] = v
        return specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the specs of :meth:`output_spec_dict` to the env's observation spec."""
        for k, v in self.output_spec_dict(observation_spec.shape).items():
            observation_spec[k] = v
        return observation_spec
