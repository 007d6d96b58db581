"""Time one SF optimiser step: the per-action head and fused Adam against the full forward and
the default Adam.

One step is what ``SFLTrainer.sf_step`` does on a replay sample that carries features: the
:class:`~torchrl_sfl.objectives.SuccessorFeatureLoss` forward (the target network's
``mean_a psi(s', a)`` and the online ``psi(s, a_t)``), the backward, the gradient-norm clip and
the Adam step. Four variants, interleaved round by round in one process (1 torch thread):

* ``full, default Adam``: the SF network's full ``(A, d)`` output for both the target and the
  prediction (the loss before ``SuccessorFeatureNetwork.action_mean`` / ``at_actions``), and
  ``torch.optim.Adam`` with its default (for-each) implementation;
* ``per-action head, default Adam``: the loss as it is, the default Adam;
* ``full, fused Adam``: the full output, :func:`~torchrl_sfl.agents.build.make_adam` (fused);
* ``per-action head, fused Adam``: what the trainer runs now.

Cases (``--cases``), each with its preset's SF network, batch (``batch_size`` transitions in
slices of ``slice_len``) and ``n_steps``, on random features of the width its encoder emits:

* ``minigrid``: ``minigrid-fourroom`` (64-d features, 4 actions, one hidden layer of 512);
* ``vizdoom-pretrained``: ``vizdoom-cpu-fixed`` with the shipped frozen encoder's width
  (256-d), 7 actions, hidden 512-256 with BatchNorm;
* ``vizdoom-oracle-test1`` / ``vizdoom-oracle-sgm``: the same network on the oracle features of
  Test-1 (``deepmind_small`` MAP05) and of the SGM-Map (``D3_battle_navigation_split`` MAP01,
  the geometry of its re-textured copy), their widths computed from the maps.

    python benchmarks/bench_sf_step.py --rounds 15 --steps 20

Prints milliseconds per step (median over rounds, each the mean of ``--steps`` steps) and each
variant's speed-up over ``full, default Adam`` (median of the per-round ratios).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
SPTM = ROOT.parent / "shared" / "maps" / "sptm"
CASES = ("minigrid", "vizdoom-pretrained", "vizdoom-oracle-test1", "vizdoom-oracle-sgm")
VARIANTS = ("full, default Adam", "per-action head, default Adam", "full, fused Adam",
            "per-action head, fused Adam")


def case_shape(case: str) -> tuple[str, int, int]:
    """``(preset, feature_dim, num_actions)`` of a case."""
    if case == "minigrid":
        from torchrl_sfl.envs import MiniGridGoalEnv

        return "minigrid-fourroom", 64, MiniGridGoalEnv.num_actions
    if case == "vizdoom-pretrained":
        from torchrl_sfl.pretraining import FrozenStackEncoder
        from torchrl_sfl.pretraining.weights import shipped_weights

        return "vizdoom-cpu-fixed", FrozenStackEncoder.from_file(shipped_weights(), frame_stack=4).feature_dim, 7
    if case.startswith("vizdoom-oracle"):
        from torchrl_sfl.envs.geometry import MapGeometry
        from torchrl_sfl.modules.oracle import ORACLE_SETTINGS, OraclePoseEncoder

        wad, name = ((SPTM / "deepmind_small.wad_manymaps_test.wad", "MAP05") if case.endswith("test1")
                     else (SPTM / "D3_battle_navigation_split.wad", "MAP01"))
        geo = MapGeometry.from_wad(wad, name)
        return ("vizdoom-cpu-random" if case.endswith("sgm") else "vizdoom-cpu-fixed",
                OraclePoseEncoder.from_geometry(geo, **ORACLE_SETTINGS).feature_dim, 7)
    raise ValueError(f"unknown case {case!r}; choose from {CASES}")


def make_step(case: str, variant: str, seed: int):
    """A closure running one SF optimiser step of ``variant`` on a fixed random sample."""
    from torchrl_sfl.agents import SFLConfig
    from torchrl_sfl.agents.build import make_adam
    from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork
    from torchrl_sfl.objectives.successor import SuccessorFeatureLoss

    class FullHead(SuccessorFeatureNetwork):
        """The network without its per-action shortcuts: the loss uses the full forward."""

        @property
        def action_mean(self):
            raise AttributeError("action_mean")

        @property
        def at_actions(self):
            raise AttributeError("at_actions")

    preset, d, A = case_shape(case)
    cfg = SFLConfig.preset(preset)
    scale = (1.0 / (1.0 - cfg.gamma)) if cfg.sf_output_scale == "horizon" else float(cfg.sf_output_scale)
    torch.manual_seed(seed)
    cls = SuccessorFeatureNetwork if variant.startswith("per-action") else FullHead
    net = cls(feature_dim=d, num_actions=A, hidden=tuple(cfg.sf_hidden), batch_norm=cfg.sf_batch_norm,
              output_scale=scale)
    loss = SuccessorFeatureLoss(SuccessorFeatureModel(nn.Identity(), net), gamma=cfg.gamma, n_steps=cfg.n_steps,
                                delta_clip=cfg.sf_delta_clip)
    params = [p for p in loss.parameters() if p.requires_grad]
    opt = make_adam(params, lr=cfg.lr) if variant.endswith("fused Adam") else torch.optim.Adam(params, lr=cfg.lr)
    B, T = cfg.batch_size // cfg.slice_len, cfg.slice_len
    g = torch.Generator().manual_seed(seed)
    phi = torch.rand(B, T + 1, d, generator=g)
    td = TensorDict({"pixels": torch.zeros(B, T, 1), "action": torch.randint(0, A, (B, T), generator=g),
                     "exploring": torch.ones(B, T, dtype=torch.bool), "features": phi[:, :T],
                     "next": {"pixels": torch.zeros(B, T, 1), "features": phi[:, 1:],
                              "terminated": torch.zeros(B, T, 1, dtype=torch.bool)}}, [B, T])

    def step() -> None:
        out = loss(td)["loss_sf"]
        opt.zero_grad()
        out.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()

    n_params = sum(p.numel() for p in params)
    return step, {"preset": preset, "feature_dim": d, "num_actions": A, "hidden": list(cfg.sf_hidden),
                  "batch_norm": cfg.sf_batch_norm, "transitions": B * T, "parameters": n_params}


def bench(case: str, *, rounds: int, steps: int, seed: int) -> dict:
    """Median ms per step of each variant over interleaved rounds, and per-round speed-ups."""
    runners, shape = {}, None
    for v in VARIANTS:
        runners[v], shape = make_step(case, v, seed)
        for _ in range(3):  # warm-up
            runners[v]()
    times = {v: [] for v in VARIANTS}
    for _ in range(rounds):
        for v in VARIANTS:
            t = time.perf_counter()
            for _ in range(steps):
                runners[v]()
            times[v].append((time.perf_counter() - t) / steps * 1e3)
    base = times[VARIANTS[0]]
    return {"case": case, **shape,
            "ms_per_step": {v: round(statistics.median(t), 2) for v, t in times.items()},
            "speedup": {v: round(statistics.median(b / x for b, x in zip(base, t)), 2) for v, t in times.items()}}


def render(results: list[dict]) -> str:
    """A markdown table of :func:`bench` results."""
    lines = ["| case | d | actions | parameters | transitions | " + " | ".join(VARIANTS) + " | speed-up |",
             "|---|---|---|---|---|" + "---|" * len(VARIANTS) + "---|"]
    for r in results:
        ms = " | ".join(f"{r['ms_per_step'][v]:.1f} ms" for v in VARIANTS)
        lines.append(f"| {r['case']} | {r['feature_dim']} | {r['num_actions']} | {r['parameters']:,} | "
                     f"{r['transitions']} | {ms} | {r['speedup'][VARIANTS[-1]]:.2f}x |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--steps", type=int, default=20, help="steps per round and variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    if args.rounds < 1 or args.steps < 1:
        raise SystemExit("--rounds and --steps must be >= 1")
    torch.set_num_threads(1)
    results = []
    for case in args.cases:
        r = bench(case, rounds=args.rounds, steps=args.steps, seed=args.seed)
        print(json.dumps(r), flush=True)
        results.append(r)
    print(render(results))
    if args.json:
        meta = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "machine": f"{platform.processor() or platform.machine()}, 1 torch thread, torch {torch.__version__}",
                "git": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                      text=True).stdout.strip(),
                "command": "python benchmarks/bench_sf_step.py " + " ".join(sys.argv[1:] if argv is None else argv)}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    return results


if __name__ == "__main__":
    main()
