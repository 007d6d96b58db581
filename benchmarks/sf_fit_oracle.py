"""How well does the SF network fit the true successor features? An offline check with oracle
features, no RL: the SF learner of a preset, run on uniform-random-action data of a ViZDoom map,
against Monte-Carlo SFs of the same data.

With oracle features (:class:`~torchrl_sfl.modules.OraclePoseEncoder`, a fixed function of the
true pose) the SF of the uniform random policy is a fixed target: its Monte-Carlo estimate on a
random-action trajectory, ``sum_k gamma^k phi(s_{t+k})`` over the next 150 steps, is local (the
SFS of two states falls with their distance). This script collects ``--steps`` random-action
steps (episodes of 2,500 steps from random free starts, seed 0), fits the preset's SF network
with the trainer's own loss, optimiser and target updates (:mod:`torchrl_sfl.agents.build`) on
slices sampled uniformly from that data, and prints, after several update counts:

* ``|psi|``: the median norm of the fitted state SF ``mean_a psi(s, a)`` at 600 held states,
  beside the Monte-Carlo SF's;
* ``rel err``: the median of ``|psi_hat - psi_MC| / |psi_MC|`` (the MC estimate is one sample,
  so this has a floor above 0);
* for pairs of the 600 states by true distance (map units, walls ignored): the median SFS and
  the fraction above 0.9 (the presets' localisation threshold ``delta_local``).

A first row gives the same for the Monte-Carlo SFs themselves: what a well-fitted SF looks like.

With ``--hops N`` it then tests the fitted SF as the navigation policy of a hop, the way
landmark mode uses it: from a start pose of the data, head for a target pose of the data
with the epsilon-greedy policy ``argmax_a <psi(s,a)/|psi(s,a)|, psi_hat(target)>`` (epsilon
0.05, the target's normalised state SF as the heading) for ``n_land`` steps; a hop succeeds
when the agent comes within 48 map units of the target's position. ``N`` (start, target)
pairs per bin of their geodesic distance, beside uniform random actions on the same pairs.

Usage (about 2 minutes per 4,000 updates on a 2-core CPU; overrides as the examples' --set):
    python benchmarks/sf_fit_oracle.py --map test1 --updates 4000
    python benchmarks/sf_fit_oracle.py --map test1 --updates 4000 --set lr=0.001 --set sf_delta_clip=1000.0
    python benchmarks/sf_fit_oracle.py --map test1 --updates 4000 --hops 30 --oracle-spacing 80 --oracle-gaze 80 \
        --oracle-geodesic
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_sfl.agents.build import (
    build_sfl_losses,
    build_sfl_modules,
    build_sfl_optimizers,
    build_sfl_target_updater,
)
from torchrl_sfl.agents.config import SFLConfig, parse_overrides
from torchrl_sfl.envs.vizdoom import ACTION_NAMES, ViZDoomGoalEnv
from torchrl_sfl.modules.oracle import OraclePoseEncoder

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"
MAPS = {
    "test1": dict(wad=str(SPTM / "deepmind_small.wad_manymaps_test.wad"), map="map05"),
    "maze": dict(maze_kwargs=dict(rows=5, cols=5, seed=0)),
    # the SGM-Map's geometry (its re-textured copy differs in textures only, which oracle features ignore)
    "sgm": dict(wad=str(SPTM / "D3_battle_navigation_split.wad"), map="map01"),
}
BINS = ((0, 100), (100, 200), (200, 400), (400, 800), (800, 1600))
HOP_BINS = ((25, 75), (75, 150), (150, 250))
HOP_RADIUS = 48.0
HORIZON = 150  # Monte-Carlo SF truncation (gamma^150 < 1e-3 for gamma = 0.95)


def collect(env_kwargs: dict, steps: int, seed: int = 0) -> tuple[dict[str, np.ndarray], object]:
    """``steps`` uniform-random-action steps: ``(data, geometry)``, ``data`` holding poses
    ``(N, 3)``, actions (-1 marks the last pose of an episode, which has no action) and
    episode ids, and ``geometry`` the map's :class:`~torchrl_sfl.envs.geometry.MapGeometry`."""
    env = ViZDoomGoalEnv(**env_kwargs, max_steps=2500, seed=seed, random_start=True)
    try:
        td = env.reset()
        poses, acts, eps = [], [], []
        g, ep = torch.Generator().manual_seed(seed), 0
        for _ in range(steps):
            a = torch.randint(0, len(ACTION_NAMES), (), generator=g)
            poses.append(td["pose"].clone())
            acts.append(int(a))
            eps.append(ep)
            td["action"] = a
            td = env.step(td)["next"]
            if td["done"].any():
                poses.append(td["pose"].clone())
                acts.append(-1)
                eps.append(ep)
                td, ep = env.reset(), ep + 1
        return dict(pose=torch.stack(poses).numpy(), act=np.array(acts), ep=np.array(eps)), env.geometry
    finally:
        env.close()


