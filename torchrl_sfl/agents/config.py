"""SFL hyperparameters: :class:`SFLConfig`, the named :data:`PRESETS` and ``--set`` parsing.

The presets restate supplement tables 5 and 6 and section C.5 of Hoang et al. (2021);
where a value is our reading rather than a published number the field's comment says so,
and ``docs/ablations.md`` lists what was measured against it.
"""

from __future__ import annotations

import ast
import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from torchrl_sfl.agents._validation import (BOOL, FLOAT, INT, INTS, NONE, STR, CrossRule, Rule, check_types, described,
                                            validate)

__all__ = ["SFLConfig", "PRESETS", "FIXED_FEATURE_AGENT_SETTINGS", "SFL_RULES", "SFL_CROSS_RULES", "SFL_FIELD_GROUPS",
           "format_overrides", "parse_overrides"]


def parse_overrides(items: Sequence[str], *, owner: str = "SFLConfig", rules: Mapping | None = None) -> dict:
    """Command-line ``FIELD=VALUE`` strings to typed :class:`SFLConfig` overrides (or another
    config's: ``owner="MSSConfig", rules=MSS_RULES``).

    Values are read as Python literals where possible, else kept as strings; ``true`` /
    ``false`` and ``none`` / ``null`` are read in any case (a string ``"false"`` would be
    truthy). A value of a kind its field does not take (``lr=abc``, ``n_add=4e3``) is refused
    here, with the field's rule; ranges and unknown names are checked by :class:`SFLConfig`.

    Raises:
        ValueError: an item without ``=``, or a value of the wrong kind for its field.

    Example:
        >>> parse_overrides(["n_add=4000", "delta_edge=median", "edge_filter=none", "sf_center=false"])
        {'n_add': 4000, 'delta_edge': 'median', 'edge_filter': None, 'sf_center': False}
        >>> parse_overrides(["lr=abc"])
        Traceback (most recent call last):
        ...
        ValueError: --set lr=abc: SFLConfig.lr='abc' must be a number; expected a learning rate > 0, e.g. 5e-4
    """
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE, e.g. --set n_add=4000")
        k, v = item.split("=", 1)
        k, v = k.strip(), v.strip()
        words = {"true": True, "false": False, "none": None, "null": None}  # shell habits, any case
        if v.lower() in words:
            out[k] = words[v.lower()]
            continue
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v  # plain strings such as 'median'
        try:
            check_types(owner, {k: out[k]}, SFL_RULES if rules is None else rules)
        except ValueError as e:
            raise ValueError(f"--set {item}: {e}") from None
    return out


def format_overrides(overrides: Mapping[str, Any]) -> list[str]:
    """Parsed overrides (:func:`parse_overrides`) back as ``FIELD=VALUE`` strings, sorted by field:
    one spelling per set of overrides, so that two commands can be compared.

    Example:
        >>> format_overrides(parse_overrides(["n_add=7", "delta_edge=median", "sf_center=false", "n_add=8"]))
        ["delta_edge='median'", 'n_add=8', 'sf_center=False']
    """
    return [f"{k}={v!r}" for k, v in sorted(overrides.items())]


