"""Goal-conditioned ViZDoom navigation env driving :class:`vizdoom.DoomGame` directly.

This is the ViZDoom setting of SFL (Hoang et al. 2021, section 5 and supplement C.1), which
follows SPTM/SGM: 160x120 RGB first-person frames, action repeat 4, the seven navigation
actions, start and goal poses set with the ``warp`` cheat, a goal given as the first-person
frame at the goal pose, and success when the player is within 63 map units of the goal.

The env is a plain :class:`~torchrl.envs.EnvBase`; frame stacking (4 frames in the paper)
and the 4-fold goal stack are transforms added by :func:`make_vizdoom_env`, so they can be
changed or removed.

Example:
    >>> from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
    >>> env = ViZDoomGoalEnv()                  # a small generated maze
    >>> td = env.reset()
    >>> td["pixels"].shape, td["pixels"].dtype
    (torch.Size([3, 120, 160]), torch.uint8)
    >>> td = env.rand_step(td)
    >>> td["next", "pose"].shape
    torch.Size([3])
    >>> env.close()
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_sfl.envs import engine_guard

__all__ = ["ViZDoomGoalEnv", "make_vizdoom_env", "ACTION_NAMES"]

#: The paper's action set, in the order of the categorical action index.
ACTION_NAMES: tuple[str, ...] = (
    "noop", "forward", "backward", "strafe_left", "strafe_right", "turn_left", "turn_right",
)

# The engine process inherits the working directory at ``init()`` time (it writes
# ``_vizdoom.ini`` and a ``_vizdoom/`` folder there). ``os.chdir`` is process-wide, so
# concurrent inits in one process are serialised.
_CWD_LOCK = threading.Lock()


class _Episode:
    """Per-episode engine state, kept off ``nn.Module.__setattr__`` (slow) on the hot path."""

    __slots__ = ("t", "goal_xy", "last_pixels", "last_pose", "goal_pixels")

    def __init__(self, frame_shape: tuple[int, int, int]) -> None:
        self.t = 0
        self.goal_xy: tuple[float, float] | None = None
        self.last_pixels = torch.zeros(frame_shape, dtype=torch.uint8)
        self.last_pose = torch.zeros(3)
        self.goal_pixels = torch.zeros(frame_shape, dtype=torch.uint8)


def _new_td(source: dict, device) -> TensorDict:
    """A batch-size-() TensorDict from trusted tensors (skips per-entry validation)."""
    return _TD_NEW(source, batch_size=torch.Size([]), device=device)


_TD_NEW = getattr(TensorDict, "_new_unsafe", TensorDict)


def _check_pose(name: str, value) -> tuple[float, float, float]:
    t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    if t.numel() != 3 or not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}={value!r} must be three finite floats [x, y, angle_degrees]")
    return float(t[0]), float(t[1]), float(t[2]) % 360.0



def configure_doom_game(
    game, *, wad, map_name: str, workdir: str, grayscale: bool = False, always_run: bool = True
) -> None:
    """Apply the SFL/SPTM engine settings to an un-initialised ``vizdoom.DoomGame``.

    160x120 channels-first frames (or GRAY8), no HUD/weapon/crosshair/decals/particles,
    ``episode_start_time = 10``, no engine timeout, ``+sv_cheats 1 +cl_run 1 +vid_aspect 3``,
    the 7 navigation buttons plus ``TURN_LEFT_RIGHT_DELTA`` (for setting the start angle) and
    the pose game variables. The engine's ``_vizdoom.ini`` goes to ``workdir``. Shared by
    :class:`ViZDoomGoalEnv` and the raw-engine baseline of ``benchmarks/bench_vizdoom_env.py``.
    """
    import vizdoom as vzd

    g = game
    g.set_doom_scenario_path(str(wad))
    g.set_doom_map(map_name.lower())
    g.set_doom_config_path(os.path.join(workdir, "_vizdoom.ini"))
    g.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    # CRCGCB is channels-first already: no transpose on the hot path
    g.set_screen_format(vzd.ScreenFormat.GRAY8 if grayscale else vzd.ScreenFormat.CRCGCB)
    g.set_window_visible(False)
    g.set_render_hud(False)
    g.set_render_weapon(False)
    g.set_render_crosshair(False)
    g.set_render_decals(False)
    g.set_render_particles(False)
    g.set_episode_start_time(10)
    g.set_episode_timeout(0)
    g.add_game_args(f"+sv_cheats 1 +cl_run {int(always_run)} +vid_aspect 3")
    for b in (vzd.Button.MOVE_FORWARD, vzd.Button.MOVE_BACKWARD, vzd.Button.MOVE_LEFT,
              vzd.Button.MOVE_RIGHT, vzd.Button.TURN_LEFT, vzd.Button.TURN_RIGHT,
              vzd.Button.TURN_LEFT_RIGHT_DELTA):
        g.add_available_button(b)
    for v in (vzd.GameVariable.POSITION_X, vzd.GameVariable.POSITION_Y, vzd.GameVariable.ANGLE):
        g.add_available_game_variable(v)

class ViZDoomGoalEnv(EnvBase):
    """First-person goal-conditioned navigation in a ViZDoom map.

    Observations (per step): ``"pixels"`` uint8 ``(C, H, W)`` (``C`` = 3 RGB or 1 grayscale,
    ``(H, W)`` = (120, 160) or (60, 80) with ``downsample=2``), ``"goal_pixels"`` the frame
    rendered at the goal pose at reset (zeros when there is no goal), ``"pose"`` float32
    ``[x, y, angle]`` (ground truth, for metrics and plots, not for the agent), ``"success"``
    bool ``(1,)``. Action: ``"action"`` categorical over :data:`ACTION_NAMES`, each repeated
    for ``frame_skip`` tics. Reward: 1.0 on the success step, else 0.0 (the paper's methods
    do not use it).

    Reset keys (state spec, class attributes ``start_key`` / ``goal_key``):
    ``"start_pose"`` and ``"goal_pose"``, float ``[x, y, angle_degrees]``. Missing keys or
    NaN entries mean "default": the map's own spawn (or a random free pose with
    ``random_start=True``) and no goal (or a random free goal with ``random_goal=True``).
    Without a goal no step succeeds and ``"goal_pose"`` is NaN. The reset output holds the
    poses actually used. ``warp`` truncates positions to integers: the env does too (poses
    are reported as set). A pose whose position is not free for the player (walls, void,
    map edge; :meth:`MapGeometry.is_free`) raises ``ValueError``.

    Episodes end with ``terminated`` (and ``success``) when the player is within
    ``success_radius`` (63) map units of the goal position after a step, and are
    ``truncated`` after ``max_steps`` (2,500) agent steps.

    Engine settings follow the SFL/SPTM code: ``+sv_cheats 1 +cl_run 1 +vid_aspect 3``, no
    HUD, weapon or crosshair, ``episode_start_time = 10`` (input is ignored for the first
    tics after ``new_episode``), no engine episode timeout. With ``remove_objects=True`` every
    non-player thing present after ``new_episode`` is deleted with the ``remove <class>``
    console cheat (this covers the Train map, whose ACS script spawns four goal objects at
    random; the script's random player spawn is then overridden by the start pose).

    The engine process never outlives its parent (:mod:`torchrl_sfl.envs.engine_guard`): it
    ignores SIGINT, SIGTERM and SIGHUP (the parent handles them and closes it), a watchdog kills
    it if the parent dies, and the temp folders of dead parents are deleted when an env starts.
    :meth:`episode_state` holds the RNG of random poses only (an engine's episode cannot be
    saved): a resumed run starts new episodes.

    Args:
        wad: path of a WAD file. ``None`` generates a small maze with
            :func:`torchrl_sfl.envs.mazes.generate_maze` into a private temp dir.
        map: map name in the WAD (case-insensitive, e.g. ``"map05"``); default its first map.
        maze_kwargs: arguments for ``generate_maze`` when ``wad`` is None (default
            ``rows=5, cols=5, seed=0``).
        frame_skip: action repeat in tics (>= 1; paper 4).
        grayscale: 1-channel frames instead of RGB.
        downsample: 1 (160x120) or 2 (80x60, by taking every second pixel).
        max_steps: agent steps before ``truncated`` (>= 1; paper 2,500 for training).
        success_radius: map units (> 0; paper 63).
        remove_objects: delete every non-player thing at reset (paper: yes).
        random_start, random_goal: default poses are uniform free positions (largest
            connected free component) with a uniform angle.
        default_start: ``[x, y, angle]`` used when a reset gives no start pose (e.g. the
            fixed-spawn protocol's start for training with collectors, which reset without
            keys); checked for free space at reset. Exclusive with ``random_start``.
        player_radius: half-width of the player used for the free-space check (16 in Doom).
        always_run: ``+cl_run 1`` (the authors' setting; about twice the walking speed).
            ``False`` walks (``+cl_run 0``), for checking its effect.
        seed: seed of the engine and of random default poses.
        device: torch device of the outputs.

    Raises:
        FileNotFoundError: ``wad`` does not exist.
        ValueError: unknown map name, a truncated or corrupt WAD, or bad argument values; at
            :meth:`step`, an action that is not an integer in ``0..6``.
        RuntimeError: :meth:`step` or :meth:`reset` after :meth:`close`.

    Example:
        >>> env = ViZDoomGoalEnv(maze_kwargs=dict(rows=3, cols=3, seed=1))
        >>> from tensordict import TensorDict
        >>> import torch
        >>> td = env.reset(TensorDict({"start_pose": torch.tensor([48., 48., 90.]),
        ...                            "goal_pose": torch.tensor([144., 48., 0.])}))
        >>> td["pose"].tolist()
        [48.0, 48.0, 90.0]
        >>> env.close()
    """

    start_key = "start_pose"
    goal_key = "goal_pose"
    # the action repeat is done in ``_step`` (one engine call); without this flag torchrl's
    # EnvBase metaclass sees ``self.frame_skip > 1`` and silently wraps the env in a
    # FrameSkipTransform, repeating every step ``frame_skip`` more times (16 tics per step).
    _has_frame_skip = True

    def __init__(
        self,
        wad: str | os.PathLike | None = None,
        map: str | None = None,
        *,
        maze_kwargs: dict | None = None,
        frame_skip: int = 4,
        grayscale: bool = False,
        downsample: int = 1,
        max_steps: int = 2500,
        success_radius: float = 63.0,
        remove_objects: bool = True,
        random_start: bool = False,
        random_goal: bool = False,
        default_start: Sequence[float] | None = None,
        player_radius: float = 16.0,
        always_run: bool = True,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        # attributes used by close() first, so a failing __init__ can clean up
        self._game = None
        self._tmpdir: str | None = None
        self._engine: tuple[int, int | None] | None = None  # (pid, start time) of the engine process
        if isinstance(frame_skip, bool) or not isinstance(frame_skip, int) or frame_skip < 1:
            raise ValueError(f"frame_skip={frame_skip!r} must be an int >= 1")
        if downsample not in (1, 2):
            raise ValueError(f"downsample={downsample!r} must be 1 (160x120) or 2 (80x60)")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps={max_steps!r} must be an int >= 1")
        if not success_radius > 0:
            raise ValueError(f"success_radius={success_radius!r} must be > 0 map units")
        if not player_radius >= 0:
            raise ValueError(f"player_radius={player_radius!r} must be >= 0 map units")
        if default_start is not None:
            default_start = _check_pose("default_start", default_start)
            if random_start:
                raise ValueError("pass default_start=... or random_start=True, not both")
        if wad is not None and maze_kwargs is not None:
            raise ValueError("pass either wad=... or maze_kwargs=... (maze_kwargs generates a WAD)")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.frame_skip = frame_skip
        self.grayscale = bool(grayscale)
        self.downsample = downsample
        self.max_steps = max_steps
        self.success_radius = float(success_radius)
        self.remove_objects = bool(remove_objects)
        self.random_start = bool(random_start)
        self.random_goal = bool(random_goal)
        self.default_start = default_start
        self.player_radius = float(player_radius)
        self.always_run = bool(always_run)
        self._np_rng = np.random.default_rng(seed)
        self._geometry = None
        self.maze = None
        try:
            self._tmpdir = engine_guard.make_engine_dir()  # reclaims the folders of dead runs first
            self.wad, self.map_name = self._resolve_map(wad, map, maze_kwargs)
            self._make_specs()
            self._init_game(seed)
        except BaseException:
            self.close()
            raise

    # -- construction --------------------------------------------------------------------------
    def _resolve_map(self, wad, map_name, maze_kwargs) -> tuple[Path, str]:
        from torchrl_sfl.envs.wad import wad_map_names

        if wad is None:
            from torchrl_sfl.envs.mazes import generate_maze

            kw = dict(rows=5, cols=5, seed=0)
            if maze_kwargs:
                kw.update(maze_kwargs)
            kw.setdefault("objects", not self.remove_objects)
            self.maze = generate_maze(**kw)
            wad = self.maze.write_wad(Path(self._tmpdir) / "maze.wad")
            self._geometry = self.maze.geometry
        wad = Path(wad).expanduser().resolve()
        if not wad.is_file():
            raise FileNotFoundError(f"WAD file {str(wad)!r} does not exist")
        names = wad_map_names(wad)
        if not names:
            raise ValueError(f"WAD {str(wad)!r} holds no map")
        if map_name is None:
            map_name = names[0]
        if not isinstance(map_name, str) or map_name.upper() not in names:
            raise ValueError(f"map={map_name!r} is not in {str(wad)!r}; available maps: {names}")
        return wad, map_name.upper()

    @property
    def geometry(self):
        """:class:`~torchrl_sfl.envs.geometry.MapGeometry` of the map (read lazily)."""
        if self._geometry is None:
            from torchrl_sfl.envs.geometry import MapGeometry

            self._geometry = MapGeometry.from_wad(self.wad, self.map_name)
        return self._geometry

    def _make_specs(self) -> None:
        c = 1 if self.grayscale else 3
        h, w = 120 // self.downsample, 160 // self.downsample
        self._frame_shape = (c, h, w)
        frame = Bounded(low=0, high=255, shape=(c, h, w), dtype=torch.uint8, device=self.device)
        self.observation_spec = Composite(
            pixels=frame,
            goal_pixels=frame.clone(),
            pose=Unbounded(shape=(3,), dtype=torch.float32, device=self.device),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
        )
        self.state_spec = Composite(
            {
                self.start_key: Unbounded(shape=(3,), dtype=torch.float32, device=self.device),
                self.goal_key: Unbounded(shape=(3,), dtype=torch.float32, device=self.device),
            },
            shape=(),
        )
        self.action_spec = Categorical(len(ACTION_NAMES), shape=(), dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
        )

    def _init_game(self, seed: int | None) -> None:
        import vizdoom as vzd

        self._vzd = vzd
        g = vzd.DoomGame()
        configure_doom_game(
            g, wad=self.wad, map_name=self.map_name, workdir=self._tmpdir,
            grayscale=self.grayscale, always_run=self.always_run,
        )
        g.set_objects_info_enabled(True)  # needed to find the things to remove; cheap
        g.set_mode(vzd.Mode.PLAYER)
        if seed is not None:
            g.set_seed(int(seed) % (2**31))
        self._game = g
        with _CWD_LOCK:
            old, before = os.getcwd(), engine_guard.child_engines()
            os.chdir(self._tmpdir)
            try:
                with engine_guard.engine_signals_blocked():  # SIGINT/SIGTERM are the parent's to handle
                    g.init()
            finally:
                os.chdir(old)
                new = engine_guard.child_engines() - before
            if len(new) == 1:  # watched: it dies with this process (engine_guard)
                pid = new.pop()
                self._engine = (pid, engine_guard.watch_engine(pid, self._tmpdir))
        n = len(g.get_available_buttons())  # 7: six moves + TURN_LEFT_RIGHT_DELTA
        # one action list per categorical index (index 0 = no-op), built once
        self._action_table = [[0.0] * n]
        for i in range(6):
            a = [0.0] * n
            a[i] = 1.0
            self._action_table.append(a)
        self._noop = self._action_table[0]
        self._r2 = self.success_radius**2
        self._ep = _Episode(self._frame_shape)

    # -- engine helpers ------------------------------------------------------------------------
    def _frame(self, buf: np.ndarray) -> torch.Tensor:
        if self.grayscale:
            buf = buf[None]
        if self.downsample == 2:
            buf = np.ascontiguousarray(buf[:, ::2, ::2])
        return torch.from_numpy(buf)

    def _validate_pose(self, name: str, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        x, y, a = float(math.trunc(pose[0])), float(math.trunc(pose[1])), pose[2]
        if not self.geometry.is_free(x, y, self.player_radius):
            raise ValueError(
                f"{name}={list(pose)} is not in free space of {self.map_name} in {self.wad.name} "
                f"(after truncation to integers: ({x}, {y}); bbox {self.geometry.bbox}, "
                f"player_radius {self.player_radius}); pick a position inside the map away from walls"
            )
        return x, y, a

    def _random_pose(self) -> tuple[float, float, float]:
        xy = self.geometry.sample_free(self._np_rng, 1, self.player_radius)[0]
        x, y = float(math.trunc(xy[0])), float(math.trunc(xy[1]))
        tries = 0
        while not self.geometry.is_free(x, y, self.player_radius) and tries < 100:
            xy = self.geometry.sample_free(self._np_rng, 1, self.player_radius)[0]
            x, y = float(math.trunc(xy[0])), float(math.trunc(xy[1]))
            tries += 1
        return x, y, float(self._np_rng.uniform(0.0, 360.0))

    def _warp(self, x: float, y: float, angle: float):
        """Teleport to ``(x, y)`` and turn to ``angle``; returns the new state.

        The warp and the turn take one tic; a second, no-op tic lets the engine restore the
        player's view height, which the warp drops to the floor: a frame rendered straight after
        the turn looks from 4 units above the floor instead of the standing 41, and matches no
        frame the agent sees while moving (mean absolute pixel difference ~24 of 255 at the same
        pose; ``tests/test_vizdoom_env.py::test_warped_frame_is_rendered_at_standing_view_height``).
        """
        g = self._game
        g.send_game_command(f"warp {int(x)} {int(y)}")
        cur = g.get_game_variable(self._vzd.GameVariable.ANGLE)
        a = list(self._noop)
        a[-1] = (cur - angle + 180.0) % 360.0 - 180.0
        g.set_action(a)
        g.advance_action(1, True)
        g.set_action(list(self._noop))
        g.advance_action(1, True)
        return g.get_state()

    def _read_pose(self, state) -> torch.Tensor:
        return torch.from_numpy(state.game_variables.astype(np.float32))

    def _poses_from(self, tensordict: TensorDictBase | None, key: str):
        if tensordict is None:
            return None
        value = tensordict.get(key, None)
        if value is None:
            return None
        t = torch.as_tensor(value)
        if t.numel() == 3 and bool(torch.isnan(t.float()).all()):
            return None
        return _check_pose(key, t)

    # -- EnvBase API ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._game is None:
            raise self._closed_error()
        start = self._poses_from(tensordict, self.start_key)
        goal = self._poses_from(tensordict, self.goal_key)
        if start is not None:
            start = self._validate_pose(self.start_key, start)
        elif self.default_start is not None:
            start = self._validate_pose("default_start", self.default_start)
        elif self.random_start:
            start = self._random_pose()
        if goal is not None:
            goal = self._validate_pose(self.goal_key, goal)
        elif self.random_goal:
            goal = self._random_pose()
        g = self._game
        g.new_episode()
        state = g.get_state()
        if self.remove_objects:
            names = {o.name for o in state.objects if o.name != "DoomPlayer"}
            for name in sorted(names):
                g.send_game_command(f"remove {name}")
        if start is None and goal is not None:
            # rendering the goal moves the player: come back to the map's spawn afterwards
            gv = state.game_variables
            start = (float(gv[0]), float(gv[1]), float(gv[2]))
        ep = self._ep
        if goal is not None:
            state = self._warp(*goal)
            goal_pixels = self._frame(state.screen_buffer)
            ep.goal_xy = (goal[0], goal[1])
        else:
            goal_pixels = torch.zeros(self._frame_shape, dtype=torch.uint8)
            ep.goal_xy = None
        if start is not None:
            state = self._warp(*start)
        else:
            # map spawn: one no-op tic runs the queued console commands
            g.set_action(self._noop)
            g.advance_action(1, True)
            state = g.get_state()
        pixels = self._frame(state.screen_buffer)
        pose = self._read_pose(state)
        ep.goal_pixels, ep.last_pixels, ep.last_pose, ep.t = goal_pixels, pixels, pose, 0
        nan3 = torch.full((3,), float("nan"))
        start_t = pose.clone() if start is None else torch.tensor(start, dtype=torch.float32)
        goal_t = nan3 if goal is None else torch.tensor(goal, dtype=torch.float32)
        f = torch.zeros(1, dtype=torch.bool)
        return TensorDict(
            {
                "pixels": pixels,
                "goal_pixels": goal_pixels,
                "pose": pose,
                "success": f,
                self.start_key: start_t,
                self.goal_key: goal_t,
                "done": f.clone(),
                "terminated": f.clone(),
                "truncated": f.clone(),
            },
            batch_size=(),
            device=self.device,
        )

    def _closed_error(self) -> RuntimeError:
        return RuntimeError(f"this {type(self).__name__} is closed (its engine stopped); make a new env to "
                            "step or reset")

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        g, ep = self._game, self._ep
        if g is None:
            raise self._closed_error()
        action = tensordict.get("action")
        if action.dtype.is_floating_point or action.dtype is torch.bool:
            raise ValueError(f"action={action.tolist()!r} must be an integer tensor (int64) in "
                             f"0..{len(ACTION_NAMES) - 1} ({', '.join(ACTION_NAMES)})")
        a = int(action)
        if not 0 <= a < len(ACTION_NAMES):  # -1 would index the last action (turn right)
            raise ValueError(f"action={a} is out of range; allowed 0..{len(ACTION_NAMES) - 1} "
                             f"({', '.join(ACTION_NAMES)})")
        g.set_action(self._action_table[a])
        g.advance_action(self.frame_skip, True)
        ep.t += 1
        success = False
        if g.is_episode_finished():
            # the map ended the episode (exit line, death): keep the last frame, stop here
            pixels, pose, ended = ep.last_pixels, ep.last_pose, True
        else:
            state = g.get_state()
            pixels = self._frame(state.screen_buffer)
            gv = state.game_variables
            pose = torch.from_numpy(gv.astype(np.float32))
            ep.last_pixels, ep.last_pose, ended = pixels, pose, False
            if ep.goal_xy is not None:
                dx = gv[0] - ep.goal_xy[0]
                dy = gv[1] - ep.goal_xy[1]
                success = bool(dx * dx + dy * dy <= self._r2)
        truncated = (ended or ep.t >= self.max_steps) and not success
        # one small tensor for the flags; each entry is a view of its own element
        flags = torch.tensor([success, success, success or truncated, truncated])
        return _new_td(
            {
                "pixels": pixels,
                "goal_pixels": ep.goal_pixels,
                "pose": pose,
                "success": flags[0:1],
                "terminated": flags[1:2],
                "done": flags[2:3],
                "truncated": flags[3:4],
                "reward": torch.tensor([1.0 if success else 0.0]),
            },
            self.device,
        )

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # EnvBase.step post-processes every step (reward reshape, missing done keys, spec
        # type checks): ``_step`` already returns every key with its spec's shape and dtype,
        # so that generic pass (~60 us a step here, half the engine's own time) is skipped.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _set_seed(self, seed: int | None) -> None:
        self._np_rng = np.random.default_rng(seed)
        if seed is not None and self._game is not None:
            self._game.set_seed(int(seed) % (2**31))

    #: an engine's episode cannot be saved: :meth:`episode_state` holds the RNG of random poses only,
    #: and a resumed run starts new episodes (:mod:`torchrl_sfl.agents.run_state`)
    episode_state_exact = False

    def episode_state(self) -> dict:
        """The state of the RNG that draws random start and goal poses, for a checkpoint."""
        return {"rng": self._np_rng.bit_generator.state}

    def load_episode_state(self, state: dict) -> None:
        """Restore what :meth:`episode_state` saved (the next resets draw the poses that the
        uninterrupted run would have drawn next)."""
        self._np_rng.bit_generator.state = state["rng"]

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Stop the engine process and delete the private temp dir (idempotent)."""
        game, self._game = getattr(self, "_game", None), None
        if game is not None:
            try:
                game.close()
            except Exception:
                pass
        engine, self._engine = getattr(self, "_engine", None), None
        if engine is not None:
            engine_guard.release_engine(*engine)  # (killed if close() left it running)
        tmp, self._tmpdir = getattr(self, "_tmpdir", None), None
        if tmp is not None:
            engine_guard.release_dir(tmp)
        try:
            super().close(raise_if_closed=False)
        except Exception:
            self.is_closed = True

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def make_vizdoom_env(
    *,
    frame_stack: int = 4,
    goal_stack: int | None = None,
    init_tracker: bool = True,
    **env_kwargs,
):
    """The paper's ViZDoom observation pipeline around :class:`ViZDoomGoalEnv`.

    Returns ``TransformedEnv(ViZDoomGoalEnv(**env_kwargs), Compose(...))`` with
    ``CatFrames(frame_stack, dim=-3)`` on ``"pixels"`` (the last ``frame_stack`` frames along
    channels, padded with copies of the first frame at reset), the goal frame repeated
    ``goal_stack`` (default ``frame_stack``) times along channels (:class:`GoalFrameStack`),
    and :class:`~torchrl.envs.InitTracker` (``"is_init"``) for stateful policies.

    Args:
        frame_stack: frames per observation (>= 1; paper 4).
        goal_stack: copies of the goal frame (>= 1; default ``frame_stack``).
        init_tracker: add ``InitTracker``.
        **env_kwargs: forwarded to :class:`ViZDoomGoalEnv`.

    Example:
        >>> env = make_vizdoom_env(maze_kwargs=dict(rows=3, cols=3))
        >>> td = env.reset()
        >>> td["pixels"].shape, td["goal_pixels"].shape
        (torch.Size([12, 120, 160]), torch.Size([12, 120, 160]))
        >>> env.close()
    """
    from torchrl.envs import CatFrames, Compose, InitTracker, TransformedEnv

    from torchrl_sfl.transforms.frames import GoalFrameStack

    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise ValueError(f"frame_stack={frame_stack!r} must be an int >= 1")
    goal_stack = frame_stack if goal_stack is None else goal_stack
    if isinstance(goal_stack, bool) or not isinstance(goal_stack, int) or goal_stack < 1:
        raise ValueError(f"goal_stack={goal_stack!r} must be an int >= 1")
    env = ViZDoomGoalEnv(**env_kwargs)
    ts = []
    if frame_stack > 1:
        ts.append(CatFrames(N=frame_stack, dim=-3, in_keys=["pixels"], out_keys=["pixels"]))
    if goal_stack > 1:
        ts.append(GoalFrameStack(goal_stack, in_keys=["goal_pixels"], out_keys=["goal_pixels"]))
    if init_tracker:
        ts.append(InitTracker())
    return TransformedEnv(env, Compose(*ts))
