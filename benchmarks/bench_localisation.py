"""Localisation cost at paper scale, and packed against one-at-a-time evaluation.

Part 1, localisation: ``LandmarkGraphTransform`` with the ViZDoom settings (``window=8``,
``delta_local=0.9``) on ``--envs`` envs against a graph of ``L`` landmarks with ``--dim``-d
successor features (random unit vectors, every slot in use), in the steady state (full
windows). One call is the transform's work per env step: the state SF, the SFS matmul, the
history update, the window median and the outputs. It is timed against the SFS matmul alone
(``sfs(state_sf, graph.sf)``, the same ``(B, d) x (d, L)`` product) in the same rounds, and
against the previous implementation (a private copy below: the history shifted and the
median taken by a sort of every window), whose outputs are checked equal to the current
ones at every call. ``--rounds`` rounds interleave the variants; each round times
``--repeats`` calls per variant and keeps the median; the table gives the median over rounds
and the median of the per-round ratios. The last lines fit a power law to the times against
``L``.

Part 2, evaluation: random actions (``policy=None``) on ``--eval-episodes`` episodes, run by
an ``Evaluator`` on one env, on ``--eval-envs`` envs in a ``SerialEnv`` packed
(``pack=True, pack_tasks=True``), and with ``pack="auto"`` (the measured choice, given both
envs). The envs carry an evaluation policy's state (``InitTracker`` and the primer of a
``FrontierExplorationPolicy`` with ``--eval-slots`` landmark slots and W = 8), as in
``examples/sfl_vizdoom.py``. The three must give the same episodes (checked); the table gives
the time per episode (median over ``--eval-rounds`` interleaved rounds) and the ratios.

    python benchmarks/bench_localisation.py --sizes 500 1000 2500 5000 --dim 2048 --envs 8 \\
        --rounds 5 --repeats 20 --eval-env minigrid --eval-episodes 32 --eval-rounds 3 \\
        --json outputs/bench_localisation.json

``--write`` puts the tables into ``docs/benchmarks.md`` (section "Localisation and
evaluation packing"); ``--markdown PATH`` writes them to a file. ``--device cuda`` runs the
localisation part on a GPU (wall time after synchronising); ``--clock cpu`` times it by the
thread's CPU time, which leaves out the time a busy machine kept the process off a core.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_sfl.landmarks.graph import LandmarkGraph
from torchrl_sfl.landmarks.sfs import sfs, window_median, window_median_reference
from torchrl_sfl.landmarks.sfs import state_sf as _state_sf
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

SECTION = "Localisation and evaluation packing"
METHOD = (
    "One localisation is `LandmarkGraphTransform`'s work for {envs} envs per step (state SF, SFS matmul, "
    "history, W = 8 window median with the `{rule}` rule, outputs) against a graph of L landmarks with "
    "{dim}-d SFs, every slot used, windows full, on `{device}`, timed by {clock} time. \"SFS matmul\" is "
    "the `(B, d) x (d, L)` product alone, timed in the same rounds; ratios are medians of per-round "
    "ratios ({rounds} rounds of {repeats} calls, median per round). \"previous\" is the implementation "
    "before the selection-network median (a sort of every window; a copy is kept in the script), whose "
    "outputs were checked equal to the current ones in every round. The \"median\" columns time the "
    "window median alone on the same history. Target: localisation at most 1.3x the SFS matmul at "
    "L = 5,000, d = 2,048. The evaluation table times random actions (`policy=None`) on the same "
    "episodes one env at a time, packed in a `SerialEnv` and with `pack=\"auto\"`, per episode, each env "
    "carrying an eval policy's state (InitTracker and the primer of {slots} landmark slots, W = 8); the "
    "three gave the same episodes."
)
WINDOW, DELTA_LOCAL, ACTIONS = 8, 0.9, 7  # the ViZDoom presets: W = 8, delta_local = 0.9, 7 actions


# ------------------------------------------------------------------ part 1: localisation
def _previous_compute(self: LandmarkGraphTransform, obs_td: TensorDictBase, prev: TensorDictBase | None,
                      fresh: torch.Tensor | None) -> dict:
    """``LandmarkGraphTransform._compute`` before the selection-network median (``sf_key`` input).

    The one change: new tensors are made on the SFS's device (``dev``), so that it also runs
    off the CPU (the copy in the package did not).
    """
    sf = obs_td.get(self.sf_key)
    B = sf.shape[0]
    ssf = _state_sf(sf)
    graph = self.graph
    S, _ = graph.localize(ssf)
    C, dev = S.shape[1], S.device
    fresh = torch.ones(B, dtype=torch.bool, device=dev) if fresh is None else fresh.to(dev)
    last = prev.get("landmark_last", None) if prev is not None else None
    last = torch.full((B,), -1, dtype=torch.long, device=dev) if last is None else last.reshape(B).clone()
    last[fresh] = -1
    out = {"state_sf": ssf, "landmark_from": last.clone()}
    hist = prev.get("sfs_history", None) if prev is not None else None
    count = prev.get("sfs_count", None) if prev is not None else None
    if hist is None:
        hist = torch.zeros(B, self.window, C, device=dev)
        count = torch.zeros(B, dtype=torch.long, device=dev)
    hist = torch.cat([hist[:, 1:], S.clamp_min(-1.0).unsqueeze(1)], dim=1)
    count = torch.where(fresh, torch.ones_like(count.reshape(B)), (count.reshape(B) + 1).clamp_max(self.window))
    agg = window_median_reference(hist, count, rule=self.median_rule).masked_fill(~graph.valid, float("-inf"))
    out["sfs_history"] = hist
    out["sfs_count"] = count
    best, idx = agg.max(dim=1)
    localized = (torch.full((B,), bool(graph.valid.any()), device=dev) if self.delta_local is None
                 else best > self.delta_local)
    idx = torch.where(torch.isfinite(best), idx, torch.full_like(idx, -1))
    best = torch.where(torch.isfinite(best), best, torch.full_like(best, -1.0))
    localized &= idx >= 0
    out["sfs"] = torch.where(torch.isfinite(agg), agg, torch.full_like(agg, -1.0))
    out["landmark"] = idx
    out["landmark_sfs"] = best
    out["localized"] = localized
    out["landmark_last"] = torch.where(localized, idx, last)
    return out


def synthetic_localiser(size: int, *, dim: int, rule: str, seed: int,
                        device: str | torch.device = "cpu") -> LandmarkGraphTransform:
    """A transform over ``size`` landmarks with random unit SFs (the buffers are set directly:
    localisation reads only ``sf`` and ``valid``), its graph on ``device``."""
    g = torch.Generator().manual_seed(seed)
    graph = LandmarkGraph(capacity=size, obs_shape=(1,), sf_dim=dim)
    graph.sf.copy_(torch.nn.functional.normalize(torch.randn(size, dim, generator=g), dim=1))
    graph.valid.fill_(True)
    graph.to(device)
    return LandmarkGraphTransform(graph, None, in_key="obs", window=WINDOW, delta_local=DELTA_LOCAL,
                                  median_rule=rule)


def _inputs(envs: int, dim: int, *, n: int, seed: int, device: str | torch.device = "cpu") -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed + 1)
    return [torch.randn(envs, ACTIONS, dim, generator=g).to(device) for _ in range(n)]


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def _clock(device: torch.device, kind: str = "wall") -> float:
    """Wall time once the device's queued work is done, or this thread's CPU time (``"cpu"``:
    leaves out the time a busy machine kept the process waiting for a core)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return CLOCKS[kind]()


