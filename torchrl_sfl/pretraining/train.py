"""Pretrain the siamese reachability network on generated mazes: :func:`pretrain`.

The stage runs in three steps: collect random-action frames on ``mazes`` generated mazes (and
``val_mazes`` further ones for held-out pairs; :func:`~torchrl_sfl.pretraining.data.collect_frames`),
train :class:`~torchrl_sfl.pretraining.siamese.SiameseReachability` with Adam, and write the
weights with their config, data source and hash (:func:`~torchrl_sfl.pretraining.weights.save_pretrained`).
Two objectives (``objective``):

* ``"classifier"`` (SPTM's): cross-entropy of the pair head on SPTM's pairs drawn afresh for
  every batch (:func:`~torchrl_sfl.pretraining.pairs.sample_pairs`).
* ``"infonce"`` (ours): the branch alone, trained so that the cosine of two standardised
  embeddings (what SFL's features compare) ranks a frame's temporal neighbour above every
  other frame of the batch: a symmetric InfoNCE (NT-Xent, as in SimCLR) over batches of
  :func:`~torchrl_sfl.pretraining.pairs.contrastive_batch` (``contrastive_mazes`` mazes, far
  frames of the same episode and frames of other mazes as negatives), temperature
  ``temperature``. The pair head is not trained.

Held-out scores use a fixed, balanced set of SPTM pairs from the held-out mazes, which the
network never trains on, measured before training, every ``eval_interval`` steps and at the
end: the pair head's accuracy (``val_accuracy``; chance for ``"infonce"``) and the ROC AUC of
the embeddings' cosine (``val_auc``: how well the features alone tell near from far, for
either objective).

The hyperparameters are the keyword-only :class:`PretrainConfig` with named presets
(:data:`PRETRAIN_PRESETS`): ``"cpu"`` (about an hour on a 2-core CPU) and ``"paper"`` (SPTM's
network and optimiser, for a GPU).

Example:
    >>> cfg = PretrainConfig.preset("cpu", steps=10)
    >>> cfg.net, cfg.lr, cfg.batch_size, cfg.steps
    ('cpu', 0.0001, 64, 10)
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from torchrl_sfl.agents._validation import FLOAT, INT, INTS, NONE, STR, CrossRule, Rule, validate
from torchrl_sfl.pretraining.data import (
    PRETRAIN_SEED_BASE,
    TEXTURE_POOLS,
    FrameDataset,
    collect_frames,
    pretraining_seeds,
)
from torchrl_sfl.pretraining.pairs import (
    SPTM_NEGATIVE_GAP,
    SPTM_POSITIVE_GAP,
    contrastive_batch,
    pose_contrastive_batch,
    sample_pairs,
)
from torchrl_sfl.pretraining.siamese import SIAMESE_PRESETS, SiameseReachability, resolve_device

__all__ = [
    "PretrainConfig",
    "PRETRAIN_PRESETS",
    "PRETRAIN_RULES",
    "PretrainResult",
    "pretrain",
    "pair_accuracy",
    "embedding_auc",
    "info_nce_loss",
    "standardised_embedding",
    "OBJECTIVES",
    "POSITIVES",
    "recalibrate_batchnorm",
]


@dataclass(kw_only=True)
class PretrainConfig:
    """Hyperparameters of :func:`pretrain`; :meth:`preset` gives the named sizes.

    Every field is checked against :data:`PRETRAIN_RULES` when the config is made.

    Data: ``mazes`` training mazes with seeds ``first_seed, first_seed + 1, ...`` (all >= 1000,
    disjoint from every maze seed the benchmarks evaluate on), ``episodes_per_maze`` episodes
    of ``episode_steps`` random actions each, maze sizes drawn from ``maze_rows`` x
    ``maze_cols`` (inclusive), each maze with ``texture_variants`` wall-texture variants drawn
    from ``texture_pool`` (:data:`~torchrl_sfl.pretraining.data.TEXTURE_POOLS`).
    Held-out pairs come from ``val_mazes`` further mazes right after the training ones
    (``held_out="mazes"``: unseen layouts and textures, what matters for new maps), or from
    one further episode of each training maze (``held_out="episodes"``: unseen frames of
    known mazes; ``val_mazes`` is then unused).

    Pairs: positives ``positive_gap`` steps apart (inclusive), negatives at least
    ``negative_gap`` apart in the same episode, a fraction ``other_maze_negatives`` of the
    negatives from another maze instead (0: SPTM's rule), ``positive_fraction`` positives.

    Objective: ``"classifier"`` or ``"infonce"`` (module docstring); for ``"infonce"`` each
    batch holds ``batch_size`` anchors from ``contrastive_mazes`` mazes and their partners, and
    ``temperature`` scales the cosines. ``positives`` picks the InfoNCE pairs: ``"time"``
    (SPTM's gaps, :func:`~torchrl_sfl.pretraining.pairs.contrastive_batch`) or ``"pose"`` (ours:
    partners within ``pose_radius`` units and ``pose_heading`` degrees anywhere in the episode,
    in-batch negatives more than ``negative_radius`` units away,
    :func:`~torchrl_sfl.pretraining.pairs.pose_contrastive_batch`); the held-out measures keep
    SPTM's temporal pairs either way.

    Training: ``steps`` Adam steps of ``batch_size`` pairs at learning rate ``lr``;
    ``val_pairs`` held-out pairs, evaluated every ``eval_interval`` steps (0: only before and
    after). Before each evaluation and at the end, the BatchNorm statistics are recomputed
    with the current weights over ``bn_batches`` batches of training pairs (a cumulative
    average; 0 keeps the moving averages): ours, see :func:`recalibrate_batchnorm`. ``seed``
    seeds the actions, pairs and weights; ``device`` ``"auto"`` (CUDA when present), ``"cpu"``
    or ``"cuda[:i]"``; ``threads`` torch CPU threads during the run (None: as they are).
    """

    net: str = "cpu"
    # --- data
    mazes: int = 64
    val_mazes: int = 4
    held_out: str = "mazes"
    episodes_per_maze: int = 2
    episode_steps: int = 1000
    maze_rows: tuple[int, int] = (3, 8)
    maze_cols: tuple[int, int] = (3, 8)
    texture_variants: int = 4
    texture_pool: str = "default"
    first_seed: int = PRETRAIN_SEED_BASE
    # --- pairs (SPTM)
    positive_gap: tuple[int, int] = SPTM_POSITIVE_GAP
    negative_gap: int = SPTM_NEGATIVE_GAP
    other_maze_negatives: float = 0.0
    positive_fraction: float = 0.5
    # --- objective
    objective: str = "classifier"
    contrastive_mazes: int = 8
    temperature: float = 0.1
    positives: str = "time"
    pose_radius: float = 32.0
    pose_heading: float = 30.0
    negative_radius: float = 96.0
    # --- training
    steps: int = 20_000
    batch_size: int = 64
    lr: float = 1e-4
    val_pairs: int = 2048
    eval_interval: int = 1000
    bn_batches: int = 50
    seed: int = 0
    device: str = "auto"
    threads: int | None = None

    def __post_init__(self) -> None:
        validate(self, PRETRAIN_RULES, PRETRAIN_CROSS_RULES)

    @classmethod
    def preset(cls, name: str, **overrides) -> "PretrainConfig":
        """A named preset of :data:`PRETRAIN_PRESETS` with field overrides."""
        if name not in PRETRAIN_PRESETS:
            raise ValueError(f"unknown pretraining preset {name!r}; choose one of {sorted(PRETRAIN_PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"unknown PretrainConfig fields {bad}; the fields are {sorted(fields)}")
        return cls(**{**PRETRAIN_PRESETS[name], **overrides})

    @property
    def frames(self) -> int:
        """Training frames collected: ``mazes * episodes_per_maze * (episode_steps + 1)``."""
        return self.mazes * self.episodes_per_maze * (self.episode_steps + 1)


#: The pretraining objectives (module docstring).
OBJECTIVES = ("classifier", "infonce")
#: How InfoNCE pairs are drawn: SPTM's time gaps, or the frames' true poses (PretrainConfig).
POSITIVES = ("time", "pose")


def _range(v) -> bool:
    return len(v) == 2 and 2 <= v[0] <= v[1] <= 64


PRETRAIN_RULES: dict[str, Rule] = {
    "net": Rule((STR,), lambda v: v in SIAMESE_PRESETS, f"a network preset, one of {sorted(SIAMESE_PRESETS)}"),
    "mazes": Rule((INT,), lambda v: v >= 1, "a number of training mazes >= 1"),
    "val_mazes": Rule((INT,), lambda v: v >= 1, "a number of held-out mazes >= 1"),
    "held_out": Rule((STR,), lambda v: v in ("mazes", "episodes"), "'mazes' or 'episodes'"),
    "episodes_per_maze": Rule((INT,), lambda v: v >= 1, "a number of episodes >= 1"),
    "episode_steps": Rule((INT,), lambda v: v >= 1, "agent steps per episode, > negative_gap"),
    "maze_rows": Rule((INTS,), _range, "(lo, hi) cells with 2 <= lo <= hi <= 64"),
    "maze_cols": Rule((INTS,), _range, "(lo, hi) cells with 2 <= lo <= hi <= 64"),
    "texture_variants": Rule((INT,), lambda v: 1 <= v <= 99, "a number of texture variants in [1, 99]"),
    "texture_pool": Rule((STR,), lambda v: v in TEXTURE_POOLS, f"one of {TEXTURE_POOLS} (data.pool_textures)"),
    "first_seed": Rule(
        (INT,),
        lambda v: v >= PRETRAIN_SEED_BASE,
        f"a maze seed >= {PRETRAIN_SEED_BASE} (lower seeds are evaluation mazes)",
    ),
    "positive_gap": Rule((INTS,), lambda v: len(v) == 2 and 1 <= v[0] <= v[1], "(lo, hi) steps, 1 <= lo <= hi"),
    "negative_gap": Rule((INT,), lambda v: v >= 1, "a number of steps > positive_gap[1]"),
    "other_maze_negatives": Rule((FLOAT,), lambda v: 0.0 <= v <= 1.0, "a fraction in [0, 1]"),
    "positive_fraction": Rule((FLOAT,), lambda v: 0.0 < v < 1.0, "a fraction in (0, 1); SPTM 0.5"),
    "objective": Rule((STR,), lambda v: v in OBJECTIVES, f"one of {OBJECTIVES}"),
    "contrastive_mazes": Rule((INT,), lambda v: v >= 1, "a number of mazes per InfoNCE batch >= 1"),
    "temperature": Rule((FLOAT,), lambda v: v > 0, "a softmax temperature > 0, e.g. 0.1"),
    "positives": Rule((STR,), lambda v: v in POSITIVES, f"one of {POSITIVES}"),
    "pose_radius": Rule((FLOAT,), lambda v: v > 0, "map units > 0, e.g. 32"),
    "pose_heading": Rule((FLOAT,), lambda v: 0 < v <= 180, "degrees in (0, 180], e.g. 30"),
    "negative_radius": Rule((FLOAT,), lambda v: v > 0, "map units > 0, e.g. 96 (the place-recognition radius)"),
    "steps": Rule((INT,), lambda v: v >= 0, "a number of training steps >= 0"),
    "batch_size": Rule((INT,), lambda v: v >= 2, "a number of pairs >= 2 per batch (BatchNorm); SPTM 64"),
    "lr": Rule((FLOAT,), lambda v: v > 0, "a learning rate > 0; SPTM 1e-4"),
    "val_pairs": Rule((INT,), lambda v: v >= 2, "a number of held-out pairs >= 2"),
    "eval_interval": Rule((INT,), lambda v: v >= 0, "a number of steps >= 0 (0: before and after only)"),
    "bn_batches": Rule((INT,), lambda v: v >= 0, "a number of batches >= 0 (0: keep the moving averages)"),
    "seed": Rule((INT,), lambda v: v >= 0, "an integer >= 0"),
    "device": Rule((STR,), lambda v: v in ("auto", "cpu") or v.startswith("cuda"), "'auto', 'cpu' or 'cuda[:i]'"),
    "threads": Rule((INT, NONE), lambda v: v >= 1, "a number of threads >= 1, or None"),
}

PRETRAIN_CROSS_RULES: tuple[CrossRule, ...] = (
    CrossRule(
        "contrastive_mazes",
        lambda c: c.objective != "infonce"
        or (c.contrastive_mazes <= c.mazes and c.batch_size % c.contrastive_mazes == 0),
        "<= mazes={c.mazes} and a divisor of batch_size={c.batch_size} (each InfoNCE batch takes "
        "batch_size / contrastive_mazes anchors from each of contrastive_mazes distinct mazes)",
    ),
    CrossRule(
        "positives",
        lambda c: c.positives == "time" or c.objective == "infonce",
        "'time' with objective={c.objective!r} (pose pairs are drawn for the InfoNCE objective only)",
    ),
    CrossRule("negative_gap", lambda c: c.negative_gap > c.positive_gap[1], "> positive_gap[1]={c.positive_gap[1]}"),
    CrossRule(
        "episode_steps",
        lambda c: c.episode_steps >= c.negative_gap,
        ">= negative_gap={c.negative_gap} (an episode must hold negative pairs)",
    ),
    CrossRule(
        "other_maze_negatives",
        lambda c: c.other_maze_negatives == 0 or c.mazes >= 2,
        "0 with a single training maze (other-maze negatives need mazes >= 2)",
    ),
)

#: Named presets. ``cpu``: 64 mazes x 2 episodes x 1,000 steps (128K frames, ~1.5K frames/s
#: to collect here) and 20K steps of 64 pairs, about an hour on a 2-core CPU (docs/pretraining.md).
#: ``paper``: SPTM's network (ResNet-18, RGB 160x120, 512-d), optimiser (Adam 1e-4, batch 64) and
#: pairs, on 128 generated mazes; SPTM trained ~1M steps (a week); size ``steps`` to the GPU time.
PRETRAIN_PRESETS: dict[str, dict] = {
    "cpu": dict(net="cpu", mazes=64, val_mazes=4, episodes_per_maze=2, episode_steps=1000, steps=20_000),
    "paper": dict(
        net="paper", mazes=128, val_mazes=8, episodes_per_maze=2, episode_steps=1000, steps=100_000, eval_interval=5000
    ),
}


@dataclass
class PretrainResult:
    """What :func:`pretrain` returns.

    Attributes:
        net: the trained network (eval mode).
        path: the weights file (``None`` without ``out``).
        weights_sha256: the weights' hash.
        val_accuracy_init, val_accuracy: held-out pair accuracy of the head before and after
            training (chance for ``objective="infonce"``, which does not train the head).
        val_auc_init, val_auc: held-out ROC AUC of the standardised embeddings' cosine.
        history: one row per evaluation (``step``, ``loss``, ``train_accuracy`` (the head's, or
            for InfoNCE the fraction of anchors whose partner is their most similar frame in
            the batch), ``val_accuracy``, ``val_auc``, ``elapsed_s``).
        train_frames, val_frames: frames collected.
        collect_s, train_s: wall seconds collecting and training.
        frames_per_s, steps_per_s: collection and training speed.
        config: the config as a dict; data: the data source description.
    """

    net: SiameseReachability
    path: Path | None
    weights_sha256: str
    val_accuracy_init: float
    val_accuracy: float
    val_auc_init: float
    val_auc: float
    history: list[dict]
    train_frames: int
    val_frames: int
    collect_s: float
    train_s: float
    frames_per_s: float
    steps_per_s: float
    config: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)


@torch.no_grad()
def pair_accuracy(net: SiameseReachability, frames: torch.Tensor, a, b, y, *, batch: int = 512) -> float:
    """Fraction of pairs ``(frames[a], frames[b])`` whose argmax class is ``y`` (eval mode)."""
    was = net.training
    net.eval()
    device = next(net.parameters()).device
    a, b, y = (torch.as_tensor(np.asarray(v), dtype=torch.long) for v in (a, b, y))
    correct = 0
    try:
        for i in range(0, len(a), batch):
            fa = frames[a[i : i + batch].to(frames.device)].to(device)
            fb = frames[b[i : i + batch].to(frames.device)].to(device)
            correct += int((net(fa, fb).argmax(-1).cpu() == y[i : i + batch]).sum())
    finally:
        net.train(was)
    return correct / max(len(a), 1)


def standardised_embedding(net: SiameseReachability, frames: torch.Tensor, *, training: bool) -> torch.Tensor:
    """The branch's embedding standardised by its top BatchNorm without the affine part.

    In eval mode (``training=False``) this is SFL's frozen per-frame feature (the moving
    statistics, :class:`~torchrl_sfl.pretraining.encoder.FrozenStackEncoder`); in train mode it
    uses the batch statistics and updates the moving ones, as the BatchNorm itself does.
    """
    norm = net.branch.norm
    raw = net.branch.raw(frames)
    return F.batch_norm(raw, norm.running_mean, norm.running_var, None, None, training, norm.momentum, norm.eps)


def info_nce_loss(za: torch.Tensor, zb: torch.Tensor, temperature: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric InfoNCE (NT-Xent) of ``N`` positive pairs ``(za[i], zb[i])``, and the hits.

    Each of the ``2N`` embeddings is scored by cosine / ``temperature`` against the other
    ``2N - 1``; the loss is the cross-entropy of picking its partner. Returns the mean loss and
    a boolean ``(2N,)`` of whether the partner scored highest.

    Example:
        >>> z = torch.eye(4)
        >>> loss, hit = info_nce_loss(z, z + 0.01, 0.1)
        >>> bool(hit.all()), loss.item() < 0.01
        (True, True)
    """
    if za.shape != zb.shape or za.dim() != 2:
        raise ValueError(f"za and zb must both be (N, D); got {tuple(za.shape)} and {tuple(zb.shape)}")
    n = za.shape[0]
    z = F.normalize(torch.cat([za, zb]), dim=-1)
    logits = (z @ z.T) / temperature
    logits = logits.masked_fill(torch.eye(2 * n, dtype=torch.bool, device=z.device), float("-inf"))
    target = torch.cat([torch.arange(n, 2 * n), torch.arange(n)]).to(z.device)
    return F.cross_entropy(logits, target), logits.argmax(-1) == target