@dataclass(kw_only=True)
class SFLConfig:
    """All SFL hyperparameters. Use :meth:`preset` for the paper's settings.

    Every field is checked when the config is made against its rule in :data:`SFL_RULES`
    (the kinds of value it takes and its range) and the rules between fields in
    :data:`SFL_CROSS_RULES`; a bad value raises ``ValueError`` naming the field, the value
    and what is allowed (``docs/reliability.md``).

    Example:
        >>> cfg = SFLConfig.preset("minigrid-fourroom", total_frames=5_000)
        >>> cfg.max_landmarks, cfg.delta_add, cfg.total_frames
        (20, 0.99, 5000)
    """

    # --- SF learning (table 5)
    sf_hidden: tuple[int, ...] = described((512,), "hidden layer widths of the SF network psi(s, a) on top of the "
                                           "features (empty: linear)")
    sf_batch_norm: bool = described(False, "BatchNorm after each hidden layer of the SF network")
    lr: float = described(5e-4, "Adam learning rate of the SF network")
    batch_size: int = described(128, "transitions per gradient step (batch_size / slice_len replay slices)")
    n_steps: int = described(1, "bootstrap steps of the SF TD target (1: one-step TD)")
    gamma: float = described(0.99, "discount of the successor features")
    replay_size: int = described(20_000, "replay buffer capacity in transitions")
    target_update: int = described(250, "SF gradient steps between copies to the target network")
    grad_clip: float = described(1.0, "gradient-norm clip of the SF network")
    sf_delta_clip: float = described(1.0, "Huber threshold of the SF loss (the authors' delta_clip; table 5's "
                                     "'gradient clip')")
    sf_output_scale: float | str = described(1.0, "scale of the SF network's output; 'horizon' = 1 / (1 - gamma) "
                                             "(ours, SuccessorFeatureNetwork)")
    sf_center: bool = described(False, "ours: SFS and navigation on psi minus the replay's mean state SF")
    # --- features (supplement C.2)
    feature_dim: int = described(64, "size of the encoder's features phi(s)")
    tcl_triplets_per_slice: int | None = described(None, "time-contrastive anchors per replay slice (None: "
                                                   "slice_len)")
    feature_train_frames: int | None = described(None, "freeze the encoder after this many env steps (0: a fixed "
                                                 "encoder; None: train it throughout)")
    replay_features: bool | None = described(None, "the replay keeps features phi(s) instead of observations "
                                             "(None: with a fixed encoder when phi(s) takes fewer bytes than an "
                                             "observation; True needs a fixed encoder)")
    # --- landmark graph (table 6, D.1-D.3)
    max_landmarks: int = described(10, "capacity of the landmark graph")
    delta_add: float = described(0.99, "a state whose SFS to every landmark is below this becomes a landmark "
                                 "candidate (D.1)")
    delta_local: float | None = described(None, "SFS a state needs to be localised at its most similar landmark "
                                          "(None: always localise, MiniGrid's delta_local = 1)")
    delta_edge: float | str = described(1.0, "transitions between two landmarks that make an edge, or 'median' "
                                        "(the median non-zero count, D.2)")
    n_cand: int = described(1, "candidates added to the graph at each addition")
    n_add: int = described(3_000, "env steps between landmark additions")
    n_update: int = described(1_000, "env steps between refreshes of the landmarks' SFs")
    n_form_edges: int = described(1_000, "env steps between edge rebuilds")
    window: int = described(1, "steps in the median window of the SFS (D.1)")
    edge_filter: int | str | None = described(
        None, "D.3 edge filter: k (each vertex keeps its k most travelled edges, random spawn), 'temporal' (edges "
        "between landmarks at most max(|L|/10, 10) insertions apart, fixed spawn), 'temporal-slot' (the authors' "
        "code: storage indices instead of insertion order), or None")
    rules: str = described("ours", "'ours', or 'authors' (their ViZDoom code: SFS traversal that re-plans on "
                           "failure, >= median edges, 1/N weights, failure penalty, true window median, one rebuild)")
    symmetric_counts: bool = described(False, "count each landmark transition in both directions")
    max_transition_gap: int | None = described(None, "ours: count a transition only this many unlocalised steps "
                                               "after the last (None: no limit)")
    edge_min_sfs: float | None = described(None, "ours: an edge also needs its landmarks' SFS >= this (None: no "
                                           "floor)")
    replace: str = described("least_visited", "landmark a full graph replaces: 'least_visited' (the authors' "
                             "code) or 'redundant' (ours, see LandmarkGraph)")
    candidate_order: str = described("newest", "candidate added next: 'newest', or 'novel' (ours: farthest-point "
                                     "choice among the buffered candidates)")
    candidate_capacity: int = described(256, "candidates kept between additions (ring buffer)")
    # --- navigation (table 6, C.5)
    n_front: int = described(40, "step limit for reaching the frontier landmark")
    n_explore: int = described(40, "random exploration steps at the frontier")
    n_land: int = described(8, "steps allowed per landmark hop on a planned path")
    eps_train: float = described(0.1, "epsilon-greedy probability of the training navigation policy")
    # --- evaluation (ours unless noted; FrontierExplorationPolicy)
    eps_eval: float = described(0.05, "epsilon-greedy probability of the evaluation policy")
    eval_goal_link: str = described("nearest", "landmark the goal joins: 'nearest' (the code: its most similar "
                                    "landmark) or 'reachable' (ours)")
    eval_replan: bool = described(False, "avoid a failed hop for the rest of an evaluation episode")
    eval_goal_steps: int | None = described(None, "unstick after this many goal-mode steps (None: 2 n_land "
                                            "without progress)")
    eval_n_land: int | None = described(None, "n_land of the evaluation policy (steps per hop, unstick length; "
                                        "None: n_land)")
    eval_avoid_loops: int = described(0, "mask an action already taken from the same observation within this "
                                      "many steps (0: off)")
    # --- run
    train_terminate_on_goal: bool = described(True, "training episodes end at the goal cell (False, ours: they "
                                              "run on over it)")
    num_envs: int = described(8, "training envs collected side by side")
    frames_per_batch: int = described(128, "env steps per collected batch (a multiple of num_envs)")
    total_frames: int = described(60_000, "training budget in env steps")
    frames_per_update: int = described(32, "env steps per gradient step")
    init_random_frames: int = described(1_000, "env steps before learning starts")
    slice_len: int = described(16, "steps per replay slice (one trajectory each)")
    eval_interval: int = described(0, "env steps between evaluations during training (0: only at the end)")
    checkpoint_interval: int = described(0, "env steps between checkpoints (0: only at the end)")
    seed: int = described(0, "seed of torch, the envs and the run")

    def __post_init__(self) -> None:
        validate(self, SFL_RULES, SFL_CROSS_RULES)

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