def _step_td(sf: torch.Tensor, state: dict) -> TensorDict:
    init = torch.full((sf.shape[0], 1), not state, dtype=torch.bool, device=sf.device)
    return TensorDict({"sf": sf, "is_init": init, **state}, [sf.shape[0]])


def _same_outputs(a: TensorDictBase, b: TensorDictBase, keys) -> bool:
    return all(bool(((a[k] == b[k]) | (a[k].isnan() & b[k].isnan())).all()) for k in keys)


def time_localisation(size: int, *, dim: int, envs: int, rule: str, rounds: int, repeats: int, seed: int,
                      device: str | torch.device = "cpu", clock: str = "wall") -> dict:
    """Per-call medians (seconds) of the SFS matmul, the localisation and the previous one."""
    device = torch.device(device)
    if clock not in CLOCKS or (clock == "cpu" and device.type != "cpu"):
        raise ValueError(f"clock={clock!r}: use 'wall', or 'cpu' on the CPU")
    t = synthetic_localiser(size, dim=dim, rule=rule, seed=seed, device=device)
    sfs_in = _inputs(envs, dim, n=WINDOW + 4, seed=seed, device=device)
    keys = ["landmark", "landmark_sfs", "localized", "landmark_from", "landmark_last", "sfs", "sfs_history",
            "sfs_count", "state_sf"]
    state_keys = list(t.state_spec().keys())
    states = {"new": {}, "previous": {}}
    for sf in sfs_in[:WINDOW]:  # fill the windows (steady state), checking both on the way
        outs = {}
        for name in states:
            with _implementation(name):
                outs[name] = t(_step_td(sf, states[name]))
            states[name] = {k: outs[name][k] for k in state_keys}
        if not _same_outputs(outs["new"], outs["previous"], keys):
            raise AssertionError(f"L={size}: the two localisations differ")
    steady = states["new"]  # full windows; every timed call starts from it (and keeps count = W)
    ssf = [_state_sf(sf) for sf in sfs_in]
    hist, count = steady["sfs_history"], steady["sfs_count"]
    per_round = {k: [] for k in ("matmul", "new", "previous", "median", "median_previous")}
    for r in range(rounds):
        for name in per_round:
            times = []
            for i in range(repeats):
                j = (r * repeats + i) % len(sfs_in)
                if name == "matmul":
                    q = ssf[j]
                    t0 = _clock(device, clock)
                    sfs(q, t.graph.sf)
                elif name in ("median", "median_previous"):
                    fn = window_median if name == "median" else window_median_reference
                    t0 = _clock(device, clock)
                    fn(hist, count, rule=rule)
                else:
                    td = _step_td(sfs_in[j], steady)
                    with _implementation(name):
                        t0 = _clock(device, clock)
                        t(td)
                times.append(_clock(device, clock) - t0)
            per_round[name].append(statistics.median(times))
        j = r % len(sfs_in)  # once per round, outside the timing: the same outputs
        outs = []
        for name in ("new", "previous"):
            with _implementation(name):
                outs.append(t(_step_td(sfs_in[j], steady)))
        if not _same_outputs(*outs, keys):
            raise AssertionError(f"L={size}: the two localisations differ")
    med = {k: statistics.median(v) for k, v in per_round.items()}
    ratio = {k: statistics.median(a / m for a, m in zip(per_round[k], per_round["matmul"]))
             for k in ("new", "previous", "median", "median_previous")}
    return {"size": size, "seconds": med, "ratio_to_matmul": ratio,
            "speedup": statistics.median(p / n for p, n in zip(per_round["previous"], per_round["new"])),
            "history_bytes_per_step": hist.numel() * hist.element_size(), "outputs_equal": True}


