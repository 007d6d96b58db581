"""Diagnose a trained SFL MiniGrid agent from its checkpoint, against ground truth.

Prints where the landmarks are (the agent cell and heading of each stored landmark
observation, and in MultiRoom which doors are open in it), their visits, which landmark the
goal observation localises to and whether the graph connects the start's landmark to it,
the fraction of free cells whose localised landmark lies in the same room as the cell
(FourRoom only), and the SFS of every cell (agent facing +x) to the goal:

    python benchmarks/sfl_minigrid_diagnostics.py runs/bench_sfl_minigrid/fourroom/seed0/checkpoint.pt

With ``--nav`` it measures the SF navigation policy against ground truth: over all pairs
of states (cell, heading; in MultiRoom also every open/closed combination of the doors) at
most 10 steps apart, the fraction where the greedy action
``argmax_a <psi(s,a)/|psi(s,a)|, psi_hat(target)>`` shortens the true shortest path, for the
learned SF, for the exact SF of the *learned features* (closed form ``(I - gamma P)^-1 Phi``
of the uniform random policy) and for the exact SF of one-hot state features; plus the
relative error of the learned SF against its closed form, and the score of a uniform
random action as the floor. This separates feature quality
from SF-learning quality.

With ``--trace N`` it also runs N evaluation episodes (the benchmark's protocol) and prints,
per episode, whether it succeeded and the sequence of (mode, localised landmark, waypoint)
changes with the agent's cell (landmarks as ``#slot(cell)``), so that a failure can be attributed
to planning (wrong goal landmark, no path), traversal (a hop that is never reached) or the final
goal approach.
"""

from __future__ import annotations

import argparse
import functools

import networkx as nx
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules, load_checkpoint, parse_overrides
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder


def fourroom_room(x: int, y: int) -> int:
    """Room id (0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right) of a FourRoom 9x9
    cell; -1 for the doorways (4,3), (2,4), (6,5), (4,7). The left rooms split at y=4, the
    right ones at y=5."""
    if (x, y) in ((4, 3), (2, 4), (6, 5), (4, 7)):
        return -1
    if x < 4:
        return 0 if y < 4 else 2
    return 1 if y < 5 else 3


def multiroom_rooms(env: MiniGridGoalEnv) -> dict[tuple[int, int], int]:
    """Room id of every free MultiRoom cell, -1 for doorways: the connected components of
    the floor with the doors taken out, numbered along the chain from the start's room (0)
    to the goal's by their distance from the start. Ground truth read from the env, for the
    diagnostics only."""
    doors = set(map(tuple, env.door_positions))
    floor = set(map(tuple, env.free_cells())) | doors
    grid = nx.grid_2d_graph(*env.grid_shape).subgraph(floor)
    dist = nx.single_source_shortest_path_length(grid, tuple(env.default_start_pose[:2]))
    rooms = sorted(nx.connected_components(grid.subgraph(floor - doors)),
                   key=lambda cells: min(dist.get(c, len(floor)) for c in cells))
    comp = {c: k for k, cells in enumerate(rooms) for c in cells}
    comp.update({d: -1 for d in doors})
    return comp


