"""Loss modules: successor features, time-contrastive features, MSS's UVFA."""

from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss, sample_triplet_indices
from torchrl_sfl.objectives.successor import SuccessorFeatureLoss

__all__ = ["SuccessorFeatureLoss", "TimeContrastiveLoss", "sample_triplet_indices"]
