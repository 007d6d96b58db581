"""Where does SFL's ViZDoom evaluation go wrong? Ground-truth diagnostics of the evaluation
episodes of a finished run of ``examples/sfl_vizdoom.py``.

The run is rebuilt from its ``summary.json`` (the example's own command line, without
``--fresh``) and its checkpoint, without training; the evaluation is run again with a
callback that records, per episode, the true poses of the agent, the landmark it is
localised to, the landmark the goal is linked to and the policy's mode. Per level it prints:

* ``goal link err``: distance between the goal and the true position of the landmark the
  goal is linked to (the plan's last landmark), median and fraction within 96 units;
* ``start loc err``: the same for the start and the landmark of the first step;
* ``loc err``: over all localised evaluation steps, distance of the agent to its landmark;
* ``near goal lm``: fraction of episodes in which the agent came within 96 units of the goal
  landmark's true position (the graph part of the plan worked), and ``success``;
* ``goal mode``: fraction of steps spent heading for the goal's own SF;
* the failure trace: ``path``, the fraction of episodes whose first plan found a path from
  the start's landmark to the goal's; ``hops``, the fraction of hops (waypoints set by the
  policy) reached rather than failed; ``near goal lm`` and ``success`` as above.

It also prints the SFS of landmark pairs against their true distance (median SFS per
distance bin), which shows how local the SFS is.

It also measures how well other ways of linking the goal would have done (the same median
error and fraction within 96 units; the policy itself is not changed): ``features``, the
landmark whose encoder features are most cosine-similar to the goal's; ``frame``, the
landmark with one frame of its stack most similar to the goal frame (per-frame features);
``oracle``, the landmark truly nearest the goal (the graph's coverage bound). With the oracle
encoder (``--encoder oracle``) only the last is measured (its features are the pose).

Usage (a finished run; about as long as its evaluation), then one table over several runs:
    python benchmarks/sfl_vizdoom_diagnostics.py runs/sfl_vizdoom_bench/test1-fixed@500k --seed 0 \
        --json runs/diag/test1.json
    python benchmarks/sfl_vizdoom_diagnostics.py --combine runs/diag/*.json
"""

from __future__ import annotations

import argparse
import json
import shlex
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from torchrl_sfl.policies.frontier import LANDMARK

R = 96.0  # the ground-truth diagnostics' radius (map units)


def run_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of the ViZDoom recipe (``examples/sfl_vizdoom.py``, ``torchrl-sfl train --env
    vizdoom``): the same flags, defaults and config fields as the run had."""
    from torchrl_sfl.recipes.sfl_vizdoom import build_parser

    return build_parser(argv)


def parse_run_args(argv: list[str]) -> argparse.Namespace:
    """A run's argv (:func:`run_args`) as the recipe reads it: its flags, and its field options
    and ``--set`` items resolved into ``overrides``, ``seed``, ``num_envs`` and ``frames``
    (:func:`torchrl_sfl.recipes.sfl_vizdoom.resolve`); flags of the command around it
    (``--env vizdoom``) are ignored."""
    from torchrl_sfl.recipes.options import normalize_argv
    from torchrl_sfl.recipes.sfl_vizdoom import resolve

    p = run_parser(argv)
    return resolve(p.parse_known_args(normalize_argv(p, argv))[0])


def run_args(run_dir: Path) -> list[str]:
    """The recipe's argv of a run, from its ``summary.json``, never with ``--fresh``."""
    summary = run_dir / "summary.json"
    if not summary.exists():
        raise FileNotFoundError(f"{summary} not found: pass the --out folder of a finished examples/sfl_vizdoom.py run")
    record = json.loads(summary.read_text())
    argv = record.get("argv")
    if argv is None:  # runs from before "argv" was recorded: the command after "python examples/sfl_vizdoom.py"
        cmd = record.get("command")
        if not cmd:
            raise ValueError(f"{summary} has no 'command' (made by older code); rerun the example to record it")
        argv = shlex.split(cmd)[2:]
    return [a for a in argv if a != "--fresh"]


