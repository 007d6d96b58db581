"""Goal-conditioned MiniGrid mazes as a fast TorchRL environment.

:class:`MiniGridGoalEnv` reproduces the MiniGrid setting of Hoang et al. (2021), section 5 and
supplement C.1: a full top-down object encoding of the grid (what minigrid's
``FullyObsWrapper`` returns), four actions (turn left, turn right, forward, toggle), a goal
given as the observation the agent would see on the goal cell with every door open, and
success when the agent stands on the goal cell.

The dynamics are minigrid's, re-implemented for the three object types that these layouts
contain (walls, floor, unlocked doors) so that a step does not pay for minigrid's partial
view. The static encoding of the grid is cached as an array at construction; a step copies
it (doors patched in place when toggled) and writes the agent's cell. The test-suite checks
the result bit for bit against ``FullyObsWrapper`` on thousands of random steps.
"""

from __future__ import annotations

import numbers
import zlib
from collections import deque
from collections.abc import Sequence

import numpy as np
import torch
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX
from minigrid.core.grid import Grid
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_sfl.envs.minigrid_layouts import LAYOUTS, LayoutMiniGridEnv, build_layout

__all__ = ["MiniGridGoalEnv", "LayoutMiniGridEnv", "LAYOUTS"]

#: minigrid action ids behind our actions 0..3 (left, right, forward, toggle).
MINIGRID_ACTIONS = (0, 1, 2, 5)

_FLOOR, _WALL, _DOOR = 0, 1, 2
_DX = (1, 0, -1, 0)  # minigrid DIR_TO_VEC: 0 right (+x), 1 down (+y), 2 left, 3 up
_DY = (0, 1, 0, -1)
_AGENT = OBJECT_TO_IDX["agent"]
_AGENT_COLOR = COLOR_TO_IDX["red"]

def _is_unset(value) -> bool:
    """``None`` or an all ``-1`` request (what the env writes back after a reset)."""
    if value is None:
        return True
    if isinstance(value, torch.Tensor):
        return bool((value == -1).all())
    try:
        return all(int(v) == -1 for v in np.asarray(value).reshape(-1))
    except (TypeError, ValueError):
        return False


