r"""Collection speed of the SFL collector policy in process against TorchRL's ``RayCollector``.

The policy is the MiniGrid recipe's ``FrontierExplorationPolicy`` (``SFLConfig`` preset
``minigrid-fourroom``, ``MiniGridEncoder``, :func:`~torchrl_sfl.agents.build.build_sfl_modules`)
on FourRoom, its graph seeded with ``--landmarks`` landmarks taken from collected observations
and a chain of edges between them (:func:`seed_graph`), so that every step localises and plans.
Both paths run the same policy on the same graph with the same ``--frames-per-batch``:

* ``in-process``: TorchRL's single-process ``Collector`` over a ``SerialEnv`` of ``--envs``
  envs with ``InitTracker`` and the policy's primer, as ``SFLTrainer`` builds it
  (``SFLTrainer.make_env``, ``_start_collector``);
* ``ray``: ``torchrl.collectors.distributed.RayCollector`` (``sync=True``) with 2 remote
  workers (a local Ray instance, ``num_cpus=2``, one CPU per worker), each a ``Collector``
  over a ``SerialEnv`` of ``--envs / 2`` envs; each batch is the two workers' halves stacked.

After each batch both call ``update_policy_weights_`` as the trainer does (in process it is a
no-op; in Ray it ships the policy's parameters and buffers, the graph included, to both
workers), timed apart as ``sync_s`` (per batch). Ray's start-up (``ray.init``, the two actors
and their collectors, the first weight sync) and one warm-up batch per path are not timed with
collection; the start-up is reported as ``ray_startup_s``. Ray starts once; each of
``--repeats`` rounds then collects ``--frames`` env steps with each path, the order
alternating, and the results are medians over rounds: ``steps_per_s`` per path (weight syncs
included) and ``ratio`` (Ray / in-process, the median of the per-round ratios). Ray is shut
down at the end (also on errors).

A Ray weight sync ships every parameter and buffer of the policy as ``TensorDict.from_module``
lists them (about 2.8 MB for this preset): the graph twice (as ``graph`` and as
``localizer.graph``), each with its 4096-observation candidate buffer ``cand_obs`` (1 MB),
which the workers do not need.

Ray is an optional extra (``pip install 'torchrl-sfl[ray]'``). Keep the cores free of other
work while measuring: each Ray worker takes one.

Usage (about 2-3 minutes on 2 free cores, Ray's start-up included):
    python benchmarks/bench_ray_collection.py --envs 8 --frames 20000 --frames-per-batch 128 --repeats 3 \
        --json runs/bench_ray_collection.json
    nice -n 19 python benchmarks/bench_ray_collection.py --envs 2 --frames 400 --frames-per-batch 100 --repeats 1
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, EnvBase, InitTracker, SerialEnv, TransformedEnv

from torchrl_sfl.agents import SFLConfig
from torchrl_sfl.agents.build import build_sfl_modules
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder
from torchrl_sfl.policies.frontier import FrontierExplorationPolicy

ROOT = Path(__file__).resolve().parents[1]
PRESET = "minigrid-fourroom"
WORKERS = 2
#: per-path results kept (medians over rounds); ``localised`` / ``planning``: fractions of steps
#: with a landmark / a planned target landmark
KEYS = ("steps_per_s", "sync_s", "localised", "planning")


def make_policy(seed: int = 0) -> FrontierExplorationPolicy:
    """The MiniGrid recipe's train policy for FourRoom (seeded weights, empty graph)."""
    torch.manual_seed(seed)
    config = SFLConfig.preset(PRESET)
    probe = MiniGridGoalEnv(layout="fourroom")
    obs_shape = tuple(probe.observation_spec["pixels"].shape)
    probe.close()
    encoder = MiniGridEncoder(grid_size=obs_shape[0], feature_dim=config.feature_dim)
    _, _, policy, _ = build_sfl_modules(config, encoder=encoder, obs_shape=obs_shape,
                                        num_actions=MiniGridGoalEnv.num_actions)
    return policy