@torch.no_grad()
def embedding_auc(net: SiameseReachability, frames: torch.Tensor, a, b, y, *, batch: int = 512) -> float:
    """ROC AUC of the cosine of standardised eval-mode embeddings on pairs (label 1 = near).

    The probability that a random positive pair is more alike than a random negative one (ties
    count half): 0.5 is chance, 1.0 a perfect ranking.
    """
    was = net.training
    net.eval()
    device = next(net.parameters()).device
    a, b, y = (torch.as_tensor(np.asarray(v), dtype=torch.long) for v in (a, b, y))
    sims = []
    try:
        for i in range(0, len(a), batch):
            za = standardised_embedding(net, frames[a[i : i + batch].to(frames.device)].to(device), training=False)
            zb = standardised_embedding(net, frames[b[i : i + batch].to(frames.device)].to(device), training=False)
            sims.append(F.cosine_similarity(za, zb, dim=-1).cpu())
    finally:
        net.train(was)
    s = torch.cat(sims).double()
    pos, neg = s[y == 1], s[y == 0]
    if len(pos) == 0 or len(neg) == 0:
        return math.nan
    greater = (pos[:, None] > neg[None, :]).double().mean()
    ties = (pos[:, None] == neg[None, :]).double().mean()
    return float(greater + 0.5 * ties)


