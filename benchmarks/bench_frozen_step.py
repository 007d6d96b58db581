"""Policy-step encoding with the frozen pretrained encoder: every frame of the stacks against
each env's newest frame only (``FrozenStackEncoder.step_features``).

``--envs`` envs step through a stream of ``CatFrames``-like stacks (4 grayscale 60x80 frames,
oldest first; an env resets with probability ``--reset-p`` per step, its stack then its first
frame 4 times). At each step ``full`` is ``encoder(obs)`` (4 frames per env embedded) and
``reused`` is ``encoder.step_features(obs, cache)`` with one cache kept over the whole stream
(1 frame per continuing env, its self-checks included), on the same stacks, whose outputs are
checked equal bit for bit. ``--rounds`` rounds interleave the two (the order alternating); each
round times ``--repeats`` consecutive steps per variant and keeps the median per step; the
result is the median over rounds and the median of the per-round ratios, by wall time and by
the thread's CPU time (which leaves out time a loaded machine kept the process off a core).

    nice -n 19 python benchmarks/bench_frozen_step.py --envs 8 --rounds 15 --repeats 60
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import time

import torch

from torchrl_sfl.pretraining.encoder import FrozenStackEncoder
from torchrl_sfl.pretraining.weights import SHIPPED_WEIGHTS

CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def stream(envs: int, steps: int, *, reset_p: float, seed: int, frame=(1, 60, 80)) -> list[torch.Tensor]:
    """``steps`` observations ``(envs, 4 * C, H, W)`` uint8 of envs that reset with probability ``reset_p``."""
    g = torch.Generator().manual_seed(seed)
    stacks, out = [None] * envs, []
    for t in range(steps):
        new = torch.randint(0, 256, (envs, *frame), dtype=torch.uint8, generator=g)
        resets = torch.rand(envs, generator=g) < reset_p
        for b in range(envs):
            stacks[b] = [new[b]] * 4 if t == 0 or resets[b] else stacks[b][1:] + [new[b]]
        out.append(torch.stack([torch.cat(s, 0) for s in stacks]))
    return out


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    enc = FrozenStackEncoder.from_file(args.weights, device="cpu")
    n = args.warmup + args.rounds * args.repeats
    obs = stream(args.envs, n, reset_p=args.reset_p, seed=args.seed, frame=enc.embedding.frame_shape)
    cache: dict = {}
    with torch.no_grad():
        for o in obs[: args.warmup]:  # first call (whole stacks), first self-checks
            if not torch.equal(enc.step_features(o, cache), enc(o)):
                raise AssertionError("step_features differ from encoding the stacks")
        per_round = {(v, c): [] for v in ("full", "reused") for c in CLOCKS}
        for r in range(args.rounds):
            steps = obs[args.warmup + r * args.repeats: args.warmup + (r + 1) * args.repeats]
            outs = {}
            for variant in (("full", "reused") if r % 2 == 0 else ("reused", "full")):
                times = {c: [] for c in CLOCKS}
                outs[variant] = []
                for o in steps:
                    t0 = {c: f() for c, f in CLOCKS.items()}
                    out = enc(o) if variant == "full" else enc.step_features(o, cache)
                    for c, f in CLOCKS.items():
                        times[c].append(f() - t0[c])
                    outs[variant].append(out)
                for c in CLOCKS:
                    per_round[(variant, c)].append(statistics.median(times[c]))
            if not all(torch.equal(a, b) for a, b in zip(outs["full"], outs["reused"])):
                raise AssertionError(f"round {r}: step_features differ from encoding the stacks")
    res = {
        "envs": args.envs, "reset_p": args.reset_p, "rounds": args.rounds, "repeats": args.repeats,
        "threads": args.threads, "weights": str(args.weights),
        "disabled": bool(cache.get("disabled", False)),
        "frames_embedded": cache.get("encoded"), "frames_reused": cache.get("reused"),
        "torch": torch.__version__, "machine": platform.machine(), "processor": platform.processor(),
        "date": datetime.date.today().isoformat(),
    }
    for c in CLOCKS:
        full, reused = per_round[("full", c)], per_round[("reused", c)]
        res[f"full_ms_{c}"] = 1e3 * statistics.median(full)
        res[f"reused_ms_{c}"] = 1e3 * statistics.median(reused)
        res[f"ratio_{c}"] = statistics.median(a / b for a, b in zip(full, reused))
    return res


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default=SHIPPED_WEIGHTS, help="weights file (default: the shipped ones)")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--reset-p", type=float, default=0.0, help="per-step reset probability of an env")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--repeats", type=int, default=60, help="timed steps per variant and round")
    p.add_argument("--warmup", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the result here")
    args = p.parse_args(argv)
    res = run(args)
    print(f"{args.envs} envs, reset_p={args.reset_p}, {args.rounds} rounds x {args.repeats} steps, "
          f"{args.threads} thread(s), torch {res['torch']}, reuse {'OFF (self-check)' if res['disabled'] else 'on'}")
    for c in CLOCKS:
        print(f"  {c:4s}: full {res[f'full_ms_{c}']:.3f} ms/step, reused {res[f'reused_ms_{c}']:.3f} ms/step, "
              f"full/reused {res[f'ratio_{c}']:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return res


if __name__ == "__main__":
    main()
