"""The MiniGrid layouts of :class:`~torchrl_sfl.envs.minigrid.MiniGridGoalEnv`: the paper's
9x9 FourRoom, a 13x13 variant, and minigrid's MultiRoom-n, plus :class:`LayoutMiniGridEnv`,
the plain minigrid env that replays a layout (the reference the fast env is tested against).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Goal, Wall
from minigrid.envs.multiroom import MultiRoomEnv
from minigrid.minigrid_env import MiniGridEnv

__all__ = ["LAYOUTS", "LayoutMiniGridEnv", "build_layout"]

#: Layout names accepted by :class:`MiniGridGoalEnv`.
LAYOUTS = ("fourroom", "fourroom13", "multiroom")

# The paper's FourRoom: 9x9 cells, 7x7 interior, doorways (4,3) (2,4) (6,5) (4,7).
# Rows are y (top to bottom), columns x. "#" wall, "." floor.
_FOURROOM9 = (
    "#########",
    "#...#...#",
    "#...#...#",
    "#.......#",
    "##.##...#",
    "#...##.##",
    "#...#...#",
    "#.......#",
    "#########",
)
# Our 13x13 variant (11x11 interior) with the same topology: a vertical wall at x=6 with
# doorways (6,3) and (6,10), a left horizontal wall at y=6 with doorway (3,6) and a right
# horizontal wall at y=7 with doorway (9,7).
_FOURROOM13 = (
    "#############",
    "#.....#.....#",
    "#.....#.....#",
    "#...........#",
    "#.....#.....#",
    "#.....#.....#",
    "###.###.....#",
    "#.....###.###",
    "#.....#.....#",
    "#.....#.....#",
    "#...........#",
    "#.....#.....#",
    "#############",
)
_FOURROOM_DEFAULTS = {
    "fourroom": (_FOURROOM9, (1, 1, 0), (6, 7)),
    "fourroom13": (_FOURROOM13, (1, 1, 0), (9, 10)),
}
_MIN_ROOMS, _MAX_ROOMS = 2, 8


def _grid_from_rows(rows: Sequence[str]) -> Grid:
    grid = Grid(len(rows[0]), len(rows))
    for y, row in enumerate(rows):
        for x, ch in enumerate(row):
            if ch == "#":
                grid.set(x, y, Wall())
    return grid


def _multiroom_layout(num_rooms: int, layout_seed: int):
    """Generates minigrid's MultiRoom (-v1 semantics: exactly ``num_rooms`` rooms)."""
    env = MultiRoomEnv(minNumRooms=num_rooms, maxNumRooms=num_rooms, maxRoomSize=5)
    env.reset(seed=int(layout_seed))
    if len(env.rooms) != num_rooms:  # pragma: no cover - guaranteed by minigrid's generator
        raise RuntimeError(f"minigrid built {len(env.rooms)} rooms instead of {num_rooms}")
    grid = env.grid
    goal = tuple(int(v) for v in env.goal_pos)
    # The goal is given as an observation, not drawn in the grid (see the module docs).
    if isinstance(grid.get(*goal), Goal):
        grid.set(goal[0], goal[1], None)
    start = (int(env.agent_pos[0]), int(env.agent_pos[1]), int(env.agent_dir))
    return grid, start, goal


class LayoutMiniGridEnv(MiniGridEnv):
    """A plain minigrid env that replays a fixed grid and start pose at each reset.

    It is the reference implementation for :class:`MiniGridGoalEnv` (tests compare the fast
    encoding with ``FullyObsWrapper`` on it) and the "raw minigrid" side of the benchmark.
    Build it with :meth:`MiniGridGoalEnv.make_minigrid_env`.

    Args:
        grid: the grid to copy at each reset (doors in their initial state).
        start_pose: ``(x, y, dir)`` of the agent after reset.
        max_steps: minigrid's episode limit.
    """

    def __init__(self, grid: Grid, start_pose: Sequence[int], *, max_steps: int, **kwargs) -> None:
        self._template = grid
        self._start = tuple(int(v) for v in start_pose)
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: "reach the goal"),
            width=grid.width,
            height=grid.height,
            max_steps=max_steps,
            see_through_walls=True,
            **kwargs,
        )

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = copy.deepcopy(self._template)
        self.agent_pos = (self._start[0], self._start[1])
        self.agent_dir = self._start[2]
        self.mission = "reach the goal"


def build_layout(layout: str, num_rooms: int | None = None, layout_seed: int = 0):
    """The grid of a layout (doors in their initial state, no goal object), its default start
    pose ``(x, y, dir)``, default goal cell ``(x, y)`` and default episode limit (100 steps on
    FourRoom, 40 per room on MultiRoom, as in the paper).

    Raises:
        ValueError: an unknown layout, or ``num_rooms`` missing, out of range or given for a
            layout other than ``"multiroom"``.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout={layout!r}; choose one of {LAYOUTS}")
    if layout == "multiroom":
        if num_rooms is None or isinstance(num_rooms, bool) or not isinstance(num_rooms, int):
            raise ValueError(
                f"num_rooms={num_rooms!r} is required for layout='multiroom': an int in "
                f"[{_MIN_ROOMS}, {_MAX_ROOMS}]"
            )
        if not _MIN_ROOMS <= num_rooms <= _MAX_ROOMS:
            raise ValueError(
                f"num_rooms={num_rooms} is out of range; allowed [{_MIN_ROOMS}, {_MAX_ROOMS}]"
            )
        grid, layout_start, layout_goal = _multiroom_layout(num_rooms, layout_seed)
        default_limit = 40 * num_rooms
    else:
        if num_rooms is not None:
            raise ValueError(
                f"num_rooms={num_rooms!r} only applies to layout='multiroom'; "
                f"leave it None for layout={layout!r}"
            )
        rows, layout_start, layout_goal = _FOURROOM_DEFAULTS[layout]
        grid = _grid_from_rows(rows)
        default_limit = 100
    return grid, layout_start, layout_goal, default_limit