@torch.no_grad()
def recalibrate_batchnorm(net: SiameseReachability, frames: torch.Tensor, draw, batches: int) -> None:
    """Recompute every BatchNorm's running mean and variance with the current weights.

    The statistics are reset and averaged (``momentum=None``: a cumulative average) over
    ``batches`` forward passes in train mode on the pairs ``draw()`` returns (``(a, b)`` index
    arrays into ``frames``); no weight changes. Ours, not SPTM's: with a short run the moving
    averages (momentum 0.1) lag the weights, and the eval-mode network (whose branch
    statistics SFL's features use) then misclassifies what the train-mode one gets right (a
    tiny run measured 0.63 eval-mode accuracy on its own training pairs against 0.81 in train
    mode; 0.82 after recalibration). SWA's ``update_bn`` does the same.
    """
    if batches <= 0:
        return
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    was = net.training
    device = next(net.parameters()).device
    try:
        for m in bns:
            m.reset_running_stats()
            m.momentum = None
        net.train()
        for _ in range(batches):
            a, b = (torch.from_numpy(np.asarray(v)).to(frames.device) for v in draw())
            net(frames[a].to(device), frames[b].to(device))
    finally:
        for m, mom in zip(bns, saved):
            m.momentum = mom
        net.train(was)


def _collect(
    config: PretrainConfig, seeds: list[int], what: str, progress: bool, *, episodes: int, first_episode: int = 0
) -> FrameDataset:
    from tqdm.auto import tqdm

    kw = SIAMESE_PRESETS[config.net]
    total = len(seeds) * episodes * (config.episode_steps + 1)
    with tqdm(total=total, desc=f"{what} frames", unit="fr", disable=not progress, leave=False) as bar:
        return collect_frames(
            seeds,
            episodes_per_maze=episodes,
            episode_steps=config.episode_steps,
            frame_channels=kw["frame_channels"],
            frame_size=kw["frame_size"],
            maze_ranges=dict(
                rows=config.maze_rows,
                cols=config.maze_cols,
                texture_variants=config.texture_variants,
                texture_pool=config.texture_pool,
            ),
            seed=config.seed,
            first_episode=first_episode,
            progress=bar,
        )


