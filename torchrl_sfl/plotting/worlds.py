"""The map side of a trained run, for pictures: drawing it, placing landmarks, seeing places.

A run's pictures need the same few things from its environment whatever it is: the map
from above, where each landmark truly is (ground truth, for pictures only: the agent never
sees it), the observation the agent would have at a place (to ask the SF network about it),
an evaluation task and env, the agent's position in a step, and a picture of that step.
:class:`MiniGridWorld` and :class:`ViZDoomWorld` provide them; :func:`world_from_run_args`
picks and builds one from the run arguments a checkpoint records.

Example:
    >>> import matplotlib
    >>> matplotlib.use("Agg")
    >>> world = MiniGridWorld(layout="fourroom")
    >>> world.name, len(world.places()), world.default_task().goal
    ('fourroom', 40, (6, 7))
    >>> ax = world.draw(title="FourRoom")
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

__all__ = ["MiniGridWorld", "ViZDoomWorld", "world_from_run_args", "MINIGRID_AGENT"]

#: minigrid's object index of the agent in the grid encoding (``OBJECT_TO_IDX["agent"]``)
MINIGRID_AGENT = 10
_DX = (1, 0, -1, 0)  # MiniGrid headings: 0 +x, 1 +y (down), 2 -x, 3 -y
_DY = (0, 1, 0, -1)


class MiniGridWorld:
    """A :class:`~torchrl_sfl.envs.MiniGridGoalEnv` layout as pictures see it.

    Positions are grid cells ``(x, y)``; a landmark's position is the agent's cell in its stored
    observation (the full top-down grid encoding).

    Args:
        layout: ``"fourroom"``, ``"fourroom13"`` or ``"multiroom"``.
        num_rooms: MultiRoom rooms (``None`` for the FourRoom layouts).
        layout_seed: the MultiRoom layout's seed (``examples/sfl_minigrid.py`` uses the run's seed).
    """

    kind = "minigrid"
    #: the reset-tensordict keys of a task's start and goal
    start_key = "start_pose"
    goal_key = "goal_pos"

    def __init__(self, *, layout: str, num_rooms: int | None = None, layout_seed: int = 0) -> None:
        from torchrl_sfl.envs import MiniGridGoalEnv

        self.env_kwargs = dict(layout=layout, num_rooms=num_rooms, layout_seed=layout_seed)
        self.env = MiniGridGoalEnv(**self.env_kwargs)
        self.name = layout if layout != "multiroom" else f"multiroom-{num_rooms} (layout seed {layout_seed})"

    # --------------------------------------------------------------------- drawing
    def draw(self, ax=None, *, start: Any = True, goal: Any = True, values: np.ndarray | None = None,
             value_label: str | None = None, cmap: str = "viridis", vmin: float | None = None,
             vmax: float | None = None, title: str | None = None):
        """The layout from above (:func:`~torchrl_sfl.plotting.maps.plot_grid_map`); ``values``
        are ``(W, H)`` cell values indexed ``[x, y]``."""
        from torchrl_sfl.plotting.maps import plot_grid_map

        return plot_grid_map(self.env, ax=ax, start=start, goal=goal, values=values, value_label=value_label,
                             cmap=cmap, vmin=vmin, vmax=vmax, title=title)

    # ------------------------------------------------------------------- positions
    def landmark_positions(self, graph, extra: Mapping[str, Any] | None = None, *,
                           spread: float = 0.22) -> np.ndarray:
        """``(C, 2)`` position of every landmark slot: the agent's cell in its observation,
        moved ``spread`` of a cell towards the agent's heading there (a landmark is a cell and
        a heading: up to four share a cell); NaN for unused slots."""
        pos = np.full((graph.capacity, 2), np.nan)
        for i in graph.valid.nonzero().squeeze(1).tolist():
            obs = graph.obs[i]
            cells = (obs[..., 0] == MINIGRID_AGENT).nonzero()
            if len(cells):
                x, y = cells[0].tolist()
                d = int(obs[x, y, 2]) % 4
                pos[i] = (x + spread * _DX[d], y + spread * _DY[d])
        return pos

    def position(self, td) -> np.ndarray:
        """The agent's cell ``(x, y)`` in a step's tensordict (``"agent_pos"``)."""
        return td.get("agent_pos").reshape(-1)[:2].cpu().numpy().astype(float)

    def places(self) -> list[tuple[int, int]]:
        """Every free cell (door cells excluded), as ``(x, y)``."""
        return self.env.free_cells()

    def observations(self, places: Sequence[Sequence[float]], *, heading: int = 0) -> torch.Tensor:
        """The observation at each place: the agent on the cell facing ``heading`` (0 +x, 1 +y,
        2 -x, 3 -y), doors in their initial state. Observations do not depend on the goal."""
        if not 0 <= int(heading) <= 3:
            raise ValueError(f"heading={heading!r}: a MiniGrid direction 0..3 (0 faces +x)")
        env, goal = self.env, self.env.default_goal_pos
        spare = next(c for c in env.free_cells() if c != goal)
        out = []
        for p in places:
            x, y = int(p[0]), int(p[1])
            g = goal if (x, y) != tuple(goal) else spare  # a start may not lie on the goal
            out.append(env.reset(env.reset_tensordict(start=[x, y, int(heading)], goal=g))["pixels"])
        return torch.stack(out)

    def goal_observation(self, goal: Sequence[float]) -> torch.Tensor:
        """The goal observation the evaluation policy is given for a goal cell."""
        return self.env.goal_image([int(goal[0]), int(goal[1])])

    def parse_place(self, text: str) -> tuple[int, ...]:
        """``"x,y"`` or ``"x,y,dir"`` as integers (the command line's ``--source`` / ``--start``)."""
        try:
            vals = tuple(int(v) for v in text.split(","))
        except ValueError:
            vals = ()
        if len(vals) not in (2, 3):
            raise ValueError(f"{text!r}: expected a MiniGrid cell 'x,y' or a pose 'x,y,dir' (integers), e.g. 1,1,0")
        return vals

    # ----------------------------------------------------------------- evaluation
    def default_task(self, level: str | None = None):
        """The paper's MiniGrid task: the layout's start and goal, the env's episode limit."""
        from torchrl_sfl.evaluation import Task

        env = self.env
        return Task(start=list(env.default_start_pose), goal=list(env.default_goal_pos), budget=env.max_steps,
                    difficulty=self.env_kwargs["layout"])

    def task(self, start: Sequence[float] | None, goal: Sequence[float] | None, level: str | None = None):
        """A task from the given start pose and goal cell (the default ones where ``None``)."""
        from torchrl_sfl.evaluation import Task

        base = self.default_task()
        s = list(base.start) if start is None else [int(v) for v in start]
        if len(s) == 2:
            s.append(0)
        g = list(base.goal) if goal is None else [int(v) for v in goal[:2]]
        return Task(start=s, goal=g, budget=base.budget, difficulty=base.difficulty)

    def make_eval_env(self, eval_policy, *, seed: int):
        """One evaluation env with ``InitTracker`` and the policy's state primer."""
        from torchrl.envs import Compose, InitTracker, TransformedEnv

        from torchrl_sfl.envs import MiniGridGoalEnv

        env = TransformedEnv(MiniGridGoalEnv(**self.env_kwargs), Compose(InitTracker(), eval_policy.make_primer()))
        env.set_seed(seed)
        return env

    def frame(self, td, *, tile_size: int = 24, goal: Sequence[int] | None = None) -> np.ndarray:
        """The step as MiniGrid renders it, ``(H * tile, W * tile, 3)`` uint8 (the goal cell drawn green)."""
        from minigrid.core.grid import Grid
        from minigrid.core.world_object import Goal

        obs = td.get("pixels").cpu().numpy()
        grid, _ = Grid.decode(obs)
        if goal is not None:
            grid.set(int(goal[0]), int(goal[1]), Goal())
        pos = tuple(int(v) for v in td.get("agent_pos").reshape(-1)[:2].tolist())
        return grid.render(tile_size, pos, int(td.get("agent_dir")))

    def close(self) -> None:
        self.env.close(raise_if_closed=False)


class ViZDoomWorld:
    """A ViZDoom map of a run as pictures see it.

    Positions are map units ``(x, y)``. The map geometry is read without the engine (the
    WAD's lines, or the generated maze's); observations at places and evaluation episodes start
    engines (each in its own temporary folder).

    Args:
        env_kwargs: the run's :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` keyword arguments
            (:func:`~torchrl_sfl.envs.vizdoom_protocol.vizdoom_env_settings`).
        name: the map's short name.
        protocol: ``"fixed"`` or ``"random"`` spawn (the evaluation pairs).
        start: the fixed-spawn start the run asked (``None``: the protocol's default).
        obs_key: what the encoder reads: ``"pixels"`` (stacked frames) or ``"pose"`` (oracle).
        frame_stack: frames per observation (1 for the oracle).
    """

    kind = "vizdoom"
    start_key = "start_pose"
    goal_key = "goal_pose"

    def __init__(self, *, env_kwargs: Mapping[str, Any], name: str, protocol: str = "fixed",
                 start: Sequence[float] | None = None, obs_key: str = "pixels", frame_stack: int = 4) -> None:
        self.env_kwargs = dict(env_kwargs)
        self.name = name
        self.protocol = protocol
        self.start = None if start is None else tuple(float(v) for v in start)
        self.obs_key = obs_key
        self.frame_stack = frame_stack
        self._geometry = None
        self._tasks = None

    @property
    def geometry(self):
        """The map's :class:`~torchrl_sfl.envs.geometry.MapGeometry` (no engine needed)."""
        if self._geometry is None:
            kw = self.env_kwargs
            if kw.get("wad") is None:
                from torchrl_sfl.envs.mazes import generate_maze

                maze = {"rows": 5, "cols": 5, "seed": 0, **(kw.get("maze_kwargs") or {})}
                maze.setdefault("objects", not kw.get("remove_objects", True))
                self._geometry = generate_maze(**maze).geometry
            else:
                from torchrl_sfl.envs.geometry import MapGeometry
                from torchrl_sfl.envs.wad import wad_map_names

                wad = Path(kw["wad"])
                if not wad.is_file():
                    raise FileNotFoundError(f"the run's WAD {wad} does not exist (moved?): put it back there to draw "
                                            "its map")
                self._geometry = MapGeometry.from_wad(wad, kw.get("map") or wad_map_names(wad)[0])
        return self._geometry

    # --------------------------------------------------------------------- drawing
    def draw(self, ax=None, *, start: Any = None, goal: Any = None, values: np.ndarray | None = None,
             value_label: str | None = None, cmap: str = "viridis", vmin: float | None = None,
             vmax: float | None = None, title: str | None = None):
        """The map from above (:func:`~torchrl_sfl.plotting.maps.plot_map`); ``start`` /
        ``goal`` poses are drawn when given (``True``: the fixed-spawn start, if known)."""
        from torchrl_sfl.plotting.maps import plot_map

        if start is True:
            start = self.start or self.env_kwargs.get("default_start")
        if goal is True:
            goal = None
        ax = plot_map(self.geometry, ax=ax, objects=False, title=title,
                      start=None if start is None else start[:2],
                      start_angle=None if start is None or len(start) < 3 else start[2],
                      goal=None if goal is None else goal[:2], goal_radius=63.0 if goal is not None else None)
        return ax

    # ------------------------------------------------------------------- positions
    def landmark_positions(self, graph, extra: Mapping[str, Any] | None = None) -> np.ndarray:
        """``(C, 2)`` true position of every landmark slot: the pose the trainer recorded for it
        (``PoseDiagnosticsTrainer``, saved in the checkpoint), or its stored observation with
        the oracle encoder (the pose itself); NaN where unknown or unused."""
        pos = np.full((graph.capacity, 2), np.nan)
        valid = graph.valid.cpu().numpy()
        if self.obs_key == "pose":
            pos[valid] = graph.obs[valid, :2].float().cpu().numpy()
            return pos
        poses = ((extra or {}).get("poses") or {}).get("landmark_pose")
        if poses is not None:
            p = torch.as_tensor(poses).float().cpu().numpy()
            pos[valid] = p[valid, :2]
        return pos

    def position(self, td) -> np.ndarray:
        """The player's ``(x, y)`` in a step's tensordict (``"pose"``)."""
        return td.get("pose").reshape(-1)[:2].cpu().numpy().astype(float)

    def places(self, resolution: float = 32.0) -> list[tuple[float, float]]:
        """Free positions on a grid of ``resolution`` map units (a 16-unit player fits)."""
        grid = self.geometry.occupancy(resolution, 16.0)
        return [tuple(float(v) for v in grid.cell_to_world(c)) for c in np.argwhere(grid.free)]

    def observations(self, places: Sequence[Sequence[float]], *, heading: float = 0.0) -> torch.Tensor:
        """The observation at each place, facing ``heading`` degrees: the pose itself for the
        oracle encoder, else the stacked frames rendered there (one engine, one reset per place:
        the first frame of an episode, repeated as ``CatFrames`` pads it)."""
        poses = torch.tensor([[float(p[0]), float(p[1]), float(heading)] for p in places], dtype=torch.float32)
        if self.obs_key == "pose":
            return poses
        from tensordict import TensorDict

        from torchrl_sfl.envs.vizdoom import make_vizdoom_env

        kw = {k: v for k, v in self.env_kwargs.items() if k not in ("random_start", "default_start")}
        env = make_vizdoom_env(frame_stack=self.frame_stack, init_tracker=False, **kw)
        try:
            out = [env.reset(TensorDict({self.start_key: p}, []))["pixels"] for p in poses]
        finally:
            env.close()
        return torch.stack(out)

    def parse_place(self, text: str) -> tuple[float, ...]:
        """``"x,y"`` or ``"x,y,angle"`` in map units (the command line's ``--source`` / ``--start``)."""
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            vals = ()
        if len(vals) not in (2, 3):
            raise ValueError(f"{text!r}: expected a ViZDoom position 'x,y' or a pose 'x,y,angle' in map units, "
                             "e.g. 128,-64,0")
        return vals

    # ----------------------------------------------------------------- evaluation
    def tasks(self) -> list:
        """The run protocol's evaluation tasks, one pair per level (pairs seed 0; an engine
        probes the map's spawn once)."""
        if self._tasks is None:
            from torchrl_sfl.envs.tasks import pairs_to_tasks
            from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
            from torchrl_sfl.envs.vizdoom_protocol import vizdoom_protocol_pairs

            kw = {k: v for k, v in self.env_kwargs.items() if k not in ("random_start", "default_start")}
            probe = ViZDoomGoalEnv(**kw)
            try:
                spawn = probe.reset()["pose"].tolist()
            finally:
                probe.close()
            pairs, budgets, default_start = vizdoom_protocol_pairs(self.geometry, protocol=self.protocol,
                                                                   name=self.name, spawn=spawn, start=self.start,
                                                                   pairs=1)
            if default_start is not None:
                self.env_kwargs["default_start"] = default_start
            self._tasks = pairs_to_tasks(pairs, budgets)
        return self._tasks

    def default_task(self, level: str | None = None):
        """The first evaluation pair of ``level`` (default: the last level, the hardest)."""
        tasks = self.tasks()
        levels = list(dict.fromkeys(t.difficulty for t in tasks))
        level = levels[-1] if level is None else level
        if level not in levels:
            raise ValueError(f"level {level!r} is not one of this protocol's levels {levels}")
        return next(t for t in tasks if t.difficulty == level)

    def task(self, start: Sequence[float] | None, goal: Sequence[float] | None, level: str | None = None):
        """A task from the given start pose and goal (the level's first pair where ``None``)."""
        from torchrl_sfl.evaluation import Task

        base = self.default_task(level)
        s = list(base.start) if start is None else [float(v) for v in start]
        if len(s) == 2:
            s.append(0.0)
        g = list(base.goal) if goal is None else [float(v) for v in goal]
        if len(g) == 2:
            g.append(0.0)
        return Task(start=s, goal=g, budget=base.budget, difficulty=base.difficulty)

    def make_eval_env(self, eval_policy, *, seed: int):
        """One evaluation env as the example evaluates (seeded ``10_000 + seed``, no random starts)."""
        from torchrl_sfl.evaluation.pose_diagnostics import make_vizdoom_eval_env

        self.tasks()  # the fixed-spawn default start, as the example's env has it
        return make_vizdoom_eval_env(env_kwargs=self.env_kwargs, seed=seed, eval_policy=eval_policy, num_envs=1,
                                     frame_stack=self.frame_stack)

    def frame(self, td, *, goal: Sequence[float] | None = None, **_) -> np.ndarray:
        """The newest first-person frame of a step, ``(H, W, 3)`` uint8."""
        pix = td.get("pixels")
        c = 1 if self.env_kwargs.get("grayscale") else 3
        img = pix[-c:].permute(1, 2, 0).cpu().numpy().astype(np.uint8)
        return np.repeat(img, 3, axis=2) if c == 1 else img

    def close(self) -> None:
        pass


def world_from_run_args(run_args: Mapping[str, Any], *, obs_key: str = "pixels", frame_stack: int = 4):
    """The world of a run from the arguments its checkpoint records (``run_args``).

    ``examples/sfl_minigrid.py`` records ``--layout``, ``--num-rooms`` and ``--seed`` (the
    MultiRoom layout's seed); ``examples/sfl_vizdoom.py`` records ``--wad``/``--map`` or
    ``--maze``/``--maze-seed``, ``--protocol``, ``--start``, ``--preset`` and ``--encoder``.

    Raises:
        ValueError: arguments of neither example (e.g. a checkpoint of a hand-made trainer).

    Example:
        >>> world_from_run_args({"--layout": "fourroom", "--num-rooms": None, "--seed": 3}).name
        'fourroom'
    """
    if "--layout" in run_args:
        layout = run_args["--layout"]
        rooms = run_args.get("--num-rooms") if layout == "multiroom" else None
        return MiniGridWorld(layout=layout, num_rooms=rooms, layout_seed=int(run_args.get("--seed") or 0))
    if "--protocol" in run_args:
        from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

        encoder = run_args.get("--encoder")
        from torchrl_sfl.pretraining.weights import resolve_weights

        weights = run_args.get("--encoder-weights")
        weights = resolve_weights(weights) if weights else None  # (the shipped file is recorded by hash)
        if encoder == "pretrained" and weights and not Path(weights).is_file():
            raise FileNotFoundError(f"the run's pretrained encoder weights {weights} do not exist: put them back "
                                    "there (the checkpoint holds the encoder, but its frame format is read from them)")
        kw, name, _, _ = vizdoom_env_settings(
            protocol=run_args["--protocol"], wad=run_args.get("--wad"), map_name=run_args.get("--map"),
            maze=run_args.get("--maze") or "5x5", maze_seed=int(run_args.get("--maze-seed") or 0),
            preset=run_args.get("--preset"), encoder=encoder, encoder_weights=weights)
        start = run_args.get("--start")
        start = None if start is None else [float(v) for v in str(start).split(",")]
        return ViZDoomWorld(env_kwargs=kw, name=name, protocol=run_args["--protocol"], start=start,
                            obs_key=obs_key, frame_stack=frame_stack)
    raise ValueError(f"run arguments {dict(run_args)!r} are neither examples/sfl_minigrid.py's (--layout) nor "
                     "examples/sfl_vizdoom.py's (--protocol)")
