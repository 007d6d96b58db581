"""Ground-truth diagnostics of a landmark graph on ViZDoom: where the landmarks truly are.

:class:`PoseDiagnosticsTrainer` is an :class:`~torchrl_sfl.agents.SFLTrainer` that also
remembers the true pose of every landmark (from the candidate step it was taken from) and
the localisation error of the localised training steps. With a learned encoder the agent
never sees poses (the env's ``"pose"`` entry): they only measure landmark coverage of the
map and localisation error afterwards (:meth:`PoseDiagnosticsTrainer.diagnostics`).

:func:`build_vizdoom_agent` builds that trainer and the eval-mode policy of one ViZDoom run
(seed), and :func:`make_vizdoom_eval_env` the envs evaluating it side by side: used by
``examples/sfl_vizdoom.py`` and ``benchmarks/sfl_vizdoom_diagnostics.py``. Its
``encoder_preset="oracle"`` (:func:`vizdoom_encoder`) is the exception to "never sees
poses": a diagnostic whose features are the true pose (privileged information; "oracle
features" rows, not SFL).
"""

from __future__ import annotations

import collections
import functools
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules, delete_checkpoint

__all__ = ["PoseDiagnosticsTrainer", "VIZDOOM_CHECKPOINT_INTERVAL", "VizdoomEncoderChoice", "build_vizdoom_agent",
           "make_vizdoom_eval_env", "vizdoom_config", "vizdoom_encoder"]

#: env steps between the checkpoints of a ViZDoom run (:func:`vizdoom_config`; ``--set
#: checkpoint_interval=N`` changes it): a killed run loses at most this many steps
VIZDOOM_CHECKPOINT_INTERVAL = 20_000


