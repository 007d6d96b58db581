"""Encoder pretraining in SPTM's way, on generated mazes only (docs/pretraining.md).

* :mod:`~torchrl_sfl.pretraining.data`: random-action frames from generated mazes (never a WAD,
  never an evaluation map; maze seeds >= 1000).
* :mod:`~torchrl_sfl.pretraining.pairs`: SPTM's positive (1-5 steps) and negative (>= 25 steps)
  pairs, pure functions of index arrays.
* :mod:`~torchrl_sfl.pretraining.siamese`: the siamese reachability classifier, ``"cpu"`` and
  ``"paper"`` sizes.
* :mod:`~torchrl_sfl.pretraining.train`: :func:`pretrain` and its :class:`PretrainConfig`.
* :mod:`~torchrl_sfl.pretraining.weights`: the weights file (config, data source, SHA-256).
* :mod:`~torchrl_sfl.pretraining.encoder`: :class:`FrozenStackEncoder`, SFL's fixed features.

Command: ``python -m torchrl_sfl.pretraining --preset cpu --out DIR``.
"""

from torchrl_sfl.pretraining.data import PRETRAIN_SEED_BASE, FrameDataset, check_pretraining_source, collect_frames
from torchrl_sfl.pretraining.encoder import (
    PRETRAINED_ENCODER,
    FrozenStackEncoder,
    PretrainedEncoder,
    load_pretrained_encoder,
)
from torchrl_sfl.pretraining.pairs import EpisodeIndex, negative_pairs, pair_labels, positive_pairs, sample_pairs
from torchrl_sfl.pretraining.siamese import SIAMESE_PRESETS, FrameEmbedding, SiameseReachability
from torchrl_sfl.pretraining.train import PRETRAIN_PRESETS, PretrainConfig, PretrainResult, pair_accuracy, pretrain
from torchrl_sfl.pretraining.weights import load_pretrained, save_pretrained, weights_sha256

__all__ = [
    "EpisodeIndex",
    "FrameDataset",
    "FrameEmbedding",
    "FrozenStackEncoder",
    "PRETRAINED_ENCODER",
    "PRETRAIN_PRESETS",
    "PRETRAIN_SEED_BASE",
    "PretrainConfig",
    "PretrainResult",
    "PretrainedEncoder",
    "SIAMESE_PRESETS",
    "SiameseReachability",
    "check_pretraining_source",
    "collect_frames",
    "load_pretrained",
    "load_pretrained_encoder",
    "negative_pairs",
    "pair_accuracy",
    "pair_labels",
    "positive_pairs",
    "pretrain",
    "sample_pairs",
    "save_pretrained",
    "weights_sha256",
]