#: SFLConfig fields ``--set`` may change: they act in evaluation only, so the run's checkpoint is
#: evaluated as trained (localisation window and threshold, hop budget, exploration rate, ...).
#: ``rules`` also sets the learner's graph rules, but nothing rebuilds the graph in an evaluation:
#: there it changes the traversal and the window median only.
EVAL_FIELDS = ("rules", "window", "delta_local", "eps_eval", "eval_n_land", "eval_replan", "eval_goal_steps",
               "eval_goal_link", "eval_avoid_loops")


class OracleSteering:
    """A ceiling for the SF policy: the evaluation policy, whose navigation actions (landmark and
    goal mode) are replaced by a step down the geodesic distance field of the waypoint's true
    position (the goal's in goal mode). Of forward, backward and the two strafes it takes the
    move whose end point, ``step`` units along its direction, lies closest to the waypoint by
    geodesic distance (a uniform random action with probability ``eps``); everything else (the
    localisation, the plan, when a hop counts as reached or failed, the modes) is the policy's.
    ``goal_mode=False`` steers the hops only (goal mode keeps the SF policy's actions).
    Privileged information: it only splits the SF policy's steering from the rest of the machinery.
    """

    #: ``ACTION_NAMES`` indices of the moves and their direction relative to the heading (degrees)
    MOVES = ((1, 0.0), (2, 180.0), (3, 90.0), (4, -90.0))

    def __init__(self, policy, geometry, lm_xy: torch.Tensor, *, eps: float, step: float = 24.0,
                 seed: int = 0, goal_mode: bool = True):
        from torchrl_sfl.envs.vizdoom import ACTION_NAMES
        from torchrl_sfl.policies.frontier import GOAL

        self.num_actions = len(ACTION_NAMES)
        self.policy, self.geometry, self.lm_xy, self.eps, self.step = policy, geometry, lm_xy, eps, step
        self.goal_mode = GOAL if goal_mode else None  # None: goal mode keeps the policy's actions
        self.gen = torch.Generator().manual_seed(seed)
        self.fields: dict[tuple[int, int], object] = {}
        self.goal: torch.Tensor | None = None

    def field(self, xy: torch.Tensor):
        key = (int(round(float(xy[0]) / 16.0)), int(round(float(xy[1]) / 16.0)))  # one field per 16-unit cell
        if key not in self.fields:
            self.fields[key] = self.geometry.distance_field(xy.tolist(), resolution=16.0)
        return self.fields[key]

    def __call__(self, td):
        td = self.policy(td)
        mode, waypoint = td.get("sfl_mode").reshape(-1), td.get("sfl_waypoint").reshape(-1)
        pose = td.get("pose").reshape(-1, 3)
        if "goal_pose" in td.keys():  # a reset step: the task's goal, kept per env for the episode
            fresh = td.get("is_init").reshape(-1)
            new = td.get("goal_pose").reshape(-1, 3)
            self.goal = new.clone() if self.goal is None or self.goal.shape != new.shape else torch.where(
                fresh[:, None], new, self.goal)
        goal = self.goal
        action = td.get("action").clone()
        flat = action.reshape(-1)
        for i in range(len(flat)):
            if mode[i] == LANDMARK and waypoint[i] >= 0:
                target = self.lm_xy[waypoint[i]]
            elif mode[i] == self.goal_mode:
                target = goal[i, :2]
            else:
                continue
            if not torch.isfinite(target).all():
                continue
            if torch.rand((), generator=self.gen) < self.eps:
                flat[i] = torch.randint(0, self.num_actions, (), generator=self.gen)
                continue
            angle = torch.deg2rad(pose[i, 2] + torch.tensor([m[1] for m in self.MOVES]))
            unit = torch.stack([angle.cos(), angle.sin()], -1)
            for step in (self.step, self.step / 2):  # against a wall the longer moves may all end in it
                d = self.geometry.lookup(self.field(target), (pose[i, :2] + step * unit).numpy(), resolution=16.0)
                if np.isfinite(d).any():
                    flat[i] = self.MOVES[int(d.argmin())][0]
                    break
        td.set("action", action)
        return td


