"""Paired comparison of two sets of MiniGrid benchmark runs (same layout, same seeds).

Reads ``<dir>/seed<k>/result.json`` under each directory (as ``benchmarks/sfl_minigrid.py``
writes them), keeps the seeds both have, and prints the per-seed success of each, their mean
+- standard error, the paired difference (B - A) with its standard error, and how many seeds
went up or down. Used for the paired figures of ``docs/results.md``:

    python benchmarks/compare_runs.py runs/b120/multiroom-3 runs/rp/multiroom-3

With a single directory it prints that set alone; ``--pool`` adds more directories of the
same layout whose runs are pooled with B's (e.g. held-out seeds).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from torchrl_sfl.evaluation import mean_se


def load(directory: Path) -> dict[int, float]:
    """Seed -> success in % of every finished run under ``directory``."""
    out = {}
    for f in directory.glob("seed*/result.json"):
        m = re.fullmatch(r"seed(\d+)", f.parent.name)
        if m:
            out[int(m.group(1))] = 100.0 * json.loads(f.read_text())["success"]
    if not out:
        raise SystemExit(f"no finished runs (seed<k>/result.json) under {directory}: check the path")
    return out


def _fmt(values: list[float]) -> str:
    m, se = mean_se(values)
    return f"{m:.1f} ± {se:.1f} (n={len(values)})"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="runs of one layout, e.g. runs/b120/multiroom-3")
    p.add_argument("b", type=Path, nargs="?", help="the same layout's runs to compare with (paired by seed)")
    p.add_argument("--pool", type=Path, nargs="+", default=[], help="more runs pooled with b's (or a's)")
    args = p.parse_args(argv)
    a = load(args.a)
    if args.b is None:
        print(f"{args.a}: seeds {sorted(a)} success {[round(a[k]) for k in sorted(a)]} = {_fmt(list(a.values()))}")
        pooled = dict(a)
    else:
        b = load(args.b)
        seeds = sorted(set(a) & set(b))
        if not seeds:
            raise SystemExit(f"{args.a} and {args.b} share no seed: nothing to pair")
        diff = [b[k] - a[k] for k in seeds]
        print(f"seeds {seeds}")
        print(f"A {args.a}: {[round(a[k]) for k in seeds]} = {_fmt([a[k] for k in seeds])}")
        print(f"B {args.b}: {[round(b[k]) for k in seeds]} = {_fmt([b[k] for k in seeds])}")
        m, se = mean_se(diff)
        print(f"B - A: {m:+.1f} (SE {se:.1f}); up {sum(d > 0 for d in diff)}, down {sum(d < 0 for d in diff)}")
        pooled = {k: b[k] for k in seeds}
    for extra in args.pool:
        more = load(extra)
        clash = sorted(set(more) & set(pooled))
        if clash:
            raise SystemExit(f"--pool {extra} repeats seeds {clash}: pool only distinct seeds")
        pooled.update(more)
    if args.pool:
        print(f"pooled seeds {sorted(pooled)}: {_fmt(list(pooled.values()))}")


if __name__ == "__main__":
    main()