def failure_filter_stats(counts: torch.Tensor, failures: torch.Tensor, adjacency: torch.Tensor,
                         valid: torch.Tensor | None = None, *, eps: float = 1e-6) -> dict[str, float]:
    """What the failure filter did to a graph: among the landmark pairs ``(i, j)``, ``i != j``,
    with recorded transitions, how many are edges, how many are not edges although they carry
    recorded (decayed) failures ("cut") and the transitions those cut pairs carried; and the
    strongly connected components of the directed graph over the ``valid`` landmarks (all if
    ``None``), as it is and with the cut pairs put back.

    Example:
        >>> c = torch.tensor([[0., 5, 2], [5, 0, 0], [2, 0, 0]])
        >>> f = torch.tensor([[0., 1, 0], [0, 0, 0], [0, 0, 0]])
        >>> a = torch.tensor([[0, 0, 1], [1, 0, 0], [1, 0, 0]], dtype=torch.bool)
        >>> failure_filter_stats(c, f, a)
        {'pairs': 4, 'edges': 3, 'cut': 1, 'cut_transitions': 5.0, 'components': 2, 'components_uncut': 1}
    """
    off = ~torch.eye(counts.shape[0], dtype=torch.bool, device=counts.device)
    seen = (counts > 0) & off
    cut = seen & ~adjacency & (failures > eps)
    nodes = range(counts.shape[0]) if valid is None else valid.nonzero().squeeze(1).tolist()

    def components(edges: torch.Tensor) -> int:
        g = nx.DiGraph()
        g.add_nodes_from(nodes)
        g.add_edges_from((i, j) for i, j in (edges & off).nonzero().tolist() if i in g and j in g)
        return nx.number_strongly_connected_components(g)

    return {"pairs": int(seen.sum()), "edges": int((adjacency & off).sum()), "cut": int(cut.sum()),
            "cut_transitions": float(counts[cut].sum()),
            "components": components(adjacency), "components_uncut": components(adjacency | cut)}


