"""Pictures of SFL runs, headless (matplotlib's Agg backend): learning curves, the landmark
graph over the map, SFS from one state to every place, and a GIF of an evaluation episode.

Each picture is a function and a subcommand of ``python -m torchrl_sfl.plotting``
(:mod:`torchrl_sfl.plotting.__main__`; docs/plotting.md):

* :mod:`~torchrl_sfl.plotting.curves`: learning curves from CSV logs (``curves``);
* :mod:`~torchrl_sfl.plotting.graph_map`: the landmark graph (``graph``);
* :mod:`~torchrl_sfl.plotting.sfs_map`: SFS heat maps (``sfs``);
* :mod:`~torchrl_sfl.plotting.video`: an episode GIF (``video``);

built on :mod:`~torchrl_sfl.plotting.maps` (top-down maps), :mod:`~torchrl_sfl.plotting.runs`
(a trained run read back from its checkpoint), :mod:`~torchrl_sfl.plotting.worlds` (the map
side of a run) and :mod:`~torchrl_sfl.plotting.episode` (a recorded evaluation episode).
matplotlib is an optional dependency (``pip install torchrl-sfl[plot]``), imported only
when a picture is drawn.
"""

from torchrl_sfl.plotting.curves import load_curves, plot_curves
from torchrl_sfl.plotting.episode import EpisodeRecord, record_episode
from torchrl_sfl.plotting.graph_map import edge_statistics, plot_graph
from torchrl_sfl.plotting.runs import TrainedRun, load_run
from torchrl_sfl.plotting.sfs_map import SFSMap, plot_sfs_map, sfs_to_places
from torchrl_sfl.plotting.video import write_episode_gif

__all__ = [
    "EpisodeRecord",
    "SFSMap",
    "TrainedRun",
    "edge_statistics",
    "load_curves",
    "load_run",
    "plot_curves",
    "plot_graph",
    "plot_sfs_map",
    "record_episode",
    "sfs_to_places",
    "write_episode_gif",
]
