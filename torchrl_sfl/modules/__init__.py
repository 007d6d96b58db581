"""Networks: observation encoders and successor-feature networks."""

from torchrl_sfl.modules.encoders import MiniGridEncoder, fixed_norm
from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork

__all__ = ["MiniGridEncoder", "fixed_norm", "SuccessorFeatureModel", "SuccessorFeatureNetwork"]