def agent_cell(obs: torch.Tensor) -> tuple[int, int]:
    x, y = (obs[..., 0] == 10).nonzero()[0].tolist()
    return x, y


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--trace", type=int, default=0, help="evaluation episodes to trace")
    p.add_argument("--nav", action="store_true", help="score the SF navigation policy against ground truth")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed of the traced episodes")
    p.add_argument("--num-rooms", type=int, default=None,
                   help="MultiRoom checkpoints (25x25): rooms of the layout; its layout seed is the run's seed")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override the checkpoint's config (evaluation and edge settings)")
    p.add_argument("--rebuild-graph", action="store_true",
                   help="form the edges again from the stored counts (under --set filters) first, "
                        "as examples/sfl_minigrid.py --rebuild-graph does (this alone changes the edges: "
                        "it re-applies the failure filter to the failures recorded since the last rebuild)")
    args = p.parse_args(argv)
    sd = load_checkpoint(args.checkpoint)  # checks its format version and checksum
    cfg = SFLConfig(**{**sd["config"], "sf_hidden": tuple(sd["config"]["sf_hidden"]), **parse_overrides(args.set)})
    obs_shape = tuple(sd["graph"]["obs"].shape[1:])
    fourroom = obs_shape[0] == 9
    if fourroom:
        env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom")
    elif args.num_rooms:
        env_fn = functools.partial(MiniGridGoalEnv, layout="multiroom", num_rooms=args.num_rooms,
                                   layout_seed=sd["config"]["seed"])  # the run's layout, whatever --set says
    else:
        raise SystemExit(f"a {obs_shape} grid: FourRoom is 9x9; for MultiRoom pass --num-rooms")
    if fourroom:
        room = fourroom_room
    else:
        rooms = multiroom_rooms(env_fn())
        room = lambda x, y: rooms.get((x, y), -1)  # noqa: E731
    sf_model, graph, policy, _ = build_sfl_modules(
        cfg, encoder=MiniGridEncoder(grid_size=obs_shape[0]), obs_shape=obs_shape, num_actions=4
    )
    SFLTrainer(cfg, env_fn=env_fn, sf_model=sf_model, graph=graph, policy=policy, progress=False,
               checkpoint_path=args.checkpoint)
    if args.rebuild_graph:
        graph.rebuild()
    env = env_fn()
    goal_obs = env.reset()["goal_pixels"]
    idx = graph.valid.nonzero().squeeze(1).tolist()
    env_doors = list(getattr(env, "door_positions", ()) or ())  # MultiRoom: o(pen) / c(losed) / a(gent) per door
    cells = {i: agent_cell(graph.obs[i]) for i in idx}
    print(f"frames {sd['frames']}, landmarks {len(idx)}, edges {int(graph.adjacency.sum())}")
    ff = failure_filter_stats(graph.counts, graph.failures, graph.adjacency, graph.valid)
    print(f"failure filter: {ff['pairs']} landmark pairs with transitions, {ff['edges']} edges; {ff['cut']} pairs "
          f"cut with recorded failures ({ff['cut_transitions']:.0f} transitions); {ff['components']} strongly "
          f"connected components ({ff['components_uncut']} with the cut pairs put back)")
    for i in idx:
        o = graph.obs[i]
        x, y = cells[i]
        doors = "".join("a" if (dx, dy) == (x, y) else "o" if int(o[dx, dy, 2]) == 0 else "c"
                        for dx, dy in env_doors)  # a: the agent stands in that doorway
        print(f"  landmark {i}: cell {cells[i]} heading {int(o[x, y, 2])} room {room(*cells[i])} "
              f"visits {int(graph.visits[i])}" + (f" doors {doors}" if env_doors else ""))
    gsf = sf_model.state_sf(goal_obs[None])
    g_lm = int(graph.localize(gsf)[1])
    gx, gy = env.default_goal_pos
    print(f"goal {env.default_goal_pos} (room {room(gx, gy)}) localises to landmark {g_lm} at "
          f"{cells[g_lm]} (room {room(*cells[g_lm])})")
    s_lm = int(graph.localize(sf_model.state_sf(env.reset()["pixels"][None]))[1])
    reach = graph.reachable(torch.tensor([s_lm]))[0]
    print(f"start {env.default_start_pose} localises to landmark {s_lm} at {cells[s_lm]}; the goal's landmark is "
          f"{'reachable' if bool(reach[g_lm]) else 'NOT reachable'} from it in the graph "
          f"({int(reach.sum())} of {len(idx)} landmarks are)")
    if not fourroom:  # MultiRoom: landmarks, goal, edges, navigation and traces
        per_room = [sum(room(*cells[i]) == r for i in idx) for r in range(max(rooms.values()) + 1)]
        print(f"landmarks per room (start's room first, doorways not counted): {per_room}; "
              f"goal's room {room(gx, gy)}")
        same = total = 0
        for x, y in env.free_cells():
            r = room(x, y)  # free cells are never doorways
            if (x, y) == (gx, gy):
                continue
            o = env.reset(env.reset_tensordict(start=[x, y, 0]))["pixels"]
            total += 1
            same += room(*cells[int(graph.localize(sf_model.state_sf(o[None]))[1])]) == r
        print(f"cells (facing +x, doors closed) localised to a landmark in their own room: "
              f"{same}/{total} = {same / max(total, 1):.2f}")
        print_edges(graph, idx, cells)
        if args.nav:
            navigation_quality(env, sf_model, cfg.gamma)
        if args.trace:
            trace(args, cfg, env_fn, sf_model, graph, cells)
        return
    sfs_map = np.full(obs_shape[:2], np.nan)
    same = total = 0
    for x, y in env.free_cells():
        o = goal_obs if (x, y) == (gx, gy) else env.reset(env.reset_tensordict(start=[x, y, 0]))["pixels"]
        s = sf_model.state_sf(o[None])
        sfs_map[y, x] = float(s[0] @ gsf[0])
        lm = int(graph.localize(s)[1])
        r = fourroom_room(x, y)
        if r >= 0:
            total += 1
            same += fourroom_room(*cells[lm]) == r
    print(f"cells localised to a landmark in their own room: {same}/{total} = {same / max(total, 1):.2f}")
    np.set_printoptions(precision=2, linewidth=120, nanstr="  . ")
    print("SFS of each cell (rows y, columns x, agent facing +x) to the goal observation:")
    print(sfs_map)
    print_edges(graph, idx, cells)
    if args.nav:
        navigation_quality(env, sf_model, cfg.gamma)
    if args.trace:
        trace(args, cfg, env_fn, sf_model, graph, cells)


