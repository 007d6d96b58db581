"""MSS (Mapping State Space) on MiniGrid, CleanRL style: the whole agent in one file.

Supplement C.6 / table 8 of Hoang et al. (2021): a UVFA Q(s, g) trained with DQN + HER
(reward 0 when the next state is the goal exactly, else -1), landmarks by farthest point
sampling over a random replay subset in the UVFA's feature space, a graph of clipped UVFA
distances, and a planner-driven epsilon-greedy policy. Evaluation follows the paper's
MiniGrid protocol: fixed start and goal (given as the goal observation), 100 episodes,
the training episode limit as budget.

Run (about 3 minutes on a 2-core CPU):

    python examples/mss_minigrid.py --layout fourroom --total-steps 30000 --seed 0
    python examples/mss_minigrid.py --layout multiroom --num-rooms 2 --seed 0

Outputs: a tqdm progress bar, a CSV log (torchrl CSVLogger) under ``--log-dir`` and a final
success table (mean +- SE over the seeds run, here one).
"""

from __future__ import annotations

import argparse
import functools
import time

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from torchrl_sfl.agents.finite import check_finite
from torchrl_sfl.agents.mss import MSS_PRESETS, make_mss_env
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation import Evaluator, Task, aggregate
from torchrl_sfl.landmarks.fps import farthest_point_sampling
from torchrl_sfl.modules.uvfa import UVFANetwork, make_uvfa_actor
from torchrl_sfl.policies.mss import MSSPlanner, MSSPolicy
from torchrl_sfl.transforms.her import ExactGoalReward, HERTransform


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--layout", choices=["fourroom", "multiroom"], default="fourroom")
    p.add_argument("--num-rooms", type=int, default=2, help="MultiRoom rooms (2..8)")
    p.add_argument("--seed", type=int, default=0, help="torch seed; MultiRoom layout_seed too")
    p.add_argument("--total-steps", type=int, default=30_000)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--log-dir", default="runs/mss_minigrid")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = p.parse_args(argv)
    try:
        check_args(args)
    except ValueError as e:
        p.error(str(e))  # exit 2 with the usage line, before any env is made
    return args


def check_args(args: argparse.Namespace) -> None:
    """Refuse bad flags before any env is made (a negative ``--total-steps`` would make the
    collector run without end).

    Raises:
        ValueError: the first bad flag, named with its value and what is allowed.
    """
    for flag, value, low in (("--total-steps", args.total_steps, 1), ("--eval-episodes", args.eval_episodes, 1),
                             ("--threads", args.threads, 1), ("--seed", args.seed, 0)):
        if value < low:
            raise ValueError(f"{flag} {value}: must be >= {low}")
    if args.layout == "multiroom" and not 2 <= args.num_rooms <= 8:
        raise ValueError(f"--num-rooms {args.num_rooms}: MultiRoom takes 2..8 rooms")


@torch.no_grad()
def refresh_mss_landmarks(rb, uvfa, planner, policy, cfg) -> None:
    """FPS in UVFA feature space over a random subset of replay states."""
    n = len(rb)
    k = min(cfg.landmark_pool_size, n)
    pool = rb.storage[:].get(("next", "pixels"))[torch.randperm(n)[:k]]
    chosen = farthest_point_sampling(uvfa.encode(pool), cfg.max_landmarks,
                                     start_index=int(torch.randint(k, ())))
    planner.build(pool[chosen], uvfa)  # pairwise clipped UVFA distances + shortest paths
    policy.set_goal_pool(pool)  # exploration goals: random stored states


def dqn_update(rb, loss_fn, optim, target_update, cfg, steps: int = 0) -> dict:
    """One DQN step on a HER-relabelled batch; returns its figures. A non-finite loss or
    gradient norm stops training (NonFiniteError, naming it and the env step) before the step."""
    sample = rb.sample()  # HER-relabelled batch
    loss = loss_fn(sample)["loss"]
    check_finite("loss", loss, frames=steps, what="MSS training")
    optim.zero_grad()
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), cfg.grad_clip)
    check_finite("gradient of loss", norm, frames=steps, what="MSS training")
    optim.step()
    target_update.step()
    return {"loss": loss.item(), "her_reached_frac": (sample["next", "reward"] == 0).float().mean().item()}


def log_train(logger, stats: dict, episodes: int, updates: int, steps: int) -> None:
    for k, v in stats.items():
        logger.log_scalar(f"train/{k}", v, step=steps)
    logger.log_scalar("train/episodes", episodes, step=steps)
    logger.log_scalar("train/updates", updates, step=steps)


