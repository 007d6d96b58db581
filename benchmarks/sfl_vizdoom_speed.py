"""Throughput of the whole SFL ViZDoom training loop (CPU preset) and where the time goes.

Runs ``SFLTrainer`` with the ``vizdoom-cpu-<protocol>`` preset (8 envs in a SerialEnv, 4x80x60
grayscale stacks, collection with the frontier policy, TCL + SF updates, graph upkeep) on a
generated maze, after a warm-up that fills the replay past ``init_random_frames`` so that every
measured batch also learns. Timers wrap the policy forward (encoder + SF net + localisation +
frontier logic, per step of the 8 envs), the learner steps (``learn``, with the replay
``sample`` that the loop does once per collected batch), the graph upkeep
(``update_graph``) and the replay ``extend``; "env + collector" is the rest of the loop
(engine steps, CatFrames, SerialEnv and collector bookkeeping). A second measurement steps
the same 8-env SerialEnv with random actions and no policy, for reference.

Usage (heavy: wrap in the lock):
    flock /tmp/heavy.lock python benchmarks/sfl_vizdoom_speed.py --frames 12288 --warmup 4096
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import subprocess
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=12_288, help="measured env steps (after warm-up)")
    p.add_argument("--warmup", type=int, default=4_096, help="env steps before measuring")
    p.add_argument("--protocol", default="fixed", choices=["fixed", "random"])
    p.add_argument("--maze", default="5x5")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the result here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules
    from torchrl_sfl.envs.vizdoom import make_vizdoom_env  # the example's env: 4-frame and goal stacks
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    rows, cols = (int(v) for v in args.maze.split("x"))
    env_kwargs = dict(grayscale=True, downsample=2, random_start=args.protocol == "random",
                      maze_kwargs=dict(rows=rows, cols=cols, seed=0))
    preset = f"vizdoom-cpu-{args.protocol}"
    timers = {"policy": 0.0, "learn": 0.0, "sample": 0.0, "graph": 0.0, "replay": 0.0}
    counts = {"learn": 0}

    class TimedTrainer(SFLTrainer):
        def learn(self, sample=None):
            t = time.perf_counter()
            out = super().learn(sample)
            timers["learn"] += time.perf_counter() - t
            counts["learn"] += 1
            return out

        def sample(self, num_batches=1):  # one call per collected batch, for all its learner steps
            t = time.perf_counter()
            out = super().sample(num_batches)
            timers["sample"] += time.perf_counter() - t
            return out

        def update_graph(self, batch):
            t = time.perf_counter()
            super().update_graph(batch)
            timers["graph"] += time.perf_counter() - t

    def run(total: int, warm: int):
        encoder = ViZDoomEncoder.preset("cpu")
        cfg = SFLConfig.preset(preset, total_frames=warm, seed=args.seed, init_random_frames=min(2_000, warm))
        sf_model, graph, policy, _ = build_sfl_modules(cfg, encoder=encoder, obs_shape=encoder.obs_shape, num_actions=7)
        fwd = policy.forward

        def timed_forward(td):
            t = time.perf_counter()
            out = fwd(td)
            timers["policy"] += time.perf_counter() - t
            return out

        policy.forward = timed_forward
        env_fn = functools.partial(make_vizdoom_env, init_tracker=False, seed=args.seed, **env_kwargs)
        trainer = TimedTrainer(cfg, env_fn=env_fn,
                               sf_model=sf_model, graph=graph, policy=policy, progress=False)
        ext = trainer.replay.extend

        def timed_extend(data):
            t = time.perf_counter()
            out = ext(data)
            timers["replay"] += time.perf_counter() - t
            return out

        trainer.replay.extend = timed_extend
        trainer.train()  # warm-up: replay filled, graph seeded, learning on
        for k in timers:
            timers[k] = 0.0
        counts["learn"] = 0
        trainer.config = SFLConfig.preset(preset, total_frames=warm + total, seed=args.seed,
                                          init_random_frames=min(2_000, warm))
        t = time.perf_counter()
        trainer.train()
        wall = time.perf_counter() - t
        return trainer, wall

    trainer, wall = run(args.frames, args.warmup)
    frames = args.frames
    rest = wall - sum(timers.values())
    breakdown = {k: round(v / wall * 100, 1) for k, v in timers.items()}
    breakdown["env_collector"] = round(rest / wall * 100, 1)

    # reference: the same 8-env SerialEnv stepped with random actions, no policy
    from torchrl.envs import SerialEnv

    env = SerialEnv(8, functools.partial(make_vizdoom_env, init_tracker=False, seed=args.seed, **env_kwargs))
    env.set_seed(args.seed)
    td = env.reset()
    n = max(64, frames // 8 // 4)
    t = time.perf_counter()
    for _ in range(n):
        td = env.rand_step(td)
        td = td["next"]  # noqa: PLW2901 - step_mdp without the copy of every key
    env_fps = 8 * n / (time.perf_counter() - t)
    env.close()

    result = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s)",
        "git": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip(),
        "preset": preset,
        "frames": frames,
        "wall_s": round(wall, 2),
        "env_steps_per_s": round(frames / wall, 1),
        "learner_steps": counts["learn"],
        # the replay sampling is part of a learner step's cost (done once per batch since c403807)
        "ms_per_learner_step": round((timers["learn"] + timers["sample"]) / max(counts["learn"], 1) * 1e3, 2),
        "ms_per_policy_call_8_envs": round(timers["policy"] / (frames / 8) * 1e3, 3),
        "time_share_percent": breakdown,
        "landmarks": int(trainer.graph.num_landmarks),
        "serial_env_random_steps_per_s": round(env_fps, 1),
    }
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
