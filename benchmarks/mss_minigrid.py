"""Benchmark: MSS on the paper's MiniGrid protocol (success rate, mean +- SE over seeds).

Protocol (METHOD.md section 6, supplement C.1): FourRoom 9x9, fixed start (1, 1) facing 0,
goal (6, 7), budget 100 steps; MultiRoom with 2/3/4 rooms, ``layout_seed = seed``, budget
40 x rooms; 100 evaluation episodes per run, goal given as the goal observation. Each run
trains :class:`~torchrl_sfl.agents.mss.MSSTrainer` with the table-8 preset for at most
``--steps`` env steps or ``--time-budget`` seconds (whichever comes first), then evaluates
with :class:`~torchrl_sfl.evaluation.Evaluator`.

Run it under the shared lock (2-core machine, other jobs):

    flock /tmp/heavy.lock python benchmarks/mss_minigrid.py --envs fourroom --seeds 0 1 2 3 4

``--variant legacy`` trains the ``*-legacy`` presets (the rules before the MSS authors' were
adopted) and ``--set FIELD=VALUE`` overrides one field, e.g. ``--set planner_rule='ours'``.
Each run also records the ground-truth diagnostics of
:func:`~torchrl_sfl.evaluation.mss_diagnostics.mss_diagnostics` (UVFA distance against the
exact step count over every pose pair, the replay's no-op share, goal coverage, landmarks) and
the success of the UVFA alone on the goal, without the planner (``success_uvfa_only``).

Per-run results go to ``--out`` (JSON, appended run by run, so an interrupted benchmark
keeps what it finished; ``--resume`` skips runs already there, and refuses an ``--out`` whose
runs had another ``--steps``, ``--time-budget`` or ``--eval-episodes``). ``--write-results`` puts the
MSS row in docs/results.md (section ``## MSS (MiniGrid)``), from every run in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from torchrl_sfl.agents import atomic_write_text, format_overrides, parse_overrides
from torchrl_sfl.agents.mss import MSS_RULES, MSSConfig, MSSTrainer, make_mss_planner, make_mss_policy
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.evaluation import Evaluator, Task, mean_se
from torchrl_sfl.evaluation.mss_diagnostics import mss_diagnostics, noop_share

ENVS = ("fourroom", "multiroom2", "multiroom3", "multiroom4")
#: ``--variant``: the layout's preset (``default``) or its ``-legacy`` twin (MSS_PRESETS)
VARIANTS = ("default", "legacy")
#: further diagnostic rows of the table: (run key, label, format of the mean over seeds)
EXTRA_ROWS = (
    ("success_uvfa_only", "success of the UVFA alone on the goal (no planner)", lambda v: f"{100 * v:.1f}%"),
    ("uvfa_spearman", "Spearman corr(UVFA distance, true steps), all pose pairs", lambda v: f"{v:.2f}"),
    ("uvfa_negative_share", "share of negative UVFA distances", lambda v: f"{v:.2f}"),
    ("uvfa_start_goal_uvfa", "UVFA distance start -> goal", lambda v: f"{v:.1f}"),
    ("uvfa_start_goal_true", "true steps start -> goal pose", lambda v: f"{v:.0f}"),
    ("uvfa_greedy_optimal_share", "greedy action starts a shortest path, all pose pairs", lambda v: f"{v:.2f}"),
    ("uvfa_greedy_random_optimal_share", "the same for a random action", lambda v: f"{v:.2f}"),
    ("uvfa_greedy_noop_share", "greedy action is a no-op, all pose pairs", lambda v: f"{v:.2f}"),
    ("noop_share", "no-op share of the whole replay", lambda v: f"{v:.2f}"),
    ("goal_exact_goal_obs", "replay states equal to the goal observation", lambda v: f"{v:.0f}"),
    ("goal_near_goal", "replay states within 2 moves of the goal cell", lambda v: f"{v:.0f}"),
    ("trusted_edges", "trusted landmark edges", lambda v: f"{v:.1f}"),
)
COLUMNS = {"fourroom": "FourRoom", "multiroom2": "MultiRoom-2", "multiroom3": "MultiRoom-3",
           "multiroom4": "MultiRoom-4"}
SECTION = "## MSS (MiniGrid)"


def env_factory(name: str, seed: int):
    if name == "fourroom":
        return lambda: MiniGridGoalEnv(layout="fourroom")
    if name.startswith("multiroom") and name[-1].isdigit():
        n = int(name[len("multiroom"):])
        return lambda: MiniGridGoalEnv(layout="multiroom", num_rooms=n, layout_seed=seed)
    raise ValueError(f"unknown env {name!r}; choose from {ENVS}")


@torch.no_grad()
def diagnostics(trainer: MSSTrainer, env: MiniGridGoalEnv, *, max_pairs: int | None = None) -> dict:
    """Ground-truth diagnostics of a trained agent (metrics only; :func:`mss_diagnostics`).

    ``noop_frac``: share of the last 5000 stored transitions whose next state equals the state
    (the figure of the rows before ``mss_diagnostics``). ``uvfa_dist_corr``: Pearson correlation
    of the UVFA distance with the exact step count over every ordered pair of poses of the layout
    (doors open). The rest is :func:`~torchrl_sfl.evaluation.mss_diagnostics.mss_diagnostics` over
    the whole replay (``noop_share``, ``goal_*``, ``uvfa_*``, ``landmark_*``, ``trusted_edges``).
    """
    replay = trainer.rb.storage[: len(trainer.rb)]
    out = mss_diagnostics(trainer.uvfa, trainer.planner, replay, env, max_pairs=max_pairs)
    last = noop_share(replay["pixels"][-5000:], replay["next", "pixels"][-5000:])
    out["noop_frac"] = round(last["noop_share"], 3)
    out["uvfa_dist_corr"] = round(out["uvfa_pearson"], 3)
    return out


def config_for(name: str, variant: str, overrides: dict | None = None):
    """The MSS config of env ``name``: its layout's preset (``variant="default"``) or that
    preset's ``-legacy`` twin, with ``overrides``."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {VARIANTS}")
    base = "fourroom" if name == "fourroom" else "multiroom"
    preset = base if variant == "default" else f"{base}-{variant}"
    return preset, MSSConfig.preset(preset, **(overrides or {}))