def diagnose(run_dir: Path, seed: int, eval_overrides: dict | None = None, oracle_steering: str | None = None) -> dict:
    from torchrl_sfl.envs.vizdoom import ACTION_NAMES, ViZDoomGoalEnv
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_protocol
    from torchrl_sfl.evaluation import Evaluator
    from torchrl_sfl.evaluation.pose_diagnostics import build_vizdoom_agent, make_vizdoom_eval_env
    from torchrl_sfl.policies.frontier import GOAL

    args = parse_run_args(run_args(run_dir))
    args.overrides = {**args.overrides, **(eval_overrides or {})}
    start = None if args.start is None else tuple(float(v) for v in args.start.split(","))
    from torchrl_sfl.recipes.sfl_vizdoom import encoder_weights

    weights = encoder_weights(args) if args.encoder == "pretrained" else None  # the run's frozen encoder
    env_kwargs, tasks, geometry, name, preset, encoder_preset = vizdoom_protocol(
        protocol=args.protocol, wad=args.wad, map_name=args.map, maze=args.maze, maze_seed=args.maze_seed,
        start=start, preset=args.preset, encoder=args.encoder, pairs=args.pairs, encoder_weights=weights)
    trainer, eval_policy = build_vizdoom_agent(
        preset=preset, encoder_preset=encoder_preset, env_kwargs=env_kwargs, seed=seed,
        out_dir=Path(args.out) / f"seed{seed}", num_envs=args.num_envs, total_frames=args.frames,
        overrides=args.overrides, progress=False, geometry=geometry, encoder_weights=weights)
    last_batch = trainer.config.total_frames - trainer.config.frames_per_batch
    if not trainer.checkpoint_path.exists() or trainer.frames < last_batch:
        raise ValueError(f"{trainer.checkpoint_path}: not a finished run ({trainer.frames} env steps)")
    lm_xy = trainer.landmark_pose  # (C, 2) true positions of the landmarks (NaN: unknown)
    g = trainer.graph
    model = trainer.sf_model
    k = getattr(model.encoder, "frame_stack", None)  # None: the oracle encoder (no image features)
    goal_key = ViZDoomGoalEnv.goal_key if k is None else "goal_pixels"
    if k is not None:
        with torch.no_grad():
            lm_feat = torch.nn.functional.normalize(model.features(g.obs), dim=-1)  # (C, D)
            lm_frames = torch.nn.functional.normalize(lm_feat.reshape(len(g.obs), k, -1), dim=-1)  # (C, k, D/k)
    usable = g.valid & torch.isfinite(lm_xy).all(1)
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))

    def feature_links(rollout):
        """The landmarks the goal's features and its frame are most similar to (-1: oracle encoder)."""
        n = rollout.shape[0]
        if k is None:
            return torch.full((n,), -1), torch.full((n,), -1)
        with torch.no_grad():
            gf = torch.nn.functional.normalize(model.features(rollout.get(goal_key)[:, 0]), dim=-1)
        by_feat = (gf @ lm_feat.T).masked_fill(~g.valid, float("-inf")).argmax(1)
        gfr = torch.nn.functional.normalize(gf.reshape(len(gf), k, -1)[:, -1], dim=-1)  # the goal frame's block
        by_frame = torch.einsum("bd,cjd->bcj", gfr, lm_frames).amax(-1).masked_fill(~g.valid, float("-inf")).argmax(1)
        return by_feat, by_frame

    fields: dict[int, object] = {}
    nav = {name: torch.zeros(len(ACTION_NAMES), dtype=torch.long) for name in ("landmark", "goal")}

    def geodesic(slot: int, xy: torch.Tensor) -> float:
        """Geodesic distance from landmark ``slot``'s true position to ``xy`` (16-unit grid)."""
        if slot not in fields:
            fields[slot] = geometry.distance_field(lm_xy[slot].tolist(), resolution=16.0)
        return float(geometry.lookup(fields[slot], xy.numpy(), resolution=16.0))

    def dist(slot, goal):
        return float((lm_xy[slot] - goal).norm()) if slot >= 0 else float("nan")

    def record(batch_tasks, rollout, mask):
        pose = rollout.get("pose")[..., :2]  # (n, T, 2) true position at each step
        lm = rollout.get("landmark")
        loc = rollout.get("localized").reshape(lm.shape) & (lm >= 0) & mask
        goal_lm = rollout.get("sfl_goal_landmark")[:, 0]
        mode = rollout.get("sfl_mode")
        by_feat, by_frame = feature_links(rollout)
        hop_from = rollout.get("sfl_hop_from")
        failed = rollout.get("failed_edge")[..., 0] >= 0
        act = rollout.get("action").reshape(mask.shape)
        for m, name in ((LANDMARK, "landmark"), (GOAL, "goal")):
            taken = act[mask & (mode.reshape(mask.shape) == m)]
            nav[name] += torch.bincount(taken, minlength=len(ACTION_NAMES))[:len(ACTION_NAMES)]
        new_hop = torch.zeros_like(failed)
        new_hop[:, 1:] = (hop_from[:, 1:] != hop_from[:, :-1]) & (hop_from[:, 1:] >= 0)
        waypoint = rollout.get("sfl_waypoint")
        for i, t in enumerate(batch_tasks):
            if t is None:  # a padding env of the last batch
                continue
            r = rows[t.difficulty]
            goal = torch.as_tensor(t.goal[:2], dtype=torch.float32)
            start = torch.as_tensor(t.start[:2], dtype=torch.float32)
            g_xy = lm_xy[goal_lm[i]] if goal_lm[i] >= 0 else torch.full((2,), float("nan"))
            r["goal_link"].append(float((g_xy - goal).norm()))
            r["link_features"].append(dist(by_feat[i], goal))
            r["link_frame"].append(dist(by_frame[i], goal))
            first = int(lm[i, 0])
            r["path"].append(bool(first >= 0 and goal_lm[i] >= 0 and g.hops[first, goal_lm[i]] >= 0))
            r["hops_reached"].append(int(new_hop[i][mask[i]].sum()))
            r["hops_failed"].append(int(failed[i][mask[i]].sum()))
            r["link_oracle"].append(float((lm_xy[usable] - goal).norm(dim=-1).min()))
            s_xy = lm_xy[lm[i, 0]] if loc[i, 0] else torch.full((2,), float("nan"))
            r["start_loc"].append(float((s_xy - start).norm()))
            d = (pose[i][loc[i]] - lm_xy[lm[i][loc[i]]]).norm(dim=-1)
            r["loc"].extend(d[torch.isfinite(d)].tolist())
            steps = pose[i][mask[i]]
            near = bool(((steps - g_xy).norm(dim=-1) <= R).any()) if torch.isfinite(g_xy).all() else False
            r["near_goal_lm"].append(near)
            r["success"].append(bool(rollout.get(("next", "success")).reshape(mask.shape)[i][mask[i]].any()))
            r["goal_mode"].append(float((mode[i][mask[i]] == GOAL).float().mean()))
            r["failure"].append(failure_kind(r["success"][-1], r["goal_link"][-1], r["path"][-1], near))
            r["hop"].extend(trace_hops(pose[i], mode[i], hop_from[i], waypoint[i], failed[i], int(mask[i].sum()),
                                      lm_xy, geodesic, g.sf))

    eval_env = make_vizdoom_eval_env(env_kwargs=env_kwargs, seed=seed, eval_policy=eval_policy,
                                     num_envs=args.eval_envs, frame_stack=4 if k is not None else 1)
    ev = Evaluator(eval_env, tasks, episodes_per_task=1, pack_tasks=args.eval_envs > 1,
                   start_key=ViZDoomGoalEnv.start_key, goal_key=ViZDoomGoalEnv.goal_key)
    if oracle_steering:
        cfg = trainer.config
        eval_policy = OracleSteering(eval_policy, geometry, lm_xy, eps=cfg.eps_eval, seed=seed,
                                     goal_mode=oracle_steering == "all")
    ev.run(eval_policy, seed=seed, callback=record)
    eval_env.close()

    def within(v):
        t = torch.tensor(v)
        return float((t <= R).float().mean()) if t.numel() else float("nan")

    out = {"run": str(run_dir), "seed": seed, "map": name, "env_steps": trainer.frames,
           "landmarks": int(trainer.graph.num_landmarks), "levels": {}}
    for level, r in rows.items():
        out["levels"][level] = {
            "episodes": len(r["success"]),
            "goal_link_err_median": _finite_median(r["goal_link"]), "goal_link_within": within(r["goal_link"]),
            "start_loc_err_median": _finite_median(r["start_loc"]), "start_loc_within": within(r["start_loc"]),
            "loc_err_median": _finite_median(r["loc"]), "loc_within": within(r["loc"]),
            **{f"link_{m}_err_median": _finite_median(r[f"link_{m}"]) for m in ("features", "frame", "oracle")},
            **{f"link_{m}_within": within(r[f"link_{m}"]) for m in ("features", "frame", "oracle")},
            "near_goal_landmark": sum(r["near_goal_lm"]) / len(r["near_goal_lm"]),
            "success": sum(r["success"]) / len(r["success"]),
            "goal_mode_frac": sum(r["goal_mode"]) / len(r["goal_mode"]),
            "path_found": sum(r["path"]) / len(r["path"]),
            "hop_success": sum(r["hops_reached"]) / max(sum(r["hops_reached"]) + sum(r["hops_failed"]), 1),
            "failures": {kind: sum(f == kind for f in r["failure"]) / len(r["failure"]) for kind in FAILURE_KINDS},
        }
    out["sfs_by_distance"] = sfs_by_distance(g, lm_xy)
    out["hops_by_distance"] = hops_by_distance([h for r in rows.values() for h in r["hop"]])
    out["hops_by_sfs"] = hops_by_sfs([h for r in rows.values() for h in r["hop"]])
    out["actions"] = {name: dict(zip(ACTION_NAMES, (c / max(int(c.sum()), 1)).tolist())) for name, c in nav.items()}
    return out


