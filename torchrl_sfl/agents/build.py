"""Build SFL's pieces from an :class:`~torchrl_sfl.agents.config.SFLConfig` in one call each.

:func:`build_sfl_modules` gives the networks, the graph and the two policies,
:func:`build_sfl_losses` the two losses, :func:`build_sfl_replay` the replay buffer and
:func:`build_sfl_optimizers` the optimisers and :func:`build_sfl_target_updater` the SF target's
hard update, all exactly as
:class:`~torchrl_sfl.agents.trainer.SFLTrainer` configures them, so a hand-written loop
built from them learns as the trainer does.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn
from torchrl.data import SliceSampler, TensorDictReplayBuffer

from torchrl_sfl.agents.config import SFLConfig
from torchrl_sfl.agents.replay_storage import RowCopyTensorStorage
from torchrl_sfl.landmarks.graph import LandmarkGraph
from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss
from torchrl_sfl.objectives.successor import SuccessorFeatureLoss
from torchrl_sfl.objectives.target import HardUpdateWithBuffers
from torchrl_sfl.policies.frontier import FrontierExplorationPolicy
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

__all__ = ["FEATURE_LR", "make_adam", "build_sfl_modules", "build_sfl_losses", "build_sfl_replay",
           "build_sfl_optimizers", "build_sfl_target_updater"]

#: learning rate of the feature (time-contrastive) optimiser; pass your own optimiser for another
FEATURE_LR = 5e-4


def graph_rule_kwargs(rules: str) -> dict:
    """The :class:`LandmarkGraph` arguments of ``SFLConfig.rules`` (its traversal and window
    median are the policy's and the transform's, set by :func:`build_sfl_modules`).

    ``"ours"``: more than ``delta_edge`` transitions, ``-log`` probability weights, failed edges
    removed while their count, decayed by 0.25 per rebuild, is at least 1. ``"authors"`` (their
    ViZDoom code): at least ``delta_edge`` transitions, ``1 / N`` weights, an edge with more
    than one failure keeps its place with the capacity added to its weight, and failures fade
    by 0.25 per rebuild (subtracted).

    Example:
        >>> graph_rule_kwargs("authors")["weight_rule"]
        'inverse'
    """
    if rules == "authors":
        return {"inclusive_threshold": True, "weight_rule": "inverse", "failure_rule": "penalty"}
    if rules == "ours":
        return {}
    raise ValueError(f"rules={rules!r}: use 'ours' or 'authors'")


def edge_filter_kwargs(edge_filter: int | str | None) -> dict:
    """The :class:`LandmarkGraph` arguments of ``SFLConfig.edge_filter`` (supplement D.3).

    Example:
        >>> edge_filter_kwargs(5), edge_filter_kwargs("temporal-slot")["temporal_order"]
        ({'top_k': 5}, 'slot')
    """
    if edge_filter is None:
        return {}
    if edge_filter in ("temporal", "temporal-slot"):
        return {"temporal_filter": True, "temporal_order": "slot" if edge_filter == "temporal-slot" else "insertion"}
    if isinstance(edge_filter, int) and not isinstance(edge_filter, bool) and edge_filter >= 1:
        return {"top_k": edge_filter}
    raise ValueError(f"edge_filter={edge_filter!r}: use None, k >= 1, 'temporal' or 'temporal-slot'")


def build_sfl_modules(
    config: SFLConfig,
    *,
    encoder: nn.Module,
    obs_shape: Sequence[int],
    num_actions: int,
    obs_key: str = "pixels",
    obs_dtype: torch.dtype = torch.uint8,
    goal_key: str = "goal_pixels",
):
    """Build the SF model, landmark graph, localiser and train/eval policies from a config.

    ``obs_key`` is the observation the encoder reads (``obs_shape``, ``obs_dtype``: what the
    graph stores for each landmark) and ``goal_key`` the goal observation the eval policy
    reads at each episode start (e.g. ``"pose"`` and ``"goal_pose"`` for
    :class:`~torchrl_sfl.modules.OraclePoseEncoder`).

    Returns ``(sf_model, graph, train_policy, eval_policy)``; the two policies share the
    graph and the model.
    """
    scale = config.sf_output_scale
    if scale == "horizon":
        scale = 1.0 / (1.0 - config.gamma)
    elif isinstance(scale, str):
        raise ValueError(f"SFLConfig.sf_output_scale={scale!r}: use a positive number or 'horizon'")
    sf_net = SuccessorFeatureNetwork(
        feature_dim=config.feature_dim, num_actions=num_actions, hidden=config.sf_hidden,
        batch_norm=config.sf_batch_norm, output_scale=scale,
    )
    sf_model = SuccessorFeatureModel(encoder, sf_net, center=config.sf_center)
    graph = LandmarkGraph(
        capacity=config.max_landmarks,
        obs_shape=obs_shape,
        obs_dtype=obs_dtype,
        sf_dim=config.feature_dim,
        delta_add=config.delta_add,
        delta_edge=config.delta_edge,
        n_cand=config.n_cand,
        **edge_filter_kwargs(config.edge_filter),
        **graph_rule_kwargs(config.rules),
        symmetric=config.symmetric_counts,
        replace=config.replace,
        candidate_order=config.candidate_order,
        candidate_capacity=config.candidate_capacity,
        min_edge_sfs=config.edge_min_sfs,
    )

    def policy(mode: str, eps: float) -> FrontierExplorationPolicy:
        extra = (
            {"goal_link": config.eval_goal_link, "goal_steps": config.eval_goal_steps,
             "replan": config.eval_replan, "avoid_loops": config.eval_avoid_loops}
            if mode == "eval" else {}
        )
        loc = LandmarkGraphTransform(
            graph, sf_model, in_key=obs_key, window=config.window, delta_local=config.delta_local,
            median_rule="authors" if config.rules == "authors" else "lower",
        )
        return FrontierExplorationPolicy(
            loc,
            num_actions=num_actions,
            mode=mode,
            n_land=config.eval_n_land if mode == "eval" and config.eval_n_land is not None else config.n_land,
            n_front=config.n_front,
            n_explore=config.n_explore,
            epsilon=eps,
            goal_key=goal_key,
            traversal="sfs" if config.rules == "authors" else "localized",
            reach_sfs=0.9 if config.delta_local is None else config.delta_local,
            **extra,
        )

    return sf_model, graph, policy("train", config.eps_train), policy("eval", config.eps_eval)


def build_sfl_losses(
    config: SFLConfig, sf_model: SuccessorFeatureModel, *, obs_key: str = "pixels"
) -> tuple[SuccessorFeatureLoss, TimeContrastiveLoss | None]:
    """The SF loss and the time-contrastive feature loss as the trainer configures them.

    The SF loss bootstraps over ``config.n_steps`` steps with ``config.gamma``, ignores goal
    termination (ours: it is a task artefact, not dynamics; the ViZDoom
    training episodes have no goal and never terminate), uses the Huber threshold
    ``config.sf_delta_clip`` and trains on random-policy steps only
    (the paper); the feature loss draws ``config.tcl_triplets_per_slice`` anchors per slice
    (``slice_len`` when None). The feature loss is ``None`` when
    ``config.feature_train_frames == 0`` (a fixed encoder). Both read ``obs_key``.
    Batches are ``[B, T]`` trajectory slices (see :func:`build_sfl_replay`).
    """
    sf_loss = SuccessorFeatureLoss(
        sf_model, gamma=config.gamma, n_steps=config.n_steps, ignore_terminal=True,
        delta_clip=config.sf_delta_clip,
    )
    sf_loss.set_keys(observation=obs_key, next_observation=("next", obs_key))
    tcl_loss = None
    if config.feature_train_frames != 0:
        triplets = config.tcl_triplets_per_slice or config.slice_len
        tcl_loss = TimeContrastiveLoss(sf_model.encoder, triplets_per_slice=triplets)
        tcl_loss.set_keys(observation=obs_key)
    return sf_loss, tcl_loss


def build_sfl_replay(config: SFLConfig) -> TensorDictReplayBuffer:
    """The trainer's replay: ``config.replay_size`` flat transitions, sampled as contiguous
    single-trajectory slices of ``config.slice_len`` steps keyed by the collector's
    ``("collector", "traj_ids")`` (reshape a sample of ``batch_size`` to
    ``[batch_size // slice_len, slice_len]``). The losses read ``obs_key``, ``action``,
    ``exploring``, ``("next", obs_key)`` and ``("next", "terminated")``. The storage is a
    :class:`~torchrl_sfl.agents.replay_storage.RowCopyTensorStorage` (``LazyTensorStorage`` with
    block copies)."""
    return TensorDictReplayBuffer(
        storage=RowCopyTensorStorage(config.replay_size),
        sampler=SliceSampler(slice_len=config.slice_len, traj_key=("collector", "traj_ids"), strict_length=True),
    )


def make_adam(params, *, lr: float) -> torch.optim.Adam:
    """``torch.optim.Adam`` with the fused kernel where every parameter allows it (floating
    point, on the CPU or CUDA), else the default implementation: the same update up to float
    rounding. With the SGM-Map oracle SF network (2.7M parameters) a whole SF step is 13 %
    faster on the CPU for the fused Adam alone (``docs/benchmarks.md``, "The SF optimiser step").

    Example:
        >>> import torch
        >>> make_adam(torch.nn.Linear(4, 2).parameters(), lr=1e-3).defaults["fused"]
        True
    """
    params = list(params)
    fused = bool(params) and all(
        p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params
        if isinstance(p, torch.Tensor))
    return torch.optim.Adam(params, lr=lr, fused=True if fused else None)


def build_sfl_optimizers(
    config: SFLConfig, sf_model: SuccessorFeatureModel
) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer | None]:
    """Adam on the SF head (``config.lr``) and, unless the encoder is fixed
    (``feature_train_frames == 0``), Adam on the encoder (:data:`FEATURE_LR`), each fused
    where the parameters allow it (:func:`make_adam`)."""
    sf_optim = make_adam(sf_model.sf_net.parameters(), lr=config.lr)
    feature_optim = None
    if config.feature_train_frames != 0:
        feature_optim = make_adam(sf_model.encoder.parameters(), lr=FEATURE_LR)
    return sf_optim, feature_optim


def build_sfl_target_updater(config: SFLConfig, sf_loss: SuccessorFeatureLoss) -> HardUpdateWithBuffers:
    """The SF target's hard update every ``config.target_update`` SF steps, copying the
    online network's parameters *and* buffers (BatchNorm running statistics; see
    :class:`~torchrl_sfl.objectives.HardUpdateWithBuffers`). Call its ``step()`` after each
    SF optimiser step.

    Example:
        >>> from torchrl_sfl.modules import MiniGridEncoder
        >>> config = SFLConfig.preset("minigrid-fourroom")
        >>> sf_model = build_sfl_modules(config, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3),
        ...                              num_actions=4)[0]
        >>> updater = build_sfl_target_updater(config, build_sfl_losses(config, sf_model)[0])
        >>> updater.value_network_update_interval == config.target_update
        True
    """
    return HardUpdateWithBuffers(sf_loss, value_network_update_interval=config.target_update)