@torch.no_grad()
def uvfa_only_success(trainer: MSSTrainer, env: MiniGridGoalEnv, task: Task, *, episodes: int, seed: int) -> float:
    """Success of the same UVFA acting ``eps_eval``-greedily on the goal itself, without the planner."""
    cfg = trainer.cfg
    empty = make_mss_planner(cfg, trainer.obs_shape)  # no landmarks: every waypoint is the goal
    policy = make_mss_policy(trainer.uvfa, empty, cfg).eval()
    return Evaluator(env, [task], episodes_per_task=episodes).run(policy, seed=seed).success_rate


def run_one(name: str, seed: int, *, steps: int, time_budget: float, episodes: int, variant: str = "default",
            overrides: dict | None = None) -> dict:
    make_env = env_factory(name, seed)
    preset, cfg = config_for(name, variant, overrides)
    t0 = time.perf_counter()
    trainer = MSSTrainer(make_env, cfg, seed=seed)
    log = trainer.train(steps, progress=False, time_budget_s=time_budget)
    train_s = time.perf_counter() - t0
    env = make_env()
    task = Task(start=list(env.default_start_pose), goal=list(env.default_goal_pos),
                budget=env.max_steps, difficulty=name)
    trainer.policy.eval()
    t1 = time.perf_counter()
    res = Evaluator(env, [task], episodes_per_task=episodes).run(trainer.policy, seed=seed)
    eval_s = time.perf_counter() - t1
    diag = diagnostics(trainer, make_env())
    uvfa_only = uvfa_only_success(trainer, make_env(), task, episodes=episodes, seed=seed)
    return {
        "env": name, "seed": seed, "success_rate": res.success_rate, "success_uvfa_only": uvfa_only,
        "preset": preset, "overrides": format_overrides(overrides or {}), **diag,
        "env_steps": log["env_steps"], "updates": log["updates"],
        "train_s": round(train_s, 1), "eval_s": round(eval_s, 1),
        "landmarks": trainer.planner.n, "cells_visited": log.get("cells_visited"),
        "start": task.start, "goal": task.goal, "budget": task.budget, "episodes": episodes,
        "max_steps": steps, "time_budget_s": time_budget,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": "python benchmarks/mss_minigrid.py " + " ".join(sys.argv[1:]),
    }