def _door_state_space(env, doors: tuple) -> tuple[list, dict, list, dict]:
    """Every (x, y, heading, door states) state of ``env``, its index, its observation and
    its successor under each action, read by setting the env's internal state directly."""
    import itertools

    base = env.static_encoding(doors_open=False).numpy()

    def set_state(s) -> None:
        x, y, d, open_ = s
        env.reset()
        env._x, env._y, env._dir = x, y, d
        if doors:
            env._door_open = dict(zip(doors, open_))
            env._enc = base.copy()
            for (dx, dy), o in zip(doors, open_):
                env._enc[dx, dy, 2] = 0 if o else 1

    cells = list(env.free_cells())
    states = []
    for open_ in itertools.product((False, True), repeat=len(doors)):
        here = cells + [c for c, o in zip(doors, open_) if o]  # a doorway needs its door open
        states += [(x, y, d, open_) for x, y in here for d in range(4)]
    index = {s: i for i, s in enumerate(states)}
    obs, succ = [], {}
    for s in states:
        set_state(s)
        obs.append(env._obs())
        for a in range(env.num_actions):
            set_state(s)
            env._step(TensorDict({"action": torch.tensor(a)}, []))
            succ[s, a] = (env._x, env._y, env._dir, tuple(env._door_open[c] for c in doors))
    return states, index, obs, succ


def _shortest_path_lengths(num_states: int, pred: list[list[int]]) -> np.ndarray:
    """``dist[s, t]``: the fewest steps from state ``s`` to state ``t`` (-1 if unreachable), by a
    breadth-first search backwards from every ``t`` over the predecessor lists ``pred``."""
    from collections import deque

    dist = np.full((num_states, num_states), -1)  # dist[s, t]
    for t in range(num_states):
        dist[t, t] = 0
        q = deque([t])
        while q:
            u = q.popleft()
            for v in pred[u]:
                if dist[v, t] < 0:
                    dist[v, t] = dist[u, t] + 1
                    q.append(v)
    return dist


def navigation_quality(env, sf_model, gamma: float, max_dist: int = 10) -> dict:
    """Greedy SF navigation against BFS distances on the (cell, heading, door states) state
    space (FourRoom has no doors: (cell, heading)). MultiRoom states include every open/closed
    combination of the doors and the doorways (with that door open); the env's internal state
    is set directly, since no reset can open a door."""
    doors = tuple(getattr(env, "door_positions", ()) or ())
    if len(doors) > 4:  # 2^doors door combinations and a dense (A, N, N) transition array
        raise SystemExit(f"--nav enumerates every door combination: {len(doors)} doors are too many "
                         "(at most 4, i.e. MultiRoom with up to 5 rooms)")
    states, index, obs, succ = _door_state_space(env, doors)
    N, A = len(states), env.num_actions
    P = np.zeros((A, N, N))
    for (s, a), n in succ.items():
        P[a, index[s], index[n]] = 1.0
    pred = [[] for _ in range(N)]
    for (s, a), n in succ.items():
        pred[index[n]].append(index[s])
    dist = _shortest_path_lengths(N, pred)  # dist[s, t]
    nxt = np.array([[index[succ[s, a]] for a in range(A)] for s in states])  # (N, A)
    obs_batch = torch.stack(obs)

    def score(psi: np.ndarray) -> float:  # psi (N, A, d)
        pn = psi / np.linalg.norm(psi, axis=2, keepdims=True)
        t = psi.mean(1)
        t = t / np.linalg.norm(t, axis=1, keepdims=True)
        act = np.einsum("sad,td->tsa", pn, t).argmax(2)  # (target, state)
        d = dist.T  # d[t, s]
        d_next = dist[nxt[np.arange(N)[None, :], act], np.arange(N)[:, None]]
        mask = (d > 0) & (d <= max_dist)
        return float(((d_next < d) & (d_next >= 0))[mask].mean())

    def random_score() -> float:  # a uniform random action, averaged over the actions
        d = dist.T
        mask = (d > 0) & (d <= max_dist)
        hits = [((dn < d) & (dn >= 0))[mask].mean() for dn in (dist[nxt[:, a][None, :], np.arange(N)[:, None]]
                                                            for a in range(A))]
        return float(np.mean(hits))

    M = np.linalg.inv(np.eye(N) - gamma * P.mean(0))
    sr = np.eye(N)[:, None] + gamma * np.einsum("asj,jk->sak", P, M)  # exact SR, one-hot features
    with torch.no_grad():
        raw = sf_model(obs_batch)
        learned = raw.double().numpy()
        used = sf_model.used_sf(raw).double().numpy()  # what the policy acts on (centred if sf_center)
        phi = sf_model.features(obs_batch).double().numpy()
    exact = np.einsum("sak,kd->sad", sr, phi)
    out = {
        "learned_sf": score(used),
        "exact_sf_of_learned_features": score(exact),
        "exact_sf_one_hot": score(sr),
        "random_action": random_score(),
        "learned_sf_relative_error": float(np.linalg.norm(learned - exact) / np.linalg.norm(exact)),
    }
    print(f"greedy SF action shortens the true path (pairs <= {max_dist} steps apart): learned SF "
          f"{out['learned_sf']:.2f}, exact SF of the learned features {out['exact_sf_of_learned_features']:.2f}, "
          f"exact SF of one-hot states {out['exact_sf_one_hot']:.2f}, a random action {out['random_action']:.2f}; "
          f"learned SF relative error "
          f"{out['learned_sf_relative_error']:.2f}")
    return out


