"""Hindsight Experience Replay as a replay-buffer transform.

:class:`HERTransform` relabels sampled transitions with goals that were *achieved* later in
the same trajectory (Andrychowicz et al., 2017), as the MSS baseline of Hoang et al. (2021,
supplement C.6) requires. It is a :class:`torchrl.envs.Transform` used as a
:class:`~torchrl.data.ReplayBuffer` transform: ``rb.append_transform(HERTransform(...))``.

Design (how the transform finds future goals):

* The transform holds a reference to the buffer's storage (``storage=rb.storage``).
* Every row carries a trajectory id (``traj_key``, by default the collector's
  ``("collector", "traj_ids")``, unique across workers of multi-process collectors) and a
  position in its trajectory. The position is either the env's step counter
  (``step_key="step_count"`` from :class:`~torchrl.envs.StepCounter`) or, by default, a
  write-sequence number that the transform's inverse pass (run by ``rb.extend``) stamps on
  every row (``seq_key``). Collector batches are ``[n_envs, time]``: flattened, each env's rows
  are in time order, and later extends get larger numbers, so sorting a trajectory's rows
  by sequence number puts them in time order. Trajectories are identified by id, never by
  ``done`` flags, so chunks of different envs that lie next to each other in storage are
  never joined.
* At sample time the transform sorts the storage's (trajectory, position) keys once per
  write (cached until the next ``extend``), finds each relabelled row in that order with a
  binary search, and draws its new goal from rows of the *same trajectory*: ``"future"``
  draws uniformly from the next ``future_limit`` rows (the goal is the achieved next
  observation, so it lies 1..``future_limit`` steps ahead), ``"final"`` takes the last
  stored row of the trajectory, ``"episode"`` any stored row of it.
* The reward (and ``terminated``/``done``) of *every* sampled row is recomputed from the
  goal-reached predicate, so relabelled and original rows follow one reward definition:
  ``success_reward`` (0) when reached, ``failure_reward`` (-1) otherwise.

Compared with :class:`torchrl.data.HERReplayBuffer`: that buffer finds episodes from
``done`` flags only (flattened batched collection joins chunks of different envs), has no
future step limit, relabels the first ``her_ratio * B`` rows of the batch instead of a random
subset, leaves ``terminated`` untouched, and needs an explicit achieved-goal entry. See
``docs/her.md``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.transforms import Transform

__all__ = [
    "GoalReward",
    "ExactGoalReward",
    "FeatureCosineGoalReward",
    "HERTransform",
]

_STRATEGIES = ("future", "final", "episode")


class GoalReward(nn.Module):
    """Sparse goal-reaching reward: ``success_reward`` if the goal is reached, else ``failure_reward``.

    Subclasses implement :meth:`reached`, a predicate on (achieved state, goal) batches.
    Calling the module returns the reward with a trailing singleton dimension.

    Args:
        success_reward: reward when the goal is reached (0 in MSS).
        failure_reward: reward otherwise (-1 in MSS).
    """

    def __init__(self, *, success_reward: float = 0.0, failure_reward: float = -1.0) -> None:
        super().__init__()
        self.success_reward = float(success_reward)
        self.failure_reward = float(failure_reward)

    def reached(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Boolean tensor of shape ``batch`` (no trailing dim): is ``goal`` reached?"""
        raise NotImplementedError

    def forward(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        hit = self.reached(achieved, goal)
        out = torch.full(hit.shape, self.failure_reward, device=hit.device)
        out[hit] = self.success_reward
        return out.unsqueeze(-1)


class ExactGoalReward(GoalReward):
    """Goal reached iff the achieved observation equals the goal observation exactly.

    This is MSS's MiniGrid reward (``delta_reach = 1``): the full top-down encoding of the
    next state must equal the goal state's encoding.

    Args:
        obs_ndim: number of trailing observation dims compared (3 for ``(H, W, C)`` grids).
        success_reward: reward when reached.
        failure_reward: reward otherwise.

    Example:
        >>> import torch
        >>> r = ExactGoalReward(obs_ndim=3)
        >>> a = torch.zeros(2, 9, 9, 3, dtype=torch.uint8); g = a.clone(); g[1, 0, 0, 0] = 1
        >>> r(a, g).squeeze(-1).tolist()
        [0.0, -1.0]
    """

    def __init__(
        self, *, obs_ndim: int = 3, success_reward: float = 0.0, failure_reward: float = -1.0
    ) -> None:
        super().__init__(success_reward=success_reward, failure_reward=failure_reward)
        if obs_ndim < 1:
            raise ValueError(f"obs_ndim={obs_ndim} must be >= 1")
        self.obs_ndim = obs_ndim

    def reached(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if achieved.shape != goal.shape:
            raise ValueError(
                f"achieved {tuple(achieved.shape)} and goal {tuple(goal.shape)} shapes differ"
            )
        return (achieved == goal).flatten(-self.obs_ndim).all(-1)


class FeatureCosineGoalReward(GoalReward):
    """Goal reached iff the cosine of encoder features exceeds ``threshold``.

    MSS's ViZDoom reward (supplement eq. 11): ``f(s')/|f(s')| . f(g)/|f(g)| > delta_reach``
    with ``delta_reach = 0.8``.

    Args:
        encoder: maps observations ``(*batch, ...)`` to features ``(*batch, d)``.
        threshold: cosine threshold in ``[-1, 1]``.
        success_reward: reward when reached.
        failure_reward: reward otherwise.

    Example:
        >>> import torch
        >>> r = FeatureCosineGoalReward(encoder=torch.nn.Identity(), threshold=0.8)
        >>> r(torch.tensor([[1.0, 0.0], [1.0, 0.0]]), torch.tensor([[2.0, 0.1], [0.0, 1.0]])).squeeze(-1).tolist()
        [0.0, -1.0]
    """

    def __init__(
        self,
        *,
        encoder: nn.Module,
        threshold: float = 0.8,
        success_reward: float = 0.0,
        failure_reward: float = -1.0,
    ) -> None:
        super().__init__(success_reward=success_reward, failure_reward=failure_reward)
        if not -1.0 <= threshold <= 1.0:
            raise ValueError(f"threshold={threshold} must lie in [-1, 1] (a cosine)")
        self.encoder = encoder
        self.threshold = float(threshold)

    @torch.no_grad()
    def reached(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        fa = nn.functional.normalize(self.encoder(achieved).float(), dim=-1)
        fg = nn.functional.normalize(self.encoder(goal).float(), dim=-1)
        return (fa * fg).sum(-1) > self.threshold


def _as_key(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


class HERTransform(Transform):
    """Replay-buffer transform that relabels sampled goals with achieved future states.

    Args:
        reward_fn: a :class:`GoalReward` (or any callable ``(achieved, goal) -> bool`` tensor of
            shape ``batch``) deciding whether a goal is reached.

    Keyword Args:
        storage: the replay buffer's storage (``rb.storage``), 1-D. Can be set later with
            :meth:`attach`.
        strategy: ``"future"`` (goals at most ``future_limit`` steps ahead), ``"final"`` (last
            stored state of the trajectory) or ``"episode"`` (any stored state of it).
        future_limit: maximum number of steps between a transition and its relabelled goal
            (supplement table 8: 10 FourRoom, 20 MultiRoom, 400 ViZDoom). Only for
            ``"future"``.
        relabel_ratio: fraction of each sampled batch relabelled, in ``[0, 1]``; the rows are
            a random subset.
        observation_key: observation whose next value is the achieved goal ("pixels").
        goal_key: goal entry replaced by relabelling ("goal_pixels"); ``("next", goal_key)``
            is written with the same goal (value targets read it).
        traj_key: per-row trajectory id, unique per episode (collector ``traj_ids``).
        step_key: per-row step within the episode (e.g. ``"step_count"`` of ``StepCounter``);
            ``None`` uses the write-sequence number stamped by this transform on extend.
        seq_key: key of that write-sequence number.
        reward_key, terminated_key, done_key, truncated_key: entries rewritten on every
            sampled row: reward from ``reward_fn``, ``terminated = reached``,
            ``done = reached | truncated``.
        relabeled_key: boolean flag ``(*batch, 1)`` written on sampled rows (``None`` to skip).
        generator: optional :class:`torch.Generator` for the relabelling draws.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        >>> her = HERTransform(ExactGoalReward(obs_ndim=1), storage=rb.storage,
        ...                    future_limit=3, relabel_ratio=1.0, observation_key="obs",
        ...                    goal_key="goal", traj_key="traj")
        >>> _ = rb.append_transform(her)
        >>> t = torch.arange(10.0).unsqueeze(-1)
        >>> _ = rb.extend(TensorDict(obs=t, goal=torch.full((10, 1), -1.0),
        ...     traj=torch.zeros(10, dtype=torch.long),
        ...     next=TensorDict(obs=t + 1, reward=torch.zeros(10, 1),
        ...                     done=torch.zeros(10, 1, dtype=torch.bool),
        ...                     terminated=torch.zeros(10, 1, dtype=torch.bool)), batch_size=[10]))
        >>> s = rb.sample()
        >>> bool(((s["goal"] - s["obs"] >= 1) & (s["goal"] - s["obs"] <= 3)).all())
        True
    """

    def __init__(
        self,
        reward_fn: GoalReward | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        storage=None,
        strategy: str = "future",
        future_limit: int | None = 10,
        relabel_ratio: float = 0.8,
        observation_key: NestedKey = "pixels",
        goal_key: NestedKey = "goal_pixels",
        traj_key: NestedKey = ("collector", "traj_ids"),
        step_key: NestedKey | None = None,
        seq_key: NestedKey = "_her_seq",
        reward_key: NestedKey = ("next", "reward"),
        terminated_key: NestedKey | None = ("next", "terminated"),
        done_key: NestedKey | None = ("next", "done"),
        truncated_key: NestedKey | None = ("next", "truncated"),
        relabeled_key: NestedKey | None = "her_relabeled",
        generator: torch.Generator | None = None,
    ) -> None:
        if strategy not in _STRATEGIES:
            raise ValueError(f"strategy={strategy!r}; choose one of {_STRATEGIES}")
        if strategy == "future":
            if future_limit is None or int(future_limit) < 1:
                raise ValueError(
                    f"future_limit={future_limit} must be an integer >= 1 for strategy='future'"
                )
        if not 0.0 <= relabel_ratio <= 1.0:
            raise ValueError(f"relabel_ratio={relabel_ratio} must lie in [0, 1]")
        if not callable(reward_fn):
            raise ValueError(f"reward_fn={reward_fn!r} is not callable")
        super().__init__(in_keys=[], out_keys=[])
        self.reward_fn = reward_fn
        self.strategy = strategy
        self.future_limit = int(future_limit) if future_limit is not None else None
        self.relabel_ratio = float(relabel_ratio)
        self.observation_key = _as_key(observation_key)
        self.achieved_key = ("next",) + self.observation_key
        self.goal_key = _as_key(goal_key)
        self.traj_key = _as_key(traj_key)
        self.step_key = None if step_key is None else _as_key(step_key)
        self.seq_key = _as_key(seq_key)
        self.reward_key = _as_key(reward_key)
        self.terminated_key = None if terminated_key is None else _as_key(terminated_key)
        self.done_key = None if done_key is None else _as_key(done_key)
        self.truncated_key = None if truncated_key is None else _as_key(truncated_key)
        self.relabeled_key = None if relabeled_key is None else _as_key(relabeled_key)
        self.generator = generator
        self._storage = None
        self._n_written = 0
        self._version = 0
        self._cache = None
        if storage is not None:
            self.attach(storage)

    # ------------------------------------------------------------------ setup
    def attach(self, storage) -> "HERTransform":
        """Give the transform the buffer storage it reads future goals from (``rb.storage``)."""
        if getattr(storage, "ndim", 1) != 1:
            raise ValueError(
                f"HERTransform needs a 1-D storage, got ndim={storage.ndim}; extend the buffer "
                "with flattened batches (batch.reshape(-1)) into a 1-D storage"
            )
        self._storage = storage
        self._cache = None
        return self

    def get_extra_state(self) -> dict:
        """The write-sequence counter and the generator's state: saved with the buffer's
        ``state_dict`` (``rb.state_dict()`` holds its transforms'), so that a resumed buffer
        numbers its next rows after the stored ones."""
        generator = None if self.generator is None else self.generator.get_state()
        return {"n_written": self._n_written, "generator": generator}

    def set_extra_state(self, state: dict) -> None:
        """Counterpart of :meth:`get_extra_state` (run by ``load_state_dict``)."""
        self._n_written = int(state["n_written"])
        if self.generator is not None and state.get("generator") is not None:
            self.generator.set_state(state["generator"])
        self._version += 1
        self._cache = None

    # ------------------------------------------------------------- write side
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Runs inside rb.extend/rb.add before the write: stamp write-sequence numbers and
        # invalidate the sorted index.
        self._version += 1
        if self.step_key is None:
            flat = tensordict.reshape(-1)
            n = flat.numel()
            seq = torch.arange(self._n_written, self._n_written + n, dtype=torch.long)
            self._n_written += n
            tensordict.set(self.seq_key, seq.reshape(tensordict.shape))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "HERTransform is a replay-buffer transform: append it to a ReplayBuffer "
            "(rb.append_transform(...)), not to an environment"
        )

    # ------------------------------------------------------------ index side
    def _pos_key(self) -> tuple:
        return self.seq_key if self.step_key is None else self.step_key

    def _sorted_index(self):
        storage = self._storage
        n = len(storage)
        key = (self._version, n)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        view = storage[:]
        for k in (self.traj_key, self._pos_key()):
            if view.get(k, None) is None:
                hint = (
                    "append the HERTransform to the buffer before the first extend"
                    if k == self.seq_key
                    else "collect with a torchrl Collector (traj_ids) or add StepCounter"
                )
                raise ValueError(f"HERTransform: key {k!r} not found in storage; {hint}")
        traj = view.get(self.traj_key).reshape(n, -1)[:, 0].to(torch.long).cpu().numpy()
        pos = view.get(self._pos_key()).reshape(n, -1)[:, 0].to(torch.long).cpu().numpy()
        if (traj < 0).any() or (pos < 0).any():
            raise ValueError("HERTransform: negative trajectory ids or steps found in storage")
        mult = int(pos.max()) + 1
        if int(traj.max()) + 1 > (2**62) // mult:
            raise ValueError("HERTransform: trajectory id x step range overflows int64")
        keys = traj * mult + pos
        order = np.argsort(keys, kind="stable")
        skeys = keys[order]
        dup = np.nonzero(skeys[1:] == skeys[:-1])[0]
        if dup.size:
            raise ValueError(
                f"HERTransform: {dup.size} duplicated (trajectory id, step) pairs in storage; "
                "trajectory ids must be unique per episode"
            )
        index = (order, skeys, mult)
        self._cache = (key, index)
        return index

    # ------------------------------------------------------------ read side
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._storage is None:
            raise ValueError(
                "HERTransform has no storage: build it with storage=rb.storage or call "
                ".attach(rb.storage)"
            )
        batch = tensordict.reshape(-1) if tensordict.ndim != 1 else tensordict
        b = batch.shape[0]
        goal = batch.get(self.goal_key).clone()
        relabeled = torch.zeros(b, dtype=torch.bool)
        n_rel = int(math.floor(self.relabel_ratio * b + 0.5))
        if n_rel > 0 and b > 0:
            rows = torch.randperm(b, generator=self.generator)[:n_rel]
            src = torch.as_tensor(self._goal_sources(batch, rows), dtype=torch.long)
            achieved_all = self._storage[:].get(self.achieved_key)
            goal[rows] = achieved_all[src].to(goal.device, goal.dtype)
            relabeled[rows] = True
        batch.set(self.goal_key, goal)
        # the goal is constant along a transition: the TD target reads ("next", goal_key)
        batch.set(("next",) + self.goal_key, goal.clone())
        achieved = batch.get(self.achieved_key)
        hit = self._reached(achieved, goal)
        self._write_reward(batch, hit)
        if self.relabeled_key is not None:
            batch.set(self.relabeled_key, relabeled.unsqueeze(-1))
        if batch is not tensordict:
            tensordict.update(batch.reshape(tensordict.shape))
        return tensordict

    def _reached(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if isinstance(self.reward_fn, GoalReward):
            hit = self.reward_fn.reached(achieved, goal)
        else:
            hit = torch.as_tensor(self.reward_fn(achieved, goal))
        hit = hit.to(torch.bool).reshape(-1)
        if hit.numel() != achieved.shape[0]:
            raise ValueError(
                f"reward_fn returned {hit.numel()} values for a batch of {achieved.shape[0]}"
            )
        return hit

    def _write_reward(self, batch: TensorDictBase, hit: torch.Tensor) -> None:
        if isinstance(self.reward_fn, GoalReward):
            succ, fail = self.reward_fn.success_reward, self.reward_fn.failure_reward
        else:
            succ, fail = 0.0, -1.0
        old = batch.get(self.reward_key, None)
        shape = old.shape if old is not None else (hit.shape[0], 1)
        dtype = old.dtype if old is not None else torch.float32
        rew = torch.where(hit, torch.tensor(succ), torch.tensor(fail)).to(dtype).reshape(shape)
        batch.set(self.reward_key, rew)
        hit1 = hit.unsqueeze(-1)
        if self.terminated_key is not None and batch.get(self.terminated_key, None) is not None:
            batch.set(self.terminated_key, hit1.clone())
        if self.done_key is not None and batch.get(self.done_key, None) is not None:
            trunc = None
            if self.truncated_key is not None:
                trunc = batch.get(self.truncated_key, None)
            done = hit1 if trunc is None else hit1 | trunc.to(torch.bool).reshape(hit1.shape)
            batch.set(self.done_key, done)

    def _goal_sources(self, batch: TensorDictBase, rows: torch.Tensor) -> np.ndarray:
        """Storage indices (1-D) of the rows whose achieved next observation becomes the goal."""
        order, skeys, mult = self._sorted_index()
        # index only the two key entries (not the whole sampled tensordict)
        b = batch.shape[0]
        traj = batch.get(self.traj_key).reshape(b, -1)[rows, 0].to(torch.long).cpu().numpy()
        pos = batch.get(self._pos_key()).reshape(b, -1)[rows, 0].to(torch.long).cpu().numpy()
        qkey = traj * mult + pos
        p = np.searchsorted(skeys, qkey, side="left")
        if (p >= len(skeys)).any() or (skeys[np.minimum(p, len(skeys) - 1)] != qkey).any():
            raise ValueError(
                "HERTransform: a sampled row was not found in the attached storage; is the "
                "transform attached to this buffer's storage?"
            )
        first = np.searchsorted(skeys, traj * mult, side="left")
        last = np.searchsorted(skeys, (traj + 1) * mult, side="left") - 1
        if self.strategy == "future":
            if self.step_key is None:
                hi = np.minimum(p + self.future_limit - 1, last)
            else:
                # steps k..k+L-1 of this trajectory (their next states lie 1..L steps ahead)
                hi = np.searchsorted(skeys, qkey + self.future_limit - 1, side="right") - 1
                hi = np.minimum(hi, last)
            lo = p
        elif self.strategy == "final":
            lo = hi = last
        else:  # episode
            lo, hi = first, last
        u = torch.rand(len(rows), generator=self.generator, dtype=torch.float64).numpy()
        pick = lo + np.minimum(np.floor(u * (hi - lo + 1)).astype(np.int64), hi - lo)
        return order[pick]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, future_limit={self.future_limit}, "
            f"relabel_ratio={self.relabel_ratio}, goal_key={self.goal_key}, traj_key={self.traj_key})"
        )