def make_env(num_envs: int, seed: int = 0) -> EnvBase:
    """``num_envs`` FourRoom envs (train episodes run on over the goal, as the recipe's) in a
    ``SerialEnv`` with ``InitTracker`` and the policy's primer, as ``SFLTrainer.make_env``.

    Module level (and picklable through ``functools.partial``): the Ray workers call it."""
    config = SFLConfig.preset(PRESET)
    env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom", terminate_on_goal=config.train_terminate_on_goal)
    base = SerialEnv(num_envs, env_fn) if num_envs > 1 else env_fn()
    env = TransformedEnv(base, Compose(InitTracker(), make_policy().make_primer()))
    env.set_seed(seed)
    return env


def seed_graph(policy: FrontierExplorationPolicy, obs: torch.Tensor, landmarks: int) -> dict:
    """Add ``landmarks`` distinct observations of ``obs`` to the policy's graph with a chain of
    edges between consecutive ones (recorded transitions, then a rebuild), so that the policy
    localises and plans on it. Returns the graph's landmark and edge counts."""
    g = policy.graph
    flat = obs.reshape(obs.shape[0], -1)
    uniq = torch.unique(flat, dim=0)
    pick = uniq[torch.linspace(0, uniq.shape[0] - 1, min(landmarks, uniq.shape[0])).long()]
    pick = pick.reshape(-1, *obs.shape[1:])
    with torch.no_grad():
        slots = g.add(pick, policy.localizer.sf_model.state_sf(pick))
    src, dst = slots[:-1], slots[1:]
    for _ in range(5):  # chain edges seen 5 times each way
        g.record(landmark=torch.cat([dst, src]), localized=torch.ones(2 * src.numel(), dtype=torch.bool),
                 transition_from=torch.cat([src, dst]))
    g.record(landmark=slots[2:], localized=torch.ones(slots.numel() - 2, dtype=torch.bool),
             transition_from=slots[:-2])  # skip links seen once: below the median, not edges
    g.rebuild()
    hops = g.next_hop[slots][:, slots]
    return {"landmarks": int(g.num_landmarks), "reachable_pairs": int((hops >= 0).sum()) - slots.numel()}


def timed_batches(it, collector, sync: Callable[[], None], batches: int) -> dict:
    """Collect ``batches`` batches from ``it``, each followed by a weight sync; wall seconds of
    the whole and of the syncs, and the frames collected."""
    sync_s, frames, acting, planning = [], 0, 0, 0
    t0 = time.perf_counter()
    for _ in range(batches):
        batch = next(it)
        frames += batch.numel()
        acting += int((batch["landmark"] >= 0).sum())
        planning += int((batch["sfl_target"] >= 0).sum())
        t1 = time.perf_counter()
        sync()
        sync_s.append(time.perf_counter() - t1)
    total = time.perf_counter() - t0
    return {"seconds": total, "frames": frames, "steps_per_s": frames / total,
            "sync_s": statistics.median(sync_s), "sync_total_s": sum(sync_s),
            "localised": acting / frames, "planning": planning / frames}


def ray_init_config() -> dict:
    """A local Ray instance of 2 CPUs whose workers import this checkout (as the tests' Ray run)."""
    path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    return {"address": "local", "num_cpus": WORKERS, "include_dashboard": False, "log_to_driver": False,
            "runtime_env": {"env_vars": {"PYTHONPATH": path}}}