def write_results(runs: list[dict], path: Path, command: str, threads: int) -> str:
    by_env: dict[str, list[dict]] = {}
    for r in runs:
        by_env.setdefault(r["env"], []).append(r)
    cells, steps, walls, seeds = [], [], [], []
    diag_noop, diag_cells, diag_corr = [], [], []
    extra = {key: [] for key, _, _ in EXTRA_ROWS}
    for e in ENVS:
        rs = sorted(by_env.get(e, []), key=lambda r: r["seed"])
        if not rs:
            cells.append("not run")
            for column in (steps, walls, seeds, diag_noop, diag_cells, diag_corr, *extra.values()):
                column.append("-")
            continue
        for key, _, fmt in EXTRA_ROWS:
            vals = [r[key] for r in rs if isinstance(r.get(key), (int, float))]
            extra[key].append(fmt(sum(vals) / len(vals)) if vals else "-")
        m, se = mean_se([100.0 * r["success_rate"] for r in rs])
        cells.append(f"{m:.1f} +- {se:.1f}%" if len(rs) > 1 else f"{m:.1f}% (1 seed, no SE)")
        steps.append(f"{sum(r['env_steps'] for r in rs) // len(rs)}")
        walls.append(f"{sum(r['train_s'] + r['eval_s'] for r in rs) / len(rs):.0f} s")
        seeds.append(",".join(str(r["seed"]) for r in rs))
        nf = [r["noop_frac"] for r in rs if "noop_frac" in r]
        cv = [r["cells_visited"] for r in rs if r.get("cells_visited") is not None]
        dc = [r["uvfa_dist_corr"] for r in rs if "uvfa_dist_corr" in r]
        diag_noop.append(f"{sum(nf) / len(nf):.2f}" if nf else "-")
        diag_cells.append(f"{sum(cv) / len(cv):.0f}" if cv else "-")
        diag_corr.append(f"{sum(dc) / len(dc):.2f}" if dc else "-")
    dates = sorted({r["date"] for r in runs})
    cmds = sorted({r.get("command", command) for r in runs})
    eps = sorted({r["episodes"] for r in runs})
    block = "\n".join([
        SECTION,
        "",
        "Success rate of MSS (supplement C.6, table-8 presets) on the paper's fixed-start,",
        f"fixed-goal MiniGrid protocol: {'/'.join(map(str, eps))} evaluation episodes per run, "
        "mean +- SE over seeds.",
        "Commands: " + "; ".join(f"`{c}`" for c in cmds) + ".",
        "Machine: 2-core CPU dev box, shared with other jobs,",
        f"torch threads = {threads}. Runs dated {dates[0]} .. {dates[-1]}.",
        "Training is capped per run (env steps or wall time, see columns) far below the",
        "paper's budget, so these are short-budget numbers, not a reproduction of its curves.",
        "",
        "| | " + " | ".join(COLUMNS[e] for e in ENVS) + " |",
        "|---|" + "---|" * len(ENVS),
        "| MSS success | " + " | ".join(cells) + " |",
        "| env steps per run (mean) | " + " | ".join(steps) + " |",
        "| wall time per run (train + eval, mean) | " + " | ".join(walls) + " |",
        "| seeds | " + " | ".join(seeds) + " |",
        "| diag: no-op share of last 5K transitions | " + " | ".join(diag_noop) + " |",
        "| diag: cells visited in training | " + " | ".join(diag_cells) + " |",
        "| diag: corr(UVFA distance, true steps), Pearson, all pose pairs | " + " | ".join(diag_corr) + " |",
        *[f"| diag: {label} | " + " | ".join(extra[key]) + " |" for key, label, _ in EXTRA_ROWS],
        "",
    ])
    text = path.read_text() if path.exists() else "# Results\n\n"
    # the "MSS (ours)" row of the MiniGrid table at the top, from the same runs
    main_cells = [c.replace("+-", "±").rstrip("%") if c != "not run" else c for c in cells]
    text = "\n".join(
        "| MSS (ours) | " + " | ".join(main_cells) + " |" if ln.startswith("| MSS (ours) |") else ln
        for ln in text.split("\n")
    )
    if SECTION in text:
        start = text.index(SECTION)
        nxt = text.find("\n## ", start + len(SECTION))
        old = text[start:] if nxt < 0 else text[start:nxt + 1]
        reading = old.find("\n**Reading")  # the hand-written reading below the table is kept
        if reading >= 0:
            block = block + "\n" + old[reading + 1:].rstrip("\n") + "\n"
        text = text[:start] + block + ("" if nxt < 0 else text[nxt + 1:])
    else:
        text = text.rstrip("\n") + "\n\n" + block
    path.write_text(text)
    return block