class PoseDiagnosticsTrainer(SFLTrainer):
    """SFLTrainer that also remembers the true pose of every landmark (from the candidate
    step it was taken from) and the poses of localised steps. The agent never sees poses;
    they only measure coverage and localisation error afterwards. They are saved in every
    checkpoint (``extra_state_dict``), so that a resumed run keeps them.

    The collected batches need a ``"pose"`` entry (``[x, y, angle]``, as
    :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` gives). Landmarks are matched to their
    candidate step by a hash of the observation.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        C = self.graph.capacity
        self.landmark_pose = torch.full((C, 2), float("nan"))
        self._order_seen = torch.full((C,), -1, dtype=torch.long)
        self._cand_pose: collections.OrderedDict = collections.OrderedDict()
        self._loc_err: collections.deque = collections.deque(maxlen=20_000)
        g = torch.Generator().manual_seed(12345)
        self._hash_w = torch.randint(1, 2**20, (int(np.prod(self.graph.obs_shape)),), generator=g)
        sd = getattr(self, "_pending_poses", None)  # restored from the resumed checkpoint
        side = None if self.checkpoint_path is None else self.checkpoint_path.with_name("checkpoint_poses.pt")
        if sd is None and side is not None and side.exists():  # runs of 2026-12-15 kept them beside it
            old = torch.load(side, weights_only=False)
            sd = old if old.get("frames") == self.frames else None
        if sd:
            self.landmark_pose, self._order_seen = sd["landmark_pose"], sd["order_seen"]
            self._cand_pose = collections.OrderedDict(sd["cand_pose"])
            self._loc_err.extend(sd["loc_err"])

    def extra_state_dict(self) -> dict:
        return {"poses": {"landmark_pose": self.landmark_pose, "order_seen": self._order_seen,
                          "cand_pose": list(self._cand_pose.items()), "loc_err": list(self._loc_err)}}

    def load_extra_state(self, state: dict) -> None:
        # runs inside SFLTrainer.__init__, before this class's attributes exist: keep it
        self._pending_poses = state.get("poses")

    def _hash(self, obs: torch.Tensor) -> list[int]:
        return (obs.flatten(1).long() * self._hash_w).sum(1).tolist()

    def update_graph(self, batch) -> None:
        c = self.config
        obs = batch.get(self.obs_key).transpose(0, 1).flatten(0, 1)
        pose = batch.get("pose").transpose(0, 1).flatten(0, 1)[:, :2]
        cand = (batch.get("landmark_sfs") < c.delta_add).transpose(0, 1).flatten()
        if not bool(self.graph.valid.any()):
            cand[0] = True  # the first landmark is seeded from the first step
        for h, p in zip(self._hash(obs[cand]), pose[cand]):
            self._cand_pose[h] = p
        while len(self._cand_pose) > 4 * self.graph.cand_obs.shape[0]:
            self._cand_pose.popitem(last=False)
        # localisation error of this batch against the landmark poses known so far
        lm = batch.get("landmark").transpose(0, 1).flatten()
        loc = batch.get("localized").transpose(0, 1).flatten() & (lm >= 0)
        if loc.any():
            d = (pose[loc] - self.landmark_pose[lm[loc]]).norm(dim=1)
            self._loc_err.extend(d[torch.isfinite(d)].tolist())
        super().update_graph(batch)
        g = self.graph
        new = g.valid & (g.order != self._order_seen)
        for i in new.nonzero().squeeze(1).tolist():
            p = self._cand_pose.get(self._hash(g.obs[i : i + 1])[0])
            self.landmark_pose[i] = p if p is not None else float("nan")
            self._order_seen[i] = g.order[i]

    def diagnostics(self, geometry, radius: float = 96.0) -> dict:
        """Landmark coverage (fraction of free 16-unit cells within ``radius`` map units of a
        landmark) and localisation error (distance of a localised step to its landmark)."""
        ok = self.graph.valid & torch.isfinite(self.landmark_pose).all(1)
        grid = geometry.occupancy(16.0, 16.0)
        cells = np.argwhere(grid.free)
        xy = torch.as_tensor(np.stack([grid.cell_to_world(c) for c in cells]), dtype=torch.float32)
        lp = self.landmark_pose[ok]
        cov = float((torch.cdist(xy, lp).min(1).values <= radius).float().mean()) if lp.numel() else float("nan")
        err = torch.tensor(list(self._loc_err)) if self._loc_err else torch.tensor([float("nan")])
        return {
            "landmarks_with_pose": int(ok.sum()),
            f"coverage_r{int(radius)}": cov,
            "loc_err_median": float(err.median()),
            f"loc_within_r{int(radius)}": float((err <= radius).float().mean()),
        }


def _make_env(*, frame_stack: int = 4, **kwargs):
    """One env: 4-frame stack on ``pixels``, goal frame stacked 4 times (supplement C.1).

    The fixed-spawn protocol trains from the test start pose (Test-1: ``(128, -64, 0)``),
    which is not the map's own player spawn: ``default_start`` is where resets without a
    ``"start_pose"`` (the collectors') start."""
    from torchrl_sfl.envs.vizdoom import make_vizdoom_env

    return make_vizdoom_env(frame_stack=frame_stack, init_tracker=False, **kwargs)


class VizdoomEncoderChoice(NamedTuple):
    """The encoder of a ViZDoom run and the observation it reads.

    Attributes:
        encoder: the encoder module.
        obs_key: the observation the encoder reads (``"pixels"``, or ``"pose"`` for the oracle).
        goal_key: the goal observation of evaluation tasks (``"goal_pixels"`` or ``"goal_pose"``).
        obs_dtype: what the landmark graph stores.
        frame_stack: frames per observation in the env (1 for the oracle: frames are unused).
        oracle: whether the features are the privileged oracle ones.
        fixed: whether the encoder is fixed (no feature loss: ``feature_train_frames=0``), as the
            oracle and the pretrained encoder are.
    """

    encoder: torch.nn.Module
    obs_key: str
    goal_key: str
    obs_dtype: torch.dtype
    frame_stack: int
    oracle: bool
    fixed: bool = False


def vizdoom_encoder(encoder_preset: str, geometry=None, *, weights=None) -> VizdoomEncoderChoice:
    """The encoder of a preset name: a :class:`~torchrl_sfl.modules.vizdoom_encoder.ViZDoomEncoder`
    preset on 4 stacked frames, ``"pretrained"``
    (:data:`~torchrl_sfl.pretraining.encoder.PRETRAINED_ENCODER`): the fixed
    :class:`~torchrl_sfl.pretraining.FrozenStackEncoder` of the weights file ``weights`` (hash
    checked; CUDA when present; ``None``: the package's shipped CPU weights,
    :data:`~torchrl_sfl.pretraining.weights.SHIPPED_WEIGHTS`) on 4 stacked frames, or ``"oracle"``
    (:data:`~torchrl_sfl.modules.ORACLE_ENCODER`):
    :class:`~torchrl_sfl.modules.OraclePoseEncoder` with the settings of
    :data:`~torchrl_sfl.modules.oracle.ORACLE_SETTINGS` over ``geometry``,
    reading the env's true ``"pose"`` and the task's ``"goal_pose"`` (privileged information: a
    diagnostic, reported as "oracle features", never as SFL).

    Example:
        >>> from torchrl_sfl.envs.mazes import generate_maze
        >>> choice = vizdoom_encoder("oracle", generate_maze(rows=3, cols=3, seed=1).geometry)
        >>> choice.obs_key, choice.goal_key, choice.frame_stack, choice.encoder.feature_dim
        ('pose', 'goal_pose', 1, 40)
    """
    from torchrl_sfl.modules.oracle import ORACLE_ENCODER, ORACLE_SETTINGS, OraclePoseEncoder
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    if encoder_preset == ORACLE_ENCODER:
        if geometry is None:
            raise ValueError("the oracle encoder needs the map's geometry (vizdoom_protocol(...).geometry)")
        return VizdoomEncoderChoice(OraclePoseEncoder.from_geometry(geometry, **ORACLE_SETTINGS), "pose", "goal_pose",
                                    torch.float32, 1, True, True)
    from torchrl_sfl.pretraining.encoder import PRETRAINED_ENCODER, FrozenStackEncoder

    if encoder_preset == PRETRAINED_ENCODER:
        if weights is None:  # the CPU-size weights shipped in the package
            from torchrl_sfl.pretraining.weights import shipped_weights

            weights = shipped_weights()
        return VizdoomEncoderChoice(FrozenStackEncoder.from_file(weights, frame_stack=4), "pixels", "goal_pixels",
                                    torch.uint8, 4, False, True)
    return VizdoomEncoderChoice(ViZDoomEncoder.preset(encoder_preset), "pixels", "goal_pixels", torch.uint8, 4, False)


def vizdoom_config(
    preset: str,
    *,
    seed: int,
    num_envs: int = 8,
    total_frames: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    oracle: bool = False,
    feature_dim: int | None = None,
    fixed_encoder: bool = False,
) -> SFLConfig:
    """The :class:`~torchrl_sfl.agents.SFLConfig` of one seed of a ViZDoom run.

    ``num_envs`` envs of 16 steps per batch, a checkpoint every :data:`VIZDOOM_CHECKPOINT_INTERVAL`
    env steps, ``total_frames`` (``None``: the preset's), then ``overrides``;
    ``feature_train_frames=0`` and
    :data:`~torchrl_sfl.agents.config.FIXED_FEATURE_AGENT_SETTINGS` with a fixed encoder (the
    ``oracle`` one, or another with ``fixed_encoder=True``: the frozen pretrained one) and
    ``feature_dim`` the encoder's, unless an override names them. Needs no engine, so a run can check its
    settings before it starts one (``examples/sfl_vizdoom.py`` does).

    Raises:
        ValueError: a field out of its rule (:data:`~torchrl_sfl.agents.config.SFL_RULES`), an
            unknown preset or field, or a feature loss for the oracle or another fixed encoder.

    Example:
        >>> vizdoom_config("vizdoom-cpu-fixed", seed=1, num_envs=2).frames_per_batch
        32
    """
    # a killed run resumes from the last checkpoint (written atomically every 20K env steps)
    fields = dict(seed=seed, num_envs=num_envs, frames_per_batch=16 * num_envs,
                  checkpoint_interval=VIZDOOM_CHECKPOINT_INTERVAL)
    if total_frames is not None:
        fields["total_frames"] = total_frames
    fields.update(overrides or {})
    if oracle and fields.setdefault("feature_train_frames", 0) != 0:  # fixed features
        raise ValueError("the oracle encoder is fixed: feature_train_frames must be 0")
    if fixed_encoder and fields.setdefault("feature_train_frames", 0) != 0:
        raise ValueError("the encoder is fixed (pretrained and frozen): feature_train_frames must be 0")
    if oracle or fixed_encoder:
        from torchrl_sfl.agents.config import FIXED_FEATURE_AGENT_SETTINGS

        for name, value in FIXED_FEATURE_AGENT_SETTINGS.items():
            fields.setdefault(name, value)
    if feature_dim is not None:
        fields.setdefault("feature_dim", feature_dim)
    return SFLConfig.preset(preset, **fields)


def build_vizdoom_agent(
    *,
    preset: str,
    encoder_preset: str,
    env_kwargs: Mapping[str, Any],
    seed: int,
    out_dir: str | os.PathLike,
    num_envs: int = 8,
    total_frames: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    fresh: bool = False,
    progress: bool = True,
    geometry=None,
    encoder_weights: str | os.PathLike | None = None,
    run_args: Mapping[str, Any] | None = None,
    logger=None,
) -> tuple[PoseDiagnosticsTrainer, Any]:
    """The trainer and the eval-mode frontier policy of one seed of a ViZDoom run.

    Seeds torch with ``seed``, builds the encoder (:func:`vizdoom_encoder`), the config
    (``num_envs`` envs of 16 steps per batch, a checkpoint every :data:`VIZDOOM_CHECKPOINT_INTERVAL`
    env steps, ``feature_dim`` from the encoder; ``feature_train_frames=0`` with the fixed oracle
    encoder), the SF network, landmark graph and train/eval policies
    (:func:`~torchrl_sfl.agents.build_sfl_modules`, on the encoder's observation and goal
    keys) and a :class:`PoseDiagnosticsTrainer` that logs CSV scalars to ``out_dir/log`` and
    resumes ``out_dir/checkpoint.pt`` if there is one (its log continues after the checkpoint's
    last step).

    Args:
        preset: :class:`~torchrl_sfl.agents.SFLConfig` preset name.
        encoder_preset: :class:`~torchrl_sfl.modules.vizdoom_encoder.ViZDoomEncoder` preset name,
            or ``"oracle"`` (features of the true pose: a privileged diagnostic).
        env_kwargs: :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` keyword arguments
            (:func:`~torchrl_sfl.envs.vizdoom_protocol.vizdoom_protocol`); the training envs get ``seed``.
        seed: the run's seed (config, torch, training envs).
        out_dir: the seed's folder (checkpoint and CSV log).
        num_envs: training envs (the paper's 8 samplers).
        total_frames: training env steps (``None``: the preset's).
        overrides: further SFLConfig fields (they win over the ones above).
        fresh: delete an existing checkpoint (and the one kept before it) and the CSV log
            first, instead of resuming them.
        run_args: the run's defining arguments (the example's flags), saved with every
            checkpoint (:class:`~torchrl_sfl.agents.SFLTrainer`).
        progress: show a progress bar while training.
        geometry: the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry` (needed by the
            oracle encoder).
        encoder_weights: the weights file of the ``"pretrained"`` encoder.
        logger: the run's torchrl logger (default: a ``CSVLogger`` writing ``out_dir/log/scalars/``).

    Returns:
        ``(trainer, eval_policy)``.

    Raises:
        ValueError: a ``feature_dim`` the encoder does not emit, or a feature loss for the oracle.
    """
    from torchrl.record.loggers import CSVLogger

    from torchrl_sfl.envs.vizdoom import ACTION_NAMES

    torch.manual_seed(seed)
    choice = vizdoom_encoder(encoder_preset, geometry, weights=encoder_weights)
    encoder = choice.encoder
    config = vizdoom_config(preset, seed=seed, num_envs=num_envs, total_frames=total_frames, overrides=overrides,
                            oracle=choice.oracle, feature_dim=encoder.feature_dim, fixed_encoder=choice.fixed)
    if config.feature_dim != encoder.feature_dim:
        raise ValueError(f"feature_dim={config.feature_dim} but encoder {encoder_preset!r} emits {encoder.feature_dim}")
    sf_model, graph, train_policy, eval_policy = build_sfl_modules(
        config, encoder=encoder, obs_shape=encoder.obs_shape, num_actions=len(ACTION_NAMES),
        obs_key=choice.obs_key, obs_dtype=choice.obs_dtype, goal_key=choice.goal_key,
    )
    stack = {} if choice.frame_stack == 4 else {"frame_stack": choice.frame_stack}
    env_fn = functools.partial(_make_env, seed=seed, **stack, **env_kwargs)
    out = Path(out_dir)
    ckpt = out / "checkpoint.pt"
    if fresh:
        delete_checkpoint(ckpt)
        shutil.rmtree(out / "log", ignore_errors=True)
    trainer = PoseDiagnosticsTrainer(
        config, env_fn=env_fn, sf_model=sf_model, graph=graph, policy=train_policy,
        logger=logger if logger is not None else CSVLogger(exp_name="log", log_dir=str(out)), checkpoint_path=ckpt,
        progress=progress,
        obs_key=choice.obs_key, run_args=run_args,
    )
    return trainer, eval_policy


def make_vizdoom_eval_env(*, env_kwargs: Mapping[str, Any], seed: int, eval_policy, num_envs: int = 8,
                          frame_stack: int = 4):
    """``num_envs`` evaluation envs side by side (each runs its own start-goal pair; one env
    when ``num_envs`` is 1), seeded ``10_000 + seed``, without random starts, with
    ``InitTracker`` and the eval policy's state primer.

    Args:
        env_kwargs: :class:`~torchrl_sfl.envs.vizdoom.ViZDoomGoalEnv` keyword arguments.
        seed: the run's seed.
        eval_policy: the eval-mode :class:`~torchrl_sfl.policies.FrontierExplorationPolicy`.
        num_envs: envs evaluating pairs side by side.
        frame_stack: frames per observation (the training envs'; :func:`vizdoom_encoder`
            gives it: 1 for the oracle encoder, which reads the pose).
    """
    from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

    eval_fn = functools.partial(_make_env, seed=10_000 + seed, frame_stack=frame_stack,
                                **{**env_kwargs, "random_start": False})
    return TransformedEnv(SerialEnv(num_envs, eval_fn) if num_envs > 1 else eval_fn(),
                          Compose(InitTracker(), eval_policy.make_primer()))