def locality(sf: torch.Tensor, xy: torch.Tensor) -> dict[str, tuple[float, float]]:
    """Median SFS and fraction above 0.9 of all pairs of ``sf`` rows, per distance bin."""
    s = torch.nn.functional.normalize(sf, dim=-1)
    cos, dist = (s @ s.T).numpy(), torch.cdist(xy, xy).numpy()
    iu = np.triu_indices(len(s), 1)
    cos, dist = cos[iu], dist[iu]
    out = {}
    for lo, hi in BINS:
        m = (dist >= lo) & (dist < hi)
        out[f"{lo}-{hi}"] = (float(np.median(cos[m])), float((cos[m] > 0.9).mean())) if m.any() else (np.nan, np.nan)
    return out


def hop_pairs(geometry, pose: np.ndarray, per_bin: int, seed: int = 0) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``per_bin`` (start, target) pose pairs of ``pose`` per :data:`HOP_BINS` geodesic-distance bin:
    ``(bin, start, target)`` tuples, starts and targets drawn uniformly from the poses."""
    rng = np.random.default_rng(seed)
    out, need = [], {b: per_bin for b in range(len(HOP_BINS))}
    for i in rng.permutation(len(pose)):
        if not any(need.values()):
            break
        field = geometry.distance_field(pose[i, :2].tolist(), resolution=16.0)
        cand = rng.choice(len(pose), 400, replace=False)
        d = geometry.lookup(field, pose[cand, :2], resolution=16.0)
        for b, (lo, hi) in enumerate(HOP_BINS):
            ok = cand[(d >= lo) & (d < hi)]
            if need[b] and len(ok):
                out.append((b, pose[i], pose[ok[0]]))
                need[b] -= 1
    return out


def hop_test(env_kwargs: dict, pairs, act_fn, *, n_land: int, seed: int = 0) -> list[bool]:
    """Run one hop per pair with ``act_fn(pose, target, generator) -> action``: whether the
    agent came within :data:`HOP_RADIUS` of the target's position within ``n_land`` steps."""
    env = ViZDoomGoalEnv(**env_kwargs, max_steps=n_land, seed=seed)
    g = torch.Generator().manual_seed(seed)
    out = []
    try:
        for _, start, target in pairs:
            td = env.reset(TensorDict({"start_pose": torch.as_tensor(start)}, []))
            goal = torch.as_tensor(target)
            ok = False
            for _ in range(n_land):
                td["action"] = act_fn(td["pose"], goal, g)
                td = env.step(td)["next"]
                if (td["pose"][:2] - goal[:2]).norm() <= HOP_RADIUS:
                    ok = True
                    break
            out.append(ok)
    finally:
        env.close()
    return out


