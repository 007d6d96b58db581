"""Time one time-contrastive feature step (forward + backward + Adam) on MiniGrid batches.

Compares, in the same process and interleaved, ``TimeContrastiveLoss`` (which encodes each
distinct frame of the batch once) with the textbook form that encodes anchors, positives
and negatives separately (3 frames per triplet), on the MiniGrid presets' batch: 8 slices of
16 steps, 16 triplets per slice, 25x25 MultiRoom grids (``--grid 9`` for FourRoom).

    python benchmarks/bench_tcl.py --repeats 200

Prints milliseconds per step (median of ``--rounds`` rounds) and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_sfl.modules import MiniGridEncoder
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss, sample_triplet_indices


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", type=int, default=25)
    p.add_argument("--slices", type=int, default=8)
    p.add_argument("--slice-len", type=int, default=16)
    p.add_argument("--triplets", type=int, default=16)
    p.add_argument("--repeats", type=int, default=100, help="steps per round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B, T, k = args.slices, args.slice_len, args.triplets
    enc = MiniGridEncoder(grid_size=args.grid)
    opt = torch.optim.Adam(enc.parameters(), lr=5e-4)
    obs = torch.randint(0, 11, (B, T, args.grid, args.grid, 3), dtype=torch.uint8)
    td = TensorDict({"pixels": obs}, [B, T])
    loss = TimeContrastiveLoss(enc, triplets_per_slice=k, generator=torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(1)
    rows = torch.arange(B).repeat_interleave(k)

    def ours():
        out = loss(td)["loss_tcl"]
        opt.zero_grad()
        out.backward()
        opt.step()

    def separate():
        a, pp, n = sample_triplet_indices(T, B * k, generator=gen)
        f = enc(obs[rows.unsqueeze(1).expand(-1, 3), torch.stack([a, pp, n], 1)].flatten(0, 1)).reshape(B * k, 3, -1)
        out = torch.relu(2.0 + (f[:, 0] - f[:, 1]).norm(dim=-1) - (f[:, 0] - f[:, 2]).norm(dim=-1)).mean()
        opt.zero_grad()
        out.backward()
        opt.step()

    times = {"TimeContrastiveLoss (each frame once)": [], "separate a/p/n encoding": []}
    fns = dict(zip(times, (ours, separate)))
    for fn in fns.values():  # warm-up
        for _ in range(5):
            fn()
    for _ in range(args.rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                fn()
            times[name].append(1e3 * (time.perf_counter() - t0) / args.repeats)
    med = {n: statistics.median(v) for n, v in times.items()}
    print(f"grid {args.grid}x{args.grid}, {B} slices x {T} steps, {k} triplets per slice, "
          f"{args.threads} thread(s), median of {args.rounds} rounds x {args.repeats} steps")
    for n, v in med.items():
        print(f"  {n}: {v:.2f} ms per step")
    a, b = med.values()
    print(f"  ratio separate / ours: {b / a:.2f}")


if __name__ == "__main__":
    main()
