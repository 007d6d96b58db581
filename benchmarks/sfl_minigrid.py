"""SFL on the paper's MiniGrid protocol: FourRoom 9x9 and MultiRoom-2/3/4, several seeds.

Each run trains with ``examples/sfl_minigrid.py``, run as a subprocess (fixed start, goal
given as an observation, 100 evaluation episodes; ``--eval-interval N`` also evaluates every N
env steps, for learning curves in the run's ``log/``), which stores ``result.json`` under
``--out/<layout>/seed<k>``; finished runs are skipped, so a killed benchmark resumes (a
finished run that trained under other ``--set`` overrides is refused, not reused). With
``--write`` the SFL row of the success table in ``docs/results.md`` is replaced, with mean
+- standard error over seeds, env steps, wall time and training env steps/s.

    python benchmarks/sfl_minigrid.py --layouts fourroom --seeds 0 1 2 3 4 --write
    python benchmarks/sfl_minigrid.py --layouts multiroom-2 multiroom-3 multiroom-4 --seeds 0 1 2 3 4 --write
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import shlex
import subprocess
import sys
from pathlib import Path

from torchrl_sfl.agents import SFLConfig, parse_overrides
from torchrl_sfl.evaluation import mean_se

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "sfl_minigrid.py"

COLUMNS = ["fourroom", "multiroom-2", "multiroom-3", "multiroom-4"]
HEADERS = {"fourroom": "FourRoom", "multiroom-2": "MultiRoom-2", "multiroom-3": "MultiRoom-3",
           "multiroom-4": "MultiRoom-4"}


def _preset_of(layout: str | None) -> str | None:
    if layout is None:
        return None
    return "minigrid-multiroom" if layout.startswith("multiroom") else "minigrid-fourroom"


def _resolved(overrides: dict, other: dict, preset: str | None) -> dict:
    """The values of the fields named in either override set, under ``preset``."""
    if preset is None:
        return overrides
    base = SFLConfig.preset(preset)
    return {k: overrides.get(k, getattr(base, k, None)) for k in {*overrides, *other}}


def expected_env_steps(layout: str, frames: int | None, extra: list[str]) -> int:
    """The env steps a run of ``layout`` trains under ``--frames frames`` and ``--set extra``:
    the example's batches of ``16 * num_envs`` (8 envs) steps, as many as fit in total_frames."""
    overrides = {"frames_per_batch": 16 * 8}
    if frames is not None:
        overrides["total_frames"] = frames
    overrides.update(parse_overrides(extra))  # like the example: --set wins over --frames
    cfg = SFLConfig.preset(_preset_of(layout), **overrides)
    return cfg.total_frames // cfg.frames_per_batch * cfg.frames_per_batch


def check_finished_run(done: dict, res_file: Path, extra: list[str], layout: str | None = None,
                       frames: int | None = None) -> None:
    """Refuse to reuse a finished run that did not run under the ``--set`` overrides ``extra``
    (and, with ``layout``, for the env steps that ``--frames frames`` asks).

    A finished run is skipped, so without this check a benchmark rerun with a new ``--set``
    into an old ``--out`` would report the old runs under the new command. The overrides are
    compared as parsed values, the last of a repeated field winning, as in the config. With
    ``layout``, an override is compared with the value of the layout's *current* preset: a run
    trained with ``--set`` of a value the preset has since adopted matches a command without
    it (a preset change after a run without ``--set`` is not seen). A run re-evaluated
    (``eval_set``) must match on those overrides too, since its success came from them. Runs
    from before the overrides were recorded (neither key) cannot be checked.
    """
    preset = _preset_of(layout)
    asked = parse_overrides(extra)
    for key, what in (("train_set", "trained"), ("eval_set", "re-evaluated")):
        if key not in done:
            continue
        have = parse_overrides(done[key])
        if _resolved(have, asked, preset) != _resolved(asked, have, preset):
            old = " ".join(f"--set {x}" for x in done[key]) or "no --set"
            new = " ".join(f"--set {x}" for x in extra) or "no --set"
            raise SystemExit(
                f"{res_file} was {what} with {old}, but this command asks {new}: write to another "
                f"--out, or pass --reevaluate for an evaluation-only change")
    check_env_steps(done, res_file, extra, layout, frames)


def check_env_steps(done: dict, res_file: Path, extra: list[str], layout: str | None, frames: int | None) -> None:
    """Refuse a finished run (also one to re-evaluate, which would otherwise train on to the
    new length) whose env steps are not the ones this command asks."""
    if layout is None or "env_steps" not in done:
        return
    want = expected_env_steps(layout, frames, extra)
    if int(done["env_steps"]) != want:
        if "total_frames" in parse_overrides(extra):
            asked = f"--set total_frames={parse_overrides(extra)['total_frames']}"
        elif frames is not None:
            asked = f"--frames {frames}"
        else:
            asked = "the preset's total_frames"
        raise SystemExit(
            f"{res_file} trained {done['env_steps']} env steps, but this command asks {want} "
            f"({asked}): write to another --out, or ask for the same length")


def example_argv(layout: str, seed: int, out: Path, frames: int | None, extra: list[str],
                 rebuild_graph: bool = False, eval_interval: int | None = None) -> list[str]:
    """The command-line arguments of ``examples/sfl_minigrid.py`` for one run."""
    argv = ["--out", str(out), "--seed", str(seed), "--no-progress"]
    if layout.startswith("multiroom"):
        argv += ["--layout", "multiroom", "--num-rooms", layout.split("-")[1]]
    else:
        argv += ["--layout", layout]
    if frames is not None:
        argv += ["--frames", str(frames)]
    if eval_interval is not None:
        argv += ["--eval-interval", str(eval_interval)]
    for item in extra:
        argv += ["--set", item]
    if rebuild_graph:
        argv.append("--rebuild-graph")
    return argv