class _implementation:
    """Run the transform's current ``_compute`` (``"new"``) or the previous copy."""

    def __init__(self, name: str) -> None:
        self._patch = mock.patch.object(LandmarkGraphTransform, "_compute", _previous_compute) \
            if name == "previous" else None

    def __enter__(self):
        if self._patch is not None:
            self._patch.start()
        return self

    def __exit__(self, *exc):
        if self._patch is not None:
            self._patch.stop()
        return False


def power_law_exponent(sizes: list[int], seconds: list[float]) -> float:
    """Slope of ``log(seconds)`` against ``log(size)``.

    Example:
        >>> round(power_law_exponent([10, 20, 40], [1.0, 2.0, 4.0]), 6)
        1.0
    """
    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


# --------------------------------------------------------------------- part 2: evaluation
def _eval_envs(kind: str, n: int, slots: int):
    """The batched and the single evaluation env of ``kind``, with InitTracker and an
    evaluation policy's primer (``slots`` landmark slots, W = 8), and their tasks."""
    from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

    from torchrl_sfl.evaluation import Task
    from torchrl_sfl.policies import FrontierExplorationPolicy

    if kind == "minigrid":
        from torchrl_sfl.envs import MiniGridGoalEnv

        fn = functools.partial(MiniGridGoalEnv, layout="fourroom")
        cells = [c for c in fn().free_cells() if tuple(c) != (6, 7)]
        tasks = [Task(start=[*cells[(5 * i) % len(cells)], i % 4], goal=[6, 7], budget=100) for i in range(64)]
        keys = {}
    elif kind == "vizdoom":
        from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv, make_vizdoom_env

        os.chdir(tempfile.mkdtemp())  # the engine writes _vizdoom.ini to the working directory
        fn = functools.partial(make_vizdoom_env, grayscale=True, downsample=2, init_tracker=False, seed=0,
                               maze_kwargs=dict(rows=5, cols=5, seed=1), max_steps=10_000)
        centres = [(48.0 + 96 * c, 48.0 + 96 * r) for r in range(5) for c in range(5)]
        tasks = [Task(start=(*centres[i % 25], 0.0), goal=(*centres[(7 * i + 12) % 25], 0.0), budget=200)
                 for i in range(64)]
        keys = dict(start_key=ViZDoomGoalEnv.start_key, goal_key=ViZDoomGoalEnv.goal_key)
    else:
        raise ValueError(f"--eval-env {kind!r}: use 'minigrid' or 'vizdoom'")

    def primer():
        graph = LandmarkGraph(capacity=slots, obs_shape=(1,), sf_dim=64)
        loc = LandmarkGraphTransform(graph, None, window=WINDOW)
        return FrontierExplorationPolicy(loc, num_actions=3, mode="eval").make_primer()

    batched = TransformedEnv(SerialEnv(n, fn), Compose(InitTracker(), primer()))
    single = TransformedEnv(fn(), Compose(InitTracker(), primer()))
    return batched, single, tasks, keys


