"""Place recognition on held-out ViZDoom maps, without RL.

Per map and seed: a memory of ``--memory-steps`` views along a uniform-random-action
trajectory from a random free start, ``--queries`` query views at random free poses within
``--reach`` map units (geodesic) of the memory's positions, and for every feature extractor and
similarity the fraction of queries whose most similar memory view lies within ``--radius``
(96) map units (geodesic), the median error and the Spearman correlation of similarity
against geodesic distance (:mod:`torchrl_sfl.evaluation.place_recognition`). Frames are RGB
160x120 as the env renders them; extractors that read another format convert them.

Maps (``--maps``): ``test1`` = Test-1 (deepmind_small MAP05), ``test4`` = Test-4 (office1
MAP05), ``test6`` = Test-6 (office2 MAP05), ``sgm`` = the SGM-Map base map (SPTM's train maze,
D3_battle_navigation_split MAP01, original textures), ``maze`` = an unseen generated maze
(:data:`~torchrl_sfl.evaluation.place_recognition.HELD_OUT_MAZE`).

Extractors (``--extractors``): ``oracle`` (features of the true pose: privileged, an upper
reference), ``random-init`` (the CPU preset's ViZDoomEncoder, untrained, seeded by the seed),
``random-init-paper`` (the paper preset's ResNet-18, untrained; slow on a CPU), ``pixels``
(gray 30x40 frames), ``online`` (the online encoder of ``--checkpoint``, an
``examples/sfl_vizdoom.py`` run's ``seed<k>/checkpoint.pt``), or ``module:function`` (a
function called with ``geometry=`` and ``seed=`` that returns an extractor: a callable
``obs_uint8 (N, C, H, W) -> (N, D)``; e.g. a pretrained encoder).

``--write`` (re)writes the ``## Place recognition`` section of docs/results.md with the tables
of this run (or of ``--from-json``), naming the command, seeds, machine, date and commit.

Usage (about 15 s per map and extractor at the small size on a 2-core CPU):
    python benchmarks/place_recognition.py --maps test1 maze --memory-steps 2000 --queries 200 \\
        --seeds 1 --extractors oracle random-init pixels --json runs/place_recognition.json
"""

from __future__ import annotations

import argparse
import importlib
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPTM = ROOT.parent / "shared" / "maps" / "sptm"
SECTION = "Place recognition"
SECTION_DETAIL = "Measured"  # the detail table's section of docs/place_recognition.md
MACHINE = "2-core CPU"
TARGET = 0.80  # the target: at least 80 % of queries within 96 units on every held-out map

#: Map key -> (label, WAD file name in the SPTM folder or None for the generated maze, map name).
MAPS = {
    "test1": ("Test-1 (deepmind_small MAP05)", "deepmind_small.wad_manymaps_test.wad", "MAP05"),
    "test4": ("Test-4 (office1 MAP05)", "office1.wad_manymaps_test.wad", "MAP05"),
    "test6": ("Test-6 (office2 MAP05)", "office2.wad_manymaps_test.wad", "MAP05"),
    "sgm": ("SGM-Map base (D3_battle_navigation_split MAP01)", "D3_battle_navigation_split.wad", "MAP01"),
    "maze": ("unseen generated maze", None, None),
}
SIM_NAMES = {"dot": "the standardised dot product", "cosine": "the cosine", "centred": "the centred dot product"}
EXTRACTORS = ("oracle", "random-init", "random-init-paper", "pixels", "online", "pretrained")
LABELS = {
    "oracle": "oracle pose (privileged)",
    "random-init": "random-init CPU encoder",
    "random-init-paper": "random-init ResNet-18",
    "pixels": "raw pixels (gray 30x40)",
    "online": "online encoder (checkpoint)",
    "pretrained": "pretrained encoder (frozen, generated mazes)",
}


