"""Importable factories for the collector tests (multi-process collectors spawn workers,
which must be able to import the env factory and the policy by name)."""

from __future__ import annotations

import torch
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.landmarks import LandmarkGraph
from torchrl_sfl.modules import MiniGridEncoder
from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.policies.frontier import FrontierExplorationPolicy
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

GRID, FEATURES, ACTIONS = 9, 16, MiniGridGoalEnv.num_actions


def make_policy(*, capacity: int = 6, seed: int = 0, mode: str = "train") -> FrontierExplorationPolicy:
    """A small SFL collector policy for FourRoom (seeded weights, empty graph)."""
    torch.manual_seed(seed)
    model = SuccessorFeatureModel(
        MiniGridEncoder(grid_size=GRID, feature_dim=FEATURES, channels=8),
        SuccessorFeatureNetwork(feature_dim=FEATURES, num_actions=ACTIONS, hidden=(32,)),
    )
    graph = LandmarkGraph(capacity=capacity, obs_shape=(GRID, GRID, 3), sf_dim=FEATURES)
    return FrontierExplorationPolicy(
        LandmarkGraphTransform(graph, model),
        num_actions=ACTIONS,
        mode=mode,
        n_land=4,
        n_front=20,
        n_explore=10,
        epsilon=0.1,
        # no torch.Generator: one cannot be sent to spawned workers on this machine
        # (torch 2.13: "unable to resize file ... Invalid argument" when unpickling it)
    )


def make_fourroom_env(*, capacity: int = 6) -> EnvBase:
    """FourRoom with InitTracker and the primer that carries the policy's per-env state."""
    primer = make_policy(capacity=capacity).make_primer()
    return TransformedEnv(MiniGridGoalEnv(layout="fourroom"), Compose(InitTracker(), primer))
