"""Networks: observation encoders and successor-feature networks."""

from torchrl_sfl.modules.encoders import MiniGridEncoder, fixed_norm
from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork

__all__ = ["MiniGridEncoder", "fixed_norm", "SuccessorFeatureModel", "SuccessorFeatureNetwork"]
from torchrl_sfl.modules.uvfa import UVFANetwork, make_uvfa_actor  # noqa: E402 (issue 4, MSS)

__all__ += ["UVFANetwork", "make_uvfa_actor"]
