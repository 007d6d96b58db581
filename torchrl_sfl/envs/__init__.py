"""Goal-conditioned environments: MiniGrid grids and ViZDoom mazes.

Names are imported lazily so that ``import torchrl_sfl.envs`` does not start ViZDoom (an
optional dependency) or minigrid until they are used.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "MiniGridGoalEnv": "torchrl_sfl.envs.minigrid",
    "ViZDoomGoalEnv": "torchrl_sfl.envs.vizdoom",
    "make_vizdoom_env": "torchrl_sfl.envs.vizdoom",
    "generate_maze": "torchrl_sfl.envs.mazes",
    "Maze": "torchrl_sfl.envs.mazes",
    "MapGeometry": "torchrl_sfl.envs.geometry",
    "retexture_wad": "torchrl_sfl.envs.retexture",
    "vizdoom_protocol": "torchrl_sfl.envs.vizdoom_protocol",
}

__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'torchrl_sfl.envs' has no attribute {name!r}")