def sf_policies(sf_model, enc) -> tuple:
    """The hop test's epsilon-greedy SF policies: the SFS heading ``argmax_a <psi(s,a)/|psi(s,a)|,
    psi_hat(target)>`` (landmark mode's) and the Q-value of the target's features ``argmax_a
    <psi(s,a), phi(target)>``; each maps ``(pose, goal, generator)`` to an action."""
    def greedy(pose, goal, gen, eps=0.05):
        with torch.no_grad():
            psi = torch.nn.functional.normalize(sf_model.sf_net(enc(pose[None]))[0], dim=-1)  # (A, D)
            w = torch.nn.functional.normalize(sf_model.sf_net(enc(goal[None]))[0].mean(0), dim=-1)
        if torch.rand((), generator=gen) < eps:
            return torch.randint(0, len(ACTION_NAMES), (), generator=gen)
        return (psi @ w).argmax()

    def greedy_phi(pose, goal, gen, eps=0.05):
        with torch.no_grad():
            q = sf_model.sf_net(enc(pose[None]))[0] @ enc(goal[None])[0]  # (A,)
        if torch.rand((), generator=gen) < eps:
            return torch.randint(0, len(ACTION_NAMES), (), generator=gen)
        return q.argmax()

    return greedy, greedy_phi


def print_tables(args, n_land: int, rows: list[dict], hops: list[dict]) -> None:
    """Print the SF rows and the hop test as markdown tables."""
    head = " | ".join(f"{lo}-{hi}" for lo, hi in BINS)
    print(f"{args.map}, preset {args.preset}, overrides {args.set or 'none'}, {args.steps} random-action steps")
    print(f"| SF | abs psi | rel err | {head} (median SFS / > 0.9) |")
    print("|---|---|---|" + "---|" * len(BINS))
    for r in rows:
        cells = " | ".join(f"{m:.2f} / {100 * f:.0f}%" for m, f in r["sfs"].values())
        print(f"| {r['label']} | {r['psi_norm']:.0f} | {r['rel_err']:.2f} | {cells} |")
    if args.hops:
        print(f"\nhop test: within {HOP_RADIUS:.0f} units of the target in n_land={n_land} steps "
              f"({args.hops} pairs per bin of geodesic distance)")
        print("| policy | " + " | ".join(f"{lo}-{hi}" for lo, hi in HOP_BINS) + " |")
        print("|---|" + "---|" * len(HOP_BINS))
        for h in hops:
            print(f"| {h['policy']} | " + " | ".join(f"{100 * v:.0f}%" for v in h["success"].values()) + " |")


def training_rows(args, pose: torch.Tensor, act: torch.Tensor, ep: np.ndarray, T: int) -> tuple[torch.Tensor, ...]:
    """What the updates sample: poses, next poses, actions, exploring flags and slice starts,
    from the random-action data (``--aligned``: starts at multiples of ``T`` only) or from a
    run's replay (``--data``)."""
    if args.data:
        return replay_data(args.data, T)
    ok = [(ep[i] == ep[i + T]) and bool((act[i:i + T] >= 0).all()) for i in range(len(ep) - T - 1)]
    starts = torch.as_tensor(np.nonzero(ok)[0])
    if args.aligned:
        starts = starts[starts % T == 0]
    return (pose, torch.cat([pose[1:], pose[-1:]]), act.clamp_min(0), torch.ones(len(pose), dtype=torch.bool),
            starts)


