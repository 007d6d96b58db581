"""SFL agent assembly: hyperparameter presets and a trainer wiring the TorchRL pieces.

The presets restate supplement tables 5 and 6 and section C.5 of Hoang et al. (2021);
where a value is our reading rather than a published number the field's comment says so.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, InitTracker, SerialEnv, TransformedEnv
from torchrl.objectives import HardUpdate

from torchrl_sfl.landmarks.graph import LandmarkGraph
from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss
from torchrl_sfl.objectives.successor import SuccessorFeatureLoss
from torchrl_sfl.policies.frontier import FrontierExplorationPolicy
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

__all__ = ["SFLConfig", "PRESETS", "SFLTrainer", "build_sfl_modules", "atomic_save", "atomic_write_text", "parse_overrides"]


def parse_overrides(items: Sequence[str]) -> dict:
    """Command-line ``FIELD=VALUE`` strings to typed :class:`SFLConfig` overrides.

    Values are read as Python literals where possible, else kept as strings.

    Example:
        >>> parse_overrides(["n_add=4000", "delta_edge=median", "top_k=None", "sf_center=false"])
        {'n_add': 4000, 'delta_edge': 'median', 'top_k': None, 'sf_center': False}
    """
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE, e.g. --set n_add=4000")
        k, v = item.split("=", 1)
        k, v = k.strip(), v.strip()
        if v.lower() in ("true", "false"):  # shell habit: a string "false" would be truthy
            out[k] = v.lower() == "true"
            continue
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v  # plain strings such as 'median'
    return out


@dataclass(kw_only=True)
class SFLConfig:
    """All SFL hyperparameters. Use :meth:`preset` for the paper's settings.

    Example:
        >>> cfg = SFLConfig.preset("minigrid-fourroom", total_frames=5_000)
        >>> cfg.max_landmarks, cfg.delta_add, cfg.total_frames
        (20, 0.99, 5000)
    """

    # --- successor features (table 5)
    sf_hidden: tuple[int, ...] = (512,)
    sf_batch_norm: bool = False
    lr: float = 5e-4
    batch_size: int = 128
    n_steps: int = 1
    gamma: float = 0.99
    replay_size: int = 20_000
    target_update: int = 250
    grad_clip: float = 1.0
    delta_clip: float = 1.0
    sf_ignore_terminal: bool = True  # ours: goal termination is a task artefact, not dynamics
    train_terminate_on_goal: bool = True  # False (ours; MultiRoom preset): training episodes run on over the goal (the example's env)
    sf_random_steps_only: bool = True  # the paper; False (n_steps=1 only) trains on all steps
    sf_output_scale: float | str = 1.0  # ours: "horizon" = 1 / (1 - gamma) (SuccessorFeatureNetwork)
    sf_center: bool = False  # ours: SFS/navigation on psi minus the replay's mean state SF
    sf_center_samples: int = 2048  # replay states averaged for that mean (at every SF refresh)
    # --- features (supplement C.2)
    feature_dim: int = 64
    feature_lr: float = 5e-4
    tcl_margin: float = 2.0
    tcl_triplets_per_slice: int | None = None  # anchors per replay slice (None: slice_len)
    tcl_cross_negatives: bool = False  # also a negative from another slice (ours; TimeContrastiveLoss)
    train_features: bool = True
    feature_train_frames: int | None = None  # freeze the encoder after this many frames
    feature_update_every: int = 1  # ours: a feature (TCL) step on every k-th SF step (the dearer step)
    feature_pretrain_frames: int | None = None  # once, at this many frames: a features-only phase
    feature_pretrain_updates: int = 0  # TCL-only steps of that phase (landmark SFs refreshed after)
    # --- landmark graph, planner, navigation (table 6, C.5, D)
    max_landmarks: int = 10
    delta_add: float = 0.99
    delta_local: float | None = None  # MiniGrid's delta_local = 1: always localise (argmax)
    delta_edge: float | str = 1.0
    n_front: int = 40
    n_explore: int = 40
    eps_train: float = 0.1
    eps_eval: float = 0.05
    eval_unstick: bool = True  # ours: random steps when evaluation navigation stalls
    eval_goal_link: str = "nearest"  # the code: the goal joins its most similar landmark; "reachable" is ours
    n_cand: int = 1
    n_add: int = 3_000
    n_update: int = 1_000
    n_form_edges: int = 1_000
    n_land: int = 8
    window: int = 1
    top_k: int | None = None
    temporal_filter: bool = False
    symmetric_counts: bool = False
    max_failures: float = 1.0
    failure_decay: float = 0.25
    success_credit: float = 0.0  # ours: a traversal offsets this many failures of its edge (LandmarkGraph)
    replace: str = "least_visited"  # the authors' code; "redundant" is ours (see LandmarkGraph)
    candidate_order: str = "newest"  # "novel" is ours: farthest-point choice among buffered candidates
    candidate_capacity: int = 256  # candidates kept between additions (ring buffer)
    sfs_top_k: int | None = None  # ours: edges only to a landmark's k most SFS-similar landmarks
    edge_min_prob: float = 0.0  # ours: edges need this share of their source's transitions
    edge_filter_combine: str = "all"  # ours: "any" keeps an edge passing edge_min_prob OR sfs_top_k
    eval_replan: bool = False  # ours (MiniGrid presets: True): avoid a failed hop for the rest of an evaluation episode (docs/results.md)
    eval_replan_cost: float | None = None  # ours: with eval_replan, weight added per failure instead of removing the hop (None: remove)
    eval_goal_steps: int | None = None  # ours: unstick after this many goal-mode steps (None: 2 n_land w/o progress)
    eval_n_land: int | None = None  # ours: n_land of the evaluation policy (steps per hop, unstick length); None: n_land
    eval_skip_sfs: float | None = None  # ours: skip path landmarks this SFS-close to the agent's (FrontierExplorationPolicy)
    eval_plan_from_connected: bool = False  # ours: plan from the nearest landmark with an edge (FrontierExplorationPolicy)
    eval_avoid_loops: int = 0  # ours: mask an action already taken from the same observation within this many steps (FrontierExplorationPolicy)
    train_avoid_loops: int = 0  # ours: the same for the training policy's landmark-following steps
    edges_from_random_steps: bool = True  # the authors' code
    # --- loop
    num_envs: int = 8
    frames_per_batch: int = 128
    total_frames: int = 60_000
    frames_per_update: int = 32  # env steps per gradient step
    init_random_frames: int = 1_000
    slice_len: int = 16
    eval_interval: int = 0  # frames between evaluations (0: only at the end)
    eval_episodes: int = 100
    checkpoint_interval: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "num_envs": self.num_envs >= 1,
            "frames_per_batch": self.frames_per_batch >= self.num_envs and self.frames_per_batch % self.num_envs == 0,
            "total_frames": self.total_frames >= self.frames_per_batch,
            "batch_size": self.batch_size >= self.slice_len and self.batch_size % self.slice_len == 0,
            "slice_len": self.slice_len > max(self.n_steps, 10),
            "max_landmarks": self.max_landmarks >= 1,
            "lr": self.lr > 0,
            "window": self.window >= 1,
            "frames_per_update": self.frames_per_update >= 1,
            "feature_update_every": self.feature_update_every >= 1,
        }
        hints = {
            "frames_per_batch": f"a positive multiple of num_envs={self.num_envs}",
            "total_frames": f">= frames_per_batch={self.frames_per_batch}",
            "batch_size": f"a multiple of slice_len={self.slice_len}",
            "slice_len": f"> max(n_steps={self.n_steps}, 10) so that time-contrastive negatives exist",
        }
        for f in dataclasses.fields(self):  # a flag given a string or a number is a typo, not a choice
            if f.type in (bool, "bool") and not isinstance(getattr(self, f.name), bool):
                raise ValueError(
                    f"SFLConfig.{f.name}={getattr(self, f.name)!r} must be True or False "
                    f"(on the command line: --set {f.name}=False)"
                )
        for name, ok in checks.items():
            if not ok:
                raise ValueError(
                    f"SFLConfig.{name}={getattr(self, name)!r} is invalid; expected {hints.get(name, 'a positive value')}"
                )
        if self.eval_n_land is not None and (isinstance(self.eval_n_land, bool) or not isinstance(self.eval_n_land, int)
                                             or self.eval_n_land < 1):
            raise ValueError(f"SFLConfig.eval_n_land={self.eval_n_land!r}: a positive number of steps, or None (n_land)")
        if self.eval_skip_sfs is not None and not -1.0 <= self.eval_skip_sfs <= 1.0:
            raise ValueError(f"SFLConfig.eval_skip_sfs={self.eval_skip_sfs!r}: an SFS threshold in [-1, 1], or None")
        if self.eval_replan_cost is not None and (isinstance(self.eval_replan_cost, bool)
                                                  or not isinstance(self.eval_replan_cost, (int, float))
                                                  or not self.eval_replan_cost > 0):
            raise ValueError(f"SFLConfig.eval_replan_cost={self.eval_replan_cost!r}: a positive weight per failure, "
                             "or None (remove a failed hop for the rest of the episode)")
        if self.eval_replan_cost is not None and not self.eval_replan:
            raise ValueError(f"SFLConfig.eval_replan_cost={self.eval_replan_cost!r} acts only with eval_replan=True "
                             "(--set eval_replan=True), or leave it None")
        if self.edge_filter_combine not in ("all", "any"):
            raise ValueError(f"SFLConfig.edge_filter_combine={self.edge_filter_combine!r}: use 'all' or 'any'")
        if self.delta_edge != "median" and (isinstance(self.delta_edge, str) or self.delta_edge < 0):
            raise ValueError(f"SFLConfig.delta_edge={self.delta_edge!r}: use a number >= 0 or 'median'")

    @classmethod
    def preset(cls, name: str, **overrides) -> "SFLConfig":
        """A named preset (see :data:`PRESETS`) with optional field overrides."""
        if name not in PRESETS:
            raise ValueError(f"unknown SFL preset {name!r}; choose one of {sorted(PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"unknown SFLConfig fields {bad}")
        return cls(**{**PRESETS[name], **overrides})


#: Paper settings. MiniGrid: tables 5/6 right column; ViZDoom: left column plus D.1-D.3.
# MiniGrid deviations from the tables, each chosen from a traced failure (docs/sfl.md,
# docs/results.md): one SF update per 8 env steps, a target update every 50 updates and an SF
# head scaled by 1/(1-gamma) (within 120K env steps the paper's settings leave the SF of a
# gamma=0.99 random walk far from converged: 56 % relative error against its closed form,
# and a greedy SF policy no better than a coin flip), the encoder trained for half the budget
# then frozen (a moving feature map shifts the SF targets; freezing at 20K left the goal room,
# reached late, aliased with the others), full graphs replacing their most redundant landmark
# rather than the least visited one (which was always the newest frontier one), candidates
# chosen farthest-point first from a larger buffer, a goal-mode step limit in evaluation and
# 20 landmarks in FourRoom instead of 10, and gamma 0.95.
_MINIGRID = dict(
    frames_per_update=8, target_update=50, sf_output_scale="horizon", feature_train_frames=60_000,
    replace="redundant", candidate_order="novel", candidate_capacity=4096, eval_goal_steps=16,
    eval_goal_link="reachable",
    # gamma 0.95 (the paper's ViZDoom value) instead of 0.99: the SF of a room or two, not of
    # the whole map, so places contrast more in SFS and TD fits a 20-step horizon (5 seeds,
    # FourRoom 58.6 -> 90.6 %, MultiRoom-3 6.2 -> 15.0 %; docs/results.md)
    gamma=0.95,
    total_frames=120_000,
    # evaluation masks an action already taken from the same observation for the same waypoint
    # within 16 navigation steps (a greedy policy walking into a wall repeats a no-op forever):
    # re-evaluating the same checkpoints, FourRoom 67.2 -> 82.2 %, MultiRoom-2 81.6 -> 88.4 %,
    # MultiRoom-3 52.1 -> 59.2 %, MultiRoom-4 1.6 -> 6.2 % (windows 8 and 32: docs/results.md)
    eval_avoid_loops=16,
    # evaluation drops a hop that failed for the rest of the episode and re-plans around it
    # (Algorithm 3's re-planning, inside one episode): re-evaluating the same checkpoints,
    # MultiRoom-3 seeds 0-14 63.5 -> 83.8 % (120K env steps) and 47.4 -> 64.9 % (60K), FourRoom
    # seeds 0-9 96.5 -> 99.5 % (240K) and 79.1 -> 92.3 % (120K), MultiRoom-2 / -4 seeds 0-4
    # 95.4 -> 100 % and 9.8 -> 18.6 %; docs/results.md, session 11
    eval_replan=True,
)
# ViZDoom, tables 5/6 left column, W=8 median SFS (D.1) and median edge threshold (D.2).
_VIZDOOM = dict(
    sf_hidden=(2048, 1024), sf_batch_norm=True, lr=1e-4, n_steps=5, gamma=0.95,
    replay_size=100_000, target_update=1000, grad_clip=5.0, delta_add=0.8, delta_local=0.9,
    delta_edge="median", n_front=1000, n_explore=500, eps_train=0.05, eps_eval=0.05,
    n_cand=50, n_add=20_000, n_update=10_000, n_form_edges=20_000, n_land=30,
    window=8, symmetric_counts=True, sf_ignore_terminal=False, total_frames=2_000_000,
)
PRESETS: dict[str, dict] = {
    # FourRoom: 20 landmarks (paper: 10; docs/results.md compares) and 240K env steps with
    # the encoder frozen at 120K (seeds 0-9: 79.1 % at 120K / 60K, 96.5 % at 240K / 120K;
    # a run trains about 5.5 minutes on this CPU, two at a time)
    "minigrid-fourroom": dict(_MINIGRID, max_landmarks=20, total_frames=240_000, feature_train_frames=120_000),
    # MultiRoom: 120K env steps (CPU budget, not the paper's; the table's N_add = 3K and the
    # encoder frozen halfway, at 60K). At 60K env steps with N_add and the encoder's period
    # halved, MultiRoom-3 reached 53.3 % pooled over 30 runs of seeds 0-14; at 120K 63.5 %
    # over seeds 0-14 (docs/results.md, session 10); a run trains about 9.5 minutes on this
    # CPU, two at a time. One SF and feature update per 4 env steps (at 60K, MultiRoom-3
    # seeds 0-4: 15.0 % at one per 16 steps, 43.0 % at one per 4; 25.4 % over seeds 0-14).
    # Edges from every step's transitions (edges_from_random_steps=False) were tried: MultiRoom-3 25.4 ->
    # 30.2 % over seeds 0-14, MultiRoom-2 seeds 0, 1, 3 from 100, 48, 43 % to 5, 33, 5 %
    # (false edges; docs/results.md), so the preset keeps the authors' random-step edges.
    # Training episodes run on over the goal cell (train_terminate_on_goal=False), so the
    # evaluation's goal observation is a state the features and landmarks see: MultiRoom-3
    # 25.4 -> 46.8 % over seeds 0-14 (docs/results.md). Evaluation gives up on a hop after 4
    # steps instead of 8 (eval_n_land=4; re-evaluating the same checkpoints: MultiRoom-3 46.8
    # -> 52.1 %, MultiRoom-2 79.6 -> 81.6 %, MultiRoom-4 1.6 -> 1.6 %; 2, 3, 16: docs/results.md).
    "minigrid-multiroom": dict(_MINIGRID, max_landmarks=30, frames_per_update=4, train_terminate_on_goal=False,
                               eval_n_land=4),
    # fixed spawn: temporal edge filter; random spawn: top-5 filter and a larger graph (D.3)
    "vizdoom-fixed": dict(_VIZDOOM, max_landmarks=2500, temporal_filter=True),
    "vizdoom-random": dict(_VIZDOOM, max_landmarks=5000, top_k=5),
}

# CPU-sized ViZDoom presets (issue 6, docs/sfl_vizdoom.md): the paper's algorithmic settings
# (W=8 median, delta_add/local 0.8/0.9, median delta_edge, symmetric counts, top-k or temporal
# filter, failure forgetting, n-step 5, gamma 0.95, N_front/N_explore, 8 envs) with the
# sizes scaled to a 2-core CPU and a ~100K-step budget: 4x32 = 128-d learned features
# (ViZDoomEncoder.preset("cpu"), grayscale 80x60), SF MLP 512-256, replay 25K (4x80x60 uint8
# stacks, obs + next obs: ~1 GB), N_cand/N_add/N_update/N_form_edges 10/2K/1K/2K, max
# landmarks 300/500, target update 250 updates, one learner step per 128 env steps.
_VIZDOOM_CPU = dict(
    feature_dim=128, sf_hidden=(512, 256), replay_size=25_000, target_update=250,
    n_cand=10, n_add=2_000, n_update=1_000, n_form_edges=2_000, frames_per_update=128,
    tcl_triplets_per_slice=4, init_random_frames=2_000, total_frames=100_000,
)
PRESETS["vizdoom-cpu-fixed"] = dict(PRESETS["vizdoom-fixed"], **_VIZDOOM_CPU, max_landmarks=300)
PRESETS["vizdoom-cpu-random"] = dict(PRESETS["vizdoom-random"], **_VIZDOOM_CPU, max_landmarks=500)


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file, then ``os.replace``: a killed run never leaves a
    truncated checkpoint behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: str | os.PathLike) -> None:
    """:func:`atomic_save` for a text file (``result.json``, benchmark records)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def build_sfl_modules(
    config: SFLConfig,
    *,
    encoder: nn.Module,
    obs_shape: Sequence[int],
    num_actions: int,
    obs_key: str = "pixels",
    obs_dtype: torch.dtype = torch.uint8,
):
    """Build the SF model, landmark graph, localiser and train/eval policies from a config.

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
        top_k=config.top_k,
        temporal_filter=config.temporal_filter,
        symmetric=config.symmetric_counts,
        max_failures=config.max_failures,
        failure_decay=config.failure_decay,
        success_credit=config.success_credit,
        replace=config.replace,
        candidate_order=config.candidate_order,
        candidate_capacity=config.candidate_capacity,
        sfs_top_k=config.sfs_top_k,
        edge_min_prob=config.edge_min_prob,
        edge_filter_combine=config.edge_filter_combine,
    )

    def policy(mode: str, eps: float) -> FrontierExplorationPolicy:
        extra = (
            {"unstick": config.eval_unstick, "goal_link": config.eval_goal_link, "goal_steps": config.eval_goal_steps,
             "replan": config.eval_replan, "skip_sfs": config.eval_skip_sfs,
             "replan_cost": float("inf") if config.eval_replan_cost is None else float(config.eval_replan_cost),
             "plan_from_connected": config.eval_plan_from_connected, "avoid_loops": config.eval_avoid_loops}
            if mode == "eval" else {"avoid_loops": config.train_avoid_loops}
        )
        loc = LandmarkGraphTransform(
            graph, sf_model, in_key=obs_key, window=config.window, delta_local=config.delta_local
        )
        return FrontierExplorationPolicy(
            loc,
            num_actions=num_actions,
            mode=mode,
            n_land=config.eval_n_land if mode == "eval" and config.eval_n_land is not None else config.n_land,
            n_front=config.n_front,
            n_explore=config.n_explore,
            epsilon=eps,
            **extra,
        )

    return sf_model, graph, policy("train", config.eps_train), policy("eval", config.eps_eval)


class SFLTrainer:
    """Train SFL: collect with the frontier policy, learn SF and features, grow the graph.

    Every piece is built by the caller and passed in, so any of them can be replaced:

    Args:
        config: hyperparameters.
        env_fn: importable factory of one training env (no transforms needed).
        sf_model, graph, policy: from :func:`build_sfl_modules`.
        eval_fn: optional ``callable(trainer) -> dict`` run every ``config.eval_interval``
            frames and at the end; its result is logged.
        logger: optional ``torchrl.record.loggers.Logger``.
        checkpoint_path: where to write an atomic checkpoint every
            ``config.checkpoint_interval`` frames; an existing one is resumed.
        progress: show a tqdm progress bar.
    """

    def __init__(
        self,
        config: SFLConfig,
        *,
        env_fn: Callable[[], EnvBase],
        sf_model: SuccessorFeatureModel,
        graph: LandmarkGraph,
        policy: FrontierExplorationPolicy,
        obs_key: str = "pixels",
        eval_fn: Callable[["SFLTrainer"], dict] | None = None,
        logger=None,
        checkpoint_path: str | os.PathLike | None = None,
        progress: bool = True,
    ) -> None:
        self.config = c = config
        self.env_fn = env_fn
        self.sf_model = sf_model
        self.graph = graph
        self.policy = policy
        self.obs_key = obs_key
        self.eval_fn = eval_fn
        self.logger = logger
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
        self.progress = progress
        self.generator = torch.Generator().manual_seed(c.seed)
        self.sf_loss = SuccessorFeatureLoss(
            sf_model,
            gamma=c.gamma,
            n_steps=c.n_steps,
            delta_clip=c.delta_clip,
            ignore_terminal=c.sf_ignore_terminal,
            random_steps_only=c.sf_random_steps_only,
        )
        self.sf_loss.set_keys(observation=obs_key, next_observation=("next", obs_key))
        self.target_updater = HardUpdate(self.sf_loss, value_network_update_interval=c.target_update)
        self.sf_optim = torch.optim.Adam(sf_model.sf_net.parameters(), lr=c.lr)
        self.tcl_loss = None
        if c.train_features:
            self.tcl_loss = TimeContrastiveLoss(sf_model.encoder, margin=c.tcl_margin,
                                                triplets_per_slice=c.tcl_triplets_per_slice or c.slice_len,
                                                cross_negatives=c.tcl_cross_negatives)
            self.tcl_loss.set_keys(observation=obs_key)
            self.feature_optim = torch.optim.Adam(sf_model.encoder.parameters(), lr=c.feature_lr)
        self.replay = TensorDictReplayBuffer(
            storage=LazyTensorStorage(c.replay_size),
            sampler=SliceSampler(slice_len=c.slice_len, traj_key=("collector", "traj_ids"), strict_length=True),
        )
        #: phi(obs) and phi(next obs) of every replay entry, ``[replay_size, 2, d]``, kept once
        #: the encoder is frozen (see :meth:`features_frozen`), so SF steps skip the encoder
        self._feature_cache: torch.Tensor | None = None
        self.frames = 0
        self.updates = 0
        self._tcl_stats: dict = {}
        self._last = {"add": 0, "update": 0, "edges": 0, "eval": 0, "ckpt": 0}
        self.history: list[dict] = []
        self.last_row: dict = {}  # the scalars of the last logged row (kept in checkpoints)
        #: seconds spent in :meth:`train`, summed over resumed segments and saved with every
        #: checkpoint; NaN after loading a checkpoint that did not record it
        self.train_time = 0.0
        self._segment_t0: float | None = None
        if self.checkpoint_path is not None and self.checkpoint_path.exists():
            self.load(self.checkpoint_path)

    # ------------------------------------------------------------ building
    def make_env(self) -> EnvBase:
        """The batched training env: ``num_envs`` copies with InitTracker and the policy primer."""
        c = self.config
        base = SerialEnv(c.num_envs, self.env_fn) if c.num_envs > 1 else self.env_fn()
        env = TransformedEnv(base, Compose(InitTracker(), self.policy.make_primer()))
        env.set_seed(c.seed)
        return env

    def _state_sf(self, obs: torch.Tensor) -> torch.Tensor:
        return self.sf_model.state_sf(obs)

    # ------------------------------------------------------------ learning
    def update_graph(self, batch: TensorDictBase) -> None:
        """Graph bookkeeping from a collected batch ``[num_envs, T]`` (single writer)."""
        c, g = self.config, self.graph
        mask = None
        if c.edges_from_random_steps:
            expl = batch.get("exploring")
            mask = torch.zeros_like(expl)
            mask[:, 1:] = expl[:, :-1]  # the action that led to step t was random
        g.record(
            landmark=batch.get("landmark"),
            localized=batch.get("localized"),
            transition_from=batch.get("landmark_from"),
            transition_mask=mask,
            failed_edges=batch.get("failed_edge"),
            traversed_edges=batch.get("traversed_edge", None),
        )
        # time-major, so that the ring buffer's newest candidates are the latest steps
        obs = batch.get(self.obs_key).transpose(0, 1).flatten(0, 1)
        if not bool(g.valid.any()):
            g.add(obs[:1], self._state_sf(obs[:1]))
            g.rebuild()
        cand = (batch.get("landmark_sfs") < c.delta_add).transpose(0, 1).flatten()
        if cand.any():
            g.offer_candidates(obs[cand])
        f = self.frames
        if f - self._last["add"] >= c.n_add:
            self._last["add"] = f
            if g.add_candidates(self._state_sf):
                g.rebuild()
        if f - self._last["update"] >= c.n_update:
            self._last["update"] = f
            if c.sf_center and len(self.replay) >= c.slice_len:
                n = min(c.sf_center_samples, len(self.replay))
                idx = torch.randint(len(self.replay), (n,), generator=self.generator)
                self.sf_model.set_offset(self.replay.storage[idx].get(self.obs_key))
            g.refresh_sf(self._state_sf)
        if f - self._last["edges"] >= c.n_form_edges:
            self._last["edges"] = f
            g.rebuild()

    def features_frozen(self) -> bool:
        """True once the encoder will not change again: no feature loss, or past
        ``feature_train_frames`` with any feature pretraining phase done."""
        c = self.config
        if self.tcl_loss is None:
            return True
        if c.feature_train_frames is None or self.frames < c.feature_train_frames:
            return False
        return not (c.feature_pretrain_frames is not None and c.feature_pretrain_updates > 0
                    and not self._last.get("pretrained"))

    @torch.no_grad()
    def _encode(self, obs: torch.Tensor, batch_size: int = 1024) -> torch.Tensor:
        enc = self.sf_model.encoder
        return torch.cat([enc(obs[i : i + batch_size]) for i in range(0, obs.shape[0], batch_size)])

    def _build_feature_cache(self) -> None:
        """Encode every replay entry once (the encoder is frozen from now on)."""
        n = len(self.replay)
        cache = torch.zeros(self.config.replay_size, 2, self.config.feature_dim)
        if n:
            data = self.replay.storage[:n]
            cache[:n, 0] = self._encode(data.get(self.obs_key))
            cache[:n, 1] = self._encode(data.get(("next", self.obs_key)))
        self._feature_cache = cache

    def add_to_replay(self, data: TensorDictBase) -> torch.Tensor:
        """Extend the replay with flat transitions (and the feature cache, once built);
        returns their storage indices. Extend the trainer's replay only through here."""
        index = self.replay.extend(data)
        if self._feature_cache is not None:
            self._feature_cache[index, 0] = self._encode(data.get(self.obs_key))
            self._feature_cache[index, 1] = self._encode(data.get(("next", self.obs_key)))
        return index

    def sample(self, num_batches: int = 1) -> TensorDictBase:
        """``num_batches`` minibatches of trajectory slices in one sampler call, shape
        ``[num_batches, batch_size // slice_len, slice_len]``; with the feature cache built,
        they carry ``features`` and ``("next", "features")``."""
        c = self.config
        out = self.replay.sample(batch_size=num_batches * c.batch_size).reshape(num_batches, -1, c.slice_len)
        if self._feature_cache is not None:
            f = self._feature_cache[out.get("index").reshape(out.shape)]
            out.set("features", f[..., 0, :])
            out.set(("next", "features"), f[..., 1, :])
        return out

    def pretrain_features(self, updates: int) -> dict:
        """A features-only phase: ``updates`` time-contrastive steps on replay slices, then the
        landmark SFs are recomputed with the new features. Run once by :meth:`train` when
        ``config.feature_pretrain_frames`` is reached (our addition for ViZDoom, where the
        paper's encoder came pretrained)."""
        out: dict = {}
        if self.tcl_loss is None:
            return out
        for _ in range(updates):
            out = {f"pretrain_{k}": v for k, v in self.feature_step(self.sample()[0]).items()}
        if bool(self.graph.valid.any()):
            self.graph.refresh_sf(self._state_sf)
        return out

    def learn(self, sample: TensorDictBase | None = None) -> dict:
        """One gradient step of the SF loss (and the time-contrastive feature loss).

        Args:
            sample: a minibatch of slices ``[B, T]`` (one of :meth:`sample`'s); drawn here
                when omitted.
        """
        c = self.config
        if sample is None:
            sample = self.sample()[0]
        out = {}
        if self.tcl_loss is not None and (c.feature_train_frames is None or self.frames < c.feature_train_frames):
            if self.updates % c.feature_update_every == 0:
                B, T = sample.shape
                if 3 * self.tcl_loss.triplets_per_slice >= T:
                    # the triplets cover most frames of a slice: one encoder pass, with
                    # gradient, serves both losses; the SF loss reads it detached (the
                    # features from before this feature step)
                    frames = torch.cat([sample.get(self.obs_key), sample.get(("next", self.obs_key))[:, -1:]], dim=1)
                    phi = self.sf_model.encoder(frames.flatten(0, 1)).reshape(B, T + 1, -1)
                    sample = sample.clone(False)
                    sample.set("features", phi[:, :T])
                    sample.set(("next", "features"), phi[:, 1:])
                self._tcl_stats = self.feature_step(sample)
            out.update(self._tcl_stats)  # the latest feature step's figures
        out.update(self.sf_step(sample))
        self.updates += 1
        return out

    def feature_step(self, sample: TensorDictBase) -> dict:
        """One optimiser step of the time-contrastive loss on ``sample`` (its ``features``
        if present, else the loss encodes the frames)."""
        tl = self.tcl_loss(sample)
        self.feature_optim.zero_grad()
        tl["loss_tcl"].backward()
        self.feature_optim.step()
        return {k: float(v.detach()) for k, v in tl.items()}

    def sf_step(self, sample: TensorDictBase) -> dict:
        """One optimiser step of the SF loss on ``sample`` (its ``features`` if present,
        else the loss encodes the frames), then the target-network counter."""
        sl = self.sf_loss(sample)
        self.sf_optim.zero_grad()
        sl["loss_sf"].backward()
        torch.nn.utils.clip_grad_norm_(self.sf_model.sf_net.parameters(), self.config.grad_clip)
        self.sf_optim.step()
        self.target_updater.step()
        return {k: float(v.detach()) for k, v in sl.items()}

    # ---------------------------------------------------------------- loop
    def train(self) -> list[dict]:
        """Run until ``config.total_frames``; returns the logged history."""
        c = self.config
        torch.manual_seed(c.seed + self.frames)
        remaining = c.total_frames - self.frames
        if remaining < c.frames_per_batch:
            return self.history
        env = self.make_env()
        collector = Collector(
            env,
            self.policy,
            frames_per_batch=c.frames_per_batch,
            total_frames=remaining - remaining % c.frames_per_batch,
        )
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=c.total_frames, initial=self.frames, desc="SFL", unit="f")
        t0 = self._segment_t0 = time.perf_counter()
        frames0 = self.frames
        keep = [self.obs_key, "action", "exploring", ("next", self.obs_key), ("next", "terminated"), ("collector", "traj_ids")]
        # A new collector numbers trajectories from 0 again: shift its ids past the ones already
        # in the replay (after a resume), so SliceSampler never joins two trajectories.
        traj_offset = 0
        if len(self.replay):
            traj_offset = int(self.replay.storage[: len(self.replay)].get(("collector", "traj_ids")).max()) + 1
        stats: dict = {}
        try:
            for batch in collector:
                self.frames += batch.numel()
                if traj_offset:
                    batch.set(("collector", "traj_ids"), batch.get(("collector", "traj_ids")) + traj_offset)
                self.update_graph(batch)
                if self._feature_cache is None and self.features_frozen():
                    self._build_feature_cache()
                self.add_to_replay(batch.select(*keep).reshape(-1))
                if (c.feature_pretrain_frames is not None and c.feature_pretrain_updates > 0
                        and self.frames >= c.feature_pretrain_frames and not self._last.get("pretrained")):
                    self._last["pretrained"] = 1
                    stats.update(self.pretrain_features(c.feature_pretrain_updates))
                if self.frames >= c.init_random_frames and len(self.replay) > c.slice_len * 4:
                    n = max(1, batch.numel() // c.frames_per_update)
                    minibatches = self.sample(n)  # one sampler call for the batch's n steps
                    for i in range(n):
                        stats = self.learn(minibatches[i])
                collector.update_policy_weights_()
                row = {
                    "frames": self.frames,
                    "landmarks": int(self.graph.num_landmarks),
                    "edges": int(self.graph.adjacency.sum()),
                    "explore_frac": float(batch.get("exploring").float().mean()),
                    "fps": (self.frames - frames0) / max(time.perf_counter() - t0, 1e-9),
                    **stats,
                }
                if c.eval_interval and self.eval_fn and self.frames - self._last["eval"] >= c.eval_interval:
                    self._last["eval"] = self.frames
                    row.update(self.eval_fn(self))
                self._log(row)
                if bar is not None:
                    bar.update(batch.numel())
                    bar.set_postfix(L=row["landmarks"], E=row["edges"], fps=int(row["fps"]))
                if self.checkpoint_path and c.checkpoint_interval and self.frames - self._last["ckpt"] >= c.checkpoint_interval:
                    self._last["ckpt"] = self.frames
                    self.save(self.checkpoint_path)
        finally:
            collector.shutdown()
            if bar is not None:
                bar.close()
            self.train_time += time.perf_counter() - t0
            self._segment_t0 = None
        self.wall_time = time.perf_counter() - t0
        if self.checkpoint_path:
            self.save(self.checkpoint_path)
        return self.history

    def _log(self, row: dict) -> None:
        self.history.append(row)
        self.last_row = {k: v for k, v in row.items() if isinstance(v, (int, float))}
        if self.logger is not None:
            for k, v in row.items():
                if k != "frames" and isinstance(v, (int, float)) and math.isfinite(v):
                    self.logger.log_scalar(k, v, step=row["frames"])

    # ---------------------------------------------------------- checkpoint
    def state_dict(self) -> dict:
        sd = {
            "frames": self.frames,
            "updates": self.updates,
            "last": dict(self._last),
            "sf_model": self.sf_model.state_dict(),
            "graph": self.graph.state_dict(),
            "sf_loss": self.sf_loss.state_dict(),
            "sf_optim": self.sf_optim.state_dict(),
            "target_counter": self.target_updater.counter,
            "replay": self.replay.state_dict(),
            "generator": self.generator.get_state(),
            "config": dataclasses.asdict(self.config),
            "train_time": self.train_time + (0.0 if self._segment_t0 is None else time.perf_counter() - self._segment_t0),
            "last_row": dict(self.last_row),
            "extra": self.extra_state_dict(),
        }
        if self.tcl_loss is not None:
            sd["feature_optim"] = self.feature_optim.state_dict()
        return sd

    def _check_compatible(self, sd: dict, path) -> None:
        """Refuse a checkpoint whose buffers, SF scale or discount do not fit this config,
        naming the fix. ``gamma`` is the SF's definition: a resumed run would otherwise go on
        training another target, and ``sf_output_scale="horizon"`` (``1 / (1 - gamma)``)
        would rescale the loaded network's output."""
        saved = sd.get("config", {})
        now = dataclasses.asdict(self.config)
        problems = []
        for name in ("max_landmarks", "candidate_capacity", "feature_dim", "sf_output_scale", "gamma"):
            default = SFLConfig.__dataclass_fields__[name].default
            old = saved.get(name, 256 if name == "candidate_capacity" else default)
            if old != now[name]:
                problems.append(f"{name}={old!r} (this config: {now[name]!r})")
        if problems:
            sets = " ".join(f"--set {p.split(' ')[0]}" for p in problems)
            raise ValueError(
                f"checkpoint {path} was trained with {', '.join(problems)}; load it with the same "
                f"settings (e.g. {sets}) or start a fresh run (--fresh, or another --out)"
            )

    def save(self, path: str | os.PathLike) -> None:
        atomic_save(self.state_dict(), path)

    def load(self, path: str | os.PathLike) -> None:
        sd = torch.load(path, weights_only=False)
        self._check_compatible(sd, path)
        self.frames = sd["frames"]
        self.updates = sd["updates"]
        self._last.update(sd["last"])
        sd["sf_model"].setdefault("sf_offset", torch.zeros_like(self.sf_model.sf_offset))  # pre-centring checkpoints
        self.sf_model.load_state_dict(sd["sf_model"])
        self.graph.load_state_dict(sd["graph"])
        self.sf_loss.load_state_dict(sd["sf_loss"])
        self.sf_optim.load_state_dict(sd["sf_optim"])
        self.target_updater.counter = sd["target_counter"]
        self.replay.load_state_dict(sd["replay"])
        self._feature_cache = None  # rebuilt from the loaded replay when training goes on
        self.generator.set_state(sd["generator"])
        if self.tcl_loss is not None and "feature_optim" in sd:
            self.feature_optim.load_state_dict(sd["feature_optim"])
        self.train_time = float(sd.get("train_time", float("nan")))
        self.last_row = dict(sd.get("last_row", {}))
        self.load_extra_state(sd.get("extra", {}))

    def extra_state_dict(self) -> dict:
        """Extra state a subclass saves in every checkpoint (default: none).

        :meth:`load_extra_state` gets it back; it runs inside ``__init__`` when a checkpoint
        is resumed, so a subclass whose own attributes are set after ``super().__init__``
        should keep the state and apply it there.
        """
        return {}

    def load_extra_state(self, state: dict) -> None:
        """Counterpart of :meth:`extra_state_dict` (default: ignore)."""
