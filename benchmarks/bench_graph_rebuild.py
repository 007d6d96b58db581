"""Time ``LandmarkGraph.rebuild`` on synthetic landmark graphs of growing size.

The synthetic graph of ``L`` landmarks is reproducible (``--seed``): the landmarks lie at
uniform random positions in a ``sqrt(L) x sqrt(L)`` square and each has counted 1 to 29
transitions to each of its 8 nearest neighbours. The graph uses the ``vizdoom-random``
edge settings (symmetric counts, the median count as threshold, each vertex's top-5
edges, ``-log`` probability weights), so shortest paths are long: about 100 hops at
L = 5,000.

    flock /tmp/heavy.lock python benchmarks/bench_graph_rebuild.py --sizes 500 1000 2500 5000 \\
        --repeats 3 --reference --json outputs/bench_graph_rebuild.json

``rebuild`` forms the edges and their weights; shortest paths are computed on demand
(:class:`~torchrl_sfl.landmarks.planning.ShortestPaths`), a column per target the first
time a plan heads there. For each size the script reports the median over ``--repeats``
rebuilds of: ``rebuild``; the first planning round after it (8 envs: the landmarks
reachable from each env's landmark, and the next hop and hop count to a target each);
their sum, the time from new counts to the first plans; and ``all pairs``, every column
(what the eager tables cost). Peak memory is the peak resident set (``VmHWM``) of a
fresh subprocess per size that builds the graph, rebuilds it once and plans one round,
with its growth in brackets. ``--reference`` also times the previous ``rebuild``, which
computed the all-pairs tables every time (scipy's Dijkstra from every target, hop counts
by pointer jumping), on the same graphs in the same run, checks that its tables equal the
on-demand ones at every pair, and reports the speed ratio. The last lines are the
exponents of power laws fitted to the time from new counts to the first plans against
``L``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy
import torch
from scipy.spatial import cKDTree

from torchrl_sfl.landmarks import planning
from torchrl_sfl.landmarks.graph import LandmarkGraph

NEIGHBOURS = 8
EDGE_SETTINGS = dict(delta_edge="median", top_k=5, symmetric=True)  # the vizdoom-random preset


def synthetic_graph(size: int, *, seed: int = 0) -> LandmarkGraph:
    """A full landmark graph whose transition counts link spatial neighbours.

    Example:
        >>> g = synthetic_graph(50)
        >>> g.rebuild()
        >>> int(g.valid.sum()), bool(g.adjacency.any())
        (50, True)
    """
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, np.sqrt(size), size=(size, 2))
    k = min(NEIGHBOURS, size - 1)
    g = LandmarkGraph(capacity=size, obs_shape=(1,), sf_dim=2, **EDGE_SETTINGS)
    g.valid.fill_(True)
    g.order.copy_(torch.arange(size))
    g.next_order.fill_(size)
    if k > 0:
        _, nearest = cKDTree(pos).query(pos, k=k + 1)
        src = torch.from_numpy(np.repeat(np.arange(size), k))
        dst = torch.from_numpy(nearest[:, 1:].reshape(-1))
        g.counts[src, dst] = torch.from_numpy(rng.integers(1, 30, size=src.numel()).astype(np.float32))
    return g


# ---------------------------------------------------------------------------- timing
PLAN_ENVS = 8  # a planning round: this many envs plan at once (the presets' 8 envs)


def plan_round(g: LandmarkGraph, *, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What a planning round of :data:`PLAN_ENVS` envs reads from the graph: the landmarks
    reachable from each env's landmark, and the next hop and hop count from there to a
    target (random, seeded)."""
    gen = torch.Generator().manual_seed(seed)
    source = torch.randint(0, g.capacity, (PLAN_ENVS,), generator=gen)
    target = torch.randint(0, g.capacity, (PLAN_ENVS,), generator=gen)
    return g.reachable(source), g.next_hop_at(source, target), g.hops_at(source, target)


def time_rebuilds(size: int, name: str, *, repeats: int, seed: int) -> dict:
    """Median seconds of ``rebuild`` and of what planning then costs.

    ``"new"``: ``rebuild`` (edges and weights; paths are computed on demand), then one
    planning round (:func:`plan_round`: reachable sets and paths for 8 envs, the cost of the
    first plans after a rebuild), then every column (``all pairs``, what the eager tables
    cost). ``"previous"``: ``rebuild`` followed by the all-pairs tables of
    :func:`~torchrl_sfl.landmarks.planning.next_hop_tables`, which the previous ``rebuild``
    computed every time.
    """
    g = synthetic_graph(size, seed=seed)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        g.rebuild()
        t1 = time.perf_counter()
        if name == "new":
            plan_round(g, seed=seed)
            t2 = time.perf_counter()
            tables = g.paths().tables()
            t3 = time.perf_counter()
            runs.append({"rebuild": t1 - t0, "plan": t2 - t1, "all_pairs": t3 - t2, "total": t2 - t0})
        else:
            nh, hops = planning.next_hop_tables(g.edge_weight)
            nh[~g.valid], hops[~g.valid] = -1, -1
            tables = nh, hops
            t2 = time.perf_counter()
            runs.append({"rebuild": t1 - t0, "all_pairs": t2 - t1, "total": t2 - t0})
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    reach = tables[1] >= 0
    return {**med, "runs": runs, "edges": int(g.adjacency.sum()), "max_hops": int(tables[1].max()),
            "reachable_pairs": float(reach.float().mean()), "tables": tables}


