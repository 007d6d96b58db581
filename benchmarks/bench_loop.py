"""Throughput of the whole SFL training loop for each preset, and where the time goes.

For a preset, runs :class:`~torchrl_sfl.agents.SFLTrainer` (the preset's ``num_envs`` envs in
a ``SerialEnv``, collection with the frontier-exploration policy, the learner, graph upkeep)
after a warm-up that fills the replay past ``init_random_frames`` and seeds the graph, so that
every measured batch also learns. Timers wrap

* ``policy``: the policy forward (encoder, SF net, localisation, frontier logic);
* ``learner``: the learner steps (``learn``) and the replay ``sample`` the loop does once per
  collected batch;
* ``graph``: the graph upkeep (``update_graph``: candidates, additions, SF refresh, edges);
* ``replay``: the replay ``extend``;
* ``env``: the rest of the loop (engine or MiniGrid steps, transforms, ``SerialEnv`` and
  collector bookkeeping).

``--phase``: ``learning`` measures the loop as the preset starts (the encoder still learns
its features, so each learner step encodes its batch); ``frozen`` sets ``feature_train_frames``
to half the warm-up, so that the measured batches read features cached once per replay entry,
as the presets do after ``feature_train_frames`` (MiniGrid: the second half of a run);
``both`` (the default) measures each.

In the same run, the same envs are collected with uniform random actions through the same
``Collector`` with no learning (``random collection``): the loop's speed is reported as a
ratio to it, which is what stays comparable on a noisy machine.

Presets (``--preset``): ``minigrid-fourroom``, ``minigrid-multiroom`` (3 rooms),
``vizdoom-cpu-fixed`` and ``vizdoom-cpu-random`` (generated 5x5 maze, grayscale 80x60, the
``cpu`` encoder) and the paper-scale ``vizdoom-fixed`` / ``vizdoom-random`` (RGB 160x120,
ResNet-18 encoder, 2048-d features; the trainer runs on the CPU, so these are slow here).
``all`` runs the four CPU presets one after the other.

Usage (heavy: wrap in the lock):
    flock /tmp/heavy.lock python benchmarks/bench_loop.py --preset all --json runs/bench_loop.json
    python benchmarks/bench_loop.py --preset vizdoom-cpu-fixed --frames 12288
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
CPU_PRESETS = ("minigrid-fourroom", "minigrid-multiroom", "vizdoom-cpu-fixed", "vizdoom-cpu-random")
PRESETS = CPU_PRESETS + ("vizdoom-fixed", "vizdoom-random")
PARTS = ("policy", "learner", "graph", "replay")


def make_setup(preset: str, *, seed: int):
    """``(env_fn, encoder, num_actions, overrides)`` for a preset (the examples' envs)."""
    if preset.startswith("minigrid"):
        from torchrl_sfl.envs.minigrid import MiniGridGoalEnv
        from torchrl_sfl.modules.encoders import MiniGridEncoder

        if preset == "minigrid-multiroom":
            env_fn = functools.partial(MiniGridGoalEnv, layout="multiroom", num_rooms=3, layout_seed=seed,
                                       terminate_on_goal=False)
        else:
            env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom")
        probe = env_fn()
        grid = tuple(probe.observation_spec["pixels"].shape)[0]
        probe.close()
        return env_fn, (lambda cfg: MiniGridEncoder(grid_size=grid, feature_dim=cfg.feature_dim)), \
            MiniGridGoalEnv.num_actions, {}
    from torchrl_sfl.envs.vizdoom import make_vizdoom_env
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    paper = not preset.startswith("vizdoom-cpu")
    env_kwargs = dict(grayscale=not paper, downsample=1 if paper else 2, random_start=preset.endswith("random"),
                      maze_kwargs=dict(rows=5, cols=5, seed=0))
    env_fn = functools.partial(make_vizdoom_env, init_tracker=False, seed=seed, **env_kwargs)
    return env_fn, (lambda cfg: ViZDoomEncoder.preset("paper" if paper else "cpu")), 7, {}


def random_collection_fps(env_fn, num_envs: int, frames: int, seed: int) -> float:
    """Env steps per second of uniform random actions through a ``Collector`` (no learning)."""
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    env = SerialEnv(num_envs, env_fn) if num_envs > 1 else env_fn()
    env.set_seed(seed)
    per_batch = 16 * num_envs
    collector = Collector(env, None, frames_per_batch=per_batch, total_frames=-1)
    try:
        it = iter(collector)
        next(it)  # warm-up batch
        t, n = time.perf_counter(), 0
        while n < frames:
            next(it)
            n += per_batch
        return n / (time.perf_counter() - t)
    finally:
        collector.shutdown()
        env.close(raise_if_closed=False)


def bench(preset: str, *, frames: int, warmup: int, seed: int, phase: str = "learning") -> dict:
    """One preset's loop speed, its time shares and the random-collection ratio."""
    from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules

    env_fn, make_encoder, num_actions, extra = make_setup(preset, seed=seed)
    timers = dict.fromkeys(PARTS, 0.0)
    counts = {"learn": 0}

    class TimedTrainer(SFLTrainer):
        def learn(self, sample=None):
            t = time.perf_counter()
            out = super().learn(sample)
            timers["learner"] += time.perf_counter() - t
            counts["learn"] += 1
            return out

        def sample(self, num_batches=1):
            t = time.perf_counter()
            out = super().sample(num_batches)
            timers["learner"] += time.perf_counter() - t
            return out

        def update_graph(self, batch):
            t = time.perf_counter()
            super().update_graph(batch)
            timers["graph"] += time.perf_counter() - t

    def config(total: int) -> SFLConfig:
        base = SFLConfig.preset(preset)
        over = dict(extra)
        if phase == "frozen":
            over["feature_train_frames"] = warmup // 2
        return SFLConfig.preset(preset, total_frames=total, seed=seed,
                                init_random_frames=min(base.init_random_frames, warmup // 2), **over)

    cfg = config(warmup)
    encoder = make_encoder(cfg)
    obs_shape = tuple(encoder.obs_shape) if hasattr(encoder, "obs_shape") else None
    if obs_shape is None:
        probe = env_fn()
        obs_shape = tuple(probe.observation_spec["pixels"].shape)
        probe.close()
    sf_model, graph, policy, _ = build_sfl_modules(cfg, encoder=encoder, obs_shape=obs_shape,
                                                   num_actions=num_actions)
    fwd = policy.forward

    def timed_forward(td):
        t = time.perf_counter()
        out = fwd(td)
        timers["policy"] += time.perf_counter() - t
        return out

    policy.forward = timed_forward
    trainer = TimedTrainer(cfg, env_fn=env_fn, sf_model=sf_model, graph=graph, policy=policy, progress=False,
                           stop_on_signals=False)
    ext = trainer.replay.extend

    def timed_extend(data):
        t = time.perf_counter()
        out = ext(data)
        timers["replay"] += time.perf_counter() - t
        return out

    trainer.replay.extend = timed_extend
    trainer.train()  # warm-up: replay past init_random_frames, graph seeded, learning on
    for k in timers:
        timers[k] = 0.0
    counts["learn"] = 0
    trainer.config = config(warmup + frames)
    t = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - t
    measured = trainer.frames - warmup
    share = {k: v / wall for k, v in timers.items()}
    share["env"] = 1.0 - sum(share.values())
    rand_fps = random_collection_fps(env_fn, cfg.num_envs, max(2048, measured // 4), seed)
    loop_fps = measured / wall
    return {
        "preset": preset,
        "phase": phase,
        "num_envs": cfg.num_envs,
        "frames": measured,
        "wall_s": round(wall, 2),
        "loop_steps_per_s": round(loop_fps, 1),
        "random_collection_steps_per_s": round(rand_fps, 1),
        "ratio_to_random": round(loop_fps / rand_fps, 3),
        "learner_steps": counts["learn"],
        "ms_per_learner_step": round(timers["learner"] / max(counts["learn"], 1) * 1e3, 2),
        "ms_per_policy_call": round(timers["policy"] / (measured / cfg.num_envs) * 1e3, 3),
        "share": {k: round(v, 3) for k, v in share.items()},
        # each part as the collection time it costs: its share of the loop times loop / random speed
        "cost_in_random_collections": {k: round(v * rand_fps / loop_fps, 3) for k, v in share.items()},
        "landmarks": int(trainer.graph.num_landmarks),
    }


def render(results: list[dict]) -> str:
    """A markdown table of :func:`bench` results."""
    lines = [
        "| preset | features | envs | loop steps/s | random collection steps/s | ratio "
        "| env | policy | learner | graph | replay |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r["share"]
        lines.append(
            f"| {r['preset']} | {r['phase']} | {r['num_envs']} | {r['loop_steps_per_s']:.0f} "
            f"| {r['random_collection_steps_per_s']:.0f}"
            f" | {r['ratio_to_random']:.2f} | " + " | ".join(f"{100 * s[k]:.0f} %" for k in ("env",) + PARTS) + " |"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="all", choices=("all",) + PRESETS)
    p.add_argument("--frames", type=int, default=8192, help="measured env steps (after the warm-up)")
    p.add_argument("--warmup", type=int, default=4096, help="env steps before measuring")
    p.add_argument("--phase", default="both", choices=("learning", "frozen", "both"),
                   help="measure while the encoder learns, after it is frozen, or both")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    presets = CPU_PRESETS if args.preset == "all" else (args.preset,)
    results = []
    phases = ("learning", "frozen") if args.phase == "both" else (args.phase,)
    for preset in presets:
        for phase in phases:
            r = bench(preset, frames=args.frames, warmup=args.warmup, seed=args.seed, phase=phase)
            print(json.dumps(r), flush=True)
            results.append(r)
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s)",
        "git": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip(),
        "command": "python benchmarks/bench_loop.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    print(render(results))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    return results


if __name__ == "__main__":
    main()