def pretrain(config: PretrainConfig, *, out: str | os.PathLike | None = None, progress: bool = True) -> PretrainResult:
    """Collect data, train the siamese network, write ``out/encoder.pt`` (see the module doc).

    Args:
        config: the hyperparameters (:meth:`PretrainConfig.preset`).
        out: output folder for ``encoder.pt`` and ``encoder.json`` (``None``: nothing written).
        progress: show progress bars (collection, training).

    Returns:
        A :class:`PretrainResult` with the trained network, the held-out accuracies and speeds.
    """
    threads = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    try:
        return _pretrain(config, out=out, progress=progress)
    finally:
        torch.set_num_threads(threads)


def _pretrain(config: PretrainConfig, *, out, progress: bool) -> PretrainResult:
    from tqdm.auto import tqdm

    from torchrl_sfl.pretraining.weights import save_pretrained, weights_sha256

    device = resolve_device(config.device)
    train_seeds = pretraining_seeds(config.mazes, start=config.first_seed)
    t0 = time.perf_counter()
    train = _collect(config, train_seeds, "train", progress, episodes=config.episodes_per_maze)
    if config.held_out == "mazes":
        val_seeds = pretraining_seeds(config.val_mazes, start=config.first_seed + config.mazes)
        val = _collect(config, val_seeds, "held-out", progress, episodes=1)
    else:  # one more episode of each training maze
        val = _collect(config, train_seeds, "held-out", progress, episodes=1, first_episode=config.episodes_per_maze)
    collect_s = time.perf_counter() - t0
    train_index, val_index = train.index(), val.index()
    pair_kw = dict(
        positive_fraction=config.positive_fraction, positive_gap=config.positive_gap, negative_gap=config.negative_gap
    )
    va, vb, vy = sample_pairs(val_index, config.val_pairs, np.random.default_rng([config.seed, 2]), **pair_kw)
    rng = np.random.default_rng([config.seed, 3])
    torch.manual_seed(config.seed)
    net = SiameseReachability.preset(config.net, device=device)
    on_device = device.type == "cuda"  # uint8 frames fit on a GPU: gather there, not on the host
    train_frames = train.frames.to(device) if on_device else train.frames
    val_frames = val.frames.to(device) if on_device else val.frames
    optim = torch.optim.Adam(net.parameters(), lr=config.lr)
    bn_rng = np.random.default_rng([config.seed, 4])  # its own stream: training pairs stay the same

    def evaluate() -> tuple[float, float]:
        recalibrate_batchnorm(
            net,
            train_frames,
            lambda: sample_pairs(train_index, config.batch_size, bn_rng, **pair_kw)[:2],
            config.bn_batches,
        )
        return pair_accuracy(net, val_frames, va, vb, vy), embedding_auc(net, val_frames, va, vb, vy)

    infonce = config.objective == "infonce"
    per_maze = config.batch_size // config.contrastive_mazes
    gaps = dict(positive_gap=config.positive_gap, negative_gap=config.negative_gap)
    radii = dict(
        positive_radius=config.pose_radius,
        positive_heading=config.pose_heading,
        negative_radius=config.negative_radius,
    )
    acc0, auc0 = evaluate()
    history = [dict(step=0, loss=float("nan"), train_accuracy=float("nan"), val_accuracy=acc0, val_auc=auc0,
                    elapsed_s=0.0)]
    loss_sum, hits, seen = 0.0, 0, 0
    t1 = time.perf_counter()
    net.train()
    bar = tqdm(total=config.steps, desc="pretrain", unit="step", disable=not progress)
    for step in range(1, config.steps + 1):
        if infonce:
            if config.positives == "pose":
                a, b = pose_contrastive_batch(train_index, train.pose, config.contrastive_mazes, per_maze, rng, **radii)
            else:
                a, b = contrastive_batch(train_index, config.contrastive_mazes, per_maze, rng, **gaps)
        else:
            a, b, y = sample_pairs(
                train_index, config.batch_size, rng, other_maze_fraction=config.other_maze_negatives, **pair_kw
            )
        ia, ib = (torch.from_numpy(v).to(train_frames.device) for v in (a, b))
        fa = train_frames[ia].to(device, non_blocking=True)
        fb = train_frames[ib].to(device, non_blocking=True)
        if infonce:  # one batch through the branch, so its BatchNorm sees both halves
            z = standardised_embedding(net, torch.cat([fa, fb]), training=True)
            loss, hit = info_nce_loss(*z.chunk(2), config.temperature)
        else:
            target = torch.from_numpy(y).to(device)
            logits = net(fa, fb)
            loss = F.cross_entropy(logits, target)
            hit = logits.detach().argmax(-1) == target
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        loss_sum += float(loss.detach()) * len(hit)
        hits += int(hit.sum())
        seen += len(hit)
        bar.update(1)
        if (config.eval_interval and step % config.eval_interval == 0) or step == config.steps:
            acc, auc = evaluate()
            history.append(
                dict(
                    step=step,
                    loss=loss_sum / seen,
                    train_accuracy=hits / seen,
                    val_accuracy=acc,
                    val_auc=auc,
                    elapsed_s=round(time.perf_counter() - t1, 2),
                )
            )
            bar.set_postfix(loss=f"{loss_sum / seen:.3f}", val_acc=f"{acc:.3f}", val_auc=f"{auc:.3f}")
            loss_sum, hits, seen = 0.0, 0, 0
    bar.close()
    train_s = time.perf_counter() - t1
    net.eval()
    acc, auc = history[-1]["val_accuracy"], history[-1]["val_auc"]
    frames_total = len(train) + len(val)
    data = dict(train=train.description, held_out=val.description)
    metrics = dict(
        val_accuracy_init=acc0,
        val_accuracy=acc,
        val_auc_init=auc0,
        val_auc=auc,
        history=history,
        collect_s=round(collect_s, 2),
        train_s=round(train_s, 2),
        frames_per_s=round(frames_total / collect_s, 1),
        steps_per_s=round(config.steps / train_s, 2) if train_s > 0 else None,
        pairs_seen=config.steps * config.batch_size,
        device=str(device),
    )
    cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}
    path = None
    if out is not None:
        path = Path(out) / "encoder.pt"
        digest = save_pretrained(path, net, config=cfg, data=data, metrics=metrics)
    else:
        digest = weights_sha256(net.state_dict())
    return PretrainResult(
        net=net,
        path=path,
        weights_sha256=digest,
        val_accuracy_init=acc0,
        val_accuracy=acc,
        val_auc_init=auc0,
        val_auc=auc,
        history=history,
        train_frames=len(train),
        val_frames=len(val),
        collect_s=collect_s,
        train_s=train_s,
        frames_per_s=frames_total / collect_s,
        steps_per_s=config.steps / train_s if train_s > 0 else math.nan,
        config=cfg,
        data=data,
    )
