"""Loss modules: successor features, time-contrastive features, MSS's UVFA."""

from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss, sample_triplet_indices
from torchrl_sfl.objectives.goal_dqn import ClampedTD0Estimator, GoalDQNLoss
from torchrl_sfl.objectives.successor import SuccessorFeatureLoss
from torchrl_sfl.objectives.target import HardUpdateWithBuffers

__all__ = ["ClampedTD0Estimator", "GoalDQNLoss", "HardUpdateWithBuffers", "SuccessorFeatureLoss", "TimeContrastiveLoss",
           "sample_triplet_indices"]
