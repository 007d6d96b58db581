"""Networks: observation encoders, successor-feature networks and MSS's UVFA."""

from torchrl_sfl.modules.encoders import MiniGridEncoder, fixed_norm
from torchrl_sfl.modules.oracle import ORACLE_ENCODER, OraclePoseEncoder, oracle_centers
from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork
from torchrl_sfl.modules.uvfa import UVFANetwork, make_uvfa_actor

__all__ = [
    "MiniGridEncoder",
    "ORACLE_ENCODER",
    "OraclePoseEncoder",
    "fixed_norm",
    "SuccessorFeatureModel",
    "SuccessorFeatureNetwork",
    "UVFANetwork",
    "make_uvfa_actor",
    "oracle_centers",
]
