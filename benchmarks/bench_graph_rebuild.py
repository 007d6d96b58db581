"""Time ``LandmarkGraph.rebuild`` on synthetic landmark graphs of growing size.

The synthetic graph of ``L`` landmarks is reproducible (``--seed``): the landmarks lie at
uniform random positions in a ``sqrt(L) x sqrt(L)`` square and each has counted 1 to 29
transitions to each of its 8 nearest neighbours. The graph uses the ``vizdoom-random``
edge settings (symmetric counts, the median count as threshold, each vertex's top-5
edges, ``-log`` probability weights), so shortest paths are long: about 100 hops at
L = 5,000.

    flock /tmp/heavy.lock python benchmarks/bench_graph_rebuild.py --sizes 500 1000 2500 5000 \\
        --repeats 3 --reference --json outputs/bench_graph_rebuild.json

For each size the script reports the median over ``--repeats`` rebuilds of the whole
``rebuild`` and of two parts of it, timed inside the same rebuilds: scipy's Dijkstra from
every target (the same call in both implementations) and the hop tables (the hop counts
from Dijkstra's predecessor trees). Peak memory is the peak resident set (``VmHWM``) of a
fresh subprocess per size that builds the graph and rebuilds it once, with its growth over
the rebuild in brackets. ``--reference`` also times the previous
implementation (a private copy below: a full ``L x L`` pass per hop of the longest path)
on the same graphs in the same run, checks that both give the same tables, and reports
the speed ratio. The last line is the exponent of a power law fitted to rebuild time
against ``L``.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterator
from unittest import mock

import numpy as np
import scipy
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from torchrl_sfl.landmarks import graph as graph_module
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


# ------------------------------------------------------------------ previous implementation
def _previous_hop_loop(next_hop: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The previous implementation's hop counts: one full ``(L, L)`` pass per hop."""
    L = next_hop.shape[0]
    reach = np.isfinite(dist)
    hops = np.where(reach, 0, -1).astype(np.int64)
    cur = np.where(reach, np.broadcast_to(np.arange(L)[:, None], (L, L)), -1)
    tgt = np.broadcast_to(np.arange(L)[None, :], (L, L))
    active = reach & (cur != tgt)
    for _ in range(L):
        if not active.any():
            break
        cur = np.where(active, next_hop[np.where(active, cur, 0), tgt], cur)
        hops = hops + active
        active = active & (cur != tgt)
    return hops


def _previous_shortest_path_tables(weights: torch.Tensor, timers: dict[str, float] | None = None):
    """``shortest_path_tables`` before the pointer jumping (dense csr conversion, hop loop)."""
    w = weights.detach().cpu().double().numpy()
    finite = np.isfinite(w)
    if (w[finite] < 0).any():
        raise ValueError("edge weights must be non-negative for Dijkstra")
    L = w.shape[0]
    w = np.where(finite, np.maximum(w, 1e-12), 0.0)
    np.fill_diagonal(w, 0.0)
    graph_t = csr_matrix(w.T)
    t0 = time.perf_counter()
    dist_t, pred_t = dijkstra(graph_t, directed=True, return_predecessors=True)
    t1 = time.perf_counter()
    dist = dist_t.T
    next_hop = pred_t.T.astype(np.int64)
    next_hop[next_hop < 0] = -1
    np.fill_diagonal(next_hop, np.arange(L))
    t2 = time.perf_counter()
    hops = _previous_hop_loop(next_hop, dist)
    t3 = time.perf_counter()
    if timers is not None:
        timers["dijkstra"] += t1 - t0
        timers["hops"] += t3 - t2
    return torch.from_numpy(next_hop), torch.from_numpy(hops), torch.from_numpy(dist).float()


# ---------------------------------------------------------------------------- timing
def _timed(fn: Callable, timers: dict[str, float], key: str) -> Callable:
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            timers[key] += time.perf_counter() - t0
    return wrapper


@contextlib.contextmanager
def _implementation(name: str, timers: dict[str, float]) -> Iterator[None]:
    """Run ``rebuild`` with the current (``"new"``) or previous tables, timing their parts."""
    if name == "new":
        with mock.patch.object(planning, "dijkstra", _timed(dijkstra, timers, "dijkstra")), \
                mock.patch.object(planning, "tree_depths", _timed(planning.tree_depths, timers, "hops")):
            yield
    else:
        def previous(w):
            nh, hops, _ = _previous_shortest_path_tables(w, timers)
            return nh, hops
        with mock.patch.object(graph_module, "next_hop_tables", previous):
            yield


def time_rebuilds(size: int, name: str, *, repeats: int, seed: int) -> dict:
    """Median seconds of ``rebuild`` and of its Dijkstra and hop-table parts."""
    g = synthetic_graph(size, seed=seed)
    runs = []
    for _ in range(repeats):
        timers = {"dijkstra": 0.0, "hops": 0.0}
        with _implementation(name, timers):
            t0 = time.perf_counter()
            g.rebuild()
            total = time.perf_counter() - t0
        runs.append({"rebuild": total, **timers})
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    reach = g.hops >= 0
    return {**med, "runs": runs, "edges": int(g.adjacency.sum()), "max_hops": int(g.hops.max()),
            "reachable_pairs": float(reach.float().mean()), "tables": (g.next_hop.clone(), g.hops.clone())}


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
    with _implementation(name, {"dijkstra": 0.0, "hops": 0.0}):
        g.rebuild()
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
    head = ["L", "edges", "max hops", "rebuild", "Dijkstra", "hop tables", "peak memory (growth)"]
    if reference:
        head += ["previous rebuild", "previous hop loop", "previous peak memory (growth)", "speed-up (rebuild)",
                 "speed-up (hop tables)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        new = r["new"]
        cells = [f"{r['size']:,}", f"{new['edges']:,}", str(new["max_hops"]), _seconds(new["rebuild"]),
                 _seconds(new["dijkstra"]), _seconds(new["hops"]), _mem(new)]
        if reference:
            old = r["previous"]
            cells += [_seconds(old["rebuild"]), _seconds(old["hops"]), _mem(old),
                      f"{old['rebuild'] / new['rebuild']:.1f}x", f"{old['hops'] / new['hops']:.0f}x"]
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
    p.add_argument("--reference", action="store_true", help="also time the previous implementation")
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
            print(f"L={size} {name}: rebuild {_seconds(r['rebuild'])}, Dijkstra {_seconds(r['dijkstra'])}, "
                  f"hop tables {_seconds(r['hops'])}, max hops {r['max_hops']}", flush=True)
        if a.reference:
            same = all(torch.equal(x, y) for x, y in zip(row["new"]["tables"], row["previous"]["tables"]))
            if not same:
                raise AssertionError(f"L={size}: the two implementations give different tables")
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
            k = power_law_exponent(sizes, [r[name]["rebuild"] for r in rows])
            out[f"exponent_{name}"] = k
            print(f"{name}: rebuild time ~ L^{k:.2f}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