def run(args: argparse.Namespace) -> dict:
    try:
        import ray
        from torchrl.collectors.distributed import RayCollector
    except ImportError:
        sys.exit("bench_ray_collection needs Ray: pip install 'torchrl-sfl[ray]'")
    if args.envs % WORKERS or args.frames_per_batch % args.envs:
        sys.exit(f"--envs must be a multiple of {WORKERS} and --frames-per-batch a multiple of --envs")
    torch.set_num_threads(args.threads)
    fpb = args.frames_per_batch
    batches = max(1, args.frames // fpb)
    policy = make_policy(args.seed)

    # in-process collector, as SFLTrainer builds it; its first batch seeds the graph
    env = make_env(args.envs, args.seed)
    local = Collector(env, policy, frames_per_batch=fpb, total_frames=-1)
    ray_collector = None
    try:
        local_it = iter(local)
        first = next(local_it)
        graph = seed_graph(policy, first["pixels"].reshape(-1, *first["pixels"].shape[2:]), args.landmarks)
        local.update_policy_weights_()

        t0 = time.perf_counter()
        ray_collector = RayCollector(
            [functools.partial(make_env, args.envs // WORKERS, args.seed + w) for w in range(WORKERS)], policy,
            frames_per_batch=fpb, total_frames=fpb * (1 + 2 * batches * args.repeats), sync=True,
            ray_init_config=ray_init_config(), remote_configs={"num_cpus": 1},
        )
        ray_collector.update_policy_weights_(policy)  # sets up the weight sync (and ships the seeded graph)
        startup = time.perf_counter() - t0
        ray_it = iter(ray_collector)
        t0 = time.perf_counter()
        warm = next(ray_it)  # warm-up batch (the workers' first policy calls)
        warmup_s = time.perf_counter() - t0
        if warm.shape[0] != WORKERS or warm.numel() != fpb:  # the workers' [envs / 2, T] halves, stacked
            raise AssertionError(f"Ray batch of shape {tuple(warm.shape)}")
        if not (warm["landmark"] >= 0).all():
            raise AssertionError("the Ray workers do not localise on the seeded graph")
        next(local_it)  # in-process warm-up with the seeded graph

        paths = {
            "in-process": (local_it, local, local.update_policy_weights_),
            "ray": (ray_it, ray_collector, functools.partial(ray_collector.update_policy_weights_, policy)),
        }
        rounds = []
        for r in range(args.repeats):
            order = ("in-process", "ray") if r % 2 == 0 else ("ray", "in-process")
            res = {name: timed_batches(*paths[name], batches) for name in order}
            res["ratio"] = res["ray"]["steps_per_s"] / res["in-process"]["steps_per_s"]
            print(json.dumps({"round": r, **res}), flush=True)
            rounds.append(res)
    finally:
        if ray_collector is not None:
            ray_collector.shutdown()
        local.shutdown()
        if ray.is_initialized():
            ray.shutdown()

    def med(path: str, key: str) -> float:
        return statistics.median(x[path][key] for x in rounds)

    return {
        "envs": args.envs, "workers": WORKERS, "envs_per_worker": args.envs // WORKERS,
        "frames_per_batch": fpb, "frames_per_path": batches * fpb, "repeats": args.repeats,
        "threads": args.threads, "graph": graph,
        "in_process": {k: med("in-process", k) for k in KEYS},
        "ray": {k: med("ray", k) for k in KEYS},
        "ratio": statistics.median(x["ratio"] for x in rounds),
        "ray_startup_s": startup, "ray_warmup_batch_s": warmup_s,
        "rounds": rounds,
        "torch": torch.__version__, "ray_version": ray.__version__, "machine": platform.machine(),
        "processor": platform.processor(), "cpus": os.cpu_count(), "date": datetime.date.today().isoformat(),
    }


def render(res: dict) -> str:
    ip, ry = res["in_process"], res["ray"]
    return "\n".join([
        f"{res['envs']} envs ({res['workers']} Ray workers x {res['envs_per_worker']}), "
        f"{res['frames_per_batch']} frames/batch, {res['frames_per_path']} frames per path, "
        f"median of {res['repeats']}; graph {res['graph']['landmarks']} landmarks, "
        f"{res['graph']['reachable_pairs']} reachable pairs",
        f"  in-process: {ip['steps_per_s']:8.0f} steps/s  weight sync {ip['sync_s'] * 1e3:7.3f} ms/batch  "
        f"planning {ip['planning']:.0%} of steps",
        f"  ray       : {ry['steps_per_s']:8.0f} steps/s  weight sync {ry['sync_s'] * 1e3:7.3f} ms/batch  "
        f"planning {ry['planning']:.0%} of steps",
        f"  ratio ray/in-process: {res['ratio']:.2f}   Ray start-up {res['ray_startup_s']:.1f} s "
        f"(+ warm-up batch {res['ray_warmup_batch_s']:.2f} s)",
    ])


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=8,
                   help="envs in all (a SerialEnv of them in process; half of them per Ray worker)")
    p.add_argument("--frames", type=int, default=20_000, help="timed env steps per path and round")
    p.add_argument("--frames-per-batch", type=int, default=128, help="env steps per batch (a multiple of --envs)")
    p.add_argument("--repeats", type=int, default=3, help="rounds (the results are their medians)")
    p.add_argument("--landmarks", type=int, default=12, help="landmarks seeded into the policy's graph")
    p.add_argument("--threads", type=int, default=1, help="torch threads of this process")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the result here")
    args = p.parse_args(argv)
    res = run(args)
    print(render(res))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
