"""Frame-stack helpers for image goals.

SFL (supplement C.1/C.3) gives the ViZDoom agent the last 4 frames as its state and the goal
as "the first-person image at the goal position, stacked 4 times", so that state and goal
have the same shape and go through the same encoder. TorchRL's
:class:`~torchrl.envs.CatFrames` stacks the observation history; :class:`GoalFrameStack`
repeats a constant goal frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec, Unbounded
from torchrl.envs import Transform

__all__ = ["GoalFrameStack"]


class GoalFrameStack(Transform):
    """Repeat an image ``N`` times along its channel dimension (``dim=-3``).

    ``(C, H, W) -> (N * C, H, W)``, the layout ``CatFrames(N, dim=-3)`` produces for a
    history of identical frames, so a goal matches a stacked observation.

    Args:
        N: number of copies (>= 1).
        in_keys: image keys (default ``["goal_pixels"]``).
        out_keys: output keys (default: ``in_keys``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = GoalFrameStack(4)
        >>> td = t(TensorDict({"goal_pixels": torch.zeros(3, 120, 160, dtype=torch.uint8)}))
        >>> td["goal_pixels"].shape
        torch.Size([12, 120, 160])
    """

    def __init__(self, N: int = 4, *, in_keys: Sequence | None = None, out_keys: Sequence | None = None) -> None:
        if isinstance(N, bool) or not isinstance(N, int) or N < 1:
            raise ValueError(f"N={N!r} must be an int >= 1")
        in_keys = ["goal_pixels"] if in_keys is None else list(in_keys)
        out_keys = in_keys if out_keys is None else list(out_keys)
        if len(out_keys) != len(in_keys):
            raise ValueError(f"out_keys={out_keys} must have one entry per in_key {in_keys}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.N = N
        # the goal is constant within an episode and envs hand back the same tensor every
        # step: repeat it once and reuse the result while neither tensor was modified
        self._cache: tuple | None = None

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim < 3:
            raise ValueError(f"GoalFrameStack expects images (..., C, H, W), got shape {tuple(obs.shape)}")
        c = self._cache
        if c is not None and c[0] is obs and c[1] == obs._version and c[3] == c[2]._version:
            return c[2]
        reps = [1] * obs.ndim
        reps[-3] = self.N
        out = obs.repeat(*reps)
        self._cache = (obs, obs._version, out, out._version)
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        for ik, ok in zip(self.in_keys, self.out_keys):
            spec = observation_spec[ik]
            shape = list(spec.shape)
            shape[-3] *= self.N
            if isinstance(spec, Bounded):
                low = spec.space.low.repeat(*[self.N if i == len(shape) - 3 else 1 for i in range(len(shape))])
                high = spec.space.high.repeat(*[self.N if i == len(shape) - 3 else 1 for i in range(len(shape))])
                new = Bounded(low=low, high=high, shape=shape, dtype=spec.dtype, device=spec.device)
            else:
                new = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
            observation_spec[ok] = new
        return observation_spec
