"""Random-actions row of the MiniGrid success table (paper protocol, fixed start and goal).

For each environment and seed: one task (the layout's fixed start and goal, budget = the
episode limit: 100 on FourRoom, 40 x n on n-room MultiRoom), 100 evaluation episodes of
torchrl's ``RandomPolicy`` (uniform over the 4 actions), success = the agent stood on the goal
cell. FourRoom uses seeds 0..4 (one layout); MultiRoom uses seeds 0..14 with
``layout_seed = seed`` (a different fixed layout per seed, as in the paper's 15 seeds).
Reported: mean and standard error over seeds of the per-seed success rate.

Run heavy: ``flock /tmp/heavy.lock python benchmarks/random_actions_minigrid.py --write``
replaces the "Random actions" row of the MiniGrid table in docs/results.md (other rows and
sections stay untouched).
"""

from __future__ import annotations

import argparse
import datetime
import time
from pathlib import Path

from torchrl.envs.utils import RandomPolicy

from torchrl_sfl.envs.minigrid import MiniGridGoalEnv
from torchrl_sfl.evaluation import Evaluator, Task, aggregate

try:
    from benchmarks.report import upsert_table_row  # imported as a package (tests, python -m)
except ModuleNotFoundError:  # run as a script: python benchmarks/<name>.py
    from report import upsert_table_row

COLUMNS = ("FourRoom", "MultiRoom-2", "MultiRoom-3", "MultiRoom-4")
HEADER = "| method | " + " | ".join(COLUMNS) + " |"
SECTION = "MiniGrid success rate (fixed spawn, fixed goal)"
INTRO = (
    "Success rate (%) over 100 evaluation episodes per seed, mean ± standard error over seeds "
    "(FourRoom 5 seeds, MultiRoom 15 seeds with layout_seed = seed unless a note says otherwise); "
    "start and goal are the layout's fixed ones, step budget = episode limit (100 FourRoom, "
    "40 x n rooms MultiRoom). One row per method; each row's note names the command that wrote it."
)


def _env_kwargs(column: str, seed: int) -> dict:
    if column == "FourRoom":
        return {"layout": "fourroom"}
    return {"layout": "multiroom", "num_rooms": int(column.split("-")[1]), "layout_seed": seed}


def evaluate(column: str, seeds: list[int], episodes: int):
    results = []
    for seed in seeds:
        env = MiniGridGoalEnv(**_env_kwargs(column, seed))
        task = Task(
            start=env.default_start_pose,
            goal=env.default_goal_pos,
            budget=env.max_steps,
            difficulty=column,
            name=f"{column}/seed{seed}",
        )
        results.append(Evaluator(env, [task], episodes_per_task=episodes).run(RandomPolicy(env.action_spec), seed=seed))
    # MultiRoom tasks differ per seed (one layout per seed)
    return aggregate(results, match_tasks=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--fourroom-seeds", type=int, default=5)
    p.add_argument("--multiroom-seeds", type=int, default=15)
    p.add_argument("--write", action="store_true", help="write the row into docs/results.md")
    args = p.parse_args()

    cells = []
    details = []
    t0 = time.perf_counter()
    for column in COLUMNS:
        n = args.fourroom_seeds if column == "FourRoom" else args.multiroom_seeds
        table = evaluate(column, list(range(n)), args.episodes)
        cells.append(table.cell(column))
        per_seed = ", ".join(f"{100 * v:.0f}" for v in table.per_seed[column])
        steps = table.steps_mean[column]
        steps_s = "n/a" if steps != steps else f"{steps:.1f}"
        details.append(f"{column}: {table.cell(column)} (per seed: {per_seed}; steps to success {steps_s})")
        print(details[-1], flush=True)
    elapsed = time.perf_counter() - t0
    row = "| Random actions | " + " | ".join(cells) + " |"
    print(HEADER)
    print(row)
    print(f"({elapsed:.0f} s)")
    if args.write:
        date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
        note = (
            f"- Random actions: `flock /tmp/heavy.lock python benchmarks/random_actions_minigrid.py "
            f"--episodes {args.episodes} --fourroom-seeds {args.fourroom_seeds} --multiroom-seeds "
            f"{args.multiroom_seeds} --write`; torchrl RandomPolicy; FourRoom seeds 0..{args.fourroom_seeds - 1}, "
            f"MultiRoom seeds 0..{args.multiroom_seeds - 1} (layout_seed = seed); {args.episodes} episodes "
            f"per seed; 2-core CPU dev box; {date}; {elapsed:.0f} s."
        )
        path = Path(__file__).resolve().parents[1] / "docs" / "results.md"
        upsert_table_row(path, SECTION, HEADER, row, note=note, intro=INTRO, title="Results")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