def time_evaluation(*, kind: str, envs: int, episodes: int, rounds: int, slots: int, seed: int) -> dict:
    """Seconds per episode of random-action evaluation: one env, packed, and ``pack="auto"``."""
    from torchrl_sfl.evaluation import Evaluator

    batched, single, tasks, keys = _eval_envs(kind, envs, slots)
    tasks = tasks[:episodes]
    try:
        evaluators = {
            "single": Evaluator(single, tasks, **keys),
            "packed": Evaluator(batched, tasks, pack=True, pack_tasks=True, **keys),
            "auto": Evaluator(batched, tasks, pack_tasks=True, single_env=single, **keys),
        }
        for env in (batched, single):  # start the workers and engines, outside the timing
            env.set_seed(seed)
            env.reset()
        per_round = {k: [] for k in evaluators}
        results, chosen = {}, []
        for _ in range(rounds):
            for name, ev in evaluators.items():
                t0 = time.perf_counter()
                results[name] = ev.run(None, seed=seed)
                per_round[name].append((time.perf_counter() - t0) / len(tasks))
            chosen.append(evaluators["auto"].last_schedule.get("chosen"))
        same = all(r.success == results["single"].success and r.steps == results["single"].steps
                   for r in results.values())
        if not same:
            raise AssertionError("packed and one-at-a-time evaluation gave different episodes")
    finally:
        batched.close(raise_if_closed=False)
        single.close(raise_if_closed=False)
    med = {k: statistics.median(v) for k, v in per_round.items()}
    ratio = {k: statistics.median(a / s for a, s in zip(per_round[k], per_round["single"])) for k in per_round}
    return {"env": kind, "envs": envs, "episodes": len(tasks), "seconds_per_episode": med,
            "ratio_to_single": ratio, "auto_chose": chosen, "success_rate": results["single"].success_rate,
            "episodes_equal": same}


# --------------------------------------------------------------------------- reporting
def _ms(x: float) -> str:
    return f"{x * 1e3:.2f} ms" if x < 0.1 else f"{x * 1e3:.0f} ms"