def check_resume(runs: list[dict], out: Path, *, steps: int, time_budget: float,
                 episodes: int, variant: str | None = None, overrides: list[str] | None = None) -> None:
    """Refuse to resume into ``out`` when its runs were made with other settings.

    ``--resume`` skips a finished (env, seed); a run of another step budget, time budget or
    episode count would otherwise stand in the table beside the new ones unnoticed; so would a
    run of another ``--variant`` or ``--set`` (checked when given; a record without them is of the
    default variant without overrides). Records written before the settings were stored carry
    only ``episodes`` and are checked on that.
    """
    asked = {"max_steps": steps, "time_budget_s": time_budget, "episodes": episodes}
    flags = {"max_steps": "--steps", "time_budget_s": "--time-budget", "episodes": "--eval-episodes"}
    for r in runs:
        for key, want in (("variant", variant), ("overrides", overrides)):
            have = r.get(key, "default" if key == "variant" else [])
            if want is not None and have != want:
                flag = "--variant" if key == "variant" else "--set"
                raise SystemExit(f"{out} holds {r['env']} seed {r['seed']} run with {flag} {have}, but this "
                                 f"command asks {flag} {want}: write to another --out.")
        for key, want in asked.items():
            if key in r and float(r[key]) != float(want):
                raise SystemExit(
                    f"{out} holds {r['env']} seed {r['seed']} run with {flags[key]} {r[key]}, "
                    f"but this command asks {flags[key]} {want}: pass the same {flags[key]} to "
                    f"resume it, or write to another --out.")


def main() -> None:
    p = argparse.ArgumentParser(description="MSS on the MiniGrid protocol")
    p.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--steps", type=int, default=30_000, help="max env steps per run")
    p.add_argument("--time-budget", type=float, default=240.0, help="max train seconds per run")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="runs/mss_minigrid.json")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--write-results", default=None, help="e.g. docs/results.md")
    p.add_argument("--command", default=None, help="the command to cite in docs (default: this one)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing; write the table from the runs already in --out")
    p.add_argument("--variant", choices=VARIANTS, default="default",
                   help="the layout's preset ('default': fourroom / multiroom) or its '-legacy' twin")
    p.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="MSSConfig overrides, e.g. --set eps_plan_act=0.0 planner_rule=ours (one or more items)")
    args = p.parse_args()
    try:
        overrides = parse_overrides(args.overrides, owner="MSSConfig", rules=MSS_RULES)
        for e in args.envs:
            config_for(e, args.variant, overrides)  # refuse a bad field before any run
    except ValueError as err:
        p.error(str(err))
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runs = json.loads(out.read_text()) if (args.resume and out.exists()) else []
    if args.resume and not args.report_only:
        check_resume(runs, out, steps=args.steps, time_budget=args.time_budget,
                     episodes=args.eval_episodes, variant=args.variant, overrides=format_overrides(overrides))
    done = {(r["env"], r["seed"]) for r in runs}
    if args.report_only:
        runs = json.loads(out.read_text())
    for e in [] if args.report_only else args.envs:
        for s in args.seeds:
            if (e, s) in done:
                continue
            r = run_one(e, s, steps=args.steps, time_budget=args.time_budget,
                        episodes=args.eval_episodes, variant=args.variant, overrides=overrides)
            runs.append(r)
            atomic_write_text(json.dumps(runs, indent=1), out)
            print(json.dumps(r), flush=True)
    if args.write_results:
        cmd = args.command or "python benchmarks/mss_minigrid.py " + " ".join(sys.argv[1:])
        print(write_results(runs, Path(args.write_results), cmd, args.threads))


if __name__ == "__main__":
    main()
