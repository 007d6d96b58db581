"""The MSS baseline assembled: presets (supplement table 8) and a trainer.

MSS (Mapping State Space, Huang et al. 2019) as the SFL paper ran it on MiniGrid
(supplement C.6): a UVFA ``Q(s, g)`` trained with DQN + HER on the reward 0 (next state is
the goal, exactly) / -1, landmarks by farthest point sampling over a random subset of replay
states, a landmark graph of clipped UVFA distances, and a planner-driven epsilon-greedy
policy (:class:`~torchrl_sfl.policies.mss.MSSPolicy`). Where the supplement is silent the
presets follow the MSS authors' code (``map_planner``); ``docs/mss.md`` lists each choice.

Pieces: :class:`~torchrl_sfl.modules.uvfa.UVFANetwork` wrapped as a ``QValueActor``,
:class:`~torchrl_sfl.objectives.goal_dqn.GoalDQNLoss` (``DQNLoss`` with the authors' target
clamp and forward term) with a hard target update, a
:class:`~torchrl.data.TensorDictReplayBuffer` with
:class:`~torchrl_sfl.transforms.her.HERTransform`, a torchrl ``Collector`` over the env with
``InitTracker`` + ``TensorDictPrimer`` carrying each episode's training goals.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.objectives import HardUpdate

from torchrl_sfl.agents._validation import BOOL, FLOAT, INT, STR, CrossRule, Rule, described, validate
from torchrl_sfl.agents.finite import check_finite
from torchrl_sfl.landmarks.fps import farthest_point_sampling
from torchrl_sfl.modules.uvfa import UVFANetwork, make_uvfa_actor
from torchrl_sfl.objectives.goal_dqn import GoalDQNLoss
from torchrl_sfl.policies.mss import PLANNER_RULES, MSSPlanner, MSSPolicy
from torchrl_sfl.transforms.her import ExactGoalReward, HERTransform

__all__ = ["FPS_SPACES", "MSSConfig", "MSS_PRESETS", "MSS_RULES", "MSS_CROSS_RULES", "MSSTrainer", "make_mss_env",
           "make_mss_loss", "make_mss_planner", "make_mss_policy", "mss_train_env", "select_mss_landmarks",
           "refresh_mss_landmarks", "evaluate_mss"]


@dataclass(frozen=True)
class MSSConfig:
    """MSS hyperparameters. The first block is supplement table 8; the rest are ours.

    Use the presets :meth:`fourroom` / :meth:`multiroom` (or ``MSS_PRESETS[name]``) and
    ``dataclasses.replace(cfg, ...)`` to change a field. Every field is checked against its
    rule in :data:`MSS_RULES` (and :data:`MSS_CROSS_RULES`); a bad value raises ``ValueError``
    naming the field, the value and what is allowed.
    """

    # --- supplement table 8 (MiniGrid columns)
    lr: float = described(1e-4, "Adam learning rate of the UVFA")
    batch_size: int = described(256, "HER-relabelled transitions per DQN step")
    buffer_size: int = described(100_000, "replay buffer capacity in transitions")
    gamma: float = described(0.99, "discount of the UVFA Q(s, g)")
    target_update_interval: int = described(50, "DQN steps between copies to the target network")
    clip_threshold: float = described(-3.0, "UVFA values below this are no graph edge (clipped distances)")
    max_landmarks: int = described(10, "landmarks chosen by farthest point sampling")
    her_future_limit: int = described(10, "HER relabels with goals at most this many steps ahead")
    eps_plan: float = described(0.75, "training: probability of acting on the plan to the planner goal (else on the "
                                          "exploration goal)")
    eps_explore: float = described(0.1, "training: epsilon-greedy probability when acting on the exploration goal")
    eps_eval: float = described(0.1, "epsilon-greedy probability of the evaluation policy")
    # --- not given by the paper: the MSS authors' code (map_planner); docs/mss.md, "Departures",
    # lists each with its evidence
    eps_plan_act: float = described(0.2, "epsilon-greedy probability of the planner steps' actions (the MSS "
                                    "authors' DQN agent, --eps 0.2; 0: greedy)")
    target_clamp: bool = described(True, "clamp the TD target to [-1/(1-gamma), 0] (the MSS authors' agents)")
    forward_coef: float = described(0.5, "weight of the forward term Q(s, s', a)^2 (the MSS authors' DQN agent: "
                                    "0.5; 0: none)")
    planner_rule: str = described("map_planner", "'map_planner' (reserve clip, penalised edges, sampled waypoint) "
                                  "or 'ours' (hard clip, the shortest path's next "
                                  "landmark)")
    planner_heat: float = described(0.9, "inverse temperature of the sampled waypoint's softmax (map_planner)")
    fps_space: str = described("raw", "FPS over 'raw' observations (the MSS authors' code) or the UVFA's "
                               "'features'")
    train_terminate_on_goal: bool = described(False, "end a training episode on the evaluation goal (the MSS "
                                              "authors' code: no, episodes run their full length)")
    # --- not given by the paper: our choices
    her_relabel_ratio: float = described(0.8, "fraction of sampled transitions relabelled by HER (MSS/HER code: "
                                         "replay_k = 4 -> 1 - 1/(1+4))")
    landmark_pool_size: int = described(1000, "random replay subset for FPS and the exploration goals")
    landmark_interval: int = described(1000, "env steps between landmark and graph refreshes")
    warmup_steps: int = described(1000, "uniform random actions before the first refresh")
    frames_per_batch: int = described(16, "collector batch in env steps; one replay extend per batch")
    updates_per_step: float = described(0.25, "gradient updates per env step after the warm-up")
    loss_function: str = described("l2", "DQN loss: 'l2', 'l1' or 'smooth_l1'")
    grad_clip: float = described(10.0, "gradient-norm clip of the UVFA")
    feature_dim: int = described(64, "size of the UVFA encoder's features")
    hidden: int = described(512, "hidden width of the UVFA head")
    reach_distance: float = described(1.0, "UVFA distance at which a landmark counts as reached")

    def __post_init__(self) -> None:
        validate(self, MSS_RULES, MSS_CROSS_RULES)

    @classmethod
    def fourroom(cls, **overrides) -> "MSSConfig":
        """Table 8, FourRoom column: batch 256, clip -3, 10 landmarks, HER limit 10, eps_eval 0.1."""
        return cls(**overrides)

    @classmethod
    def multiroom(cls, **overrides) -> "MSSConfig":
        """Table 8, MultiRoom column: batch 128, clip -5, 30 landmarks, HER limit 20, eps_eval 0.05."""
        return cls(**{**_MULTIROOM, **overrides})

    @classmethod
    def preset(cls, name: str, **overrides) -> "MSSConfig":
        """A named preset of :data:`MSS_PRESETS` with optional field overrides.

        Example:
            >>> MSSConfig.preset("fourroom-legacy").planner_rule
            'ours'
        """
        if name not in _PRESET_FIELDS:
            raise ValueError(f"unknown MSS preset {name!r}; choose one of {sorted(_PRESET_FIELDS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"unknown MSSConfig fields {bad}; see MSSConfig for the fields")
        return cls(**{**_PRESET_FIELDS[name], **overrides})


#: table 8's MultiRoom column
_MULTIROOM = dict(batch_size=128, clip_threshold=-5.0, max_landmarks=30, her_future_limit=20, eps_eval=0.05)
#: the rules of the MSS rows measured on 2026-12-15 (docs/results.md): greedy planner steps, no
#: target clamp and no forward term, a hard clip with a deterministic waypoint, FPS over the UVFA's
#: features, training episodes ending on the evaluation goal
_LEGACY = dict(eps_plan_act=0.0, target_clamp=False, forward_coef=0.0, planner_rule="ours",
               fps_space="features", train_terminate_on_goal=True)
_PRESET_FIELDS: dict[str, dict] = {
    "fourroom": {},
    "multiroom": dict(_MULTIROOM),
    "fourroom-legacy": dict(_LEGACY),
    "multiroom-legacy": dict(_MULTIROOM, **_LEGACY),
}



#: the spaces FPS can run in: raw observations (the MSS authors' code) or the UVFA encoder's features
FPS_SPACES = ("raw", "features")


def _prob(v: float) -> bool:
    return 0.0 <= v <= 1.0


#: One rule per :class:`MSSConfig` field: accepted kinds, range and what to write instead
#: (``tests/test_config_validation.py`` checks that every field has one).
MSS_RULES: dict[str, Rule] = {
    "lr": Rule((FLOAT,), lambda v: v > 0, "a learning rate > 0, e.g. 1e-4"),
    "batch_size": Rule((INT,), lambda v: v >= 1, "a number of transitions >= 1"),
    "buffer_size": Rule((INT,), lambda v: v >= 1, "a number of transitions >= batch_size={c.batch_size}"),
    "gamma": Rule((FLOAT,), lambda v: 0.0 < v < 1.0, "a discount with 0 < gamma < 1, e.g. 0.99"),
    "target_update_interval": Rule((INT,), lambda v: v >= 1, "a number of updates >= 1 between target copies"),
    "clip_threshold": Rule((FLOAT,), lambda v: v < 0, "a Q-value threshold < 0, e.g. -3"),
    "max_landmarks": Rule((INT,), lambda v: v >= 1, "a number of landmarks >= 1"),
    "her_future_limit": Rule((INT,), lambda v: v >= 1, "a number of steps >= 1"),
    "eps_plan": Rule((FLOAT,), _prob, "a probability in [0, 1]"),
    "eps_explore": Rule((FLOAT,), _prob, "a probability in [0, 1]"),
    "eps_eval": Rule((FLOAT,), _prob, "a probability in [0, 1]"),
    "her_relabel_ratio": Rule((FLOAT,), _prob, "a fraction in [0, 1]"),
    "landmark_pool_size": Rule((INT,), lambda v: v >= 1, "a number of states >= max_landmarks={c.max_landmarks}"),
    "landmark_interval": Rule((INT,), lambda v: v >= 1, "a number of env steps >= 1"),
    "warmup_steps": Rule((INT,), lambda v: v >= 0, "a number of env steps >= 0"),
    "frames_per_batch": Rule((INT,), lambda v: v >= 1, "a number of env steps >= 1"),
    "updates_per_step": Rule((FLOAT,), lambda v: v >= 0, "a number of updates per env step >= 0"),
    "loss_function": Rule((STR,), lambda v: v in ("l2", "l1", "smooth_l1"), "'l2', 'l1' or 'smooth_l1'"),
    "grad_clip": Rule((FLOAT,), lambda v: v > 0, "a gradient-norm bound > 0"),
    "feature_dim": Rule((INT,), lambda v: v >= 1, "a number of features >= 1"),
    "hidden": Rule((INT,), lambda v: v >= 1, "a layer width >= 1"),
    "reach_distance": Rule((FLOAT,), lambda v: v >= 0, "a UVFA distance >= 0"),
    "eps_plan_act": Rule((FLOAT,), _prob, "a probability in [0, 1] (0: greedy planner steps)"),
    "target_clamp": Rule((BOOL,), None, "True or False"),
    "forward_coef": Rule((FLOAT,), lambda v: v >= 0, "a weight >= 0 (0: no forward term), e.g. 0.5"),
    "planner_rule": Rule((STR,), lambda v: v in PLANNER_RULES, "one of " + ", ".join(map(repr, PLANNER_RULES))),
    "planner_heat": Rule((FLOAT,), lambda v: v > 0, "an inverse temperature > 0, e.g. 0.9"),
    "fps_space": Rule((STR,), lambda v: v in FPS_SPACES, "one of " + ", ".join(map(repr, FPS_SPACES))),
    "train_terminate_on_goal": Rule((BOOL,), None, "True or False"),
}

#: Rules between :class:`MSSConfig` fields, checked once every field passes its own rule.
MSS_CROSS_RULES: tuple[CrossRule, ...] = (
    CrossRule("buffer_size", lambda c: c.buffer_size >= c.batch_size, ">= batch_size={c.batch_size}"),
    CrossRule("landmark_pool_size", lambda c: c.landmark_pool_size >= c.max_landmarks,
              ">= max_landmarks={c.max_landmarks}"),
)

#: named presets: table 8's two columns with the MSS authors' rules where the paper is silent
#: (``fourroom``, ``multiroom``), and the same columns with the rules of the rows measured on
#: 2026-12-15 (``*-legacy``), kept for the comparison in docs/mss.md
MSS_PRESETS: dict[str, MSSConfig] = {name: MSSConfig.preset(name) for name in _PRESET_FIELDS}


def make_mss_env(env: EnvBase) -> TransformedEnv:
    """Add what the training policy needs: ``InitTracker`` and primers for the per-episode goals."""
    pix = env.observation_spec["pixels"]
    return TransformedEnv(
        env,
        Compose(
            InitTracker(),
            TensorDictPrimer(mss_plan_goal=pix.clone(), mss_explore_goal=pix.clone()),
        ),
    )


def make_mss_loss(actor, config: MSSConfig) -> GoalDQNLoss:
    """The UVFA's DQN loss of ``config``: MSE TD on the relabelled goal ``"mss_goal"``, a delayed
    target, and (per the config) the target clamp and the forward term."""
    return GoalDQNLoss(
        actor, gamma=config.gamma, target_clamp=config.target_clamp, forward_coef=config.forward_coef,
        goal_key="mss_goal", loss_function=config.loss_function, delay_value=True,
        action_space="categorical",
    )


def make_mss_planner(config: MSSConfig, obs_shape: tuple[int, ...]) -> MSSPlanner:
    """The landmark planner of ``config`` (clip, capacity, rule)."""
    return MSSPlanner(
        config.max_landmarks, obs_shape, clip=config.clip_threshold, reach_distance=config.reach_distance,
        rule=config.planner_rule, heat=config.planner_heat,
    )


def make_mss_policy(uvfa: UVFANetwork, planner: MSSPlanner, config: MSSConfig) -> MSSPolicy:
    """The training / evaluation policy of ``config`` (its four epsilons)."""
    return MSSPolicy(
        uvfa, planner, eps_plan=config.eps_plan, eps_explore=config.eps_explore, eps_eval=config.eps_eval,
        eps_plan_act=config.eps_plan_act,
    )


def mss_train_env(env_fn: Callable[[], EnvBase], config: MSSConfig) -> EnvBase:
    """``env_fn()`` with the config's ``train_terminate_on_goal`` applied (``MiniGridGoalEnv``'s
    ``terminate_on_goal``): MSS trains on its own goals, so by default a training episode does
    not end on the evaluation goal.

    Raises:
        ValueError: ``train_terminate_on_goal=False`` for an env without ``terminate_on_goal``.
    """
    env = env_fn()
    if hasattr(env, "terminate_on_goal"):
        env.terminate_on_goal = bool(config.train_terminate_on_goal)
    elif not config.train_terminate_on_goal:
        raise ValueError(f"train_terminate_on_goal=False needs an env with a terminate_on_goal attribute "
                         f"(MiniGridGoalEnv); {type(env).__name__} has none: set train_terminate_on_goal=True")
    return env


@torch.no_grad()
def select_mss_landmarks(pool: torch.Tensor, uvfa: UVFANetwork, config: MSSConfig, *, start_index: int) -> torch.Tensor:
    """Indices of ``config.max_landmarks`` landmarks among ``pool`` by farthest point sampling,
    over the raw observations (``fps_space="raw"``, the MSS authors' code) or the UVFA encoder's
    features (``"features"``), from ``start_index``.

    Example:
        >>> import torch
        >>> cfg = MSSConfig.fourroom(max_landmarks=2)
        >>> pool = torch.zeros(3, 9, 9, 3, dtype=torch.uint8)
        >>> pool[1, 0, 0, 0], pool[2, 0, 0, 0] = 1, 9
        >>> select_mss_landmarks(pool, UVFANetwork(9), cfg, start_index=0).tolist()
        [0, 2]
    """
    points = pool.flatten(1).float() if config.fps_space == "raw" else uvfa.encode(pool)
    return farthest_point_sampling(points, config.max_landmarks, start_index=start_index)


@torch.no_grad()
def refresh_mss_landmarks(rb, uvfa: UVFANetwork, planner: MSSPlanner, policy: MSSPolicy, config: MSSConfig) -> None:
    """Draw ``landmark_pool_size`` random replay states, choose the landmarks among them
    (:func:`select_mss_landmarks`, random first point), rebuild the planner's graph, and make
    the pool the policy's exploration goals."""
    n = len(rb)
    if n == 0:
        return
    k = min(config.landmark_pool_size, n)
    pool = rb.storage[:].get(("next", "pixels"))[torch.randperm(n)[:k]]
    start = int(torch.randint(k, ()))
    chosen = select_mss_landmarks(pool, uvfa, config, start_index=start)
    planner.build(pool[chosen], uvfa)  # pairwise clipped UVFA distances + shortest paths
    policy.set_goal_pool(pool)  # exploration goals: random stored states


class MSSTrainer:
    """Train and evaluate MSS on a goal-conditioned env with ``"pixels"`` observations.

    Args:
        env_fn: callable returning a fresh env (e.g. ``lambda: MiniGridGoalEnv(layout="fourroom")``).
        config: an :class:`MSSConfig` (see :data:`MSS_PRESETS`).

    Keyword Args:
        seed: seeds torch and the env.

    Example:
        >>> from torchrl_sfl.envs import MiniGridGoalEnv
        >>> import dataclasses
        >>> cfg = dataclasses.replace(MSSConfig.fourroom(), warmup_steps=32, batch_size=16,
        ...                           landmark_interval=32, landmark_pool_size=32)
        >>> tr = MSSTrainer(lambda: MiniGridGoalEnv(layout="fourroom"), cfg, seed=0)
        >>> log = tr.train(64, progress=False)
        >>> log["env_steps"], tr.planner.n > 0
        (64, True)
    """

    #: collected entries not written to the replay buffer (never read by DQN, HER or the
    #: landmark refresh; each is one observation per row)
    REPLAY_EXCLUDE: tuple = (
        "goal_pixels", ("next", "goal_pixels"),
        "mss_plan_goal", ("next", "mss_plan_goal"),
        "mss_explore_goal", ("next", "mss_explore_goal"),
    )

    def __init__(self, env_fn: Callable[[], EnvBase], config: MSSConfig, *, seed: int = 0) -> None:
        if not isinstance(config, MSSConfig):
            raise ValueError(f"config must be an MSSConfig (see MSS_PRESETS); got {type(config)}")
        self.cfg = config
        self.seed = int(seed)
        torch.manual_seed(self.seed)
        self.env_fn = env_fn
        probe = env_fn()
        pix_shape = tuple(probe.observation_spec["pixels"].shape)
        self.num_actions = int(probe.action_spec.space.n)
        if pix_shape[0] != pix_shape[1]:
            raise ValueError(f"expected square (W, H, C) pixels, got {pix_shape}")
        self.obs_shape = pix_shape
        self.uvfa = UVFANetwork(
            pix_shape[0], num_actions=self.num_actions, feature_dim=config.feature_dim,
            hidden=config.hidden,
        )
        self.actor = make_uvfa_actor(self.uvfa, goal_key="mss_goal")
        self.loss = make_mss_loss(self.actor, config)
        self.target_updater = HardUpdate(
            self.loss, value_network_update_interval=config.target_update_interval
        )
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=config.lr)
        self.planner = make_mss_planner(config, pix_shape)
        self.policy = make_mss_policy(self.uvfa, self.planner, config)
        self.rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(config.buffer_size), batch_size=config.batch_size
        )
        self.her = HERTransform(
            ExactGoalReward(obs_ndim=len(pix_shape)), storage=self.rb.storage,
            strategy="future", future_limit=config.her_future_limit,
            relabel_ratio=config.her_relabel_ratio, observation_key="pixels",
            goal_key="mss_goal",
        )
        self.rb.append_transform(self.her)
        self.env_steps = 0
        self.updates = 0
        self._next_refresh = config.warmup_steps
        self._traj_offset = 0
        #: cells visited during training (from the env's ground-truth "agent_pos"; metrics)
        self.visited_cells: set[tuple[int, int]] = set()

    # ------------------------------------------------------------- pieces
    @torch.no_grad()
    def refresh_landmarks(self) -> None:
        """FPS over a random replay subset (:func:`refresh_mss_landmarks`): the graph and goal pool."""
        n = len(self.rb)
        if n == 0:
            return
        refresh_mss_landmarks(self.rb, self.uvfa, self.planner, self.policy, self.cfg)

    def update(self) -> dict[str, float]:
        """One DQN + HER gradient step on a sampled batch.

        Raises:
            NonFiniteError: the loss or its gradient norm is not finite; the step is not taken.
        """
        batch = self.rb.sample()
        terms = self.loss(batch)
        loss = sum(v for k, v in terms.items() if k.startswith("loss"))
        check_finite("loss", loss, frames=self.env_steps, what="MSS training")
        self.optim.zero_grad()
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.grad_clip)
        check_finite("gradient of loss", gn, frames=self.env_steps, what="MSS training")
        self.optim.step()
        self.target_updater.step()
        self.updates += 1
        out = {"loss": float(loss.detach())}
        if "loss_forward" in terms.keys():
            out["loss_forward"] = float(terms["loss_forward"].detach())
        out.update(grad_norm=float(gn), her_success_frac=float((batch["next", "reward"] == 0).float().mean()))
        return out

    # ------------------------------------------------------------- loops
    def train(
        self,
        total_steps: int,
        *,
        progress: bool = True,
        logger=None,
        log_interval: int = 1000,
        time_budget_s: float | None = None,
    ) -> dict:
        """Collect ``total_steps`` env steps with the training policy and learn.

        Args:
            total_steps: env steps to collect (rounded up to ``frames_per_batch``).

        Keyword Args:
            progress: show a tqdm progress bar.
            logger: optional torchrl logger (``log_scalar(name, value, step)``).
            log_interval: env steps between logged scalars.
            time_budget_s: stop early once this much wall time is spent.

        Returns:
            dict with ``env_steps``, ``updates``, ``wall_s``, last logged scalars.
        """
        if total_steps < 1:
            raise ValueError(f"total_steps={total_steps} must be >= 1")
        fpb = self.cfg.frames_per_batch
        total = -(-int(total_steps) // fpb) * fpb
        env = make_mss_env(mss_train_env(self.env_fn, self.cfg))
        env.set_seed(self.seed)
        self.policy.train()
        collector = Collector(env, self.policy, frames_per_batch=fpb, total_frames=total)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc="MSS train", unit="step")
        t0 = time.perf_counter()
        run = {"debt": 0.0, "stats": {}, "next_log": log_interval, "episodes": 0, "successes": 0, "max_traj": -1}
        for batch in collector:
            n = self._store_batch(batch, run)
            self._learn_from_batch(n, run)
            if bar is not None:
                bar.update(n)
                if run["stats"]:
                    bar.set_postfix(loss=f"{run['stats']['loss']:.3f}", lm=self.planner.n)
            if logger is not None and self.env_steps >= run["next_log"]:
                self._log_scalars(logger, run)
                run["next_log"] += log_interval
            if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
                break
        collector.shutdown()
        self._traj_offset += run["max_traj"] + 1
        if bar is not None:
            bar.close()
        self.refresh_landmarks()
        return {
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_s": time.perf_counter() - t0,
            "train_episodes": run["episodes"],
            "cells_visited": len(self.visited_cells),
            **run["stats"],
        }

    def _store_batch(self, batch, run: dict) -> int:
        """Write a collected batch to the replay and count its episodes; returns its steps."""
        flat = batch.reshape(-1)
        # traj ids restart with every collector: offset them so that episodes of
        # successive train() calls never share an id (HER groups rows by it)
        traj = flat.get(("collector", "traj_ids"))
        run["max_traj"] = max(run["max_traj"], int(traj.max()))
        flat.set(("collector", "traj_ids"), traj + self._traj_offset)
        # store what learning and HER read; the policy's per-episode goals and the env
        # goal (observation-sized, never read from replay) stay out of the buffer
        self.rb.extend(flat.exclude(*self.REPLAY_EXCLUDE))
        n = flat.shape[0]
        self.env_steps += n
        done = flat["next", "done"].reshape(-1)
        run["episodes"] += int(done.sum())
        if ("next", "agent_pos") in flat.keys(True):  # ground truth, metrics only
            for x, y in flat["next", "agent_pos"].reshape(-1, 2).tolist():
                self.visited_cells.add((x, y))
        run["successes"] += int((flat["next", "success"].reshape(-1) & done).sum())
        return n

    def _learn_from_batch(self, n: int, run: dict) -> None:
        """Refresh the landmarks on schedule and take the gradient steps ``n`` env steps owe."""
        cfg = self.cfg
        if self.env_steps >= self._next_refresh:
            self.refresh_landmarks()
            self._next_refresh = self.env_steps + cfg.landmark_interval
        if self.env_steps > cfg.warmup_steps and len(self.rb) >= cfg.batch_size:
            run["debt"] += n * cfg.updates_per_step
            while run["debt"] >= 1:
                run["stats"] = self.update()
                run["debt"] -= 1

    def _log_scalars(self, logger, run: dict) -> None:
        step = self.env_steps
        for k, v in run["stats"].items():
            logger.log_scalar(f"train/{k}", v, step=step)
        logger.log_scalar("train/episodes", run["episodes"], step=step)
        logger.log_scalar("train/env_goal_successes", run["successes"], step=step)
        logger.log_scalar("train/landmarks", self.planner.n, step=step)
        logger.log_scalar("train/cells_visited", len(self.visited_cells), step=step)

    def evaluate(self, env: EnvBase, **kwargs) -> torch.Tensor:
        """:func:`evaluate_mss` with this trainer's policy."""
        return evaluate_mss(self.policy, env, **kwargs)


