"""SFL on ViZDoom benchmark rows: run ``examples/sfl_vizdoom.py`` on the paper's maps and
write a success table beside the published numbers (the example runs as a subprocess).

Experiments (``--runs``; each runs the example with its own ``--out`` below ``--dir``):

* ``maze-fixed`` / ``maze-random``: the example's default generated 5x5 maze (seed 0),
  fixed spawn (start = the maze spawn, goals binned by geodesic distance 0-200/200-400/
  400-600 from it) or random spawn (SGM protocol).
* ``test1-fixed``: Test-1 (``deepmind_small`` MAP05), fixed spawn at (128, -64), disc
  protocol (Easy/Medium/Hard/Hardest, budgets 100-400).
* ``sgm-random``: SGM-Map = SPTM's train maze, MAP05 of a copy re-textured by
  :func:`torchrl_sfl.envs.retexture.retexture_wad` (seed 0, 5 variants), random spawn.
* ``test6-random``: Test-6 (``office2`` MAP05), random spawn.

``--write`` (re)writes the ``## SFL on ViZDoom`` section of docs/results.md (or ``--section``)
from every ``summary.json`` found below ``--dir`` (so runs made in separate jobs accumulate).
``--resume`` keeps existing checkpoints: finished runs are only evaluated again.

Usage (heavy: wrap in the lock; about 10 min per 100K env steps + evaluation):
    flock /tmp/heavy.lock python benchmarks/sfl_vizdoom.py --runs test1-fixed --frames 150000 \
        --dir runs/sfl_vizdoom_bench --write
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPTM = ROOT.parent / "shared" / "maps" / "sptm"
SECTION = "SFL on ViZDoom"

#: Published success rates (%), SFL paper Tables 1 and 2.
PAPER = {
    "test1-fixed": {"SFL": (85, 59, 62, 50), "MSS": (23, 9, 1, 1), "EC+SPTM": (48, 16, 2, 0)},
    "sgm-random": {"SFL": (92, 82, 67), "SGM": (92, 64, 26), "Random actions": (58, 22, 12)},
    "test6-random": {"SFL": (92, 66, 60), "SGM": (83, 43, 27), "Random actions": (80, 31, 18)},
}
LEVELS = ("easy", "medium", "hard", "hardest")
NAMES = {
    "maze-fixed": "generated maze 5x5 (seed 0), fixed spawn",
    "maze-random": "generated maze 5x5 (seed 0), random spawn",
    "test1-fixed": "Test-1 (deepmind_small MAP05), fixed spawn",
    "sgm-random": "SGM-Map (train maze, re-textured MAP05), random spawn",
    "test6-random": "Test-6 (office2 MAP05), random spawn",
}


def experiment_args(name: str, out: Path) -> list[str]:
    """Command-line arguments of ``examples/sfl_vizdoom.py`` for one experiment."""
    if name == "maze-fixed":
        return ["--protocol", "fixed"]
    if name == "maze-random":
        return ["--protocol", "random"]
    if name == "test1-fixed":
        return ["--wad", str(SPTM / "deepmind_small.wad_manymaps_test.wad"), "--map", "map05", "--protocol", "fixed"]
    if name == "test6-random":
        return ["--wad", str(SPTM / "office2.wad_manymaps_test.wad"), "--map", "map05", "--protocol", "random"]
    if name == "sgm-random":
        from torchrl_sfl.envs.retexture import retexture_wad

        out.mkdir(parents=True, exist_ok=True)
        wad = out / "train_retex.wad"
        if not wad.exists():
            retexture_wad(SPTM / "D3_battle_navigation_split.wad", wad, seed=0, map_name="MAP01", n_variants=5)
        return ["--wad", str(wad), "--map", "map05", "--protocol", "random"]
    raise ValueError(f"unknown experiment {name!r}; choose from {sorted(NAMES)}")


def _cell(v) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.0f}"


def render(directory: Path) -> str:
    """The results section from every ``summary.json`` below ``directory``."""
    rows, diag, commands = [], [], []
    for f in sorted(directory.glob("*/summary.json")):
        s = json.loads(f.read_text())
        exp, _, tag = f.parent.name.partition("@")
        levels = [lv for lv in LEVELS if lv in s["success_mean"]]
        cells = " / ".join(_cell(s["success_mean"][lv]) for lv in levels)
        steps = ", ".join(f"{n // 1000}K" for n in s["env_steps"])
        wall = ", ".join("–" if w is None else f"{w / 60:.0f} min" for w in s["train_wall_s"])
        paper = PAPER.get(exp, {})
        ref = "; ".join(f"{k} {'/'.join(map(str, v))}" for k, v in paper.items()) or "–"
        rnd = [r.get("random_actions_success") for r in s["runs"]]
        rnd_cells = "–"
        if rnd and all(rnd):
            mean = {lv: sum(r[lv] for r in rnd) / len(rnd) for lv in levels}
            rnd_cells = " / ".join(_cell(mean[lv]) for lv in levels)
        label = NAMES.get(exp, exp) + (f" [{tag}]" if tag else "")
        if "command" in s:  # paths relative to the repository, as a user would type them
            cmd = s["command"].replace(f"{ROOT}/", "").replace(f"{ROOT.parent}/", "../")
            commands.append(f"- {label}: `{cmd}`")
        rows.append(
            f"| {label} | {'/'.join(lv.capitalize() for lv in levels)} | **{cells}** | {rnd_cells} | {ref} | "
            f"{steps} | {wall} | {', '.join(map(str, s['seeds']))} | {s['preset']}, encoder {s['encoder']} | "
            f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime(f.stat().st_mtime))} |"
        )
        for r in s["runs"]:
            diag.append(
                f"| {label} | {r['seed']} | {r['landmarks']} | {r['edges']} | "
                f"{100 * r['coverage_r96']:.0f}% | {r['loc_err_median']:.0f} | {100 * r['loc_within_r96']:.0f}% | "
                f"{r['train_fps']:.0f} | {r.get('eval_wall_s', float('nan')) / 60:.1f} min |"
            )
    lines = [
        "Success rate (%) per difficulty, one episode per start-goal pair (50 pairs per level, pair seed 0), "
        "success = within 63 map units of the goal within the budget; our numbers in bold beside the paper's "
        "(SFL: 2M env steps, 5 seeds, SPTM's pretrained ResNet-18 features). Ours: features learned in-project "
        "from scratch (TCL), the CPU preset, far fewer env steps (column 'env steps'), 1 seed. Command: "
        "`flock /tmp/heavy.lock python benchmarks/sfl_vizdoom.py --runs <experiment> --frames <N> --dir "
        "runs/sfl_vizdoom_bench --write` (= `python examples/sfl_vizdoom.py` with the map flags of "
        "`benchmarks/sfl_vizdoom.py:experiment_args`; each row's exact command is listed below the table); "
        "2-core CPU dev box, shared with other jobs (the train wall and steps/s columns include that).",
        "",
        "| map, protocol | levels | ours (bold) | random actions, same tasks | paper | env steps | train wall | "
        "training seeds | preset | finished (UTC) |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        *(["Each row's run (the example's own command line, as the benchmark called it):", "", *commands, ""]
          if commands else []),
        "Ground-truth diagnostics of the final landmark graph (the agent never sees poses): coverage = "
        "fraction of free 16-unit cells within 96 map units (Euclidean) of a landmark's true pose; "
        "localisation error = distance between a localised training step's true position and its "
        "landmark's (median over the last 20K localised steps) and the fraction within 96 units.",
        "",
        "| map, protocol | seed | landmarks | edges | coverage | loc. error (units) | loc. within 96 | train steps/s "
        "| SFL eval wall |",
        "|---|---|---|---|---|---|---|---|---|",
        *diag,
    ]
    return "\n".join(lines)


def plot_graphs(directory: Path, images: Path) -> list[Path]:
    """One top-down picture per run: the map, the final landmarks at their true positions and
    the graph's edges (``result.json["graph"]``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from torchrl_sfl.envs.geometry import MapGeometry
    from torchrl_sfl.envs.mazes import generate_maze
    from torchrl_sfl.plotting.maps import plot_landmark_graph, plot_map

    written = []
    for f in sorted(directory.glob("*/seed*/result.json")):
        r = json.loads(f.read_text())
        if "graph" not in r:
            continue
        exp = f.parent.parent.name
        base = exp.partition("@")[0]
        a = experiment_args(base, f.parent.parent)
        geo = (MapGeometry.from_wad(a[a.index("--wad") + 1], a[a.index("--map") + 1]) if "--wad" in a
               else generate_maze(rows=5, cols=5, seed=0).geometry)
        slots = r["graph"]["slots"]
        pos = np.array(r["graph"]["xy"], dtype=float).reshape(-1, 2)
        index = {s_: i for i, s_ in enumerate(slots)}
        edges = [(index[i], index[j]) for i, j in r["graph"]["edges"] if i in index and j in index]
        ok = np.isfinite(pos).all(1)
        ax = plot_map(geo, objects=False, title=f"{exp} seed {r['seed']}: {r['landmarks']} landmarks, "
                                                f"{r['edges']} edges, {r['env_steps'] // 1000}K steps")
        plot_landmark_graph(ax, np.where(ok[:, None], pos, np.nan),
                            np.array([e for e in edges if ok[e[0]] and ok[e[1]]]).reshape(-1, 2))
        out = images / f"sfl_vizdoom_{exp.replace('@', '_')}_seed{r['seed']}.png"
        images.mkdir(parents=True, exist_ok=True)
        ax.figure.savefig(out, dpi=90, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(out)
    return written


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="*", default=[], choices=sorted(NAMES))
    p.add_argument("--frames", type=int, default=None, help="training env steps per run (default: preset's)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--pairs", type=int, default=50)
    p.add_argument("--dir", default="runs/sfl_vizdoom_bench")
    p.add_argument("--write", action="store_true", help="rewrite our section of docs/results.md")
    p.add_argument("--section", default=SECTION,
                   help=f"the docs/results.md section that --write replaces (default {SECTION!r})")
    p.add_argument("--plot", action="store_true", help="draw each run's final graph to docs/images/")
    p.add_argument("--tag", default="", help="suffix of the run folders (<experiment>@<tag>), e.g. 300k")
    p.add_argument("--resume", action="store_true",
                   help="continue (or only re-evaluate) runs from their checkpoints instead of starting fresh")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more example flags")
    args = p.parse_args(argv)
    directory = Path(args.dir)
    for name in args.runs:
        out = directory / (f"{name}@{args.tag}" if args.tag else name)
        argv_ex = experiment_args(name, out) + ["--out", str(out), "--seeds", str(args.seeds),
                                                 "--pairs", str(args.pairs), "--no-progress",
                                                 "--random-baseline"] + ([] if args.resume else ["--fresh"])
        if args.frames is not None:
            argv_ex += ["--frames", str(args.frames)]
        argv_ex += args.extra
        print(f"[{time.strftime('%H:%M:%S')}] {name}: examples/sfl_vizdoom.py {' '.join(argv_ex)}", flush=True)
        # the example as a user runs it; it writes <out>/summary.json, which render() reads
        subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), *argv_ex], check=True)
    body = render(directory)
    if args.plot:
        for path in plot_graphs(directory, ROOT / "docs" / "images"):
            print("wrote", path)
    print(body)
    if args.write:
        try:
            from benchmarks.report import replace_section  # imported as a package (tests, python -m)
        except ModuleNotFoundError:  # run as a script: python benchmarks/sfl_vizdoom.py
            from report import replace_section

        replace_section(ROOT / "docs" / "results.md", args.section, body)


if __name__ == "__main__":
    main()