def print_edges(graph, idx, cells) -> None:
    adj = graph.adjacency
    print("edges (cell -> cell, transition count):")
    for i in idx:
        outs = [f"{cells[j]}:{int(graph.counts[i, j])}" for j in adj[i].nonzero().squeeze(1).tolist()]
        print(f"  {i} {cells[i]} -> {', '.join(outs) or '-'}")


def trace(args, cfg, env_fn, sf_model, graph, cells) -> None:
    """Run evaluation episodes and print what each one did."""
    from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

    from torchrl_sfl.policies.frontier import FrontierExplorationPolicy

    eval_policy = build_sfl_modules(cfg, encoder=sf_model.encoder, obs_shape=graph.obs_shape, num_actions=4)[3]
    # share the trained model and graph with the freshly built evaluation policy
    eval_policy.localizer.graph = eval_policy.graph = graph
    eval_policy.localizer.sf_model = sf_model
    assert isinstance(eval_policy, FrontierExplorationPolicy)
    probe = env_fn()
    env = TransformedEnv(SerialEnv(args.trace, env_fn), Compose(InitTracker(), eval_policy.make_primer()))
    env.set_seed(args.seed)
    torch.manual_seed(args.seed)
    B = args.trace
    start = torch.tensor(list(probe.default_start_pose)).expand(B, -1).clone()
    goal = torch.tensor(list(probe.default_goal_pos)).expand(B, -1).clone()
    from tensordict import TensorDict

    td = env.reset(TensorDict({probe.start_key: start, probe.goal_key: goal}, batch_size=[B]))
    with torch.no_grad():
        ro = env.rollout(probe.max_steps, eval_policy, tensordict=td, auto_reset=False, break_when_any_done=False)
    names = {0: "L", 1: "X", 2: "G"}
    succ = ro.get(("next", "success")).reshape(B, -1)
    for b in range(B):
        done_at = int(succ[b].float().argmax()) if succ[b].any() else ro.shape[1] - 1
        events, last = [], None
        for t in range(done_at + 1):
            step = ro[b, t]
            cell = agent_cell(step["pixels"])
            mode = names[int(step["sfl_mode"])]
            lm = int(step["landmark_last"])
            wp = int(step["sfl_waypoint"])
            key = (mode, lm, wp)
            if key != last:
                wpc = f"#{wp}{cells.get(wp, '-')}" if mode == "L" else ("goal" if mode == "G" else "-")
                events.append(f"t{t}{cell}{mode} at #{lm}{cells.get(lm, '?')}->{wpc}")  # #slot(cell)
                last = key
        print(f"episode {b}: {'SUCCESS' if succ[b].any() else 'fail'} in {done_at + 1} steps; goal landmark "
              f"{cells.get(int(ro[b, 0]['sfl_goal_landmark']), '?')}")
        print("   " + " | ".join(events))
    env.close()


if __name__ == "__main__":
    main()