def replay_data(path: str, T: int) -> tuple[torch.Tensor, ...]:
    """The replay stored in a run's checkpoint, as what the updates sample: poses, next poses,
    actions, exploring flags, and the rows that start a slice of ``T`` consecutive rows of one
    trajectory (each row's next pose the following row's pose)."""
    from torchrl_sfl.agents.checkpoint import load_checkpoint

    stored = load_checkpoint(path)["replay"]["_storage"]["_storage"]
    pose, nxt, act = stored["pose"], stored["next.pose"], stored["action"]
    explore, traj = stored["exploring"], stored["collector.traj_ids"]
    link = (traj[1:] == traj[:-1]) & ((nxt[:-1] - pose[1:]).abs().sum(-1) < 1e-3)
    run = torch.cat([link.float(), torch.zeros(1)])
    window = torch.nn.functional.conv1d(run[None, None], torch.ones(1, 1, T - 1))[0, 0]
    starts = torch.nonzero(window[:len(pose) - T] > T - 1.5).squeeze(1)
    print(f"fitting on the replay of {path}: {len(pose)} rows, {len(starts)} slice starts, "
          f"{100 * float(explore.float().mean()):.0f}% exploring")
    return pose, nxt, act, explore, starts


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", default="test1", choices=sorted(MAPS))
    p.add_argument("--preset", default="vizdoom-cpu-fixed")
    p.add_argument("--steps", type=int, default=25_000, help="random-action steps (the CPU preset's replay size)")
    p.add_argument("--updates", type=int, default=4000)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--oracle-spacing", type=float, default=40.0,
                   help="RBF grid spacing of the oracle features (map units; sigma = spacing / 2)")
    p.add_argument("--oracle-gaze", type=float, default=0.0,
                   help="gaze-point distance of the oracle features (map units; 0: none; OraclePoseEncoder)")
    p.add_argument("--oracle-geodesic", action="store_true",
                   help="RBFs of the geodesic distance around walls (OraclePoseEncoder geometry=)")
    p.add_argument("--hops", type=int, default=0, help="(start, target) pairs per distance bin of the hop test")
    p.add_argument("--save", default=None, help="also save the fitted SF network's state_dict here")
    p.add_argument("--data", default=None, metavar="CHECKPOINT",
                   help="fit on the replay stored in a run's checkpoint (an oracle-encoder run on the same map) "
                        "instead of the random-action data; the held states and hop pairs still come from it")
    p.add_argument("--test-seed", type=int, default=None,
                   help="take the held states and the hop pairs from a second random-action collection with this "
                        "seed (poses the fit never saw) instead of the training data")
    p.add_argument("--phi-heading", action="store_true",
                   help="also hop-test the policy argmax_a <psi(s,a), phi(target)> (the target's features as the "
                        "reward vector, the SF's Q-value for reaching it) beside the SFS heading")
    p.add_argument("--aligned", action="store_true",
                   help="slices of the random-action data start only at multiples of the slice length (the "
                        "chunks a collector writes per env and batch), not anywhere")
    p.add_argument("--load", default=None, metavar="CHECKPOINT",
                   help="no fitting: hop-test the SF model of a run's checkpoint (an oracle-encoder run of "
                        "examples/sfl_vizdoom.py on the same map and oracle settings) beside random actions")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    torch.set_num_threads(2)
    data, geometry = collect(MAPS[args.map], args.steps)
    enc = OraclePoseEncoder.from_geometry(geometry, spacing=args.oracle_spacing, gaze=args.oracle_gaze,
                                         geodesic=args.oracle_geodesic)
    cfg = SFLConfig.preset(args.preset, **{**parse_overrides(args.set), "feature_dim": enc.feature_dim,
                                          "feature_train_frames": 0})
    sf_model, _, _, _ = build_sfl_modules(cfg, encoder=enc, num_actions=len(ACTION_NAMES), obs_shape=(3,),
                                          obs_dtype=torch.float32, obs_key="pose", goal_key="goal_pose")
    sf_loss, _ = build_sfl_losses(cfg, sf_model, obs_key="pose")
    optim, _ = build_sfl_optimizers(cfg, sf_model)
    target = build_sfl_target_updater(cfg, sf_loss)

    pose, act, ep = torch.as_tensor(data["pose"]), torch.as_tensor(data["act"]), data["ep"]
    with torch.no_grad():
        phi = enc(pose)
    T, B = cfg.slice_len, cfg.batch_size // cfg.slice_len
    fit_pose, fit_next, fit_act, fit_explore, starts = training_rows(args, pose, act, ep, T)
    with torch.no_grad():
        fit_phi, fit_next_phi = enc(fit_pose), enc(fit_next)
    if args.test_seed is not None:  # evaluate on poses of another collection
        data, _ = collect(MAPS[args.map], min(args.steps, 25_000), seed=args.test_seed)
        pose = torch.as_tensor(data["pose"])
        with torch.no_grad():
            phi = enc(pose)
    n = len(phi) - HORIZON
    mc = sum(cfg.gamma**k * phi[k:k + n] for k in range(HORIZON))
    held = torch.as_tensor(np.random.default_rng(1).choice(n, 600, replace=False))
    xy, mc_held = pose[held, :2], mc[held]
    rows = [dict(updates=0, label="Monte-Carlo SF", psi_norm=float(mc_held.norm(dim=-1).median()),
                 rel_err=0.0, sfs=locality(mc_held, xy))]
    hops, pairs = [], hop_pairs(geometry, data["pose"], args.hops) if args.hops else []
    if args.load:
        from torchrl_sfl.agents.checkpoint import load_checkpoint

        sf_model.load_state_dict(load_checkpoint(args.load)["sf_model"])
        args.updates = 0

    greedy, greedy_phi = sf_policies(sf_model, enc)

    def hop_row(name, fn):
        res = hop_test(MAPS[args.map], pairs, fn, n_land=cfg.n_land)
        rates = [float(np.mean([r for (b, _, _), r in zip(pairs, res) if b == k])) for k in range(len(HOP_BINS))]
        hops.append(dict(policy=name, success={f"{lo}-{hi}": v for (lo, hi), v in zip(HOP_BINS, rates)}))

    if pairs:
        hop_row("random actions", lambda pose, goal, gen: torch.randint(0, len(ACTION_NAMES), (), generator=gen))
    g = torch.Generator().manual_seed(0)
    checkpoints = sorted({c for c in (500, 1500, 4000, 10_000, 20_000) if c < args.updates} | {args.updates})
    if args.load:
        sf_model.eval()
        if pairs:
            hop_row(f"SF policy of {args.load}", greedy)
        with torch.no_grad():
            est = sf_model.sf_net(phi[held]).mean(dim=-2)
        rows.append(dict(updates=0, label="loaded", psi_norm=float(est.norm(dim=-1).median()),
                         rel_err=float(((est - mc_held).norm(dim=-1) / mc_held.norm(dim=-1)).median()),
                         sfs=locality(est, xy)))
    t0 = time.time()
    for u in range(1, args.updates + 1):
        idx = starts[torch.randint(0, len(starts), (B,), generator=g)][:, None] + torch.arange(T)[None]
        batch = TensorDict({"features": fit_phi[idx], "next_features": fit_next_phi[idx], "pose": fit_pose[idx],
                            ("next", "pose"): fit_next[idx], "action": fit_act[idx],
                            "exploring": fit_explore[idx].reshape(B, T, 1),
                            ("next", "terminated"): torch.zeros(B, T, 1, dtype=torch.bool)}, [B, T])
        loss = sf_loss(batch)["loss_sf"]
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(sf_model.sf_net.parameters(), cfg.grad_clip)
        optim.step()
        target.step()
        if u in checkpoints:
            sf_model.eval()
            with torch.no_grad():
                est = sf_model.sf_net(phi[held]).mean(dim=-2)
            if pairs:
                hop_row(f"SF policy, {u} updates", greedy)
                if args.phi_heading:
                    hop_row(f"SF Q-value of phi(target), {u} updates", greedy_phi)
            sf_model.train()
            rel = ((est - mc_held).norm(dim=-1) / mc_held.norm(dim=-1)).median()
            rows.append(dict(updates=u, label=f"fitted, {u} updates", psi_norm=float(est.norm(dim=-1).median()),
                             rel_err=float(rel), sfs=locality(est, xy), wall_s=time.time() - t0))
    print_tables(args, cfg.n_land, rows, hops)
    if args.save:
        torch.save(sf_model.state_dict(), args.save)
    if args.json:
        Path(args.json).write_text(json.dumps(dict(args=vars(args), rows=rows, hops=hops), indent=1))


if __name__ == "__main__":
    main()