BINS = (0, 100, 200, 400, 800, 1600, float("inf"))

#: Where a failed evaluation episode failed, in the order they are tested (:func:`failure_kind`).
FAILURE_KINDS = ("goal link", "no path", "path", "final approach")


def failure_kind(success: bool, goal_link_err: float, path: bool, near_goal_landmark: bool) -> str | None:
    """Where an episode failed (``None``: it succeeded): ``"goal link"``, the goal joined a
    landmark more than :data:`R` units from it (or none); ``"no path"``, the first plan found no
    path from the start's landmark to the goal's; ``"path"``, the agent never came within ``R``
    units of the goal's landmark (hops failed along the path); ``"final approach"``, it came
    there and still did not reach the goal."""
    if success:
        return None
    if not goal_link_err <= R:  # NaN: no landmark
        return "goal link"
    if not path:
        return "no path"
    return "final approach" if near_goal_landmark else "path"


def trace_hops(pose, mode, hop_from, waypoint, failed, n: int, lm_xy: torch.Tensor, geodesic,
               lm_sf: torch.Tensor | None = None) -> list[dict]:
    """One record per hop of an episode's first ``n`` steps: a run of landmark-mode steps with
    one (start landmark, waypoint) pair. A hop ``failed`` if the step after it reports a failed
    edge, was ``reached`` if that step starts a hop from another landmark, else ``other``
    (arrival at the target, goal mode, the episode's end). ``geo``: geodesic distance from the
    hop's first pose to the waypoint's true position (``geodesic(slot, xy)``), ``euclid`` the
    straight-line one, ``closest`` the agent's closest approach, ``edge`` the start landmark's
    geodesic distance to the waypoint, ``off`` the first pose's distance to the start
    landmark and ``sfs`` the SFS of the start landmark and the waypoint (rows of ``lm_sf``,
    the landmarks' normalised SFs; NaN without them)."""
    out, t0 = [], None
    for t in range(n + 1):
        if (t < n and t0 is not None and mode[t] == LANDMARK and waypoint[t] == waypoint[t0]
                and hop_from[t] == hop_from[t0]):
            continue
        if t0 is not None and waypoint[t0] >= 0 and torch.isfinite(lm_xy[waypoint[t0]]).all():
            w, h = int(waypoint[t0]), int(hop_from[t0])
            if t < n and bool(failed[t]):
                outcome = "failed"
            elif t < n and hop_from[t] >= 0 and hop_from[t] != hop_from[t0]:
                outcome = "reached"
            else:
                outcome = "other"
            seg = pose[t0:t]
            known = h >= 0 and bool(torch.isfinite(lm_xy[h]).all())
            out.append(dict(outcome=outcome, steps=t - t0, geo=geodesic(w, seg[0]),
                            edge=geodesic(w, lm_xy[h]) if known else float("nan"),
                            off=float((seg[0] - lm_xy[h]).norm()) if known else float("nan"),
                            euclid=float((seg[0] - lm_xy[w]).norm()),
                            sfs=float(lm_sf[h] @ lm_sf[w]) if h >= 0 and lm_sf is not None else float("nan"),
                            closest=float((seg - lm_xy[w]).norm(dim=-1).min())))
        t0 = t if t < n and mode[t] == LANDMARK else None
    return out