class MiniGridGoalEnv(EnvBase):
    """Goal-conditioned MiniGrid maze with a fast full top-down encoding.

    Layouts:

    * ``"fourroom"``: the paper's FourRoom, 9x9 cells (7x7 interior), doorways (4,3), (2,4),
      (6,5), (4,7); start (1,1) facing 0 (+x); goal (6,7); episode limit 100.
    * ``"fourroom13"``: a 13x13 variant (11x11 interior) with doorways (6,3), (3,6), (9,7),
      (6,10); start (1,1) facing 0; goal (9,10); episode limit 100.
    * ``"multiroom"``: minigrid's ``MultiRoomEnv`` on a 25x25 grid with exactly
      ``num_rooms`` rooms (2..8) of size at most 5 (the ``-v1`` semantics), fixed by
      ``layout_seed``; start and goal are the generator's for that seed; episode limit
      40 x ``num_rooms``. Doors start closed.

    Actions (``"action"``, int64 in 0..3): turn left, turn right, forward, toggle (minigrid
    actions 0, 1, 2, 5). Moving into a wall or a closed door leaves the agent in place;
    toggle opens or closes a door in front of the agent. A float or out-of-range action
    raises ``ValueError``; stepping or resetting after :meth:`close` raises ``RuntimeError``.

    Outputs:

    * ``"pixels"``: ``(W, H, 3)`` uint8, the object/colour/state encoding indexed
      ``[x, y]`` exactly as ``FullyObsWrapper(env).observation(...)["image"]`` (square grids,
      so ``W == H``).
    * ``"goal_pixels"``: the same encoding with every door open and the agent on the goal
      cell facing ``goal_dir`` (default 0, i.e. +x). A goal-conditioned policy cannot choose
      its final heading, and success ignores it, so the goal image uses one fixed direction
      as the authors' code did. The tensor is shared by all steps of an episode: read only.
    * ``"success"`` and ``"terminated"``: the agent stands on the goal cell (with
      ``terminate_on_goal=False`` ``"terminated"`` stays False). ``"truncated"``:
      the step limit was reached without termination. ``"reward"``: 1.0 on success, else 0.
    * ``"agent_pos"`` (int64 ``(2,)``, ``[x, y]``) and ``"agent_dir"`` (int64 ``()``):
      ground truth **for metrics and plots only**; an agent must not read them.

    The goal cell is not drawn in the grid: states do not depend on the goal, so successor
    features and landmarks learned on them are shared across goals.

    Start and goal per episode: put ``"start_pose"`` (int64 ``[x, y, dir]``) and/or
    ``"goal_pos"`` (int64 ``[x, y]``) in the tensordict passed to :meth:`reset` (works through
    ``TransformedEnv``, ``SerialEnv`` and ``ParallelEnv``: both are declared in the state
    spec), or pass them as keyword arguments (``env.reset(goal_pos=[6, 7])``). They are
    one-shot requests: the reset output carries ``-1`` in both keys ("no request"), so a later
    reset that does not name them (e.g. a collector's auto-reset) uses the constructor
    defaults again; ``random_start=True`` then samples a free cell and heading from the env's
    seeded generator instead of the default start. The key names are the class attributes
    :attr:`start_key` and :attr:`goal_key`; the current goal is :attr:`goal_pos`.

    Args:
        layout: ``"fourroom"``, ``"fourroom13"`` or ``"multiroom"``.
        num_rooms: number of rooms for ``"multiroom"`` (2..8); must be ``None`` otherwise.
        layout_seed: seed of the MultiRoom generator (ignored for FourRoom layouts).
        start_pose: default ``(x, y, dir)``; ``None`` takes the layout's.
        goal_pos: default ``(x, y)``; ``None`` takes the layout's.
        goal_dir: heading drawn for the agent in ``"goal_pixels"`` (0..3).
        max_steps: episode limit, an int >= 1; ``None`` takes 100 (FourRoom) or 40 x ``num_rooms``.
        random_start: sample the start pose at each reset unless one is given.
        terminate_on_goal: end the episode when the agent steps on the goal (minigrid's
            rule, the default). ``False`` (for reward-free training) reports ``"success"``
            and the reward there but lets the episode run on to the step limit, so that the
            goal cell, whose observation is the evaluation's goal image, is visited and
            seen like any other state.
        device: torch device of the outputs (``None``: CPU tensors).

    Example:
        >>> env = MiniGridGoalEnv(layout="fourroom")
        >>> td = env.reset()
        >>> td["pixels"].shape, td["pixels"].dtype
        (torch.Size([9, 9, 3]), torch.uint8)
        >>> td["agent_pos"].tolist(), int(td["agent_dir"])
        ([1, 1], 0)
        >>> td = env.reset(env.reset_tensordict(start=[5, 7, 0], goal=[6, 7]))
        >>> td["action"] = torch.tensor(2)  # forward, onto the goal
        >>> bool(env.step(td)["next", "success"])
        True
    """

    #: reset-tensordict key of the start pose ``[x, y, dir]``.
    start_key = "start_pose"
    #: reset-tensordict key of the goal cell ``[x, y]``.
    goal_key = "goal_pos"
    #: number of actions and their minigrid ids.
    num_actions = 4
    minigrid_actions = MINIGRID_ACTIONS

    def __init__(
        self,
        layout: str = "fourroom",
        *,
        num_rooms: int | None = None,
        layout_seed: int = 0,
        start_pose: Sequence[int] | None = None,
        goal_pos: Sequence[int] | None = None,
        goal_dir: int = 0,
        max_steps: int | None = None,
        random_start: bool = False,
        terminate_on_goal: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        grid, layout_start, layout_goal, default_limit = build_layout(layout, num_rooms, layout_seed)
        if not (isinstance(goal_dir, int) and 0 <= goal_dir <= 3):
            raise ValueError(f"goal_dir={goal_dir!r} is out of range; allowed 0..3")
        if max_steps is None:
            max_steps = default_limit
        if isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral) or max_steps < 1:
            raise ValueError(f"max_steps={max_steps!r} must be an int >= 1 (an episode limit in steps)")

        super().__init__(device=device, batch_size=torch.Size([]))
        self.layout = layout
        self.num_rooms = num_rooms
        self.layout_seed = int(layout_seed)
        self.max_steps = int(max_steps)
        self.goal_dir = int(goal_dir)
        self.random_start = bool(random_start)
        if not isinstance(terminate_on_goal, bool):
            raise ValueError(f"terminate_on_goal={terminate_on_goal!r} must be True or False")
        self.terminate_on_goal = terminate_on_goal
        self._grid = grid
        self.width, self.height = grid.width, grid.height
        self._layout_start = tuple(layout_start)
        self._layout_goal = tuple(layout_goal)

        self._index_static_cells(grid)
        self._free = self._reachable_floor()
        self._free_set = set(self._free)

        self._default_start = (self._check_start(start_pose, "start_pose") if start_pose is not None
                               else self._layout_start)
        self._default_goal = self._check_goal(goal_pos, "goal_pos") if goal_pos is not None else self._layout_goal
        if self._default_start[:2] == self._default_goal:
            raise ValueError(
                f"start_pose={list(self._default_start)} lies on goal_pos={list(self._default_goal)}; "
                "choose different cells"
            )
        self._goal_cache: dict[tuple[int, int], torch.Tensor] = {}
        self._rng = np.random.default_rng()

        # Episode state.
        self._enc = self._base_enc.copy()
        self._door_open = dict(self._door_init)
        self._x, self._y, self._dir = self._default_start
        self._goal = self._default_goal
        self._goal_pixels = self._goal_image(self._goal)
        self._t = 0
        self._closed = False
        self._make_specs()

    def _index_static_cells(self, grid: Grid) -> None:
        """Static structure of the grid: cell kinds, doors, the cached encodings."""
        kinds = [[_FLOOR] * self.height for _ in range(self.width)]
        doors = []
        for x in range(self.width):
            for y in range(self.height):
                obj = grid.get(x, y)
                if obj is None:
                    continue
                if obj.type == "wall":
                    kinds[x][y] = _WALL
                elif obj.type == "door":
                    if obj.is_locked:  # pragma: no cover - layouts have no locked doors
                        raise ValueError("locked doors are not supported")
                    kinds[x][y] = _DOOR
                    doors.append((x, y, bool(obj.is_open)))
                else:  # pragma: no cover - layouts only hold walls and doors
                    raise ValueError(f"unsupported object {obj.type!r} at {(x, y)}")
        self._kinds = kinds
        self._door_init = {(x, y): is_open for x, y, is_open in doors}
        self._doors = tuple((x, y) for x, y, _ in doors)
        self._base_enc = grid.encode()  # doors in their initial state, no agent
        self._open_enc = self._base_enc.copy()
        for x, y in self._doors:
            self._open_enc[x, y, 2] = 0

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        w, h = self.width, self.height
        dev = self.device
        pix = Bounded(0, 255, shape=(w, h, 3), dtype=torch.uint8, device=dev)
        self.observation_spec = Composite(
            pixels=pix,
            goal_pixels=pix.clone(),
            agent_pos=Bounded(
                low=torch.zeros(2, dtype=torch.int64),
                high=torch.tensor([w - 1, h - 1], dtype=torch.int64),
                shape=(2,),
                dtype=torch.int64,
                device=dev,
            ),
            agent_dir=Bounded(0, 3, shape=(), dtype=torch.int64, device=dev),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            shape=(),
            device=dev,
        )
        self.action_spec = Categorical(self.num_actions, shape=(), dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=dev)
        # The reset keys are declared as state so that TransformedEnv and ParallelEnv forward
        # them to ``_reset``. They are requests: after a reset the env writes -1 in them (no
        # pending request), so auto-resets without a new request use the defaults.
        self.state_spec = Composite(
            {
                self.start_key: Bounded(
                    low=-1,
                    high=torch.tensor([w - 1, h - 1, 3], dtype=torch.int64),
                    shape=(3,),
                    dtype=torch.int64,
                    device=dev,
                ),
                self.goal_key: Bounded(
                    low=-1,
                    high=torch.tensor([w - 1, h - 1], dtype=torch.int64),
                    shape=(2,),
                    dtype=torch.int64,
                    device=dev,
                ),
            },
            shape=(),
            device=dev,
        )
        obs = self.observation_spec
        for key in (self.start_key, self.goal_key):
            obs[key] = self.state_spec[key].clone()
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            shape=(),
            device=dev,
        )

    # ------------------------------------------------------------ public helpers
    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(W, H)`` of the grid (the first two dims of ``"pixels"``)."""
        return (self.width, self.height)

    @property
    def door_positions(self) -> tuple[tuple[int, int], ...]:
        """``(x, y)`` of every door of the layout (empty for FourRoom: open doorways)."""
        return self._doors

    @property
    def default_start_pose(self) -> tuple[int, int, int]:
        """``(x, y, dir)`` used when a reset names no start."""
        return tuple(self._default_start)

    @property
    def default_goal_pos(self) -> tuple[int, int]:
        """``(x, y)`` used when a reset names no goal."""
        return tuple(self._default_goal)

    @property
    def goal_pos(self) -> tuple[int, int]:
        """Goal cell of the current episode."""
        return self._goal

    @property
    def wall_mask(self) -> torch.Tensor:
        """``(W, H)`` bool tensor, ``True`` on walls (indexed ``[x, y]``)."""
        return torch.tensor([[k == _WALL for k in col] for col in self._kinds])

    def free_cells(self) -> list[tuple[int, int]]:
        """Floor cells reachable from the layout's start (door cells excluded), as ``(x, y)``.

        These are the valid start and goal cells.
        """
        return list(self._free)

    def static_encoding(self, *, doors_open: bool = False) -> torch.Tensor:
        """The grid encoding without the agent, doors closed (initial) or all open."""
        return torch.from_numpy((self._open_enc if doors_open else self._base_enc).copy())

    def goal_image(self, goal_pos: Sequence[int]) -> torch.Tensor:
        """``"goal_pixels"`` for an arbitrary goal cell (e.g. to condition a policy)."""
        return self._goal_image(self._check_goal(goal_pos, "goal_pos")).clone()

    def reset_tensordict(
        self, *, start: Sequence[int] | None = None, goal: Sequence[int] | None = None
    ) -> TensorDict:
        """A tensordict to pass to :meth:`reset` that selects the start pose and/or goal."""
        td = TensorDict({}, batch_size=self.batch_size)
        if start is not None:
            td.set(self.start_key, torch.as_tensor(list(start), dtype=torch.int64))
        if goal is not None:
            td.set(self.goal_key, torch.as_tensor(list(goal), dtype=torch.int64))
        return td

    def make_minigrid_env(self, *, start_pose: Sequence[int] | None = None) -> LayoutMiniGridEnv:
        """A plain minigrid env with the same layout (reference for tests and benchmarks)."""
        start = self._default_start if start_pose is None else self._check_start(start_pose, "start_pose")
        return LayoutMiniGridEnv(self._grid, start, max_steps=self.max_steps)

    # ----------------------------------------------------------------- checks
    def _reachable_floor(self) -> list[tuple[int, int]]:
        sx, sy = self._layout_start[:2]
        seen = {(sx, sy)}
        queue = deque([(sx, sy)])
        while queue:
            x, y = queue.popleft()
            for d in range(4):
                nx, ny = x + _DX[d], y + _DY[d]
                if 0 <= nx < self.width and 0 <= ny < self.height and (nx, ny) not in seen:
                    if self._kinds[nx][ny] != _WALL:
                        seen.add((nx, ny))
                        queue.append((nx, ny))
        return sorted(c for c in seen if self._kinds[c[0]][c[1]] == _FLOOR)

    def _cell_error(self, name: str, value, x: int, y: int) -> str | None:
        if not (0 <= x < self.width and 0 <= y < self.height):
            return (
                f"{name}={value} is out of the grid; allowed x in [0, {self.width - 1}], "
                f"y in [0, {self.height - 1}] on a free cell (see env.free_cells())"
            )
        kind = self._kinds[x][y]
        if kind == _WALL:
            return f"{name}={value}: cell ({x}, {y}) is a wall; choose one of env.free_cells()"
        if kind == _DOOR:
            return f"{name}={value}: cell ({x}, {y}) is a door; choose one of env.free_cells()"
        if (x, y) not in self._free_set:
            return (
                f"{name}={value}: cell ({x}, {y}) is not reachable from the layout's rooms; "
                "choose one of env.free_cells()"
            )
        return None

    @staticmethod
    def _as_list(value, n: int, name: str) -> list[int]:
        if isinstance(value, torch.Tensor):
            value = value.reshape(-1).tolist()
        else:
            value = list(np.asarray(value).reshape(-1).tolist())
        if len(value) != n or any(isinstance(v, float) and not float(v).is_integer() for v in value):
            raise ValueError(f"{name}={value} must hold {n} integers")
        return [int(v) for v in value]

    def _check_start(self, value, name: str) -> tuple[int, int, int]:
        x, y, d = self._as_list(value, 3, name)
        if not 0 <= d <= 3:
            raise ValueError(f"{name}={[x, y, d]}: direction {d} is out of range; allowed 0..3")
        err = self._cell_error(name, [x, y, d], x, y)
        if err:
            raise ValueError(err)
        return (x, y, d)

    def _check_goal(self, value, name: str) -> tuple[int, int]:
        x, y = self._as_list(value, 2, name)
        err = self._cell_error(name, [x, y], x, y)
        if err:
            raise ValueError(err)
        return (x, y)

    def _goal_image(self, goal: tuple[int, int]) -> torch.Tensor:
        img = self._goal_cache.get(goal)
        if img is None:
            arr = self._open_enc.copy()
            arr[goal[0], goal[1]] = (_AGENT, _AGENT_COLOR, self.goal_dir)
            img = torch.from_numpy(arr)
            if self.device is not None and self.device.type != "cpu":
                img = img.to(self.device)
            self._goal_cache[goal] = img
        return img

    # --------------------------------------------------------------- dynamics
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    #: :meth:`episode_state` holds the whole episode: a resumed run continues it exactly
    episode_state_exact = True

    def episode_state(self) -> dict:
        """The episode under way and the RNG of random starts, for a checkpoint
        (:mod:`torchrl_sfl.agents.run_state`): the agent's cell and direction, the step count,
        the goal, the doors and the RNG state.

        Example:
            >>> env = MiniGridGoalEnv(layout="fourroom")
            >>> _ = env.reset()
            >>> s = env.episode_state()
            >>> _ = env.rand_step(env.reset())
            >>> env.load_episode_state(s)
            >>> env.episode_state()["t"]
            0
        """
        return {"layout": self._layout_key(), "x": self._x, "y": self._y, "dir": self._dir, "t": self._t,
                "goal": tuple(self._goal), "door_open": dict(self._door_open), "enc": self._enc.copy(),
                "rng": self._rng.bit_generator.state}

    def _layout_key(self) -> int:
        return zlib.crc32(self._base_enc.tobytes())

    def load_episode_state(self, state: dict) -> None:
        """Continue the episode that :meth:`episode_state` saved (in this env or a new one of the
        same layout)."""
        if state["layout"] != self._layout_key():
            raise ValueError(f"this episode state is of another layout (grid {state['enc'].shape[:2]}, doors "
                             f"{sorted(state['door_open'])}) than this env's (grid {self.grid_shape}, doors "
                             f"{sorted(self._doors)}); load it into an env made with the same layout arguments")
        self._x, self._y, self._dir, self._t = int(state["x"]), int(state["y"]), int(state["dir"]), int(state["t"])
        goal = tuple(int(v) for v in state["goal"])
        if goal != self._goal:
            self._goal = goal
            self._goal_pixels = self._goal_image(goal)
        self._door_open = dict(state["door_open"])
        self._enc = state["enc"].copy()
        self._rng.bit_generator.state = state["rng"]

    def _obs(self) -> torch.Tensor:
        arr = self._enc.copy()
        x, y = self._x, self._y
        arr[x, y, 0] = _AGENT
        arr[x, y, 1] = _AGENT_COLOR
        arr[x, y, 2] = self._dir
        return torch.from_numpy(arr)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Mark the env closed: a later :meth:`reset` or :meth:`step` raises ``RuntimeError``."""
        self._closed = True
        super().close(raise_if_closed=raise_if_closed)

    def _closed_error(self) -> RuntimeError:
        return RuntimeError(f"this {type(self).__name__} is closed; make a new env to step or reset")

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._closed:
            raise self._closed_error()
        start = kwargs.pop(self.start_key, None)
        goal = kwargs.pop(self.goal_key, None)
        kwargs.pop("set_state", None)  # TorchRL-internal flag, nothing to restore here
        if kwargs:
            raise ValueError(
                f"unknown reset arguments {sorted(kwargs)}; allowed {self.start_key!r}, {self.goal_key!r}"
            )
        if tensordict is not None:
            if start is None:
                start = tensordict.get(self.start_key, None)
            if goal is None:
                goal = tensordict.get(self.goal_key, None)
        start = None if _is_unset(start) else start
        goal = None if _is_unset(goal) else goal
        if start is not None:
            start = self._check_start(start, self.start_key)
        elif self.random_start:
            start = None
        else:
            start = self._default_start
        goal = self._default_goal if goal is None else self._check_goal(goal, self.goal_key)
        if start is None:  # sample a free cell that is not the goal
            while True:
                x, y = self._free[int(self._rng.integers(len(self._free)))]
                if (x, y) != goal:
                    break
            start = (x, y, int(self._rng.integers(4)))
        if start[:2] == goal:
            raise ValueError(
                f"{self.start_key}={list(start)} lies on {self.goal_key}={list(goal)}; "
                "an episode needs different start and goal cells"
            )
        self._x, self._y, self._dir = start
        if goal != self._goal:
            self._goal = goal
            self._goal_pixels = self._goal_image(goal)
        self._t = 0
        if self._doors:
            self._enc = self._base_enc.copy()
            self._door_open = dict(self._door_init)
        return self._output(False, False, False)

    def _output(self, success: bool, truncated: bool, reward: bool, terminated: bool | None = None) -> TensorDict:
        terminated = success if terminated is None else terminated
        # numpy scalars -> torch.from_numpy is ~3x cheaper than torch.tensor for tiny values
        source = {
            "pixels": self._obs(),
            "goal_pixels": self._goal_pixels,
            "agent_pos": torch.from_numpy(np.array((self._x, self._y), dtype=np.int64)),
            "agent_dir": torch.from_numpy(np.array(self._dir, dtype=np.int64)),
            "success": torch.from_numpy(np.array((success,))),
            "done": torch.from_numpy(np.array((terminated or truncated,))),
            "terminated": torch.from_numpy(np.array((terminated,))),
            "truncated": torch.from_numpy(np.array((truncated,))),
            # "no pending request" (see the class docs): also an output so that batched
            # envs return it from reset and step_mdp carries it.
            self.start_key: torch.from_numpy(np.full(3, -1, dtype=np.int64)),
            self.goal_key: torch.from_numpy(np.full(2, -1, dtype=np.int64)),
        }
        if reward:
            source["reward"] = torch.from_numpy(np.array((1.0 if success else 0.0,), dtype=np.float32))
        dev = self.device
        if dev is not None and dev.type != "cpu":
            source = {k: v.to(dev) for k, v in source.items()}
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=dev)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # ``_step`` already returns every done key and the reward with its spec shape and
        # dtype, so EnvBase's generic completion (about a third of a step's cost) is skipped
        # unless type checks were requested.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._closed:
            raise self._closed_error()
        action = tensordict.get("action")
        if action.dtype.is_floating_point or action.dtype is torch.bool:  # 2.7 would step as 2
            raise ValueError(f"action={action.tolist()!r} must be an integer tensor (int64) in "
                             f"0..{self.num_actions - 1}")
        a = int(action)
        d = self._dir
        if a == 0:
            self._dir = (d - 1) % 4
        elif a == 1:
            self._dir = (d + 1) % 4
        elif a == 2 or a == 3:
            fx, fy = self._x + _DX[d], self._y + _DY[d]
            kind = self._kinds[fx][fy]
            if a == 2:
                if kind == _FLOOR or (kind == _DOOR and self._door_open[(fx, fy)]):
                    self._x, self._y = fx, fy
            elif kind == _DOOR:
                is_open = not self._door_open[(fx, fy)]
                self._door_open[(fx, fy)] = is_open
                self._enc[fx, fy, 2] = 0 if is_open else 1
        else:
            raise ValueError(f"action={a} is out of range; allowed 0..{self.num_actions - 1}")
        self._t += 1
        success = (self._x, self._y) == self._goal
        terminated = success and self.terminate_on_goal
        truncated = (not terminated) and self._t >= self.max_steps
        return self._output(success, truncated, True, terminated)
