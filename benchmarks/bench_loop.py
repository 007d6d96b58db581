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
``Collector`` with no learning (``random collection``), one batch of it after every measured
batch of the loop, so that both see the same machine load: the loop's speed is reported as a
ratio to it (``ratio_to_random``), which is what stays comparable on a noisy machine. The
loop's clock runs from the first batch to the last (the start of its envs and collector and
their shutdown are not counted) and stops while a random batch is collected.
``cpu_ratio_to_random`` is the same ratio in thread CPU time of this process (the load of other
processes does not enter it); it is given for MiniGrid only, whose envs run in this thread
(ViZDoom's engine is another process).

``--num-envs N [N ...]`` runs each preset with those numbers of envs (``frames_per_batch =
16 N``: 16 steps of every env per batch, as the presets' 8 envs and 128 frames); with more than
one, the table gains the fitted exponents ``k`` of ``time per vectorised step ~ N^k`` for the
whole loop, random collection and each part.

Presets (``--preset``): ``minigrid-fourroom``, ``minigrid-multiroom`` (3 rooms),
``vizdoom-cpu-fixed`` and ``vizdoom-cpu-random`` (generated 5x5 maze, grayscale 80x60, the
``cpu`` encoder) and the paper-scale ``vizdoom-fixed`` / ``vizdoom-random`` (RGB 160x120,
ResNet-18 encoder, 2048-d features; the trainer runs on the CPU, so these are slow here).
``all`` runs the four CPU presets one after the other. ``--stack-encoding`` runs the loop as it
was before frame sharing: every stack encoded whole, the replay in a plain ``LazyTensorStorage``
(the features and replay contents are the same; the time is not). ``--phase both`` measures the phases a
preset goes through: ``frozen`` only where it freezes its encoder (the MiniGrid presets; the
ViZDoom presets train it throughout).

Usage (heavy: wrap in the lock):
    flock /tmp/heavy.lock python benchmarks/bench_loop.py --preset all --json runs/bench_loop.json
    python benchmarks/bench_loop.py --preset vizdoom-cpu-fixed --frames 12288
    flock /tmp/heavy.lock python benchmarks/bench_loop.py --preset all --num-envs 4 8 16
"""

from __future__ import annotations

import argparse
import contextlib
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


def make_setup(preset: str, *, seed: int, encoder: str = "pretrained"):
    """``(env_fn, encoder, num_actions, overrides)`` for a preset (the examples' envs).

    ``encoder`` (the ``vizdoom-cpu-*`` presets only): ``"pretrained"``, the frozen encoder of
    the shipped weights with the fixed-feature agent settings, as ``examples/sfl_vizdoom.py``
    runs these presets by default; ``"cpu"``, the CPU encoder learned online."""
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
    if not paper and encoder == "pretrained":
        from torchrl_sfl.agents.config import FIXED_FEATURE_AGENT_SETTINGS
        from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings
        from torchrl_sfl.pretraining import FrozenStackEncoder
        from torchrl_sfl.pretraining.weights import shipped_weights

        weights = shipped_weights()
        env_kwargs, *_ = vizdoom_env_settings(protocol="random" if preset.endswith("random") else "fixed",
                                              preset=preset, encoder="pretrained", encoder_weights=weights)
        env_fn = functools.partial(make_vizdoom_env, init_tracker=False, seed=seed, **env_kwargs)
        frozen = FrozenStackEncoder.from_file(weights, frame_stack=4)
        extra = dict(FIXED_FEATURE_AGENT_SETTINGS, feature_train_frames=0, feature_dim=frozen.feature_dim)
        return env_fn, (lambda cfg: frozen), 7, extra
    if encoder not in ("pretrained", "cpu"):
        raise ValueError(f"--encoder {encoder!r}: use 'pretrained' or 'cpu'")
    env_kwargs = dict(grayscale=not paper, downsample=1 if paper else 2, random_start=preset.endswith("random"),
                      maze_kwargs=dict(rows=5, cols=5, seed=0))
    env_fn = functools.partial(make_vizdoom_env, init_tracker=False, seed=seed, **env_kwargs)
    return env_fn, (lambda cfg: ViZDoomEncoder.preset("paper" if paper else "cpu")), 7, {}


def uses_pretrained(preset: str, encoder: str) -> bool:
    """Whether a preset runs here with the frozen pretrained encoder (:func:`make_setup`)."""
    return preset.startswith("vizdoom-cpu") and encoder == "pretrained"


def encoder_label(preset: str, encoder: str) -> str:
    """The encoder a preset runs with here, for the result rows.

    Example:
        >>> encoder_label("vizdoom-cpu-fixed", "pretrained"), encoder_label("vizdoom-cpu-fixed", "cpu")
        ('pretrained', 'cpu')
        >>> encoder_label("vizdoom-random", "pretrained"), encoder_label("minigrid-fourroom", "pretrained")
        ('paper', 'minigrid')
    """
    if uses_pretrained(preset, encoder):
        return "pretrained"
    if preset.startswith("vizdoom"):
        return "cpu" if preset.startswith("vizdoom-cpu") else "paper"
    return "minigrid"


class RandomCollection:
    """Uniform random actions through a ``Collector`` (no learning) on ``num_envs`` envs of
    ``env_fn``, one batch of ``frames_per_batch`` frames per :meth:`batch` call (the first one,
    which resets the envs, is collected when it starts and not timed)."""

    def __init__(self, env_fn, num_envs: int, frames_per_batch: int, seed: int) -> None:
        from torchrl.collectors import Collector
        from torchrl.envs import SerialEnv

        self.env = SerialEnv(num_envs, env_fn) if num_envs > 1 else env_fn()
        self.env.set_seed(seed)
        self.collector = Collector(self.env, None, frames_per_batch=frames_per_batch, total_frames=-1)
        self.frames, self.wall, self.cpu = 0, 0.0, 0.0
        self.env_step = time_env_steps(self.collector)
        self._it = iter(self.collector)
        next(self._it)  # warm-up batch
        self.env_step[0] = 0.0

    def batch(self) -> None:
        t, c = time.perf_counter(), time.thread_time()
        data = next(self._it)
        self.wall += time.perf_counter() - t
        self.cpu += time.thread_time() - c
        self.frames += data.numel()

    def close(self) -> None:
        self.collector.shutdown()
        self.env.close(raise_if_closed=False)


def time_env_steps(collector) -> list[float]:
    """Time the env steps of ``collector`` (``step_and_maybe_reset``: the env, its transforms,
    ``step_mdp``): returns the one-element list their seconds are summed in."""
    env, seconds = collector.env, [0.0]
    step = env.step_and_maybe_reset

    def timed_step(td):
        t = time.perf_counter()
        out = step(td)
        seconds[0] += time.perf_counter() - t
        return out

    env.step_and_maybe_reset = timed_step
    return seconds


def freezes_encoder(preset: str) -> bool:
    """Whether a preset freezes its encoder partway (so that it runs a ``frozen`` phase)."""
    from torchrl_sfl.agents import SFLConfig

    return bool(SFLConfig.preset(preset).feature_train_frames)


def bench(preset: str, *, frames: int, warmup: int, seed: int, phase: str = "learning",
          num_envs: int | None = None, encoder: str = "pretrained") -> dict:
    """One preset's loop speed, its time shares and the random-collection ratio.

    ``num_envs``: that many envs and ``frames_per_batch = 16 * num_envs`` (``None``: the preset's).
    ``encoder``: see :func:`make_setup` (phase ``"fixed"`` with the pretrained encoder).
    """
    from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules

    env_fn, make_encoder, num_actions, extra = make_setup(preset, seed=seed, encoder=encoder)
    timers = dict.fromkeys(PARTS, 0.0)
    cpu_timers = dict.fromkeys(PARTS, 0.0)  # thread CPU time of each part
    counts = {"learn": 0}
    clock = {"measuring": False, "wall": 0.0, "cpu": 0.0, "t": 0.0, "c": 0.0}
    random: list[RandomCollection] = []
    env_step: list[list[float]] = []  # seconds in the loop's env steps (time_env_steps)

    def timed(part, fn, *args):
        t, c = time.perf_counter(), time.thread_time()
        out = fn(*args)
        timers[part] += time.perf_counter() - t
        cpu_timers[part] += time.thread_time() - c
        return out

    class TimedTrainer(SFLTrainer):
        def learn(self, sample=None):
            counts["learn"] += 1
            return timed("learner", super().learn, sample)

        def sample(self, num_batches=1):
            return timed("learner", super().sample, num_batches)

        def update_graph(self, batch):
            timed("graph", super().update_graph, batch)

        def _start_collector(self, remaining):
            out = super()._start_collector(remaining)
            if clock["measuring"]:  # the loop's clock starts once its envs and collector are up
                env_step[:] = [time_env_steps(out[0])]
                for k in timers:
                    timers[k] = cpu_timers[k] = 0.0
                counts["learn"] = 0
                clock["t"], clock["c"] = time.perf_counter(), time.thread_time()
            return out

        def _after_batch(self, batch, stats, frames0, t0, bar):
            super()._after_batch(batch, stats, frames0, t0, bar)
            if clock["measuring"]:  # stop the loop's clock, collect a random batch, restart it
                clock["wall"] += time.perf_counter() - clock["t"]
                clock["cpu"] += time.thread_time() - clock["c"]
                random[0].batch()
                clock["t"], clock["c"] = time.perf_counter(), time.thread_time()

    def config(total: int) -> SFLConfig:
        base = SFLConfig.preset(preset)
        over = dict(extra)
        if phase == "frozen" and "feature_train_frames" not in over:
            over["feature_train_frames"] = warmup // 2
        if num_envs is not None:
            over.update(num_envs=num_envs, frames_per_batch=16 * num_envs)
        return SFLConfig.preset(preset, total_frames=total, seed=seed,
                                init_random_frames=min(base.init_random_frames, warmup // 2), **over)

    cfg = config(warmup)
    module = make_encoder(cfg)
    obs_shape = tuple(module.obs_shape) if hasattr(module, "obs_shape") else None
    if obs_shape is None:
        probe = env_fn()
        obs_shape = tuple(probe.observation_spec["pixels"].shape)
        probe.close()
    sf_model, graph, policy, _ = build_sfl_modules(cfg, encoder=module, obs_shape=obs_shape,
                                                   num_actions=num_actions)
    fwd = policy.forward
    policy.forward = lambda td: timed("policy", fwd, td)
    trainer = TimedTrainer(cfg, env_fn=env_fn, sf_model=sf_model, graph=graph, policy=policy, progress=False,
                           stop_on_signals=False)
    ext = trainer.replay.extend
    trainer.replay.extend = lambda data: timed("replay", ext, data)
    trainer.train()  # warm-up: replay past init_random_frames, graph seeded, learning on
    random.append(RandomCollection(env_fn, cfg.num_envs, cfg.frames_per_batch, seed))
    try:
        trainer.config = config(warmup + frames)
        clock["measuring"] = True
        trainer.train()
        clock["measuring"] = False
    finally:
        random[0].close()
    wall, rand = clock["wall"], random[0]
    measured = trainer.frames - warmup
    share = {k: v / wall for k, v in timers.items()}
    share["env"] = 1.0 - sum(share.values())
    rand_fps = rand.frames / rand.wall
    loop_fps = measured / wall
    in_process = preset.startswith("minigrid")  # ViZDoom's engine runs in another process
    steps = measured / cfg.num_envs  # vectorised steps (one step of every env)
    return {
        "preset": preset,
        "encoder": encoder_label(preset, encoder),
        "phase": phase,
        "num_envs": cfg.num_envs,
        "frames": measured,
        "wall_s": round(wall, 2),
        "loop_steps_per_s": round(loop_fps, 1),
        "random_collection_steps_per_s": round(rand_fps, 1),
        "random_frames": rand.frames,
        "ratio_to_random": round(loop_fps / rand_fps, 3),
        "cpu_ratio_to_random": round((rand.cpu / rand.frames) / (clock["cpu"] / measured), 3) if in_process else None,
        "learner_steps": counts["learn"],
        "learner_steps_per_env_step": round(counts["learn"] / measured, 4),
        "ms_per_learner_step": round(timers["learner"] / max(counts["learn"], 1) * 1e3, 2),
        "ms_per_policy_call": round(timers["policy"] / steps * 1e3, 3),
        "share": {k: round(v, 3) for k, v in share.items()},
        # each part as the collection time it costs: its share of the loop times loop / random speed
        "cost_in_random_collections": {k: round(v * rand_fps / loop_fps, 3) for k, v in share.items()},
        # milliseconds per vectorised step (one step of every env): the whole loop, random collection, each part
        # (env_step: the part of env spent in the env's step_and_maybe_reset, the rest being the
        # collector's and the trainer's bookkeeping; random_env_step: the same in random collection)
        "ms_per_vector_step": {"loop": round(wall / steps * 1e3, 3),
                               "random": round(rand.wall / (rand.frames / cfg.num_envs) * 1e3, 3),
                               **{k: round(v * wall / steps * 1e3, 3) for k, v in share.items()},
                               "env_step": round(env_step[0][0] / steps * 1e3, 3),
                               "random_env_step": round(rand.env_step[0] / (rand.frames / cfg.num_envs) * 1e3, 3)},
        # the same in thread CPU time (MiniGrid only: ViZDoom's engine runs in another process)
        "cpu_ms_per_vector_step": {"loop": round(clock["cpu"] / steps * 1e3, 3),
                                   "random": round(rand.cpu / (rand.frames / cfg.num_envs) * 1e3, 3),
                                   **{k: round(v / steps * 1e3, 3) for k, v in cpu_timers.items()},
                                   "env": round((clock["cpu"] - sum(cpu_timers.values())) / steps * 1e3, 3)}
        if in_process else None,
        "landmarks": int(trainer.graph.num_landmarks),
    }


def scaling_exponents(results: list[dict]) -> dict:
    """Per ``(preset, phase)`` measured at several ``num_envs``: the exponent ``k`` of
    ``ms per vectorised step ~ num_envs^k`` for the loop, random collection and each part
    (1: linear in the envs, as stepping them one after the other; 0: one batched call's cost).

    Example:
        >>> rows = [{"preset": "p", "phase": "learning", "num_envs": n,
        ...          "ms_per_vector_step": {"loop": 2.0 * n, "policy": 3.0}} for n in (4, 8, 16)]
        >>> {k: round(v, 6) for k, v in scaling_exponents(rows)["p/learning"].items()}
        {'loop': 1.0, 'policy': 0.0}
    """
    try:
        from benchmarks.bench_localisation import power_law_exponent  # imported as a package (tests, python -m)
    except ModuleNotFoundError:  # run as a script: python benchmarks/bench_loop.py
        from bench_localisation import power_law_exponent

    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault(f"{r['preset']}/{r['phase']}", []).append(r)
    out = {}
    for name, rows in groups.items():
        if len({r["num_envs"] for r in rows}) < 2:
            continue
        sizes = [r["num_envs"] for r in rows]
        out[name] = {k: power_law_exponent(sizes, [max(r["ms_per_vector_step"][k], 1e-6) for r in rows])
                     for k in rows[0]["ms_per_vector_step"]}
    return out


def features(r: dict) -> str:
    """The features column of a result: the phase, with the encoder for ViZDoom."""
    enc = r.get("encoder")
    return r["phase"] if enc in (None, "minigrid") else f"{enc} encoder, {r['phase']}"


def render(results: list[dict]) -> str:
    """A markdown table of :func:`bench` results (and of their scaling exponents, if any)."""
    lines = [
        "| preset | features | envs | loop steps/s | random collection steps/s | ratio | CPU-time ratio "
        "| env | policy | learner | graph | replay | learner step | learner steps per env step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r["share"]
        cpu = "" if r.get("cpu_ratio_to_random") is None else f"{r['cpu_ratio_to_random']:.2f}"
        lines.append(
            f"| {r['preset']} | {features(r)} | {r['num_envs']} | {r['loop_steps_per_s']:.0f} "
            f"| {r['random_collection_steps_per_s']:.0f} | {r['ratio_to_random']:.2f} | {cpu} | "
            + " | ".join(f"{100 * s[k]:.0f} %" for k in ("env",) + PARTS)
            + f" | {r['ms_per_learner_step']:.1f} ms | {r['learner_steps_per_env_step']:.3g} |"
        )
    fits = scaling_exponents(results)
    if fits:
        keys = list(next(iter(fits.values())))
        lines += ["", "| preset / features | " + " | ".join(f"k ({k})" for k in keys) + " |",
                  "|---|" + "---|" * len(keys)]
        lines += [f"| {name} | " + " | ".join(f"{v[k]:.2f}" for k in keys) + " |" for name, v in fits.items()]
    return "\n".join(lines)


@contextlib.contextmanager
def stack_encoding(on: bool = True):
    """While inside (``on``): no frame sharing and no row-copy replay storage (``--stack-encoding``);
    restored on exit."""
    if not on:
        yield
        return
    from torchrl.data import LazyTensorStorage

    import torchrl_sfl.agents.build as build
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    saved = ViZDoomEncoder.slice_features, ViZDoomEncoder.step_features, build.RowCopyTensorStorage
    ViZDoomEncoder.slice_features = None  # encode_slices and step_sf then call the encoder on the stacks
    ViZDoomEncoder.step_features = None
    build.RowCopyTensorStorage = LazyTensorStorage
    try:
        yield
    finally:
        ViZDoomEncoder.slice_features, ViZDoomEncoder.step_features, build.RowCopyTensorStorage = saved


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="all", choices=("all",) + PRESETS)
    p.add_argument("--frames", type=int, default=8192, help="measured env steps (after the warm-up)")
    p.add_argument("--warmup", type=int, default=4096, help="env steps before measuring")
    p.add_argument("--phase", default="both", choices=("learning", "frozen", "both"),
                   help="measure while the encoder learns, after it is frozen, or both")
    p.add_argument("--num-envs", type=int, nargs="+", default=None,
                   help="numbers of envs to run each preset with (frames_per_batch = 16 per env); "
                        "default: the preset's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--encoder", default="pretrained", choices=("pretrained", "cpu"),
                   help="the vizdoom-cpu-* presets' encoder: the frozen shipped one with the fixed-feature agent "
                        "settings (their default in examples/sfl_vizdoom.py), or the CPU encoder learned online")
    p.add_argument("--stack-encoding", action="store_true",
                   help="encode every frame stack whole (no ViZDoomEncoder.slice_features / step_features) "
                        "and store the replay in a plain LazyTensorStorage: the loop without those two, "
                        "for a comparison")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    presets = CPU_PRESETS if args.preset == "all" else (args.preset,)
    results = []
    for preset in presets:
        phases = ((("learning", "frozen") if freezes_encoder(preset) else ("learning",)) if args.phase == "both"
                  else (args.phase,))
        if uses_pretrained(preset, args.encoder):
            phases = ("fixed",)  # a frozen encoder throughout
        for phase in phases:
            for n in args.num_envs or (None,):
                with stack_encoding(args.stack_encoding):
                    r = bench(preset, frames=args.frames, warmup=args.warmup, seed=args.seed, phase=phase,
                              num_envs=n, encoder=args.encoder)
                r["stack_encoding"] = args.stack_encoding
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
        Path(args.json).write_text(json.dumps({"meta": meta, "results": results,
                                               "scaling_exponents": scaling_exponents(results)}, indent=2))
    return results


if __name__ == "__main__":
    main()