HOP_BINS = (0, 50, 100, 150, 200, 300, float("inf"))


def _finite_median(values: list[float]) -> float:
    """torch's (lower) median of the finite values, NaN if none."""
    t = torch.tensor(values, dtype=torch.float32)
    t = t[torch.isfinite(t)]
    return float(t.median()) if t.numel() else float("nan")


def hops_by_distance(hops: list[dict]) -> list[dict]:
    """Hop outcomes per bin of the geodesic distance from the hop's first pose to its waypoint.

    ``reached``: the fraction of decided hops (reached or failed) that reached the waypoint;
    ``failed_near``: the fraction of failed hops that came within 48 units of the waypoint's
    true position (the agent got there but was not localised at it, against navigation
    failures that never got close); ``steps``: the median steps of the reached hops;
    ``edge``: the median geodesic length of the hops' edges (start landmark to waypoint), and
    ``off``: the median distance from the hop's first pose to its start landmark.
    """
    rows = []
    for lo, hi in zip(HOP_BINS[:-1], HOP_BINS[1:]):
        hs = [h for h in hops if lo <= h["geo"] < hi and h["outcome"] != "other"]
        if not hs:
            continue
        ok = [h for h in hs if h["outcome"] == "reached"]
        bad = [h for h in hs if h["outcome"] == "failed"]
        rows.append({"from": lo, "to": hi, "hops": len(hs), "reached": len(ok) / len(hs),
                     "failed_near": sum(h["closest"] <= 48 for h in bad) / max(len(bad), 1),
                     "steps": _finite_median([h["steps"] for h in ok]),
                     "edge": _finite_median([h["edge"] for h in hs]), "off": _finite_median([h["off"] for h in hs])})
    return rows


