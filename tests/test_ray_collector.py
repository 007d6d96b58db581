"""The SFL collector policy (``FrontierExplorationPolicy``) in TorchRL's ``RayCollector`` with two
Ray workers: a graph the learner grows after the workers started reaches them through
``update_policy_weights_`` (the graph's tensors are buffers), and both act on it."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import pytest
import torch

from _factories import GRID, make_fourroom_env, make_policy
from test_collectors import _add_landmarks, _assert_localised_with

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
CAPACITY = 6


def test_ray_collector_workers_act_on_a_graph_update_made_after_they_started():
    from torchrl.collectors.distributed import RayCollector

    torch.manual_seed(0)
    policy = make_policy(capacity=CAPACITY)
    env_fn = functools.partial(make_fourroom_env, capacity=CAPACITY)
    path = os.pathsep.join([str(ROOT), str(ROOT / "tests"), *filter(None, [os.environ.get("PYTHONPATH")])])
    collector = RayCollector(
        [env_fn, env_fn], policy, frames_per_batch=40, total_frames=40 * 4, sync=True,
        ray_init_config={"address": "local", "num_cpus": 2, "include_dashboard": False, "log_to_driver": False,
                         "runtime_env": {"env_vars": {"PYTHONPATH": path}}},
        remote_configs={"num_cpus": 1},
    )
    try:
        collector.update_policy_weights_(policy)  # sets up TorchRL's weight sync from the learner's policy
        it = iter(collector)
        batch = next(it)
        assert batch.shape == (2, 20)  # sync=True: each worker's half of the batch, stacked
        # the workers started on the empty graph: every step explores, no landmark
        assert (batch["landmark"] == -1).all() and batch["exploring"].all()
        # the learner grows its graph (landmarks and edges) after the workers started
        slots = _add_landmarks(policy, batch["pixels"].reshape(-1, GRID, GRID, 3)[[0, 7, 15, 19]])
        assert slots.tolist() == [0, 1, 2, 3]
        # each worker holds its own copy: until the update is sent they act on the old graph
        batch = next(it)
        assert (batch["landmark"] == -1).all()
        collector.update_policy_weights_(policy)  # SFLTrainer calls update_policy_weights_() after each update
        batch = next(it)  # (a sync RayCollector asks each worker for its batch after the update)
        _assert_localised_with(policy, batch)  # with the learner's SF model and graph
        for w in range(2):  # each worker localises and plans on the new graph
            assert (batch[w]["landmark"] >= 0).all() and (batch[w]["sfl_target"] >= 0).any()
    finally:
        collector.shutdown()
        ray.shutdown()
