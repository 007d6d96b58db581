"""Time the SFL learner (SF + time-contrastive steps) on MiniGrid: the trainer against the
per-step form it replaced.

Builds ``SFLTrainer`` with the ``minigrid-multiroom`` preset (MultiRoom-3, or ``--layout
fourroom``), fills the replay with ``--fill`` frames of its own frontier-policy collection (no
learning), then times the learner steps of one collected batch (``frames_per_batch //
frames_per_update`` steps, 32 in MultiRoom), in both phases of the preset:

* **feature training** (before ``feature_train_frames``): a TCL step and an SF step per
  learner step;
* **frozen encoder** (after it): an SF step per learner step.

Two variants, interleaved in one process (1 torch thread):

* ``per step``: one ``SliceSampler`` call per learner step and each loss encoding its own
  frames (the trainer before commit "learner: one sampler call per batch, ...");
* ``trainer``: ``SFLTrainer.sample(n)`` once per batch, then ``SFLTrainer.learn`` on each
  minibatch: one shared encoder pass for both losses during feature training, the cached
  features of the frozen encoder after it.

    python benchmarks/bench_sfl_learner.py --rounds 5

Prints milliseconds per learner step (median of ``--rounds`` rounds, each one batch's steps)
and the ratios.
"""

from __future__ import annotations

import argparse
import functools
import platform
import statistics
import time

import torch

from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layout", default="multiroom", choices=["multiroom", "fourroom"])
    p.add_argument("--num-rooms", type=int, default=3)
    p.add_argument("--fill", type=int, default=4096, help="frames collected into the replay first")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    if args.layout == "multiroom":
        env_fn = functools.partial(MiniGridGoalEnv, layout="multiroom", num_rooms=args.num_rooms,
                                   layout_seed=args.seed, terminate_on_goal=False)
        preset = "minigrid-multiroom"
    else:
        env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom")
        preset = "minigrid-fourroom"
    probe = env_fn()
    shape = tuple(probe.observation_spec["pixels"].shape)
    probe.close()
    cfg = SFLConfig.preset(preset, total_frames=args.fill, init_random_frames=10**9, seed=args.seed)
    sf_model, graph, policy, _ = build_sfl_modules(
        cfg, encoder=MiniGridEncoder(grid_size=shape[0], feature_dim=cfg.feature_dim), obs_shape=shape,
        num_actions=MiniGridGoalEnv.num_actions)
    tr = SFLTrainer(cfg, env_fn=env_fn, sf_model=sf_model, graph=graph, policy=policy, progress=False)
    tr.train()  # collection only: init_random_frames is never reached
    n = max(1, cfg.frames_per_batch // cfg.frames_per_update)
    T = cfg.slice_len

    def per_step(train_features: bool) -> None:
        # the learner before this change: a sampler call per step, each loss encodes its frames
        for _ in range(n):
            s = tr.replay.sample(batch_size=cfg.batch_size).reshape(-1, T)
            if train_features:
                tr.feature_step(s)  # no features key: the loss encodes its frames
            tr.sf_step(s)

    def trainer(train_features: bool) -> None:
        mb = tr.sample(n)
        for i in range(n):
            tr.learn(mb[i])

    phases = {"feature training": 0, "frozen encoder": cfg.feature_train_frames}
    times = {(ph, v): [] for ph in phases for v in ("per step", "trainer")}
    for r in range(args.rounds + 1):  # round 0 is a warm-up
        for ph, frames in phases.items():
            tr.frames = frames
            train_features = frames < cfg.feature_train_frames
            if train_features:
                tr._feature_cache = None
            elif tr._feature_cache is None:
                tr._build_feature_cache()  # as the trainer does once, at the freeze
            for name, fn in (("per step", per_step), ("trainer", trainer)):
                t0 = time.perf_counter()
                fn(train_features)
                if r:
                    times[(ph, name)].append(1e3 * (time.perf_counter() - t0) / n)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.layout}{'-' + str(args.num_rooms) if args.layout == 'multiroom' else ''}, preset {preset}: "
          f"{n} learner steps per collected batch, batch {cfg.batch_size} ({cfg.batch_size // T} slices x {T}), "
          f"replay {len(tr.replay)} frames; median of {args.rounds} rounds; 1 torch thread; "
          f"{platform.python_version()}, torch {torch.__version__}")
    out = {}
    for ph in phases:
        a, b = med[(ph, "per step")], med[(ph, "trainer")]
        out[ph] = {"per_step_ms": a, "trainer_ms": b, "ratio": a / b}
        print(f"  {ph}: per step {a:.2f} ms, trainer {b:.2f} ms per learner step, ratio {a / b:.2f}x")
    # the whole run at the preset's split of the two phases
    base = SFLConfig.preset(preset)
    w = min(base.feature_train_frames or base.total_frames, base.total_frames) / base.total_frames
    a = w * med[("feature training", "per step")] + (1 - w) * med[("frozen encoder", "per step")]
    b = w * med[("feature training", "trainer")] + (1 - w) * med[("frozen encoder", "trainer")]
    out["preset_mix"] = {"per_step_ms": a, "trainer_ms": b, "ratio": a / b, "feature_share": w}
    print(f"  at the preset's split ({w:.0%} of the frames with feature training): "
          f"{a:.2f} ms against {b:.2f} ms, ratio {a / b:.2f}x")
    return out


if __name__ == "__main__":
    main()