def peak_rss_mib() -> float:
    """Peak resident set of this process image in MiB.

    ``VmHWM`` from ``/proc/self/status``: unlike ``ru_maxrss``, it does not carry over the
    size of the parent process that started this one. ``ru_maxrss`` where ``/proc`` is missing.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def peak_memory(size: int, name: str, *, seed: int, threads: int) -> dict:
    """Peak resident set of a fresh subprocess that rebuilds once, and its growth over the rebuild (MiB)."""
    cmd = [sys.executable, __file__, "--memory-probe", str(size), name, "--seed", str(seed), "--threads", str(threads)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _memory_probe(size: int, name: str, seed: int) -> None:
    g = synthetic_graph(size, seed=seed)
    before = peak_rss_mib()
    g.rebuild()
    if name == "new":
        plan_round(g, seed=seed)
    else:
        planning.next_hop_tables(g.edge_weight)
    after = peak_rss_mib()
    print(json.dumps({"peak_rss_mib": after, "growth_mib": after - before}))


def power_law_exponent(sizes: list[int], seconds: list[float]) -> float:
    """Slope of ``log(seconds)`` against ``log(size)``.

    Example:
        >>> round(power_law_exponent([10, 20, 40], [1.0, 4.0, 16.0]), 6)
        2.0
    """
    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


def markdown_table(rows: list[dict], reference: bool) -> str:
    head = ["L", "edges", "max hops", "rebuild", "first plan round", "rebuild + plan round", "all pairs",
            "peak memory (growth)"]
    if reference:
        head += ["previous rebuild (with all-pairs tables)", "previous peak memory (growth)", "speed-up"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        new = r["new"]
        cells = [f"{r['size']:,}", f"{new['edges']:,}", str(new["max_hops"]), _seconds(new["rebuild"]),
                 _seconds(new["plan"]), _seconds(new["total"]), _seconds(new["all_pairs"]), _mem(new)]
        if reference:
            old = r["previous"]
            cells += [_seconds(old["total"]), _mem(old), f"{old['total'] / new['total']:.0f}x"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _seconds(x: float) -> str:
    return f"{x * 1e3:.0f} ms" if x < 1 else f"{x:.2f} s"


def _mem(r: dict) -> str:
    m = r.get("memory")
    return f"{m['peak_rss_mib']:,.0f} MiB ({m['growth_mib']:,.0f})" if m else "-"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2500, 5000])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (scipy's Dijkstra is single-threaded)")
    p.add_argument("--reference", action="store_true",
                   help="also time the previous rebuild (all-pairs tables every time) and check equal tables")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--memory-probe", nargs=2, metavar=("L", "IMPL"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.memory_probe:
        _memory_probe(int(a.memory_probe[0]), a.memory_probe[1], a.seed)
        return {}
    names = ["new", "previous"] if a.reference else ["new"]
    rows = []
    for size in a.sizes:
        row = {"size": size}
        for name in names:
            r = time_rebuilds(size, name, repeats=a.repeats, seed=a.seed)
            if not a.no_memory:
                r["memory"] = peak_memory(size, name, seed=a.seed, threads=a.threads)
            row[name] = r
            parts = ", ".join(f"{k} {_seconds(r[k])}" for k in ("rebuild", "plan", "all_pairs", "total") if k in r)
            print(f"L={size} {name}: {parts}, max hops {r['max_hops']}", flush=True)
        if a.reference:
            same = all(torch.equal(x, y) for x, y in zip(row["new"]["tables"], row["previous"]["tables"]))
            if not same:
                raise AssertionError(f"L={size}: the on-demand and the all-pairs tables differ")
            row["tables_equal"] = same
        for name in names:
            del row[name]["tables"]
        rows.append(row)
    print()
    print(markdown_table(rows, a.reference))
    sizes = [r["size"] for r in rows]
    args = argv if argv is not None else sys.argv[1:]
    out = {
        "command": " ".join(["python", "benchmarks/bench_graph_rebuild.py", *args]),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "platform": {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
                     "scipy": scipy.__version__, "cpu": platform.processor() or platform.machine(),
                     "threads": a.threads},
        "edge_settings": EDGE_SETTINGS, "neighbours": NEIGHBOURS, "seed": a.seed, "repeats": a.repeats,
        "rows": rows,
    }
    if len(sizes) >= 2:
        print()
        for name in names:
            k = power_law_exponent(sizes, [r[name]["total"] for r in rows])
            out[f"exponent_{name}"] = k
            print(f"{name}: time to the first plans after a rebuild ~ L^{k:.2f}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