def make_extractor(
    name: str, *, geometry, seed: int, checkpoint: str | None, device: str = "cpu", weights: str | None = None
):
    """The extractor called ``name`` (see the module docstring)."""
    import torch

    from torchrl_sfl.evaluation.place_recognition import (
        OracleExtractor,
        PixelExtractor,
        encoder_extractor,
        encoder_from_checkpoint,
    )
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    if name == "oracle":
        return OracleExtractor(geometry)
    if name in ("random-init", "random-init-paper"):
        torch.manual_seed(seed)
        return encoder_extractor(ViZDoomEncoder.preset("cpu" if name == "random-init" else "paper"), device=device)
    if name == "pixels":
        return PixelExtractor()
    if name == "online":
        if checkpoint is None:
            raise SystemExit("--extractors online needs --checkpoint PATH (an SFL run's seed<k>/checkpoint.pt)")
        return encoder_extractor(encoder_from_checkpoint(checkpoint), device=device)
    if name == "pretrained" or name.startswith("pretrained#"):
        if isinstance(weights, (list, tuple)):
            weights = weights[int(name.partition("#")[2] or 1) - 1]
        if weights is None:
            raise SystemExit(
                "--extractors pretrained needs --weights PATH (python -m torchrl_sfl.pretraining writes it)"
            )
        from torchrl_sfl.evaluation.place_recognition import pretrained_extractor

        return pretrained_extractor(weights, device=device)
    if ":" in name:
        module, _, attr = name.partition(":")
        return getattr(importlib.import_module(module), attr)(geometry=geometry, seed=seed)
    raise SystemExit(f"unknown extractor {name!r}; choose from {list(EXTRACTORS)} or give module:function")


def make_env(key: str, seed: int, max_steps: int):
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
    from torchrl_sfl.evaluation.place_recognition import HELD_OUT_MAZE

    _, wad, map_name = MAPS[key]
    kw = dict(max_steps=max_steps, seed=seed)
    if wad is None:
        return ViZDoomGoalEnv(maze_kwargs=HELD_OUT_MAZE, **kw)
    path = SPTM / wad
    if not path.is_file():
        raise SystemExit(f"{path} not found: the SPTM maps live in ../shared/maps/sptm/")
    return ViZDoomGoalEnv(wad=path, map=map_name, **kw)


def run_map(key: str, seed: int, args) -> dict:
    """Every extractor and similarity on one map and seed."""
    from torchrl_sfl.evaluation.place_recognition import (
        collect_memory,
        extract_features,
        pairwise_distances,
        place_recognition_scores,
        sample_queries,
    )

    t0 = time.time()
    env = make_env(key, seed, max_steps=args.memory_steps + 1)
    try:
        geo = env.geometry
        memory = collect_memory(env, args.memory_steps, seed, episodes=args.episodes)
        if args.memory_frames == "newest":
            memory = memory.newest_frames()
        jitter = args.heading_jitter if args.query_heading == "memory" else None
        queries, coverage = sample_queries(
            env, args.queries, seed, memory=memory, max_dist=args.reach, heading_jitter=jitter
        )
    finally:
        env.close()
    dist = pairwise_distances(queries.pose, memory.pose, geo)
    t_data = time.time() - t0
    rows = []
    for name in args.extractors:
        t1 = time.time()
        ex = make_extractor(
            name, geometry=geo, seed=seed, checkpoint=args.checkpoint, device=args.device, weights=args.weights
        )
        fq, fm = extract_features(ex, queries), extract_features(ex, memory)
        for sim in args.similarities:
            s = place_recognition_scores(
                fq, fm, queries.pose, memory.pose, geo, args.radius, similarity=sim, distances=dist
            )
            s.pop("retrieved")
            rows.append({"extractor": name, **s, "feature_dim": int(fq.shape[1]), "wall_s": time.time() - t1})
        print(
            f"  {key} seed {seed} {name}: "
            + ", ".join(
                f"{r['similarity']} {100 * r['within']:.1f}% (median {r['median_error']:.0f})"
                for r in rows
                if r["extractor"] == name
            ),
            flush=True,
        )
    return {
        "map": key,
        "seed": seed,
        "coverage": coverage,
        "data_wall_s": t_data,
        "rows": rows,
        "wall_s": time.time() - t0,
    }


def weights_record(path: str) -> dict:
    """What a pretrained row is: the weights file's own record (sizes, command, held-out scores)."""
    from torchrl_sfl.pretraining.weights import read_record

    rec = read_record(path)
    pcfg, metrics = rec.get("config") or {}, rec.get("metrics") or {}
    return {
        "preset": pcfg.get("net"),
        "mazes": pcfg.get("mazes"),
        "steps": pcfg.get("steps"),
        "sha256": rec.get("weights_sha256"),
        "val_accuracy": metrics.get("val_accuracy"),
        "val_accuracy_init": metrics.get("val_accuracy_init"),
        "objective": pcfg.get("objective", "classifier"),
        "lr": pcfg.get("lr"),
        "val_auc": metrics.get("val_auc"),
        "val_auc_init": metrics.get("val_auc_init"),
        "config": pcfg,
    }