SFS_BINS = (-1.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 1.01)


def hops_by_sfs(hops: list[dict]) -> list[dict]:
    """Decided hops (reached or failed) per bin of their edge's SFS (start landmark, waypoint):
    how well the SFS of an edge predicts that its hop succeeds."""
    rows = []
    for lo, hi in zip(SFS_BINS[:-1], SFS_BINS[1:]):
        hs = [h for h in hops if lo <= h.get("sfs", float("nan")) < hi and h["outcome"] != "other"]
        if hs:
            rows.append({"from": lo, "to": hi, "hops": len(hs),
                         "reached": sum(h["outcome"] == "reached" for h in hs) / len(hs),
                         "edge": _finite_median([h["edge"] for h in hs])})
    return rows


def sfs_by_distance(graph, lm_xy: torch.Tensor) -> list[dict]:
    """Median SFS of landmark pairs per bin of their true (straight-line) distance."""
    ok = graph.valid & torch.isfinite(lm_xy).all(1)
    sf, xy = graph.sf[ok], lm_xy[ok]
    off = ~torch.eye(len(sf), dtype=torch.bool)
    sim, d = (sf @ sf.T)[off], torch.cdist(xy, xy)[off]
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (d >= lo) & (d < hi)
        if m.any():
            rows.append({"from": lo, "to": hi, "pairs": int(m.sum()), "sfs_median": float(sim[m].median()),
                         "sfs_above_0.9": float((sim[m] > 0.9).float().mean())})
    return rows