def evaluate_and_report(make_env, policy, planner, logger, args, name, steps, updates, train_s) -> None:
    """The paper's evaluation protocol and a printed success table."""
    # fixed start and goal observation, --eval-episodes episodes (100 in the paper)
    eval_env = make_env()
    task = Task(start=list(eval_env.default_start_pose), goal=list(eval_env.default_goal_pos),
                budget=eval_env.max_steps, difficulty=name)
    policy.eval()
    result = Evaluator(eval_env, [task], episodes_per_task=args.eval_episodes).run(policy, seed=args.seed)
    table = aggregate([result])
    logger.log_scalar("eval/success_rate", result.success_rate, step=steps)
    print(f"\nMSS {name}, seed {args.seed}: {steps} env steps, {updates} updates, "
          f"train {train_s:.0f} s, landmarks {planner.n}")
    print(table.to_markdown())



def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    # ---- environment and hyperparameters (table 8 preset)
    if args.layout == "fourroom":
        cfg = MSS_PRESETS["fourroom"]

        def make_env():
            return MiniGridGoalEnv(layout="fourroom")
    else:
        cfg = MSS_PRESETS["multiroom"]

        def make_env():
            return MiniGridGoalEnv(layout="multiroom", num_rooms=args.num_rooms, layout_seed=args.seed)

    probe = make_env()
    obs_shape = tuple(probe.observation_spec["pixels"].shape)
    name = args.layout if args.layout == "fourroom" else f"multiroom{args.num_rooms}"
    logger = CSVLogger(exp_name=f"mss_{name}_seed{args.seed}", log_dir=args.log_dir)

    # ---- UVFA Q(s, g) and DQN loss with a hard-updated target network
    uvfa = UVFANetwork(obs_shape[0], num_actions=probe.num_actions, hidden=cfg.hidden)
    actor = make_uvfa_actor(uvfa, goal_key="mss_goal")  # trained on the behaviour goal
    loss_fn = DQNLoss(actor, loss_function=cfg.loss_function, delay_value=True,
                      action_space="categorical")
    loss_fn.make_value_estimator(gamma=cfg.gamma)
    target_update = HardUpdate(loss_fn, value_network_update_interval=cfg.target_update_interval)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.lr)

    # ---- replay buffer with HER: future goals <= her_future_limit steps ahead, same trajectory
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    rb.append_transform(HERTransform(
        ExactGoalReward(obs_ndim=3), storage=rb.storage, strategy="future",
        future_limit=cfg.her_future_limit, relabel_ratio=cfg.her_relabel_ratio,
        observation_key="pixels", goal_key="mss_goal",
    ))

    # ---- landmarks, planner and the MSS policy
    planner = MSSPlanner(cfg.max_landmarks, obs_shape, clip=cfg.clip_threshold,
                         reach_distance=cfg.reach_distance)
    policy = MSSPolicy(uvfa, planner, eps_plan=cfg.eps_plan, eps_explore=cfg.eps_explore,
                       eps_eval=cfg.eps_eval)

    refresh_landmarks = functools.partial(refresh_mss_landmarks, rb, uvfa, planner, policy, cfg)

    # ---- training loop
    env = make_mss_env(make_env())  # InitTracker + primers for the per-episode goals
    env.set_seed(args.seed)
    collector = Collector(env, policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=args.total_steps)
    steps, updates, debt, next_refresh, next_log = 0, 0, 0.0, cfg.warmup_steps, 1000
    episodes, t0, stats = 0, time.perf_counter(), {}
    bar = tqdm(total=args.total_steps, desc=f"MSS {name}", unit="step")
    for batch in collector:
        flat = batch.reshape(-1)
        rb.extend(flat)
        steps += flat.shape[0]
        episodes += int(flat["next", "done"].sum())
        if steps >= next_refresh:
            refresh_landmarks()
            next_refresh = steps + cfg.landmark_interval
        if steps > cfg.warmup_steps and len(rb) >= cfg.batch_size:
            debt += flat.shape[0] * cfg.updates_per_step
            while debt >= 1:
                stats = dqn_update(rb, loss_fn, optim, target_update, cfg, steps)
                updates, debt = updates + 1, debt - 1
        bar.update(flat.shape[0])
        if stats:
            bar.set_postfix(loss=f"{stats['loss']:.3f}", landmarks=planner.n)
        if steps >= next_log:
            log_train(logger, stats, episodes, updates, steps)
            next_log += 1000
    bar.close()
    collector.shutdown()
    refresh_landmarks()
    train_s = time.perf_counter() - t0

    evaluate_and_report(make_env, policy, planner, logger, args, name, steps, updates, train_s)

if __name__ == "__main__":
    main()
