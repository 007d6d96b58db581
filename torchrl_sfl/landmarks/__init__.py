"""Landmark graph, SFS and planning: the algorithmic core of SFL."""

from torchrl_sfl.landmarks.fps import farthest_point_sampling
from torchrl_sfl.landmarks.graph import LandmarkGraph, edge_threshold, edge_weights, filter_edges
from torchrl_sfl.landmarks.planning import (
    extract_path,
    next_hop_tables,
    sample_frontier,
    shortest_path_tables,
    tree_depths,
)
from torchrl_sfl.landmarks.sfs import masked_sfs, normalize, sfs, state_sf, window_median
from torchrl_sfl.landmarks.upkeep import LandmarkGraphUpkeep

__all__ = [
    "LandmarkGraph",
    "LandmarkGraphUpkeep",
    "edge_threshold",
    "edge_weights",
    "filter_edges",
    "extract_path",
    "sample_frontier",
    "shortest_path_tables",
    "next_hop_tables",
    "tree_depths",
    "farthest_point_sampling",
    "masked_sfs",
    "normalize",
    "sfs",
    "state_sf",
    "window_median",
]
