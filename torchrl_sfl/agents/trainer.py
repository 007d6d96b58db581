"""The SFL trainer: collect with the frontier policy, learn SFs and features, keep the graph.

:class:`SFLTrainer` builds whatever part it is not given (from
:mod:`torchrl_sfl.agents.build` and :class:`~torchrl_sfl.landmarks.LandmarkGraphUpkeep`),
so any of the replay buffer, losses, optimisers, target updater or graph upkeep can be
the user's own; checkpoints and resume work either way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable, NoReturn

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import OneHot
from torchrl.envs import Compose, EnvBase, InitTracker, SerialEnv, TransformedEnv

from torchrl_sfl.agents.build import (build_sfl_losses, build_sfl_optimizers, build_sfl_replay,
                                      build_sfl_target_updater)
from torchrl_sfl.agents.checkpoint import (
    load_checkpoint,
    previous_checkpoint,
    read_checkpoint_meta,
    run_args_differences,
    save_checkpoint,
    trim_csv_log,
)
from torchrl_sfl.agents.config import SFLConfig
from torchrl_sfl.agents.finite import NonFiniteError, first_non_finite
from torchrl_sfl.agents.run_state import (collection_state, load_collection_state, load_env_states, rng_state,
                                          set_rng_state)
from torchrl_sfl.agents.shutdown import SignalStop, TrainingInterrupted
from torchrl_sfl.landmarks.graph import LandmarkGraph
from torchrl_sfl.landmarks.upkeep import LandmarkGraphUpkeep
from torchrl_sfl.modules.successor import SuccessorFeatureModel
from torchrl_sfl.objectives._common import encode_slices
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss
from torchrl_sfl.objectives.successor import SuccessorFeatureLoss
from torchrl_sfl.policies.frontier import FrontierExplorationPolicy

__all__ = ["SFLTrainer", "check_categorical_actions", "metric_name", "with_shared_features"]


def metric_name(key: str) -> str:
    """The logged name of a trainer row's key, as TorchRL's examples name metrics:
    ``landmarks`` -> ``train/landmarks``, ``fps`` -> ``time/fps``, ``eval_success`` ->
    ``eval/success``; a key holding ``/`` (``eval/success/fourroom``) is kept.

    Example:
        >>> [metric_name(k) for k in ("loss_sf", "fps", "eval_success", "eval/success/fourroom")]
        ['train/loss_sf', 'time/fps', 'eval/success', 'eval/success/fourroom']
    """
    if "/" in key:
        return key
    if key == "fps":
        return "time/fps"
    if key.startswith("eval_"):
        return "eval/" + key[len("eval_"):]
    return "train/" + key


def check_categorical_actions(env: EnvBase) -> None:
    """Refuse an env whose action spec is one-hot: the frontier policy writes integer actions
    (an env reading them as one-hot vectors would silently never move)."""
    spec = env.action_spec
    if isinstance(spec, OneHot):
        raise ValueError(
            f"{type(env).__name__} has a one-hot action spec ({type(spec).__name__}), but the SFL policies write "
            "integer actions: build the env with a categorical action spec, e.g. "
            "GymWrapper(env, categorical_action_encoding=True) or GymEnv(name, categorical_action_encoding=True)"
        )


def with_shared_features(sample: TensorDictBase, encoder: nn.Module, obs_key: str = "pixels") -> TensorDictBase:
    """A shallow copy of a ``[B, T]`` slice batch carrying ``features`` and
    ``("next", "features")`` from one encoder pass over its ``T + 1`` frames, with gradient.

    The trainer uses it when the time-contrastive triplets cover most frames of a slice: the
    feature loss trains through these features and the SF loss reads them (detached), i.e.
    the features from before that step's feature update.
    """
    B, T = sample.shape
    frames = torch.cat([sample.get(obs_key), sample.get(("next", obs_key))[:, -1:]], dim=1)
    phi = encode_slices(encoder, frames).reshape(B, T + 1, -1)  # (frame stacks: each frame once)
    sample = sample.clone(False)
    sample.set("features", phi[:, :T])
    sample.set(("next", "features"), phi[:, 1:])
    return sample


class SFLTrainer:
    """Train SFL: collect with the frontier policy, learn SF and features, grow the graph.

    Args:
        config: hyperparameters.

    Keyword Args:
        env_fn: importable factory of one training env (no transforms needed; categorical
            actions).
        sf_model, graph, policy: from :func:`~torchrl_sfl.agents.build_sfl_modules`.
        replay_buffer: default :func:`~torchrl_sfl.agents.build_sfl_replay`. A replay of
            your own must sample ``[batch_size]`` rows reshapeable to ``[-1, slice_len]``
            slices and carry an ``"index"`` entry if the feature cache is used.
        sf_loss, tcl_loss: default :func:`~torchrl_sfl.agents.build_sfl_losses` (no feature
            loss when ``feature_train_frames == 0``).
        sf_optim, feature_optim: default :func:`~torchrl_sfl.agents.build_sfl_optimizers`.
        target_updater: default :func:`~torchrl_sfl.agents.build_sfl_target_updater` (a hard update
            every ``config.target_update`` SF steps that copies parameters and BatchNorm buffers;
            torchrl's ``HardUpdate`` copies parameters only).
        upkeep: default ``LandmarkGraphUpkeep.from_config(config, graph, sf_model=sf_model)``.
        obs_key: the observation key.
        eval_fn: optional ``callable(trainer) -> dict`` run every ``config.eval_interval``
            frames; its result is logged.
        logger: optional ``torchrl.record.loggers.Logger``. Every numeric value of a row is
            logged, NaN and infinities included, under the names of :func:`metric_name`
            (``train/...``, ``time/...``, ``eval/...``) at step = env steps. With a ``CSVLogger`` and a
            ``checkpoint_path``, the rows logged past the resumed checkpoint (by a run killed
            after it) are dropped from the CSV files when the trainer is made, so that a
            resumed run logs each step once.
        checkpoint_path: where to write a checkpoint (atomic, checksummed, the previous one
            kept as ``<path>.prev``: :mod:`torchrl_sfl.agents.checkpoint`) every
            ``config.checkpoint_interval`` frames and at the end; an existing one is resumed
            (a damaged one, or one of another format version, is refused by name).
        run_args: what defines the run beyond the config, e.g. a command's flags
            (``{"--seed": 0, "--set": [...]}``; JSON values). Saved with every checkpoint; a
            resumed checkpoint saved with other ``run_args`` is refused by :meth:`train`,
            naming the difference (:attr:`checkpoint_run_args` holds the checkpoint's).
        progress: show a tqdm progress bar.
        stop_on_signals: while :meth:`train` runs, SIGINT and SIGTERM stop it at the next batch
            boundary with a checkpoint (:mod:`torchrl_sfl.agents.shutdown`); an outer
            :class:`~torchrl_sfl.agents.shutdown.SignalStop` (a command's) is used when there is
            one. ``False``: the signals keep their handlers (stop with :meth:`request_stop`).

    Training stops with :class:`~torchrl_sfl.agents.finite.NonFiniteError` (naming the loss
    and the env step) when a loss or its gradient norm is not finite, before the optimiser
    step that would spread it to the weights; the last finite state is saved first. A
    checkpoint is never written with non-finite weights.
    """

    def __init__(
        self,
        config: SFLConfig,
        *,
        env_fn: Callable[[], EnvBase],
        sf_model: SuccessorFeatureModel,
        graph: LandmarkGraph,
        policy: FrontierExplorationPolicy,
        replay_buffer=None,
        sf_loss: SuccessorFeatureLoss | None = None,
        tcl_loss: TimeContrastiveLoss | None = None,
        sf_optim: torch.optim.Optimizer | None = None,
        feature_optim: torch.optim.Optimizer | None = None,
        target_updater=None,
        upkeep: LandmarkGraphUpkeep | None = None,
        obs_key: str = "pixels",
        eval_fn: Callable[["SFLTrainer"], dict] | None = None,
        logger=None,
        checkpoint_path: str | os.PathLike | None = None,
        run_args: Mapping[str, Any] | None = None,
        progress: bool = True,
        stop_on_signals: bool = True,
    ) -> None:
        self.config = c = config
        self.env_fn, self.sf_model, self.graph, self.policy = env_fn, sf_model, graph, policy
        self.obs_key, self.eval_fn, self.logger, self.progress = obs_key, eval_fn, logger, progress
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
        try:  # stored as JSON reads it back (tuples become lists), so that a resume compares like with like
            self.run_args: dict = json.loads(json.dumps(dict(run_args or {})))
        except TypeError as e:
            raise ValueError(f"run_args={run_args!r} must hold JSON values (str, int, float, bool, None, lists): "
                             f"{e}") from None
        #: the ``run_args`` of the resumed checkpoint (``None``: nothing was resumed)
        self.checkpoint_run_args: dict | None = None
        self.upkeep = upkeep if upkeep is not None else LandmarkGraphUpkeep.from_config(
            c, graph, sf_model=sf_model, obs_key=obs_key)
        if sf_loss is None or (tcl_loss is None and c.feature_train_frames != 0):
            built_sf, built_tcl = build_sfl_losses(c, sf_model, obs_key=obs_key)
            sf_loss = sf_loss if sf_loss is not None else built_sf
            tcl_loss = tcl_loss if tcl_loss is not None else built_tcl
        self.sf_loss, self.tcl_loss = sf_loss, tcl_loss
        self.target_updater = target_updater if target_updater is not None else build_sfl_target_updater(
            c, sf_loss)
        if sf_optim is None or (feature_optim is None and tcl_loss is not None):
            built_sf_optim, built_feature_optim = build_sfl_optimizers(c, sf_model)
            sf_optim = sf_optim if sf_optim is not None else built_sf_optim
            feature_optim = feature_optim if feature_optim is not None else built_feature_optim
        self.sf_optim, self.feature_optim = sf_optim, feature_optim if tcl_loss is not None else None
        self.replay = replay_buffer if replay_buffer is not None else build_sfl_replay(c)
        #: phi(obs) and phi(next obs) of every replay entry, ``[replay_size, 2, d]``, kept once
        #: the encoder is frozen (see :meth:`features_frozen`), so SF steps skip the encoder
        self._feature_cache: torch.Tensor | None = None
        #: whether the replay keeps features ``phi(s)`` (``"features"``, ``("next", "features")``)
        #: in place of the observations; decided at the first extend (see :meth:`replay_features`)
        self._replay_features: bool | None = None
        self.frames = 0
        self.updates = 0
        self._tcl_stats: dict = {}
        self._last = {"eval": 0, "ckpt": 0}
        self.history: list[dict] = []
        self.last_row: dict = {}  # the scalars of the last logged row (kept in checkpoints)
        #: seconds spent in :meth:`train`, summed over resumed segments and saved with every checkpoint
        self.train_time = 0.0
        self._segment_t0: float | None = None
        self._segment_end: float | None = None  # when the segment's training ended (before closing its envs)
        self.stop_on_signals = bool(stop_on_signals)
        self._stop: SignalStop | None = None
        #: RNG and collection state to resume from (a checkpoint's, or the end of the last train())
        self._resume: dict | None = None
        self._live: tuple | None = None  # (collector, env, traj offset) while training
        self._stats: dict = {}
        self._last_success: float | None = None  # the last evaluation's success (progress bar)
        self.resumed_exactly = False
        if self.checkpoint_path is not None and self.checkpoint_path.exists():
            self.load(self.checkpoint_path)
        if self.checkpoint_path is not None:
            trim_csv_log(self.logger, self.frames)  # rows logged after it by a killed run

    @property
    def generator(self) -> torch.Generator:
        """The generator of the upkeep's SF-centre draws."""
        return self.upkeep.generator

    # ------------------------------------------------------------ building
    def make_env(self) -> EnvBase:
        """The batched training env: ``num_envs`` copies with InitTracker and the policy primer."""
        c = self.config
        base = SerialEnv(c.num_envs, self.env_fn) if c.num_envs > 1 else self.env_fn()
        check_categorical_actions(base)
        env = TransformedEnv(base, Compose(InitTracker(), self.policy.make_primer()))
        env.set_seed(c.seed)
        return env

    def _state_sf(self, obs: torch.Tensor) -> torch.Tensor:
        return self.sf_model.state_sf(obs)

    # ------------------------------------------------------------ learning
    def update_graph(self, batch: TensorDictBase) -> None:
        """Graph upkeep from a collected batch ``[num_envs, T]`` (single writer): see
        :class:`~torchrl_sfl.landmarks.LandmarkGraphUpkeep`."""
        self.upkeep.step(batch, self.frames, self._state_sf, replay=self.replay)

    def features_frozen(self) -> bool:
        """True once the encoder will not change again: no feature loss, or past
        ``feature_train_frames``."""
        c = self.config
        if self.tcl_loss is None:
            return True
        return c.feature_train_frames is not None and self.frames >= c.feature_train_frames

    @torch.no_grad()
    def _encode(self, obs: torch.Tensor, batch_size: int = 1024) -> torch.Tensor:
        enc = self.sf_model.encoder
        return torch.cat([enc(obs[i : i + batch_size]) for i in range(0, obs.shape[0], batch_size)])

    def _build_feature_cache(self) -> None:
        """Encode every replay entry once (the encoder is frozen from now on)."""
        n = len(self.replay)
        cache = torch.zeros(self.config.replay_size, 2, self.config.feature_dim)
        if n:
            data = self.replay.storage[:n]
            cache[:n, 0] = self._encode(data.get(self.obs_key))
            cache[:n, 1] = self._encode(data.get(("next", self.obs_key)))
        self._feature_cache = cache

    def replay_features(self, data: TensorDictBase | None = None) -> bool:
        """Whether the replay keeps features ``phi(s)`` in place of observations.

        A replay that holds entries keeps what it holds (a resumed checkpoint's). An empty
        one follows ``config.replay_features``; ``None`` chooses features when the encoder is
        fixed (no feature loss: ``feature_train_frames=0``) and a feature vector takes fewer
        bytes than one observation of ``data`` (a frozen image encoder: 1 KB of features
        against 19 KB of 4 stacked 80x60 frames; not the oracle's 3-number poses). The SF
        loss and the SF centre then read the stored features, which are the same numbers the
        feature cache of a frozen encoder would hold, so training is unchanged.

        Raises:
            ValueError: ``config.replay_features`` asks the other kind than a loaded replay
                holds, or features while the encoder trains.
        """
        if self._replay_features is not None:
            return self._replay_features
        c = self.config
        if len(self.replay):
            held = "features" in self.replay.storage[:1].keys()
            if c.replay_features is not None and c.replay_features != held:
                raise ValueError(f"replay_features={c.replay_features} but the loaded replay keeps "
                                 f"{'features' if held else 'observations'}: resume with --set "
                                 f"replay_features={held}, or start over with --fresh")
            self._replay_features = held
        elif c.replay_features is not None:
            if c.replay_features and self.tcl_loss is not None:
                raise ValueError("replay_features=True needs a fixed encoder (feature_train_frames=0): the feature "
                                 "loss trains on frames")
            self._replay_features = bool(c.replay_features)
        elif self.tcl_loss is not None or data is None:
            return False  # undecided until the first extend (or frames: the encoder trains)
        else:
            obs = data.get(self.obs_key)
            obs_bytes = obs[0].numel() * obs.element_size()
            self._replay_features = c.feature_dim * 4 < obs_bytes
        return self._replay_features

    def add_to_replay(self, data: TensorDictBase) -> torch.Tensor:
        """Extend the replay with flat transitions (and the feature cache, once built);
        returns their storage indices. Extend the trainer's replay only through here: with
        :meth:`replay_features`, the observations are encoded here and stored as features."""
        if self.replay_features(data):
            k = self.obs_key
            feats, next_feats = self._encode(data.get(k)), self._encode(data.get(("next", k)))
            data = data.exclude(k, ("next", k))
            data.set("features", feats)
            data.set(("next", "features"), next_feats)
            return self.replay.extend(data)
        index = self.replay.extend(data)
        if self._feature_cache is not None:
            self._feature_cache[index, 0] = self._encode(data.get(self.obs_key))
            self._feature_cache[index, 1] = self._encode(data.get(("next", self.obs_key)))
        return index

    def sample(self, num_batches: int = 1) -> TensorDictBase:
        """``num_batches`` minibatches of trajectory slices in one sampler call, shape
        ``[num_batches, batch_size // slice_len, slice_len]``; with the feature cache built,
        they carry ``features`` and ``("next", "features")``."""
        c = self.config
        out = self.replay.sample(batch_size=num_batches * c.batch_size).reshape(num_batches, -1, c.slice_len)
        if self._feature_cache is not None:
            f = self._feature_cache[out.get("index").reshape(out.shape)]
            out.set("features", f[..., 0, :])
            out.set(("next", "features"), f[..., 1, :])
        return out

    def learn(self, sample: TensorDictBase | None = None) -> dict:
        """One gradient step of the SF loss (and the time-contrastive feature loss).

        Args:
            sample: a minibatch of slices ``[B, T]`` (one of :meth:`sample`'s); drawn here
                when omitted.
        """
        c = self.config
        if sample is None:
            sample = self.sample()[0]
        out = {}
        if self.tcl_loss is not None and (c.feature_train_frames is None or self.frames < c.feature_train_frames):
            if 3 * self.tcl_loss.triplets_per_slice >= sample.shape[1]:
                sample = with_shared_features(sample, self.sf_model.encoder, self.obs_key)
            self._tcl_stats = self.feature_step(sample)
            out.update(self._tcl_stats)
        out.update(self.sf_step(sample))
        self.updates += 1
        return out

    def feature_step(self, sample: TensorDictBase) -> dict:
        """One optimiser step of the time-contrastive loss on ``sample`` (its ``features``
        if present, else the loss encodes the frames)."""
        tl = self.tcl_loss(sample)
        self._check_finite("loss_tcl", tl["loss_tcl"])
        self.feature_optim.zero_grad()
        tl["loss_tcl"].backward()
        grads = [p.grad for group in self.feature_optim.param_groups for p in group["params"] if p.grad is not None]
        if grads:
            self._check_finite("gradient of loss_tcl", torch.nn.utils.get_total_norm(grads))
        self.feature_optim.step()
        return {k: float(v.detach()) for k, v in tl.items()}

    def sf_step(self, sample: TensorDictBase) -> dict:
        """One optimiser step of the SF loss on ``sample`` (its ``features`` if present,
        else the loss encodes the frames), then the target-network counter."""
        sl = self.sf_loss(sample)
        self._check_finite("loss_sf", sl["loss_sf"])
        self.sf_optim.zero_grad()
        sl["loss_sf"].backward()
        norm = torch.nn.utils.clip_grad_norm_(self.sf_model.sf_net.parameters(), self.config.grad_clip)
        self._check_finite("gradient of loss_sf", norm)
        self.sf_optim.step()
        self.target_updater.step()
        return {k: float(v.detach()) for k, v in sl.items()}

    # ------------------------------------------------------- non-finite guard
    def non_finite_weight(self) -> str | None:
        """The name of the first weight or buffer of the SF model (or of the SF loss's target
        network) holding a NaN or an infinity, else ``None``.

        One fused norm over every tensor (0.7 ms for the MiniGrid preset's model and its target
        on one core of the loaded 2-core CPU); the names are looked up only when it is not finite.
        """
        named = [(name, t) for name, t in itertools.chain(
            (("sf_model." + k, v) for k, v in self.sf_model.named_parameters()),
            (("sf_model." + k, v) for k, v in self.sf_model.named_buffers()),
            (("sf_loss." + k, v) for k, v in self.sf_loss.named_buffers())) if t.is_floating_point()]
        if not named or bool(torch.isfinite(torch.nn.utils.get_total_norm([t.detach() for _, t in named]))):
            return None
        return first_non_finite(named) or "the norm of the weights"  # (finite values whose norm overflows)

    def _check_finite(self, key: str, value: torch.Tensor) -> None:
        if not bool(torch.isfinite(value)):
            self._stop_non_finite(key, float(value.detach()))

    def _stop_non_finite(self, key: str, value: float | None) -> NoReturn:
        """Save the last finite state (if the weights still are finite) and raise NonFiniteError.

        ``value`` is the loss or gradient norm that was not finite; ``None`` when ``key`` names a
        weight found non-finite after the batch's gradient steps.
        """
        path, bad, saved = self.checkpoint_path, self.non_finite_weight(), None
        if value is not None:
            what = (f"{key} is {value} at env step {self.frames} (gradient step {self.updates + 1}): SFL training "
                    "stopped before the optimiser step")
        else:
            what = f"{key} is not finite after the gradient steps at env step {self.frames}: SFL training stopped"
        if path is not None and bad is None:
            self.save(path)
            saved = path
            where = (f"the last finite state (from before that step) is saved in {path}, the checkpoint before it "
                     f"in {previous_checkpoint(path)}")
        else:
            where = "nothing was saved"
            if bad is not None and bad != key:
                where = f"the weights are not finite either ({bad}), so nothing was saved"
            if path is not None and path.exists():
                try:
                    frames = read_checkpoint_meta(path)["frames"]
                    where += f"; {path} holds the last good checkpoint (env step {frames})"
                except (ValueError, KeyError):
                    pass
        raise NonFiniteError(
            f"{what}; {where}. Look for NaN or infinite observations, or lower the learning rate (lr); if the bad "
            "values come from the replay, resume from the checkpoint before, or start a fresh run (--fresh)",
            key=key, frames=self.frames, checkpoint=saved)

    # ---------------------------------------------------------------- loop
    def _replay_keys(self) -> list:
        """The batch entries the replay keeps (what the losses read, and the slice keys)."""
        k = self.obs_key
        return [k, "action", "exploring", ("next", k), ("next", "terminated"), ("collector", "traj_ids")]

    def _traj_offset(self) -> int:
        """A new collector numbers trajectories from 0 again: the offset that shifts its ids
        past the ones already in the replay (after a resume), so slices never join two."""
        if not len(self.replay):
            return 0
        return int(self.replay.storage[: len(self.replay)].get(("collector", "traj_ids")).max()) + 1

    def train(self) -> list[dict]:
        """Run until ``config.total_frames``; returns the logged history.

        A fresh run seeds torch with ``config.seed``. A resumed one restores what its checkpoint
        saved at that batch boundary (:mod:`~torchrl_sfl.agents.run_state`): the RNGs, every
        env's state and the collector's carried state, so that on envs whose episodes can be
        saved (MiniGrid) it goes on step for step as the uninterrupted run would; on others
        (ViZDoom) the envs get their RNG back and start new episodes.

        SIGINT and SIGTERM (with ``stop_on_signals``; or :meth:`request_stop`) stop it at the
        next batch boundary: it writes a checkpoint, closes its collector and envs and raises
        :class:`~torchrl_sfl.agents.shutdown.TrainingInterrupted`; a second signal raises at once.

        Raises:
            TrainingInterrupted: a signal or :meth:`request_stop` ended training early.
            NonFiniteError: a non-finite loss, gradient or weight (after saving the last finite state).
        """
        c = self.config
        remaining = c.total_frames - self.frames
        if remaining < c.frames_per_batch:
            return self.history
        self.check_run_args()
        with contextlib.ExitStack() as stack:
            stop = SignalStop.active() if self.stop_on_signals else None
            if stop is None:  # no command's handler: this trainer's own (none with stop_on_signals=False)
                stop = stack.enter_context(SignalStop() if self.stop_on_signals else SignalStop(()))
            self._stop = stack.enter_context(stop.deferring())  # signals while starting wait for the loop
            self._run_segment(remaining)
        return self.history

    def request_stop(self) -> None:
        """While :meth:`train` runs (from ``eval_fn`` or another thread): stop it at the next batch
        boundary with a checkpoint, as SIGTERM does. Outside :meth:`train` it does nothing."""
        if self._stop is not None:
            self._stop.request()

    def _start_collector(self, remaining: int) -> tuple[Collector, EnvBase, int]:
        """The env and collector of a training segment, with the resumed run state applied."""
        c, resume = self.config, self._resume
        if resume is None or resume.get("rng") is None:
            torch.manual_seed(c.seed + self.frames)  # a fresh run (or a checkpoint without RNG state)
        env = self.make_env()
        collection = (resume or {}).get("collection")
        try:
            load_env_states(env, collection)  # the RNG of the episodes the collector starts now
            # no total: a collector that reaches its total closes its envs before the last batch is
            # yielded, and their state is saved after it (the loop stops at the budget itself)
            collector = Collector(env, self.policy, frames_per_batch=c.frames_per_batch, total_frames=-1)
        except BaseException:
            env.close(raise_if_closed=False)
            raise
        traj_offset = self._traj_offset()
        #: whether this segment continues the checkpoint's episodes step for step
        self.resumed_exactly = load_collection_state(collector, env, collection)
        if self.resumed_exactly:
            traj_offset = collection["traj_offset"]
        if resume is not None and resume.get("rng") is not None:
            set_rng_state(resume["rng"], self._generators())
        self._resume = None
        return collector, env, traj_offset

    def _run_segment(self, remaining: int) -> None:
        c, threads = self.config, torch.get_num_threads()
        collector, env, traj_offset = self._start_collector(remaining)
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=c.total_frames, initial=self.frames, desc="SFL", unit="f")
        t0 = self._segment_t0 = time.perf_counter()
        frames0, stats = self.frames, self._stats
        end = self.frames + remaining - remaining % c.frames_per_batch
        self._live = (collector, env, traj_offset)
        try:
            if self._stop.requested:  # asked while the envs started: nothing new to save
                self._interrupt(save=False)
            for batch in collector:
                stats = self._stats = self._train_on_batch(batch, traj_offset, stats)
                collector.update_policy_weights_()
                self._after_batch(batch, stats, frames0, t0, bar)
                if self._stop.requested:
                    self._interrupt(save=self._last["ckpt"] != self.frames)  # (unless _after_batch just saved)
                if self.frames >= end:
                    break
            self._resume = self._run_state()  # a later train() goes on from here, as a resume would
            self._segment_end = time.perf_counter()  # the training time, in the checkpoint and here alike
            if self.checkpoint_path:
                self.save(self.checkpoint_path)
            if self._stop.requested:  # asked during the last batch: training is complete
                self._interrupt(save=False)
        finally:
            self._live = None
            collector.shutdown()
            torch.set_num_threads(threads)  # SerialEnv.close() raises torch's thread count
            if bar is not None:
                bar.close()
            self.train_time += self._segment_elapsed()
            self._segment_t0 = self._segment_end = None
            self._stop = None
        self.wall_time = time.perf_counter() - t0

    def _segment_elapsed(self) -> float:
        """Seconds of the training segment under way (0 outside :meth:`train`)."""
        if self._segment_t0 is None:
            return 0.0
        return (self._segment_end if self._segment_end is not None else time.perf_counter()) - self._segment_t0

    def _interrupt(self, *, save: bool) -> NoReturn:
        """Stop at this batch boundary: checkpoint (``save``) and raise TrainingInterrupted."""
        path, name = self.checkpoint_path, self._stop.signal_name
        if save and path is not None:
            self._last["ckpt"] = self.frames
            self.save(path)
        try:
            holds = path is not None and read_checkpoint_meta(path).get("frames") == self.frames
        except (OSError, ValueError):
            holds = False
        where = (f"checkpoint {path} holds it" if holds else "no checkpoint path" if path is None
                 else f"{path} holds an earlier state")
        raise TrainingInterrupted(f"training stopped by {name} at env step {self.frames} ({where})",
                                  signal_name=name, frames=self.frames, checkpoint=path if holds else None)

    def _generators(self) -> dict:
        """The torch generators of the parts, beyond the upkeep's (saved with it)."""
        return {"policy": getattr(self.policy, "generator", None),
                "tcl_loss": getattr(self.tcl_loss, "generator", None)}

    def _run_state(self) -> dict | None:
        """RNG and collection state for a checkpoint: live at a batch boundary, else the last one."""
        if self._live is None:
            return self._resume
        collector, env, traj_offset = self._live
        return {"rng": rng_state(self._generators()), "collection": collection_state(collector, env, traj_offset)}

    def _train_on_batch(self, batch: TensorDictBase, traj_offset: int, stats: dict) -> dict:
        """Graph upkeep, replay and the batch's gradient steps; returns the latest figures."""
        c = self.config
        self.frames += batch.numel()
        if traj_offset:
            batch.set(("collector", "traj_ids"), batch.get(("collector", "traj_ids")) + traj_offset)
        self.update_graph(batch)
        flat = batch.select(*self._replay_keys()).reshape(-1)
        if self._feature_cache is None and self.features_frozen() and not self.replay_features(flat):
            self._build_feature_cache()
        self.add_to_replay(flat)
        if self.frames >= c.init_random_frames and len(self.replay) > c.slice_len * 4:
            n = max(1, batch.numel() // c.frames_per_update)
            minibatches = self.sample(n)  # one sampler call for the batch's n steps
            for i in range(n):
                stats = self.learn(minibatches[i])
            bad = self.non_finite_weight()  # each step's loss and gradient were finite; the weights too?
            if bad is not None:
                self._stop_non_finite(bad, None)
        return stats

    def _after_batch(self, batch: TensorDictBase, stats: dict, frames0: int, t0: float, bar) -> None:
        """Log a row, evaluate and checkpoint on their intervals, advance the progress bar."""
        c = self.config
        row = {
            "frames": self.frames,
            "landmarks": int(self.graph.num_landmarks),
            "edges": int(self.graph.adjacency.sum()),
            "explore_frac": float(batch.get("exploring").float().mean()),
            "fps": (self.frames - frames0) / max(time.perf_counter() - t0, 1e-9),
            **stats,
        }
        if c.eval_interval and self.eval_fn and self.frames - self._last["eval"] >= c.eval_interval:
            self._last["eval"] = self.frames
            row.update(self.eval_fn(self))
        self._log(row)
        success = [v for k, v in row.items() if k.startswith(("eval/success", "eval_success"))]
        if success:
            self._last_success = sum(success) / len(success)
        if bar is not None:
            bar.update(batch.numel())
            post = dict(L=row["landmarks"], E=row["edges"], fps=int(row["fps"]))
            if self._last_success is not None:
                post["success"] = f"{self._last_success:.0%}"
            bar.set_postfix(post)
        if self.checkpoint_path and c.checkpoint_interval and self.frames - self._last["ckpt"] >= c.checkpoint_interval:
            self._last["ckpt"] = self.frames
            self.save(self.checkpoint_path)

    def _log(self, row: dict) -> None:
        """Keep and log a row: every number, NaN and infinities included (they show divergence).

        Logged names follow TorchRL's examples (:func:`metric_name`): ``train/<key>``,
        ``time/fps``, ``eval/<key>`` for an ``eval_<key>`` of ``eval_fn`` and a key holding
        ``/`` as it is (``eval/success/<level>``); ``time/train_s`` is the training time so
        far; the step is the env steps."""
        self.history.append(row)
        self.last_row = {k: v for k, v in row.items() if isinstance(v, (int, float))}
        if self.logger is not None:
            step = row["frames"]
            for k, v in row.items():
                if k != "frames" and isinstance(v, (int, float)):
                    self.logger.log_scalar(metric_name(k), v, step=step)
            self.logger.log_scalar("time/train_s", self.train_time + self._segment_elapsed(), step=step)

    def check_run_args(self) -> None:
        """Refuse to train on a resumed checkpoint that was saved with other ``run_args``.

        Nothing is compared when either side recorded none.

        Raises:
            ValueError: naming each differing argument, its value in the checkpoint and here.
        """
        saved = self.checkpoint_run_args
        if not saved or not self.run_args:
            return
        then, now = run_args_differences(saved, self.run_args)
        if then:
            raise ValueError(f"checkpoint {self.checkpoint_path} was trained with {then}, but this run asks {now}: "
                             "resume it with the same arguments, or start over (--fresh, or another --out)")

    # ---------------------------------------------------------- checkpoint
    def state_dict(self) -> dict:
        """Everything a resumed run needs (see :mod:`torchrl_sfl.agents.checkpoint`)."""
        sd = {
            "frames": self.frames,
            "updates": self.updates,
            "last": dict(self._last),
            "upkeep": self.upkeep.state_dict(),
            "sf_model": self.sf_model.state_dict(),
            "graph": self.graph.state_dict(),
            "sf_loss": self.sf_loss.state_dict(),
            "sf_optim": self.sf_optim.state_dict(),
            "target_counter": self.target_updater.counter,
            "replay": self.replay.state_dict(),
            "config": dataclasses.asdict(self.config),
            "train_time": self.train_time + self._segment_elapsed(),
            "last_row": dict(self.last_row),
            "run_args": dict(self.run_args),
            "extra": self.extra_state_dict(),
            "stats": dict(self._stats),
            "run_state": self._run_state(),
        }
        if self.feature_optim is not None:
            sd["feature_optim"] = self.feature_optim.state_dict()
        return sd

    def _check_compatible(self, sd: dict, path) -> None:
        """Refuse a checkpoint whose buffers, SF scale or discount do not fit this config,
        naming the fix. ``gamma`` is the SF's definition: a resumed run would otherwise go on
        training another target, and ``sf_output_scale="horizon"`` (``1 / (1 - gamma)``)
        would rescale the loaded network's output."""
        saved, now = sd["config"], dataclasses.asdict(self.config)
        problems = [f"{name}={saved[name]!r} (this config: {now[name]!r})"
                    for name in ("max_landmarks", "candidate_capacity", "feature_dim", "sf_output_scale", "gamma")
                    if saved[name] != now[name]]
        if problems:
            sets = " ".join(f"--set {p.split(' ')[0]}" for p in problems)
            raise ValueError(
                f"checkpoint {path} was trained with {', '.join(problems)}; load it with the same "
                f"settings (e.g. {sets}) or start a fresh run (--fresh, or another --out)"
            )

    def save(self, path: str | os.PathLike) -> None:
        """Write a checkpoint (:func:`~torchrl_sfl.agents.checkpoint.save_checkpoint`) with the
        meta ``{"frames", "run_args"}``.

        Raises:
            NonFiniteError: a weight is not finite; nothing is written (the file on disk stays
                the last good checkpoint).
        """
        bad = self.non_finite_weight()
        if bad is not None:
            raise NonFiniteError(f"{bad} is not finite at env step {self.frames}: no checkpoint written ({path} "
                                 "keeps the last good one, if any)", key=bad, frames=self.frames)
        save_checkpoint(self.state_dict(), path, meta={"frames": self.frames, "run_args": self.run_args})

    def load(self, path: str | os.PathLike) -> None:
        sd = load_checkpoint(path)
        self._check_compatible(sd, path)
        self.frames, self.updates = sd["frames"], sd["updates"]
        self._last.update(sd["last"])
        self.upkeep.load_state_dict(sd["upkeep"])
        self.sf_model.load_state_dict(sd["sf_model"])
        self.graph.load_state_dict(sd["graph"])
        self.sf_loss.load_state_dict(sd["sf_loss"])
        self.sf_optim.load_state_dict(sd["sf_optim"])
        self.target_updater.counter = sd["target_counter"]
        self.replay.load_state_dict(sd["replay"])
        self._feature_cache = None  # rebuilt from the loaded replay when training goes on
        self._replay_features = None  # what the loaded replay keeps (decided at the next extend)
        if self.feature_optim is not None:
            self.feature_optim.load_state_dict(sd["feature_optim"])
        self.train_time = float(sd["train_time"])
        self.last_row = dict(sd["last_row"])
        self.checkpoint_run_args = dict(sd["run_args"])
        self._stats = dict(sd.get("stats", {}))
        self._resume = sd.get("run_state")  # applied when train() starts (older checkpoints: none)
        self.load_extra_state(sd["extra"])

    def extra_state_dict(self) -> dict:
        """Extra state a subclass saves in every checkpoint (default: none).

        :meth:`load_extra_state` gets it back; it runs inside ``__init__`` when a checkpoint
        is resumed, so a subclass whose own attributes are set after ``super().__init__``
        should keep the state and apply it there.
        """
        return {}

    def load_extra_state(self, state: dict) -> None:
        """Counterpart of :meth:`extra_state_dict` (default: ignore)."""
