"""Random-actions row of SFL Table 1 (random spawn protocol): a check of env + protocol.

For each map and seed: generate 50 (``--pairs``) start-goal pairs per difficulty with
:func:`torchrl_sfl.envs.tasks.random_spawn_pairs` (seeded by the seed), save them as a pair
file, and run a uniform random policy over the 7 actions with
:class:`torchrl_sfl.evaluation.Evaluator` (one episode per pair, budgets 100/200/300,
success within 63 map units). Prints per-seed rates and mean +- SE over seeds beside the
paper's numbers.

Maps (``--maps``): ``sgm`` = SPTM's Train maze (D3_battle_navigation_split.wad MAP01),
``test2`` = open_space_five MAP05, ``test6`` = office2 MAP05, ``maze`` = a generated maze of
similar size (``generate_maze(12, 12, cell_size=160, loops=0.2, seed=0)``).

Usage (heavy: wrap in the lock):
    flock /tmp/heavy.lock python benchmarks/random_actions_vizdoom.py --seeds 0 1 2 --pairs 50 \\
        --json outputs/random_actions_vizdoom.json
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"
MAPS = {
    "sgm": ("D3_battle_navigation_split.wad", "MAP01", (58, 22, 12)),
    "test2": ("open_space_five.wad_manymaps_test.wad", "MAP05", (70, 39, 16)),
    "test6": ("office2.wad_manymaps_test.wad", "MAP05", (80, 31, 18)),
    "maze": (None, "MAP01", None),
}
MAZE_KWARGS = dict(rows=12, cols=12, cell_size=160.0, loops=0.2, seed=0)


def run_map(key: str, seeds: list[int], n_pairs: int, out_dir: Path, *, frame_skip: int, radius: float,
            maps_dir: Path, metric: str = "geodesic", always_run: bool = True) -> dict:
    from torchrl_sfl.envs.tasks import RANDOM_SPAWN_BUDGETS, load_tasks, random_spawn_pairs, save_pairs
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
    from torchrl_sfl.evaluation import Evaluator, aggregate

    wad, map_name, paper = MAPS[key]
    kw = dict(frame_skip=frame_skip, success_radius=radius, always_run=always_run)
    if wad is None:
        env = ViZDoomGoalEnv(maze_kwargs=MAZE_KWARGS, **kw)
    else:
        path = maps_dir / wad
        if not path.is_file():
            raise SystemExit(f"{path} not found (pass --maps-dir)")
        env = ViZDoomGoalEnv(wad=path, map=map_name, **kw)
    results, per_seed = [], {}
    try:
        for seed in seeds:
            t0 = time.time()
            pairs = random_spawn_pairs(env.geometry, n_per_level=n_pairs, seed=seed, metric=metric)
            pf = save_pairs(out_dir / f"pairs_{key}_{metric}_seed{seed}.json", pairs, RANDOM_SPAWN_BUDGETS,
                            meta={"wad": wad or f"generate_maze({MAZE_KWARGS})", "map": map_name, "seed": seed,
                                  "metric": metric})
            tasks = load_tasks(pf)
            t1 = time.time()
            res = Evaluator(env, tasks).run(None, seed=seed)
            rates = res.difficulty_success_rates()
            per_seed[seed] = {k: round(100 * v, 1) for k, v in rates.items()}
            print(f"{key} seed {seed}: {per_seed[seed]}  (pairs {t1 - t0:.0f} s, episodes {time.time() - t1:.0f} s)",
                  flush=True)
            results.append(res)
    finally:
        env.close()
    table = aggregate(results, match_tasks=False)  # new pairs per seed
    summary = {lv: [round(100 * table.mean[lv], 1), round(100 * table.se[lv], 1)] for lv in table.mean}
    return {"wad": wad or f"generate_maze(**{MAZE_KWARGS})", "map": map_name, "per_seed": per_seed,
            "mean_se": summary, "paper": None if paper is None else dict(zip(("easy", "medium", "hard"), paper))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", nargs="+", default=["sgm", "test2", "test6", "maze"], choices=list(MAPS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--pairs", type=int, default=50, help="pairs per difficulty and seed")
    p.add_argument("--frame-skip", type=int, default=4)
    p.add_argument("--radius", type=float, default=63.0, help="success radius, map units")
    p.add_argument("--maps-dir", default=str(SPTM))
    p.add_argument("--metric", default="geodesic", choices=["geodesic", "euclidean", "euclidean_radial"],
                   help="distance that bins goals into easy/medium/hard (protocol: geodesic)")
    p.add_argument("--walk", action="store_true", help="+cl_run 0 instead of the authors' +cl_run 1")
    p.add_argument("--out-dir", default=None, help="pair files go here (default: a temp dir)")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    out_dir = Path(a.out_dir) if a.out_dir else Path(tempfile.mkdtemp(prefix="random_actions_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {
        "command": "python benchmarks/random_actions_vizdoom.py --maps " + " ".join(a.maps) + " --seeds "
                   + " ".join(map(str, a.seeds))
                   + f" --pairs {a.pairs} --frame-skip {a.frame_skip} --radius {a.radius:g} --metric {a.metric}"
                   + (" --walk" if a.walk else ""),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{os.cpu_count()}-core CPU dev box",
        "maps": {},
    }
    for key in a.maps:
        report["maps"][key] = run_map(key, a.seeds, a.pairs, out_dir, frame_skip=a.frame_skip, radius=a.radius,
                                      maps_dir=Path(a.maps_dir), metric=a.metric, always_run=not a.walk)
        r = report["maps"][key]
        print(f"== {key}: ours " + " / ".join(f"{m:.1f}+-{s:.1f}" for m, s in r["mean_se"].values())
              + (f"   paper {r['paper']}" if r["paper"] else ""), flush=True)
        if a.json:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