def localisation_table(rows: list[dict]) -> str:
    head = ["L", "SFS matmul", "localisation", "ratio", "previous", "previous ratio", "speed-up",
            "median", "previous median", "history per step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        s, q = r["seconds"], r["ratio_to_matmul"]
        lines.append("| " + " | ".join([
            f"{r['size']:,}", _ms(s["matmul"]), _ms(s["new"]), f"{q['new']:.2f}x", _ms(s["previous"]),
            f"{q['previous']:.2f}x", f"{r['speedup']:.1f}x", _ms(s["median"]), _ms(s["median_previous"]),
            f"{r['history_bytes_per_step'] / 1e6:.2f} MB"]) + " |")
    return "\n".join(lines)


def evaluation_table(r: dict) -> str:
    s, q = r["seconds_per_episode"], r["ratio_to_single"]
    chose = ", ".join(str(c) for c in r["auto_chose"])
    return "\n".join([
        "| env | envs | episodes | one env | packed | packed / one | auto | auto / one | auto chose |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {r['env']} | {r['envs']} | {r['episodes']} | {_ms(s['single'])} | {_ms(s['packed'])} | "
        f"{q['packed']:.2f}x | {_ms(s['auto'])} | {q['auto']:.2f}x | {chose} |",
    ])


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2500, 5000])
    p.add_argument("--dim", type=int, default=2048)
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--rule", choices=["lower", "authors"], default="lower", help="the window median rule")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--eval-env", choices=["minigrid", "vizdoom", "none"], default="minigrid")
    p.add_argument("--eval-envs", type=int, default=8)
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--eval-rounds", type=int, default=3)
    p.add_argument("--eval-slots", type=int, default=500, help="landmark slots of the primed policy state")
    p.add_argument("--device", default="cpu", help="where the localisation runs (cpu, cuda)")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="localisation timer: wall time, or the thread's CPU time (a busy machine)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--markdown", default=None, help="write the tables here")
    p.add_argument("--write", action="store_true", help=f"put the tables into docs/benchmarks.md ({SECTION})")
    a = p.parse_args(argv)
    for name in ("dim", "envs", "rounds", "repeats", "eval_envs", "eval_episodes", "eval_rounds", "eval_slots"):
        if getattr(a, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}={getattr(a, name)} must be >= 1")
    for name in ("json", "markdown"):  # the ViZDoom part changes the working directory
        if getattr(a, name):
            setattr(a, name, Path(getattr(a, name)).resolve())
    torch.set_num_threads(a.threads)
    args = argv if argv is not None else sys.argv[1:]
    out = {
        "command": " ".join(["python", "benchmarks/bench_localisation.py", *args]),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "platform": {"python": platform.python_version(), "torch": torch.__version__,
                     "threads": a.threads,
                     "load_average": os.getloadavg()[0], "cores": os.cpu_count(), "cpu": _cpu_model(),
                     "git": _git_commit()},
        "dim": a.dim, "envs": a.envs, "window": WINDOW, "rule": a.rule, "device": a.device, "clock": a.clock,
        "rows": [],
    }
    with torch.no_grad():
        for size in a.sizes:
            r = time_localisation(size, dim=a.dim, envs=a.envs, rule=a.rule, rounds=a.rounds, repeats=a.repeats,
                                  seed=a.seed, device=a.device, clock=a.clock)
            out["rows"].append(r)
            print(f"L={size}: matmul {_ms(r['seconds']['matmul'])}, localisation {_ms(r['seconds']['new'])} "
                  f"({r['ratio_to_matmul']['new']:.2f}x), previous {_ms(r['seconds']['previous'])} "
                  f"({r['ratio_to_matmul']['previous']:.2f}x)", flush=True)
    tables = [localisation_table(out["rows"])]
    sizes = [r["size"] for r in out["rows"]]
    if len(sizes) >= 2:
        fits = {k: power_law_exponent(sizes, [r["seconds"][k] for r in out["rows"]])
                for k in ("matmul", "new", "previous")}
        overhead = [max(r["seconds"]["new"] - r["seconds"]["matmul"], 1e-9) for r in out["rows"]]
        fits["new_minus_matmul"] = power_law_exponent(sizes, overhead)
        out["exponents"] = fits
        tables.append("Fitted power laws in L: SFS matmul L^{matmul:.2f}, localisation L^{new:.2f} (its time "
                      "beyond the matmul L^{new_minus_matmul:.2f}), previous localisation "
                      "L^{previous:.2f}.".format(**fits))
    if a.eval_env != "none":
        ev = time_evaluation(kind=a.eval_env, envs=a.eval_envs, episodes=a.eval_episodes, rounds=a.eval_rounds,
                             slots=a.eval_slots, seed=a.seed)
        out["evaluation"] = ev
        tables.append(evaluation_table(ev))
    body = "\n\n".join(tables)
    print()
    print(body)
    header = (f"Command: `{out['command']}`; {out['date']}; {out['platform']['cores']}-core CPU "
              f"({out['platform']['cpu']}), git {out['platform']['git']}; Python {out['platform']['python']}, torch "
              f"{out['platform']['torch']}, {a.threads} torch thread(s), load average "
              f"{out['platform']['load_average']:.1f} at the start. "
              + METHOD.format(envs=a.envs, rule=a.rule, dim=a.dim, device=a.device, clock=a.clock, rounds=a.rounds,
                              repeats=a.repeats, slots=a.eval_slots))
    if a.markdown:
        Path(a.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(a.markdown).write_text(header + "\n\n" + body + "\n")
    if a.write:
        try:
            from benchmarks.report import replace_section  # imported as a package (tests, python -m)
        except ModuleNotFoundError:  # run as a script: python benchmarks/bench_localisation.py
            from report import replace_section

        replace_section(Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md", SECTION,
                        header + "\n\n" + body, title="Benchmarks")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1))
    return out


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (the platform's machine name where it is missing)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def _git_commit() -> str:
    """The short commit of the working tree the benchmark ran from ("unknown" outside git)."""
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__":
    main()