def _git(*a: str) -> str:
    r = subprocess.run(["git", "-C", str(ROOT), *a], capture_output=True, text=True)
    return r.stdout.strip()


def provenance(argv: list[str]) -> dict:
    # the code that ran: a change to the package, benchmarks or examples, committed or not
    dirty = bool(_git("status", "--porcelain", "--", "torchrl_sfl", "benchmarks", "examples"))
    return {
        "command": "python benchmarks/place_recognition.py " + shlex.join(argv),
        "commit": _git("rev-parse", "--short", "HEAD") + (" + uncommitted changes" if dirty else ""),
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
        "machine": MACHINE,
    }


def _pct(v: float) -> str:
    return "–" if v != v else f"{100 * v:.0f} %"  # NaN: a record from before the column


def _mean(vals: list[float]) -> float:
    return sum(vals) / len(vals)


def aggregate(results: list[dict]) -> dict:
    """``{(map, extractor, similarity): mean over seeds of each score}``."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        for row in r["rows"]:
            groups.setdefault((r["map"], row["extractor"], row["similarity"]), []).append(
                {**row, "coverage": r["coverage"]}
            )
    keys = ("within", "median_error", "spearman", "bound_within", "bound_seen_within", "chance_within", "coverage")
    return {
        k: {
            **{f: _mean([g.get(f, float("nan")) for g in rows]) for f in keys},
            "seeds": len(rows),
            "distance": rows[0]["distance"],
        }
        for k, rows in groups.items()
    }


def _weights_line(title: str, path: str, wrec: dict) -> str:
    """One pretrained row's footnote: the file, the command that made it, its held-out score."""
    from torchrl_sfl.pretraining.__main__ import command_flags
    from torchrl_sfl.pretraining.weights import SHIPPED_LABEL, weights_label

    objective = wrec.get("objective") or "classifier"
    if wrec.get("config"):
        flags = command_flags(wrec["config"])
    else:  # a record of an older run
        flags = f"--preset {wrec['preset']} --steps {wrec['steps']}"
        if objective != "classifier":
            flags += f" --objective {objective} --lr {wrec['lr']:g}"
    if objective == "classifier":
        score = (f"held-out pair accuracy {wrec['val_accuracy_init']:.3f} at random init, "
                 f"{wrec['val_accuracy']:.3f} trained")
    else:
        score = f"held-out cosine ROC AUC {wrec['val_auc_init']:.3f} at random init, {wrec['val_auc']:.3f} trained"
    if weights_label(path) == SHIPPED_LABEL:
        title += " (shipped, the ViZDoom CPU presets' default)"
    return (
        f"{title}: `{path}` (`python -m torchrl_sfl.pretraining {flags}`: "
        f"{wrec['mazes']} generated mazes, objective `{objective}`; {score}; "
        f"weights SHA-256 `{str(wrec['sha256'])[:12]}`)."
    )