@torch.no_grad()
def evaluate_mss(
    policy: MSSPolicy,
    env: EnvBase,
    *,
    episodes: int = 100,
    start_pose=None,
    goal_pos=None,
    max_steps: int | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """Run ``episodes`` evaluation episodes (planner + ``eps_eval``-greedy) from a fixed task.

    Args:
        policy: the MSS policy (switched to eval mode for the call).
        env: a :class:`~torchrl_sfl.envs.MiniGridGoalEnv` (uses ``reset_tensordict``).

    Keyword Args:
        episodes: number of episodes (100 in the paper).
        start_pose: ``[x, y, dir]``; ``None`` takes the env default.
        goal_pos: ``[x, y]``; ``None`` takes the env default.
        max_steps: step budget (the env's episode limit by default).
        seed: torch seed of the epsilon draws.

    Returns:
        ``(episodes,)`` bool tensor of successes.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    was_training = policy.training
    policy.eval()
    budget = int(max_steps or getattr(env, "max_steps", 100))
    torch.manual_seed(seed)
    out = torch.zeros(episodes, dtype=torch.bool)
    for e in range(episodes):
        td0 = env.reset(env.reset_tensordict(start=start_pose, goal=goal_pos))
        roll = env.rollout(budget, policy, tensordict=td0, auto_reset=False, break_when_any_done=True)
        out[e] = bool(roll["next", "success"].any())
    policy.train(was_training)
    return out
