"""Collector and evaluation policies: SFL's frontier exploration and the MSS baseline planner."""

from torchrl_sfl.policies.frontier import EXPLORE, GOAL, LANDMARK, FrontierExplorationPolicy
from torchrl_sfl.policies.mss import MSSPlanner, MSSPolicy, mss_edge_weights

__all__ = ["FrontierExplorationPolicy", "LANDMARK", "EXPLORE", "GOAL", "MSSPlanner", "MSSPolicy", "mss_edge_weights"]
