"""Steps per second: raw minigrid + FullyObsWrapper vs MiniGridGoalEnv, same random actions.

Measured per layout, on one fixed sequence of uniformly random actions (``--steps`` long,
``--seed``), resetting whenever an episode ends (both sides use the same episode limit):

* ``minigrid+FullyObs``: ``FullyObsWrapper(env).step(a)`` on a plain minigrid env with the
  same grid (:meth:`MiniGridGoalEnv.make_minigrid_env`);
* ``ours _step``: the env's dynamics, encoder and output TensorDict (``env._step(td)``);
* ``ours EnvBase.step``: the public TorchRL path, ``td = env.step(td)["next"]``;
* ``ours step_and_maybe_reset``: the loop TorchRL collectors run
  (``_, td = env.step_and_maybe_reset(td)``);
* ``ours rollout``: ``env.rollout(steps, policy)`` with a policy that replays the same
  actions (adds TorchRL's step_mdp and stacking of the trajectory);
* encoder only: ``FullyObsWrapper.observation()`` vs the env's cached-grid encoder.

Each speed is the median of ``--repeats`` runs; each ratio is the median over repeats of the
ratio measured within one repeat (both sides a few seconds apart). The first steps also check that both
sides produce identical encodings. Run heavy: ``flock /tmp/heavy.lock python
benchmarks/bench_minigrid_env.py --write`` writes the table into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from minigrid.wrappers import FullyObsWrapper

from torchrl_sfl.envs.minigrid import MiniGridGoalEnv

try:
    from benchmarks.report import replace_section  # imported as a package (tests, python -m)
except ModuleNotFoundError:  # run as a script: python benchmarks/<name>.py
    from report import replace_section

LAYOUTS = {
    "FourRoom": dict(layout="fourroom"),
    "MultiRoom-2": dict(layout="multiroom", num_rooms=2, layout_seed=1),
    "MultiRoom-4": dict(layout="multiroom", num_rooms=4, layout_seed=1),
}


def _raw(env: MiniGridGoalEnv, actions: np.ndarray) -> float:
    ref = FullyObsWrapper(env.make_minigrid_env())
    ref.reset(seed=0)
    mg = env.minigrid_actions
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = ref.step(mg[a])
        if term or trunc:
            ref.reset()
    return len(actions) / (time.perf_counter() - t0)


def _ours_core(env: MiniGridGoalEnv, actions: list[torch.Tensor]) -> float:
    td = env.reset()
    t0 = time.perf_counter()
    for a in actions:
        td.set("action", a)
        out = env._step(td)
        if out.get("done").item():
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def _ours_step(env: MiniGridGoalEnv, actions: list[torch.Tensor]) -> float:
    td = env.reset()
    t0 = time.perf_counter()
    for a in actions:
        td.set("action", a)
        td = env.step(td).get("next")
        if td.get("done").item():
            td = env.reset()
    return len(actions) / (time.perf_counter() - t0)


def _ours_collector_step(env: MiniGridGoalEnv, actions: list[torch.Tensor]) -> float:
    td = env.reset()
    t0 = time.perf_counter()
    for a in actions:
        td.set("action", a)
        _, td = env.step_and_maybe_reset(td)
    return len(actions) / (time.perf_counter() - t0)


def _ours_rollout(env: MiniGridGoalEnv, actions: list[torch.Tensor]) -> float:
    it = iter(actions)

    def policy(td):
        td.set("action", next(it))
        return td

    env.reset()
    t0 = time.perf_counter()
    env.rollout(len(actions), policy=policy, break_when_any_done=False)
    return len(actions) / (time.perf_counter() - t0)


def _encoder(env: MiniGridGoalEnv, n: int) -> tuple[float, float]:
    ref = FullyObsWrapper(env.make_minigrid_env())
    ref.reset(seed=0)
    env.reset()
    t0 = time.perf_counter()
    for _ in range(n):
        ref.observation({})
    raw = n / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(n):
        env._obs()
    ours = n / (time.perf_counter() - t0)
    return raw, ours


def _check_identical(env: MiniGridGoalEnv, actions: np.ndarray) -> None:
    ref = FullyObsWrapper(env.make_minigrid_env())
    obs, _ = ref.reset(seed=0)
    ref.unwrapped.max_steps = 10**9
    td = env.reset()
    for a in actions:
        obs, *_ = ref.step(env.minigrid_actions[a])
        td.set("action", torch.tensor(int(a)))
        td = env.step(td).get("next")
        if td.get("done").item():
            break
        assert np.array_equal(obs["image"], td.get("pixels").numpy()), "encodings differ"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write", action="store_true", help="write the table to docs/benchmarks.md")
    args = p.parse_args()
    torch.set_num_threads(1)

    rows = []
    for name, kwargs in LAYOUTS.items():
        env = MiniGridGoalEnv(**kwargs)
        rng = np.random.default_rng(args.seed)
        actions = rng.integers(0, 4, size=args.steps)
        tactions = [torch.tensor(int(a)) for a in actions]
        _check_identical(env, actions[:2000])
        res = {k: [] for k in ("raw", "core", "step", "smr", "rollout", "enc_raw", "enc_ours")}
        for _ in range(args.repeats):
            res["raw"].append(_raw(env, actions))
            res["core"].append(_ours_core(env, tactions))
            res["step"].append(_ours_step(env, tactions))
            res["smr"].append(_ours_collector_step(env, tactions))
            res["rollout"].append(_ours_rollout(env, tactions))
            er, eo = _encoder(env, args.steps)
            res["enc_raw"].append(er)
            res["enc_ours"].append(eo)
        med = {k: statistics.median(v) for k, v in res.items()}
        # ratios: median over repeats of the ratio within a repeat (robust to load drift)
        for k in ("core", "step", "smr", "rollout"):
            med[f"r_{k}"] = statistics.median(a / b for a, b in zip(res[k], res["raw"]))
        med["r_enc"] = statistics.median(a / b for a, b in zip(res["enc_ours"], res["enc_raw"]))
        rows.append((name, med))
        print(name, {k: round(v) for k, v in med.items()}, flush=True)

    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "| layout | minigrid+FullyObs steps/s | ours `_step` | ours `EnvBase.step` "
        "| ours `step_and_maybe_reset` | ours `rollout` "
        "| ratio `_step` | ratio `EnvBase.step` | ratio `step_and_maybe_reset` | ratio `rollout` | encoder ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        lines.append(
            f"| {name} | {m['raw']:,.0f} | {m['core']:,.0f} | {m['step']:,.0f} | {m['smr']:,.0f} "
            f"| {m['rollout']:,.0f} | {m['r_core']:.1f}x | {m['r_step']:.1f}x "
            f"| {m['r_smr']:.1f}x | {m['r_rollout']:.1f}x | {m['r_enc']:.1f}x |"
        )
    table = "\n".join(lines)
    print(table)
    if args.write:
        body = "\n".join(
            [
                f"Command: `flock /tmp/heavy.lock python benchmarks/bench_minigrid_env.py --steps {args.steps} "
                f"--repeats {args.repeats} --seed {args.seed} --write`; one random action sequence "
                f"(seed {args.seed}) replayed by every variant, median of {args.repeats} runs, "
                "torch.set_num_threads(1), "
                f"machine: 2-core CPU dev box ({platform.python_version()}, torch {torch.__version__}), "
                f"date: {date}. MultiRoom layouts use layout_seed=1. Encodings of both sides are checked "
                "identical on the first 2,000 steps.",
                "",
                table,
                "",
                "`_step` is the env's own work (dynamics, cached-grid encoder, output TensorDict); "
                "`EnvBase.step` adds TorchRL's public step; `step_and_maybe_reset` (what collectors call) "
                "adds step_mdp and the done check; `rollout` also stores and stacks the trajectory. "
                "The gap between `EnvBase.step` and the last two columns is TorchRL's per-step "
                "bookkeeping, outside the env. The encoder ratio compares `FullyObsWrapper.observation()` with "
                "the cached encoder alone. Ratios are medians of per-repeat ratios. The dev box is shared with "
                "other developers, so absolute numbers vary between runs; the ratios of a row come from the same run.",
            ]
        )
        path = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
        replace_section(path, "MiniGridGoalEnv throughput", body, title="Benchmarks")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
