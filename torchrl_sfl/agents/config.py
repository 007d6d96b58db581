"""SFL hyperparameters: :class:`SFLConfig`, the named :data:`PRESETS` and ``--set`` parsing.

The presets restate supplement tables 5 and 6 and section C.5 of Hoang et al. (2021);
where a value is our reading rather than a published number the field's comment says so,
and ``docs/ablations.md`` lists what was measured against it.
"""

from __future__ import annotations

import ast
import dataclasses
from dataclasses import dataclass
from typing import Sequence

__all__ = ["SFLConfig", "PRESETS", "parse_overrides"]


def parse_overrides(items: Sequence[str]) -> dict:
    """Command-line ``FIELD=VALUE`` strings to typed :class:`SFLConfig` overrides.

    Values are read as Python literals where possible, else kept as strings.

    Example:
        >>> parse_overrides(["n_add=4000", "delta_edge=median", "edge_filter=None", "sf_center=false"])
        {'n_add': 4000, 'delta_edge': 'median', 'edge_filter': None, 'sf_center': False}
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

    # --- SF learning (table 5)
    sf_hidden: tuple[int, ...] = (512,)
    sf_batch_norm: bool = False
    lr: float = 5e-4
    batch_size: int = 128
    n_steps: int = 1
    gamma: float = 0.99
    replay_size: int = 20_000
    target_update: int = 250
    grad_clip: float = 1.0
    sf_delta_clip: float = 1.0  # Huber threshold of the SF loss (the authors' delta_clip; table 5's "gradient clip")
    sf_output_scale: float | str = 1.0  # ours: "horizon" = 1 / (1 - gamma) (SuccessorFeatureNetwork)
    sf_center: bool = False  # ours: SFS/navigation on psi minus the replay's mean state SF
    # --- features (supplement C.2)
    feature_dim: int = 64
    tcl_triplets_per_slice: int | None = None  # anchors per replay slice (None: slice_len)
    feature_train_frames: int | None = None  # freeze the encoder after this many frames (0: fixed encoder)
    # --- landmark graph (table 6, D.1-D.3)
    max_landmarks: int = 10
    delta_add: float = 0.99
    delta_local: float | None = None  # MiniGrid's delta_local = 1: always localise (argmax)
    delta_edge: float | str = 1.0
    n_cand: int = 1
    n_add: int = 3_000
    n_update: int = 1_000
    n_form_edges: int = 1_000
    window: int = 1
    # D.3: k (keep each vertex's k most travelled edges, random spawn), "temporal" (edges between
    # landmarks at most max(|L|/10, 10) insertions apart, fixed spawn), "temporal-slot" (the authors'
    # code: storage indices instead of insertion order), or None
    edge_filter: int | str | None = None
    # "authors" (their ViZDoom code): SFS traversal (reach a waypoint when its SFS exceeds delta_local,
    # re-plan on failure), >= median edges, 1/N weights, failure penalty, true window median, one rebuild
    rules: str = "ours"
    symmetric_counts: bool = False
    max_transition_gap: int | None = None  # ours: count a transition only this many unlocalised steps after the last
    edge_min_sfs: float | None = None  # ours: an edge also needs its landmarks' SFS >= this (None: no floor)
    replace: str = "least_visited"  # the authors' code; "redundant" is ours (see LandmarkGraph)
    candidate_order: str = "newest"  # "novel" is ours: farthest-point choice among buffered candidates
    candidate_capacity: int = 256  # candidates kept between additions (ring buffer)
    # --- navigation (table 6, C.5)
    n_front: int = 40
    n_explore: int = 40
    n_land: int = 8
    eps_train: float = 0.1
    # --- evaluation (ours unless noted; FrontierExplorationPolicy)
    eps_eval: float = 0.05
    eval_goal_link: str = "nearest"  # the code: the goal joins its most similar landmark; "reachable" is ours
    eval_replan: bool = False  # avoid a failed hop for the rest of an evaluation episode
    eval_goal_steps: int | None = None  # unstick after this many goal-mode steps (None: 2 n_land w/o progress)
    eval_n_land: int | None = None  # n_land of the evaluation policy (steps per hop, unstick length); None: n_land
    eval_avoid_loops: int = 0  # mask an action already taken from the same observation within this many steps
    # --- run
    train_terminate_on_goal: bool = True  # False (ours): training episodes run on over the goal (the example's env)
    num_envs: int = 8
    frames_per_batch: int = 128
    total_frames: int = 60_000
    frames_per_update: int = 32  # env steps per gradient step
    init_random_frames: int = 1_000
    slice_len: int = 16
    eval_interval: int = 0  # frames between evaluations (0: only at the end)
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
                    f"SFLConfig.{name}={getattr(self, name)!r} is invalid; "
                    f"expected {hints.get(name, 'a positive value')}"
                )
        if self.eval_n_land is not None and (isinstance(self.eval_n_land, bool) or not isinstance(self.eval_n_land, int)
                                             or self.eval_n_land < 1):
            raise ValueError(f"SFLConfig.eval_n_land={self.eval_n_land!r}: a positive number of steps, "
                             "or None (n_land)")
        if self.feature_train_frames is not None and (isinstance(self.feature_train_frames, bool)
                                                      or not isinstance(self.feature_train_frames, int)
                                                      or self.feature_train_frames < 0):
            raise ValueError(f"SFLConfig.feature_train_frames={self.feature_train_frames!r}: a number of frames >= 0 "
                             "(0: a fixed encoder), or None (train the encoder throughout)")
        if isinstance(self.sf_delta_clip, bool) or not isinstance(self.sf_delta_clip, (int, float)) \
                or not self.sf_delta_clip > 0:
            raise ValueError(f"SFLConfig.sf_delta_clip={self.sf_delta_clip!r}: the SF loss's Huber threshold, "
                             "a number > 0")
        g = self.max_transition_gap
        if g is not None and (isinstance(g, bool) or not isinstance(g, int) or g < 0):
            raise ValueError(f"SFLConfig.max_transition_gap={g!r}: a number of steps >= 0, or None (no limit)")
        m = self.edge_min_sfs
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float)) or not -1.0 <= m <= 1.0):
            raise ValueError(f"SFLConfig.edge_min_sfs={m!r}: an SFS (cosine) in [-1, 1], or None (no floor)")
        if self.rules not in ("ours", "authors"):
            raise ValueError(f"SFLConfig.rules={self.rules!r}: use 'ours' or 'authors'")
        f = self.edge_filter
        if not (f is None or f in ("temporal", "temporal-slot")
                or (isinstance(f, int) and not isinstance(f, bool) and f >= 1)):
            raise ValueError(f"SFLConfig.edge_filter={f!r}: use None, a number k >= 1 (top-k edges), "
                             "'temporal' or 'temporal-slot'")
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
            raise ValueError(f"unknown SFLConfig fields {bad}; see SFLConfig for the fields (docs/ablations.md "
                             "lists the options that were removed)")
        return cls(**{**PRESETS[name], **overrides})


# MiniGrid: tables 5/6 right column with our measured changes, each one a row of (docs/ablations.md)
_MINIGRID = dict(
    frames_per_update=8, target_update=50, sf_output_scale="horizon", feature_train_frames=60_000,
    replace="redundant", candidate_order="novel", candidate_capacity=4096, eval_goal_steps=16,
    eval_goal_link="reachable", gamma=0.95, total_frames=120_000, eval_avoid_loops=16, eval_replan=True,
)
# ViZDoom: tables 5/6 left column, W=8 median SFS (D.1) and the median edge threshold (D.2) (docs/ablations.md)
_VIZDOOM = dict(
    sf_hidden=(2048, 1024), sf_batch_norm=True, lr=1e-4, n_steps=5, gamma=0.95,
    replay_size=100_000, target_update=1000, grad_clip=5.0, delta_add=0.8, delta_local=0.9,
    delta_edge="median", n_front=1000, n_explore=500, eps_train=0.05, eps_eval=0.05,
    n_cand=50, n_add=20_000, n_update=10_000, n_form_edges=20_000, n_land=30,
    window=8, symmetric_counts=True, total_frames=2_000_000,
)
PRESETS: dict[str, dict] = {
    # 20 landmarks, 240K env steps, the encoder frozen at 120K: the budget that reaches the table (docs/ablations.md)
    "minigrid-fourroom": dict(_MINIGRID, max_landmarks=20, total_frames=240_000, feature_train_frames=120_000),
    # 30 landmarks, an update per 4 steps, training past the goal, 4 steps per evaluation hop (docs/ablations.md)
    "minigrid-multiroom": dict(_MINIGRID, max_landmarks=30, frames_per_update=4, train_terminate_on_goal=False,
                               eval_n_land=4),
    # fixed spawn: the temporal edge filter of D.3 (docs/ablations.md)
    "vizdoom-fixed": dict(_VIZDOOM, max_landmarks=2500, edge_filter="temporal"),
    # random spawn: the top-5 edge filter and a larger graph of D.3 (docs/ablations.md)
    "vizdoom-random": dict(_VIZDOOM, max_landmarks=5000, edge_filter=5),
}

# the paper's ViZDoom settings with sizes scaled to a 2-core CPU and ~100K env steps (docs/ablations.md)
_VIZDOOM_CPU = dict(
    feature_dim=128, sf_hidden=(512, 256), replay_size=25_000, target_update=250,
    n_cand=10, n_add=2_000, n_update=1_000, n_form_edges=2_000, frames_per_update=128,
    tcl_triplets_per_slice=4, init_random_frames=2_000, total_frames=100_000,
)
# a 2-core CPU budget: 300 landmarks, no temporal edge filter (it cut the graph into pieces at this
# scale: docs/sfl_vizdoom.md, "Graph and traversal rules"), and an SF learner that fits in the ~1.5K
# updates of a 200K-step run: lr 1e-3 and a squared-error loss (Huber 1 fits medians of sparse
# features; docs/sfl_vizdoom.md, "The SF fit") (docs/ablations.md)
PRESETS["vizdoom-cpu-fixed"] = dict(PRESETS["vizdoom-fixed"], **_VIZDOOM_CPU, max_landmarks=300, edge_filter=None,
                                    lr=1e-3, sf_delta_clip=1000.0)
# a 2-core CPU budget: 500 landmarks (docs/ablations.md)
PRESETS["vizdoom-cpu-random"] = dict(PRESETS["vizdoom-random"], **_VIZDOOM_CPU, max_landmarks=500)
