"""policies"""
from torchrl_sfl.policies.mss import MSSPlanner, MSSPolicy, mss_edge_weights  # noqa: F401 (issue 4, MSS)