def run_example(argv: list[str], out: Path) -> dict:
    """Run ``examples/sfl_minigrid.py argv`` in a subprocess and return its ``result.json``.

    The example's output (progress, its refusals) goes to this process's terminal; a failed
    run stops the benchmark with the example's exit status."""
    proc = subprocess.run([sys.executable, str(EXAMPLE), *argv])
    if proc.returncode != 0:
        raise SystemExit(f"examples/sfl_minigrid.py {shlex.join(argv)} failed (exit status {proc.returncode})")
    return json.loads((out / "result.json").read_text())


def run_one(layout: str, seed: int, out: Path, frames: int | None, extra: list[str], reevaluate: bool = False,
            rebuild_graph: bool = False, eval_interval: int | None = None) -> dict:
    res_file = out / "result.json"
    if res_file.exists():
        done = json.loads(res_file.read_text())
        if not reevaluate:
            check_finished_run(done, res_file, extra, layout, frames)
            return done
        check_env_steps(done, res_file, extra, layout, frames)
    return run_example(example_argv(layout, seed, out, frames, extra, rebuild_graph, eval_interval), out)


def write_row(results: dict[str, list[dict]], command: str, results_md: Path, label: str = "SFL (ours)") -> None:
    cells, notes = [], []
    for col in COLUMNS:
        rs = results.get(col)
        if not rs:
            cells.append("not run")
            continue
        m, se = mean_se([100.0 * r["success"] for r in rs])
        cells.append(f"{m:.1f} ± {se:.1f}" if len(rs) > 1 else f"{m:.1f} (1 seed)")
        steps = sorted({r["env_steps"] for r in rs})
        wall = sum(r["train_wall_s"] for r in rs) / len(rs)
        fps = sum(r["train_fps"] for r in rs) / len(rs)
        notes.append(
            f"{HEADERS[col]}: {len(rs)} seeds ({', '.join(str(r['seed']) for r in rs)}), "
            f"{'/'.join(str(s) for s in steps)} env steps, {wall:.0f} s training per run, "
            f"{fps:.0f} env steps/s; per-seed success {[round(100 * r['success']) for r in rs]}"
        )
    row = f"| {label} | " + " | ".join(cells) + " |"
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    note = (
        f"- {label}: `{command}`; 100 evaluation episodes per seed; 2-core CPU dev box "
        f"(Python {platform.python_version()}); {date}. " + "; ".join(notes) + "."
    )
    text = results_md.read_text() if results_md.exists() else "# Results\n"
    lines = text.split("\n")
    lines = [ln for ln in lines if not ln.startswith(f"| {label} |") and not ln.startswith(f"- {label}:")]
    # insert the row after the last method row of the MiniGrid table, the note after its notes
    idx = max((i for i, ln in enumerate(lines) if ln.startswith("| Random actions |") or ln.startswith("| SFL (ours")),
              default=None)
    if idx is None:
        lines += ["", "| method | FourRoom | MultiRoom-2 | MultiRoom-3 | MultiRoom-4 |", "|---|---|---|---|---|", row,
                  "", note]
    else:
        lines.insert(idx + 1, row)
        j = max(i for i, ln in enumerate(lines) if ln.startswith("- Random actions:") or ln.startswith("- SFL (ours"))
        lines.insert(j + 1, note)
    results_md.write_text("\n".join(lines))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layouts", nargs="+", default=["fourroom"], choices=COLUMNS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--eval-interval", type=int, default=None, metavar="N",
                   help="also evaluate every N env steps (the example's --eval-interval; learning curves "
                        "in each run's log/); a finished run is reused as it is")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--out", default="runs/bench_sfl_minigrid")
    p.add_argument("--write", action="store_true", help="update docs/results.md")
    p.add_argument("--command", default=None, help="the command to cite in docs (default: this one)")
    p.add_argument("--label", default="SFL (ours)", help="the table row's method name")
    p.add_argument("--rebuild-graph", action="store_true",
                   help="with --reevaluate: form the edges again under this command's --set filters first "
                        "(this alone changes the edges, see examples/sfl_minigrid.py --rebuild-graph)")
    p.add_argument("--reevaluate", action="store_true",
                   help="evaluate finished runs again from their checkpoints (after an evaluation-only change); "
                        "training figures are kept")
    args = p.parse_args(argv)
    if args.rebuild_graph and not args.reevaluate:
        # finished runs would return their stored result untouched, new ones be rebuilt after training
        p.error("--rebuild-graph needs --reevaluate")
    command = args.command or "python benchmarks/sfl_minigrid.py " + shlex.join(
        argv if argv is not None else sys.argv[1:])
    results: dict[str, list[dict]] = {}
    out = Path(args.out)
    for layout in args.layouts:
        for seed in args.seeds:
            r = run_one(layout, seed, out / layout / f"seed{seed}", args.frames, args.set, args.reevaluate,
                        args.rebuild_graph, args.eval_interval)
            results.setdefault(layout, []).append(r)
            print(f"{layout} seed {seed}: success {r['success']:.2f} in {r['train_wall_s']:.0f} s", flush=True)
    # keep the other columns' finished runs in the row too
    for col in COLUMNS:
        if col in results:
            continue
        done = sorted((out / col).glob("seed*/result.json"))
        if done:
            results[col] = [json.loads(f.read_text()) for f in done]
            if args.write:  # the row credits them to this command
                for f, r in zip(done, results[col]):
                    check_finished_run(r, f, args.set, col, args.frames)
    if args.write:
        write_row(results, command, ROOT / "docs" / "results.md", label=args.label)


if __name__ == "__main__":
    main()
