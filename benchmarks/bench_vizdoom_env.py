"""Random-action throughput: raw ``vizdoom.DoomGame`` vs :class:`ViZDoomGoalEnv`, in one run.

The raw loop uses the same engine settings as the env (160x120 channels-first RGB, 7
buttons, action repeat 4, ``+cl_run 1``, objects info on) and does per agent step what any
user of DoomGame must do: ``make_action(action, 4)``, ``get_state()``, read the screen buffer and
the pose variables. The env is measured five ways: ``env._step`` alone (the env's own work),
``env.step`` on a reused tensordict with pre-sampled actions (the same loop as the raw one),
``env.step_and_maybe_reset`` (what collectors call), ``env.rollout``
with a uniform random policy (the usual TorchRL loop, which also stacks every step's
tensordict), and ``make_vizdoom_env`` (4-frame CatFrames + goal stack + InitTracker) in the
``env.step`` loop. Each round measures all four back to back from the same start pose with
the same action sequence; the reported ratio is the median over rounds of env/raw within a
round (robust to the load of a shared machine), beside the ratio of medians. Target: the env's
``step`` at >= 0.7x the raw loop.

Usage (heavy: wrap in the lock):
    flock /tmp/heavy.lock python benchmarks/bench_vizdoom_env.py --steps 500 --rounds 15
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch

DEFAULT_WAD = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm" / "D3_battle_navigation_split.wad"


def raw_game(wad: str, map_name: str, tmp: str):
    import vizdoom as vzd

    from torchrl_sfl.envs.vizdoom import configure_doom_game

    g = vzd.DoomGame()
    configure_doom_game(g, wad=wad, map_name=map_name, workdir=tmp)  # the env's exact settings
    g.set_objects_info_enabled(True)
    old = os.getcwd()
    os.chdir(tmp)
    try:
        g.init()
    finally:
        os.chdir(old)
    return g


def _actions(steps: int, seed: int) -> list[int]:
    rng = random.Random(seed)
    return [rng.randrange(7) for _ in range(steps)]


def bench_raw(g, steps: int, seed: int, start) -> float:
    import vizdoom as vzd

    table = [[0.0] * 7]
    for i in range(6):
        a = [0.0] * 7
        a[i] = 1.0
        table.append(a)
    acts = _actions(steps, seed)
    g.new_episode()
    g.send_game_command(f"warp {int(start[0])} {int(start[1])}")
    turn = [0.0] * 6 + [(g.get_game_variable(vzd.GameVariable.ANGLE) - start[2] + 180) % 360 - 180]
    g.make_action(turn, 1)
    t0 = time.perf_counter()
    for a in acts:
        g.make_action(table[a], 4)
        s = g.get_state()
        _ = s.screen_buffer, s.game_variables
    return steps / (time.perf_counter() - t0)


def _reset(env, start):
    from tensordict import TensorDict

    return env.reset(TensorDict({"start_pose": torch.tensor(start, dtype=torch.float32)}))


def bench_env_step(env, steps: int, seed: int, start) -> float:
    """``env.step`` on one reused tensordict (the loop a raw DoomGame user writes)."""
    actions = torch.tensor(_actions(steps, seed))
    td = _reset(env, start)
    t0 = time.perf_counter()
    for i in range(steps):
        td.set("action", actions[i])
        env.step(td)
    return steps / (time.perf_counter() - t0)


def bench_private_step(env, steps: int, seed: int, start) -> float:
    """``env._step`` alone: the env's own work without TorchRL's public ``step`` wrapper."""
    actions = torch.tensor(_actions(steps, seed))
    td = _reset(env, start)
    t0 = time.perf_counter()
    for i in range(steps):
        td.set("action", actions[i])
        env._step(td)
    return steps / (time.perf_counter() - t0)


def bench_step_and_maybe_reset(env, steps: int, seed: int, start) -> float:
    """``env.step_and_maybe_reset`` (what collectors call: step + step_mdp + done check)."""
    actions = torch.tensor(_actions(steps, seed))
    td = _reset(env, start)
    t0 = time.perf_counter()
    for i in range(steps):
        td.set("action", actions[i])
        _, td = env.step_and_maybe_reset(td)
    return steps / (time.perf_counter() - t0)


def bench_rollout(env, steps: int, seed: int, start) -> float:
    """``env.rollout`` with the same action sequence (a policy replaying it)."""
    actions = torch.tensor(_actions(steps, seed))
    it = iter(actions)

    def policy(td):
        return td.set("action", next(it))

    td = _reset(env, start)
    t0 = time.perf_counter()
    env.rollout(steps, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wad", default=str(DEFAULT_WAD))
    p.add_argument("--map", default="MAP01")
    p.add_argument("--steps", type=int, default=500, help="agent steps per measurement")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=float, nargs=3, default=[928.0, 928.0, 0.0],
                   help="start pose [x y angle] of every measurement (same view, same cost)")
    p.add_argument("--json", default=None, help="write results here")
    a = p.parse_args()
    if not Path(a.wad).is_file():
        raise SystemExit(f"WAD {a.wad!r} not found; pass --wad")
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv, make_vizdoom_env

    torch.set_num_threads(1)
    tmp = tempfile.mkdtemp(prefix="bench_vizdoom_")
    g = raw_game(a.wad, a.map, tmp)
    # max_steps above the measurement so no episode ends inside a timed loop
    env = ViZDoomGoalEnv(wad=a.wad, map=a.map, max_steps=10 * a.steps, seed=a.seed)
    tenv = make_vizdoom_env(wad=a.wad, map=a.map, max_steps=10 * a.steps, seed=a.seed)
    res = {"raw": [], "env__step": [], "env_step": [], "env_step_and_maybe_reset": [], "env_rollout": [],
           "stacked_step": []}
    try:
        bench_raw(g, 200, a.seed, a.start)  # warm-up
        bench_env_step(env, 200, a.seed, a.start)
        for r in range(a.rounds):
            res["raw"].append(bench_raw(g, a.steps, a.seed + r, a.start))
            res["env__step"].append(bench_private_step(env, a.steps, a.seed + r, a.start))
            res["env_step"].append(bench_env_step(env, a.steps, a.seed + r, a.start))
            res["env_step_and_maybe_reset"].append(bench_step_and_maybe_reset(env, a.steps, a.seed + r, a.start))
            res["env_rollout"].append(bench_rollout(env, a.steps, a.seed + r, a.start))
            res["stacked_step"].append(bench_env_step(tenv, a.steps, a.seed + r, a.start))
            print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in res.items()), flush=True)
    finally:
        g.close()
        env.close()
        tenv.close()
        shutil.rmtree(tmp, ignore_errors=True)
    med = {k: statistics.median(v) for k, v in res.items()}
    out = {
        "command": "python benchmarks/bench_vizdoom_env.py " + f"--steps {a.steps} --rounds {a.rounds} --seed {a.seed}"
                   + " --start " + " ".join(f"{v:g}" for v in a.start),
        "wad": Path(a.wad).name, "map": a.map, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{os.cpu_count()}-core CPU, {platform.processor() or platform.machine()}",
        "steps_per_s_median": {k: round(v, 1) for k, v in med.items()},
        "ratio_to_raw": {k: round(v / med["raw"], 3) for k, v in med.items() if k != "raw"},
        # per-round ratios (raw and env measured back to back) are robust to load drift
        "ratio_to_raw_per_round_median": {
            k: round(statistics.median(x / y for x, y in zip(v, res["raw"])), 3) for k, v in res.items() if k != "raw"},
        "all_rounds": {k: [round(x, 1) for x in v] for k, v in res.items()},
    }
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