#: The sections of :class:`SFLConfig` as ``--help`` groups them: (title, first field of the section).
SFL_FIELD_GROUPS: tuple[tuple[str, str], ...] = (
    ("SF learning (table 5)", "sf_hidden"),
    ("features (supplement C.2)", "feature_dim"),
    ("landmark graph (table 6, D.1-D.3)", "max_landmarks"),
    ("navigation (table 6, C.5)", "n_front"),
    ("evaluation (ours unless noted)", "eps_eval"),
    ("run", "train_terminate_on_goal"),
)


def _cosine(v: float) -> bool:
    return -1.0 <= v <= 1.0


def _prob(v: float) -> bool:
    return 0.0 <= v <= 1.0


_FLAG = Rule((BOOL,), None, "on the command line: --set {name}=False")

#: One rule per :class:`SFLConfig` field: accepted kinds, range and what to write instead
#: (``tests/test_config_validation.py`` checks that every field has one).
SFL_RULES: dict[str, Rule] = {
    # --- SF learning
    "sf_hidden": Rule((INTS,), lambda v: all(h >= 1 for h in v),
                      "a tuple of layer widths >= 1 (empty: no hidden layer), e.g. --set 'sf_hidden=(512, 256)'"),
    "sf_batch_norm": _FLAG,
    "lr": Rule((FLOAT,), lambda v: v > 0, "a learning rate > 0, e.g. 5e-4"),
    "batch_size": Rule((INT,), lambda v: v >= 1, "a positive multiple of slice_len={c.slice_len}"),
    "n_steps": Rule((INT,), lambda v: v >= 1, "a number of bootstrap steps >= 1 (1: one-step TD)"),
    "gamma": Rule((FLOAT,), lambda v: 0.0 < v < 1.0, "a discount with 0 < gamma < 1, e.g. 0.95"),
    "replay_size": Rule((INT,), lambda v: v >= 1, "a number of transitions >= batch_size={c.batch_size}"),
    "target_update": Rule((INT,), lambda v: v >= 1, "a number of SF steps >= 1 between target-network copies"),
    "grad_clip": Rule((FLOAT,), lambda v: v > 0, "a gradient-norm bound > 0"),
    "sf_delta_clip": Rule((FLOAT,), lambda v: v > 0, "the SF loss's Huber threshold, a number > 0"),
    "sf_output_scale": Rule((FLOAT, STR), lambda v: v == "horizon" if isinstance(v, str) else v > 0,
                            "a positive number or 'horizon' (1 / (1 - gamma))"),
    "sf_center": _FLAG,
    # --- features
    "feature_dim": Rule((INT,), lambda v: v >= 1, "a number of features >= 1 (the encoder's output size)"),
    "tcl_triplets_per_slice": Rule((INT, NONE), lambda v: v >= 1,
                                   "a number of anchors per slice >= 1, or None (slice_len)"),
    "feature_train_frames": Rule((INT, NONE), lambda v: v >= 0, "a number of frames >= 0 (0: a fixed encoder), "
                                 "or None (train the encoder throughout)"),
    "replay_features": Rule((BOOL, NONE), None, "True, False, or None (features when the encoder is fixed and "
                            "they are smaller than an observation)"),
    # --- landmark graph
    "max_landmarks": Rule((INT,), lambda v: v >= 1, "a number of landmarks >= 1"),
    "delta_add": Rule((FLOAT,), _cosine, "an SFS (cosine similarity) threshold in [-1, 1]"),
    "delta_local": Rule((FLOAT, NONE), _cosine,
                        "an SFS (cosine similarity) threshold in [-1, 1], or None (always localise)"),
    "delta_edge": Rule((FLOAT, STR), lambda v: v == "median" if isinstance(v, str) else v >= 0,
                       "a number >= 0 or 'median'"),
    "n_cand": Rule((INT,), lambda v: v >= 1, "a number of candidates >= 1 added per step"),
    "n_add": Rule((INT,), lambda v: v >= 1, "a number of frames >= 1 between landmark additions"),
    "n_update": Rule((INT,), lambda v: v >= 1, "a number of frames >= 1 between landmark SF updates"),
    "n_form_edges": Rule((INT,), lambda v: v >= 1, "a number of frames >= 1 between edge rebuilds"),
    "window": Rule((INT,), lambda v: v >= 1, "a number of steps >= 1 (the SFS median window)"),
    "edge_filter": Rule((INT, STR, NONE), lambda v: v in ("temporal", "temporal-slot") if isinstance(v, str)
                        else v >= 1, "None, a number k >= 1 (top-k edges), 'temporal' or 'temporal-slot'"),
    "rules": Rule((STR,), lambda v: v in ("ours", "authors"), "'ours' or 'authors'"),
    "symmetric_counts": _FLAG,
    "max_transition_gap": Rule((INT, NONE), lambda v: v >= 0, "a number of steps >= 0, or None (no limit)"),
    "edge_min_sfs": Rule((FLOAT, NONE), _cosine, "an SFS (cosine) in [-1, 1], or None (no floor)"),
    "replace": Rule((STR,), lambda v: v in ("least_visited", "redundant"), "'least_visited' or 'redundant'"),
    "candidate_order": Rule((STR,), lambda v: v in ("newest", "novel"), "'newest' or 'novel'"),
    "candidate_capacity": Rule((INT,), lambda v: v >= 1, "a number of candidates >= 1 (the ring buffer's size)"),
    # --- navigation
    "n_front": Rule((INT,), lambda v: v >= 1, "a number of steps >= 1"),
    "n_explore": Rule((INT,), lambda v: v >= 1, "a number of steps >= 1"),
    "n_land": Rule((INT,), lambda v: v >= 1, "a number of steps >= 1 per hop"),
    "eps_train": Rule((FLOAT,), _prob, "a probability in [0, 1]"),
    # --- evaluation
    "eps_eval": Rule((FLOAT,), _prob, "a probability in [0, 1]"),
    "eval_goal_link": Rule((STR,), lambda v: v in ("nearest", "reachable"), "'nearest' or 'reachable'"),
    "eval_replan": _FLAG,
    "eval_goal_steps": Rule((INT, NONE), lambda v: v >= 1,
                            "a number of steps >= 1, or None (2 n_land without progress)"),
    "eval_n_land": Rule((INT, NONE), lambda v: v >= 1, "a positive number of steps, or None (n_land)"),
    "eval_avoid_loops": Rule((INT,), lambda v: v >= 0, "a number of steps >= 0 (0: off)"),
    # --- run
    "train_terminate_on_goal": _FLAG,
    "num_envs": Rule((INT,), lambda v: v >= 1, "a number of envs >= 1"),
    "frames_per_batch": Rule((INT,), lambda v: v >= 1, "a positive multiple of num_envs={c.num_envs}"),
    "total_frames": Rule((INT,), lambda v: v >= 1, ">= frames_per_batch={c.frames_per_batch}"),
    "frames_per_update": Rule((INT,), lambda v: v >= 1, "a number of env steps >= 1 per gradient step"),
    "init_random_frames": Rule((INT,), lambda v: v >= 0, "a number of frames >= 0 before learning starts"),
    "slice_len": Rule((INT,), lambda v: v > 10, "> max(n_steps={c.n_steps}, 10) so that time-contrastive "
                      "negatives exist"),
    "eval_interval": Rule((INT,), lambda v: v >= 0, "a number of frames >= 0 (0: only at the end)"),
    "checkpoint_interval": Rule((INT,), lambda v: v >= 0, "a number of frames >= 0 (0: only at the end)"),
    "seed": Rule((INT,), lambda v: v >= 0, "an integer >= 0"),
}

