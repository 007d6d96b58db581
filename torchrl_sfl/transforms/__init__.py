"""transforms"""
from torchrl_sfl.transforms.her import (  # noqa: F401  (MSS/HER)
    ExactGoalReward,
    FeatureCosineGoalReward,
    GoalReward,
    HERTransform,
)