def render(record: dict, *, detail: bool = True) -> str:
    """The markdown section of a run record (``--json`` output): the summary table, and with
    ``detail`` the per-map, per-similarity table below it."""
    cfg, prov = record["config"], record["provenance"]
    agg = aggregate(record["results"])
    maps = list(cfg["maps"])
    extractors = list(dict.fromkeys(k[1] for k in agg))
    sims = cfg["similarities"]
    seeds = ", ".join(map(str, cfg["seed_list"]))
    seeds = f"mean over seeds {seeds}" if len(cfg["seed_list"]) > 1 else f"seed {seeds}"
    missing_maps = [MAPS[m][0] for m in MAPS if m not in maps]
    missing_rows = [LABELS[e] for e in ("oracle", "random-init", "pixels", "online") if e not in extractors]
    radius = int(cfg["radius"])

    def label(e: str) -> str:
        if e.startswith("pretrained#"):
            return f"pretrained encoder #{e.partition('#')[2]} (frozen, generated mazes)"
        return LABELS.get(e, e) + (f" `{cfg['checkpoint']}`" if e == "online" else "")

    head = " | ".join(MAPS[m][0] for m in maps)
    lines = [
        f"Fraction of query views whose most similar memory view lies within {radius} map units (geodesic), "
        f"by {' / by '.join(SIM_NAMES[s] for s in sims)} of the features; the target is at least "
        f"{100 * TARGET:.0f} % on every held-out "
        f"map. Memory: {cfg['memory_steps']} views along a uniform-random-action trajectory "
        f"({cfg['episodes']} random start{'s' if cfg['episodes'] > 1 else ''}"
        + ("" if cfg.get("memory_frames", "stack") == "stack" else "; each view its newest frame repeated")
        + f"); queries: {cfg['queries']} "
        f"single frames (repeated 4 times, as goal observations) at random free poses within "
        f"{cfg['reach']:.0f} units of a memory position"
        + (
            f", each facing as the nearest memory view did (+-{cfg.get('heading_jitter', 0):.0f} degrees)"
            if cfg.get("query_heading", "uniform") == "memory"
            else ", facing a uniform heading"
        )
        + f". {seeds.capitalize()}; {prov['machine']}, "
        f"{prov['date']}, commit `{prov['commit']}`. Command: `{prov['command']}`."
        + (f" Not in this run: {'; '.join(missing_maps + missing_rows)}." if missing_maps or missing_rows else ""),
        "",
        f"| extractor | {head} |",
        "|---|" + "---|" * len(maps),
    ]
    for e in extractors:
        cells = []
        for m in maps:
            got = [agg.get((m, e, s)) for s in sims]
            cells.append(" / ".join("–" if a is None else f"{100 * a['within']:.1f}" for a in got) + " %")
        lines.append(f"| {label(e)} | " + " | ".join(cells) + " |")
    if cfg.get("weights_records"):
        for i, (path, wrec) in enumerate(zip(cfg["weights"], cfg["weights_records"])):
            lines += ["", _weights_line(f"Pretrained encoder #{i + 1}", path, wrec)]
    wrec = cfg.get("weights_record")
    if wrec and "pretrained" in extractors:
        lines += ["", _weights_line("Pretrained encoder", cfg["weights"], wrec)]
    if not detail:
        lines += ["", "Per-map errors, rank correlations, bounds, chance and coverage: docs/place_recognition.md."]
        return "\n".join(lines)
    lines += [
        "",
        "Per map, extractor and similarity (`dot`: standardised features' dot product, as SFL compares SPTM "
        "features; `cosine`: cosine of the raw features; `centred`: dot product of mean-centred features): "
        "the fraction within "
        f"{radius} units, the median error of the retrieved view (map units), the Spearman correlation of "
        "similarity against geodesic distance over all query-memory pairs (negative: similar views are near; "
        f"-1 is a perfect order), the best any features could do (a memory view within {radius} units exists), "
        f"the same with a memory view that also faced within 45 degrees of the query (`seen`: its place seen "
        "from about the same side), "
        "chance (a uniformly random memory view lies within the radius) and the memory's coverage (free area "
        f"within {cfg['reach']:.0f} units of a memory position).",
        "",
        f"| map | extractor | similarity | within {radius} | median error | Spearman | bound | seen | chance | "
        "coverage |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in maps:
        for e in extractors:
            for s in sims:
                a = agg.get((m, e, s))
                if a is None:
                    continue
                lines.append(
                    f"| {MAPS[m][0]} | {label(e)} | {s} | {100 * a['within']:.1f} % | {a['median_error']:.0f} | "
                    f"{a['spearman']:+.2f} | {100 * a['bound_within']:.0f} % | {_pct(a['bound_seen_within'])} | "
                    f"{100 * a['chance_within']:.1f} % | "
                    f"{100 * a['coverage']:.0f} % |"
                )
    return "\n".join(lines)


def _check_args(p: argparse.ArgumentParser, args) -> None:
    """Refuse bad flags by name; one row per weights file."""
    for name in args.extractors:
        if name not in EXTRACTORS and ":" not in name:
            p.error(f"unknown extractor {name!r}; choose from {list(EXTRACTORS)} or give module:function")
    if "online" in args.extractors and args.checkpoint is None:
        p.error("--extractors online needs --checkpoint PATH")
    if "pretrained" in args.extractors and args.weights is None:
        p.error(
            "--extractors pretrained needs --weights PATH (python -m torchrl_sfl.pretraining writes encoder.pt)"
        )
    if args.weights is not None and len(args.weights) > 1 and "pretrained" in args.extractors:
        at = args.extractors.index("pretrained")
        args.extractors[at : at + 1] = [f"pretrained#{i + 1}" for i in range(len(args.weights))]
    elif args.weights is not None:
        args.weights = args.weights[0]  # one file: the 'pretrained' row, as before
    if args.memory_steps < 1 or args.queries < 1 or args.seeds < 1 or args.episodes < 1:
        p.error("--memory-steps, --queries, --seeds and --episodes must be >= 1")


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", nargs="+", default=list(MAPS), choices=list(MAPS))
    p.add_argument("--memory-steps", type=int, default=2000, help="memory views per map and seed")
    p.add_argument("--episodes", type=int, default=1, help="random starts the memory trajectory is split into")
    p.add_argument(
        "--memory-frames",
        default="stack",
        choices=["stack", "newest"],
        help="memory views as the trajectory's frame stacks (SFL) or their newest frame repeated "
        "(a diagnostic: built like the queries)",
    )
    p.add_argument("--queries", type=int, default=200)
    p.add_argument(
        "--query-heading",
        default="uniform",
        choices=["uniform", "memory"],
        help="queries face a uniform heading, or the way the nearest memory view faced (a view can only be "
        "recognised from views that saw the same things)",
    )
    p.add_argument("--heading-jitter", type=float, default=30.0, help="with --query-heading memory: +- degrees")
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 (memory, queries, random-init weights)")
    p.add_argument("--extractors", nargs="+", default=["oracle", "random-init", "pixels"])
    p.add_argument("--similarities", nargs="+", default=["dot", "cosine"], choices=["dot", "cosine", "centred"])
    p.add_argument("--checkpoint", default=None, help="SFL checkpoint whose online encoder is the 'online' row")
    p.add_argument(
        "--weights",
        nargs="+",
        default=None,
        help="pretrained encoder weights (encoder.pt) of the 'pretrained' row; several files: one row each "
        "('pretrained#1', 'pretrained#2', ...)",
    )
    p.add_argument("--device", default="cpu", help="torch device of the encoder extractors (e.g. cuda)")
    p.add_argument("--radius", type=float, default=96.0, help="success radius (map units)")
    p.add_argument(
        "--reach",
        type=float,
        default=48.0,
        help="queries lie within this geodesic distance of a memory position (map units)",
    )
    p.add_argument("--json", default=None, help="write the run record (config, per-seed scores) here")
    p.add_argument("--from-json", default=None, help="render (and --write) a saved record instead of running")
    p.add_argument(
        "--write",
        action="store_true",
        help=f"rewrite the '## {SECTION}' section of docs/results.md (summary) and the "
        f"'## {SECTION_DETAIL}' section of docs/place_recognition.md (detail)",
    )
    args = p.parse_args(argv)
    if args.from_json:
        record = json.loads(Path(args.from_json).read_text())
    else:
        _check_args(p, args)
        if args.checkpoint is not None:
            args.checkpoint = str(Path(args.checkpoint).expanduser())
        results = []  # each env runs its engine in a private temp dir (nothing lands in the cwd)
        for key in args.maps:
            for seed in range(args.seeds):
                results.append(run_map(key, seed, args))
                print(f"[{time.strftime('%H:%M:%S')}] {key} seed {seed}: {results[-1]['wall_s']:.0f} s", flush=True)
        config = {
            k: getattr(args, k)
            for k in (
                "maps",
                "memory_steps",
                "memory_frames",
                "query_heading",
                "heading_jitter",
                "episodes",
                "queries",
                "extractors",
                "similarities",
                "checkpoint",
                "weights",
                "radius",
                "reach",
            )
        }
        config["seed_list"] = list(range(args.seeds))
        if args.weights is not None:  # what the pretrained rows are: the weights files' own records
            files = args.weights if isinstance(args.weights, list) else [args.weights]
            records = [weights_record(f) for f in files]
            if isinstance(args.weights, list):
                config["weights_records"] = records
            else:
                config["weights_record"] = records[0]
        record = {"config": config, "provenance": provenance(argv), "results": results}
        if args.json:
            from torchrl_sfl.agents.checkpoint import atomic_write_text

            atomic_write_text(json.dumps(record, indent=1), args.json)
    body = render(record)
    print(body)
    if args.write:
        try:
            from benchmarks.report import replace_section  # imported as a package (tests, python -m)
        except ModuleNotFoundError:  # run as a script: python benchmarks/place_recognition.py
            from report import replace_section

        replace_section(ROOT / "docs" / "results.md", SECTION, render(record, detail=False))
        replace_section(ROOT / "docs" / "place_recognition.md", SECTION_DETAIL, body, title="Place recognition")
    return record


if __name__ == "__main__":
    main()