#: Rules between :class:`SFLConfig` fields, checked once every field passes its own rule.
SFL_CROSS_RULES: tuple[CrossRule, ...] = (
    CrossRule("frames_per_batch", lambda c: c.frames_per_batch % c.num_envs == 0,
              "a positive multiple of num_envs={c.num_envs}"),
    CrossRule("total_frames", lambda c: c.total_frames >= c.frames_per_batch,
              ">= frames_per_batch={c.frames_per_batch}"),
    CrossRule("slice_len", lambda c: c.slice_len > c.n_steps,
              "> max(n_steps={c.n_steps}, 10) so that time-contrastive negatives exist"),
    CrossRule("batch_size", lambda c: c.batch_size % c.slice_len == 0, "a multiple of slice_len={c.slice_len}"),
    CrossRule("replay_features", lambda c: not c.replay_features or c.feature_train_frames == 0,
              "False or None while the encoder trains (feature_train_frames={c.feature_train_frames}): a replay of "
              "features has no frames to train it on"),
    CrossRule("replay_size", lambda c: c.replay_size >= c.batch_size and c.replay_size > 4 * c.slice_len,
              ">= batch_size={c.batch_size} and > 4 * slice_len={c.slice_len} (learning starts once the replay "
              "holds more than four slices)"),
)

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

#: The agent settings of a ViZDoom run whose features are fixed (the ``"oracle"`` and the
#: frozen ``"pretrained"`` encoders; SFLConfig fields applied over the preset, ``--set`` wins):
#: a denser graph whose edges join landmarks the SF calls neighbours (``delta_add`` 0.9 and an
#: SFS floor of 0.5 on edges; without the floor the first landmarks' long edges, counted before
#: the SF was fitted, stay the plan's first hop), one SF update per 8 env steps (the authors'
#: ratio; fixed features are computed once per transition, so an SF update is a small MLP step),
#: and evaluation hops of 15 steps that avoid an edge that failed earlier in the episode
#: (docs/sfl_vizdoom.md, "Short edges"; docs/ablations.md). The online-encoder preset keeps one
#: update per 128 env steps: its conv learner would dominate the loop.
FIXED_FEATURE_AGENT_SETTINGS: dict = dict(delta_add=0.9, edge_min_sfs=0.5, frames_per_update=8, eval_n_land=15,
                                          eval_replan=True)
