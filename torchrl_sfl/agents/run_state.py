"""What a resumed run needs beyond the weights to be the same run: RNG, envs and collector.

A checkpoint written at a batch boundary holds

* the random number generators: torch's global one (and CUDA's, when initialised), numpy's
  and Python's global ones, and any ``torch.Generator`` the caller names
  (:func:`rng_state` / :func:`set_rng_state`);
* the collection state (:func:`collection_state` / :func:`load_collection_state`): the state
  of every env that can give it (``episode_state()`` / ``load_episode_state()``: MiniGrid's
  whole episode and its RNG, ViZDoom's RNG of random poses), the collector's carried
  tensordict (each env's current observation, the policy's per-env state, the trajectory
  ids) and its trajectory counter.

When every env gives its whole episode (``episode_state_exact = True``) and every transform
around it keeps no state of its own, a resumed collector continues the episodes under way,
step for step as the uninterrupted run. Otherwise (ViZDoom: an engine's episode cannot be
saved; or a transform such as ``CatFrames`` that keeps frames) the envs get their RNG back
and start new episodes.
"""

from __future__ import annotations

import random
from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv

__all__ = ["collection_state", "leaf_envs", "load_collection_state", "load_env_states", "rng_state", "set_rng_state"]

#: transforms that keep no state outside the tensordict (their state travels in the carrier)
_STATELESS_TRANSFORMS = ("InitTracker", "TensorDictPrimer", "Compose", "StepCounter")


def rng_state(generators: Mapping[str, torch.Generator | None] | None = None) -> dict:
    """The state of the global RNGs (torch, numpy, Python; CUDA when initialised) and of
    ``generators`` (``None`` entries are skipped).

    Example:
        >>> s = rng_state()
        >>> a = torch.rand(2)
        >>> set_rng_state(s)
        >>> torch.equal(torch.rand(2), a)
        True
    """
    state = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items() if g is not None},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping, generators: Mapping[str, torch.Generator | None] | None = None) -> None:
    """Restore what :func:`rng_state` captured (CUDA's only where CUDA is initialised)."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    for k, g in (generators or {}).items():
        if g is not None and k in state.get("generators", {}):
            g.set_state(state["generators"][k])
    if "cuda" in state and torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.set_rng_state_all(state["cuda"])


def leaf_envs(env: EnvBase) -> tuple[list[EnvBase], bool]:
    """The innermost envs of ``env`` (through ``TransformedEnv`` and ``SerialEnv``) and whether
    every transform on the way keeps no state of its own.

    A ``SerialEnv`` must have started (its sub-envs exist once it was reset or seeded).
    """
    stateless = True
    if isinstance(env, TransformedEnv):
        names = [type(t).__name__ for t in getattr(env.transform, "transforms", [env.transform])]
        stateless = all(n in _STATELESS_TRANSFORMS for n in names)
        leaves, inner = leaf_envs(env.base_env)
        return leaves, stateless and inner
    subs = vars(env).get("_envs")  # a started SerialEnv's envs (its __getattr__ would recurse without them)
    if isinstance(subs, list) and subs and all(isinstance(e, EnvBase) for e in subs):
        leaves = []
        for e in subs:
            got, ok = leaf_envs(e)
            leaves += got
            stateless = stateless and ok
        return leaves, stateless
    return [env], stateless


def _env_exact(env: EnvBase) -> bool:
    return bool(getattr(env, "episode_state_exact", False)) and hasattr(env, "episode_state")


def load_env_states(env: EnvBase, saved: Mapping | None) -> None:
    """Give each env of ``env`` its saved state (``saved["envs"]``), where it has one and can
    take it (the same number of envs)."""
    if not saved or not saved.get("envs"):
        return
    leaves, _ = leaf_envs(env)
    if len(leaves) != len(saved["envs"]):
        return
    for e, s in zip(leaves, saved["envs"]):
        if s is not None and hasattr(e, "load_episode_state"):
            e.load_episode_state(s)


def _carrier_name(collector) -> str | None:
    for name in ("_carrier", "_shuttle"):  # torchrl 0.15, 0.14
        if isinstance(getattr(collector, name, None), TensorDictBase):
            return name
    return None


def _traj_counter(collector) -> torch.Tensor | None:
    pool = getattr(collector, "_traj_pool", None)
    counter = getattr(pool, "_traj_id", None)
    return counter if isinstance(counter, torch.Tensor) else None


def collection_state(collector, env: EnvBase, traj_offset: int) -> dict:
    """The collection state at a batch boundary: every env's state, and, when the whole
    episode of every env can be restored, the collector's carried tensordict and trajectory
    counter.

    Args:
        collector: the running collector (single-process).
        env: its env.
        traj_offset: what the trainer adds to the collector's trajectory ids.
    """
    leaves, stateless = leaf_envs(env)
    envs = [e.episode_state() if hasattr(e, "episode_state") else None for e in leaves]
    name, counter = _carrier_name(collector), _traj_counter(collector)
    exact = stateless and all(_env_exact(e) for e in leaves) and name is not None and counter is not None
    state = {"exact": exact, "envs": envs, "traj_offset": int(traj_offset)}
    if exact:
        state["carrier"] = getattr(collector, name).clone()
        state["traj_counter"] = int(counter)
    return state


def load_collection_state(collector, env: EnvBase, saved: Mapping | None) -> bool:
    """Continue the saved episodes in a new collector (made over a new ``env``), if the
    saved state and this collector allow it; returns whether it did (else the envs keep
    their new episodes, with the saved RNG states given by :func:`load_env_states`)."""
    if not saved or not saved.get("exact"):
        return False
    now = collection_state(collector, env, 0)
    if not now["exact"] or len(now["envs"]) != len(saved["envs"]):
        return False
    name = _carrier_name(collector)
    carrier = getattr(collector, name)
    old = saved["carrier"]  # after a step it also holds the policy's outputs; after a reset, not yet
    if carrier.batch_size != old.batch_size or not set(carrier.keys(True, True)) <= set(old.keys(True, True)):
        return False
    load_env_states(env, saved)
    setattr(collector, name, old.clone())
    _traj_counter(collector).fill_(saved["traj_counter"])
    return True