def to_markdown(d: dict) -> str:
    head = ("| level | episodes | goal link err (within 96) | start loc err (within 96) | eval loc err (within 96) "
            "| near goal landmark | success | goal-mode steps |")
    lines = [head, "|" + "---|" * 8]
    for level, v in d["levels"].items():
        lines.append(
            f"| {level} | {v['episodes']} | {v['goal_link_err_median']:.0f} ({100 * v['goal_link_within']:.0f}%) | "
            f"{v['start_loc_err_median']:.0f} ({100 * v['start_loc_within']:.0f}%) | "
            f"{v['loc_err_median']:.0f} ({100 * v['loc_within']:.0f}%) | {100 * v['near_goal_landmark']:.0f}% | "
            f"{100 * v['success']:.0f}% | {100 * v['goal_mode_frac']:.0f}% |"
        )
    lines += ["", "| level | first plan has a path | hops reached | near goal landmark | success |",
              "|---|---|---|---|---|"]
    for level, v in d["levels"].items():
        lines.append(f"| {level} | {100 * v['path_found']:.0f}% | {100 * v['hop_success']:.0f}% | "
                     f"{100 * v['near_goal_landmark']:.0f}% | {100 * v['success']:.0f}% |")
    if all("failures" in v for v in d["levels"].values()):
        lines += ["", "| level | failed: goal link over 96 | no path | path (never near the goal landmark) "
                  "| final approach |", "|---|---|---|---|---|"]
        for level, v in d["levels"].items():
            lines.append(f"| {level} | " + " | ".join(f"{100 * v['failures'][k]:.0f}%" for k in FAILURE_KINDS) + " |")
    if "actions" in d:
        names = list(next(iter(d["actions"].values())))
        lines += ["", "| actions taken in | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for mode_name, share in d["actions"].items():
            lines.append(f"| {mode_name} mode | " + " | ".join(f"{100 * share[a]:.0f}%" for a in names) + " |")
    lines += ["", "| landmark pairs' distance | pairs | median SFS | SFS > 0.9 |", "|---|---|---|---|"]
    for b in d.get("sfs_by_distance", []):
        lines.append(f"| {b['from']:.0f}-{b['to']:.0f} | {b['pairs']} | {b['sfs_median']:.2f} | "
                     f"{100 * b['sfs_above_0.9']:.0f}% |")
    lines += ["", "| hop start's geodesic distance to its waypoint | hops | reached | failed hops within 48 "
              "| steps of reached hops | edge length | start off its landmark |", "|---|---|---|---|---|---|---|"]
    for b in d.get("hops_by_distance", []):
        lines.append(f"| {b['from']:.0f}-{b['to']:.0f} | {b['hops']} | {100 * b['reached']:.0f}% | "
                     f"{100 * b['failed_near']:.0f}% | {b['steps']:.0f} | {b['edge']:.0f} | {b['off']:.0f} |")
    lines += ["", "| edge SFS (start landmark, waypoint) | hops | reached | edge length |", "|---|---|---|---|"]
    for b in d.get("hops_by_sfs", []):
        lines.append(f"| {max(b['from'], 0):.1f}-{min(b['to'], 1):.1f} | {b['hops']} | {100 * b['reached']:.0f}% | "
                     f"{b['edge']:.0f} |")
    lines += ["", "| level | goal link: policy (SFS) | by features | by one frame | oracle (nearest landmark) |",
              "|---|---|---|---|---|"]
    for level, v in d["levels"].items():
        cells = [f"{v['goal_link_err_median']:.0f} ({100 * v['goal_link_within']:.0f}%)"] + [
            f"{v[f'link_{m}_err_median']:.0f} ({100 * v[f'link_{m}_within']:.0f}%)"
            for m in ("features", "frame", "oracle")
        ]
        lines.append(f"| {level} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def combined_markdown(files: list[Path]) -> str:
    """One table over several runs' ``--json`` outputs (for docs/results.md)."""
    lines = ["| run | seed | level | goal link err, policy | by features | oracle | eval loc err | near goal landmark "
             "| success |", "|" + "---|" * 9]
    for f in files:
        d = json.loads(Path(f).read_text())
        run = Path(d["run"]).name
        for level, v in d["levels"].items():
            def c(m):
                return f"{v[m + '_err_median']:.0f} ({100 * v[m + '_within']:.0f}%)"
            lines.append(
                f"| {run} | {d['seed']} | {level} | {c('goal_link')} | {c('link_features')} | {c('link_oracle')} | "
                f"{v['loc_err_median']:.0f} ({100 * v['loc_within']:.0f}%) | {100 * v['near_goal_landmark']:.0f}% | "
                f"{100 * v['success']:.0f}% |"
            )
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", nargs="?", help="the --out folder of a finished examples/sfl_vizdoom.py run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--combine", nargs="+", default=None, metavar="JSON",
                   help="only print one table over these --json outputs")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help=f"evaluate with this SFLConfig field changed (one of {', '.join(EVAL_FIELDS)}); repeatable")
    p.add_argument("--oracle-steering", choices=("hops", "all"), default=None,
                   help="a ceiling: steer each hop ('hops'), and goal mode too ('all'), down the true geodesic "
                        "distance field (OracleSteering)")
    args = p.parse_args(argv)
    from torchrl_sfl.agents.config import parse_overrides

    eval_overrides = parse_overrides(args.set)
    bad = sorted(set(eval_overrides) - set(EVAL_FIELDS))
    if bad:
        p.error(f"--set {', '.join(bad)}: only evaluation fields can change here ({', '.join(EVAL_FIELDS)})")
    if args.combine:
        print(combined_markdown(args.combine))
        return
    if args.run_dir is None:
        p.error("give a run folder (or --combine JSON ...)")
    torch.set_num_threads(1)
    d = diagnose(Path(args.run_dir), args.seed, eval_overrides, oracle_steering=args.oracle_steering)
    d["eval_overrides"], d["oracle_steering"] = eval_overrides, args.oracle_steering
    print(f"{d['map']} ({d['run']}, seed {d['seed']}, {d['env_steps']} env steps, {d['landmarks']} landmarks)")
    print(to_markdown(d))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(d, indent=2))


if __name__ == "__main__":
    main()
