"""Pictures of a generated maze: top-down map with start and goal, and first-person frames.

Writes (relative to the repository root unless ``--out`` is given):

* ``docs/images/maze_topdown.png``: top-down map of ``generate_maze(rows, cols, seed=...)``
  with the start (green), the goal (red star, 63-unit success disc), the landmark objects and
  the geodesic shortest path, next to the geodesic distance field from the start.
* ``docs/images/maze_frame.png``: the 160x120 first-person frames the agent sees at the start
  and at the goal pose (ViZDoom run headless from a temporary directory).
* ``docs/images/sptm_maps.png`` (with ``--sptm``): top-down free space of the SPTM reference
  maps read from ``../shared/maps/sptm``, a visual check of the WAD reader.

The goal is the cell whose geodesic distance from the start is closest to ``--goal-distance``
(default 500: the SGM protocol's "hard" ring is 400-600 units).

Usage::

    python benchmarks/make_maze_pictures.py --rows 9 --cols 9 --seed 0 --loops 0.1 --sptm
    python benchmarks/make_maze_pictures.py --bench   # timings only (markdown table)
    python benchmarks/make_maze_pictures.py --accuracy   # geodesic vs exact shortest paths
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def first_person_frames(wad: Path, poses: list[tuple[float, float, float]], map_name: str = "map01"):
    """160x120 RGB frames at the given ``(x, y, angle)`` poses (run from a temp dir)."""
    import vizdoom as vzd

    old = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            game = vzd.DoomGame()
            game.set_doom_scenario_path(str(wad))
            game.set_doom_map(map_name)
            game.set_window_visible(False)
            game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
            game.set_screen_format(vzd.ScreenFormat.RGB24)
            game.set_render_hud(False)
            game.set_render_weapon(False)
            game.set_render_crosshair(False)
            game.add_game_args("+sv_cheats 1 +vid_aspect 3")
            game.set_episode_start_time(10)
            game.set_available_buttons([vzd.Button.TURN_LEFT_RIGHT_DELTA])
            game.set_available_game_variables([vzd.GameVariable.POSITION_X, vzd.GameVariable.POSITION_Y,
                                               vzd.GameVariable.ANGLE])
            game.init()
            game.new_episode()
            frames, got = [], []
            for x, y, ang in poses:
                game.send_game_command(f"warp {int(x)} {int(y)}")
                game.make_action([0], 1)
                cur = game.get_state().game_variables[2]
                game.make_action([(cur - ang + 180) % 360 - 180], 1)
                st = game.get_state()
                frames.append(st.screen_buffer.copy())
                got.append(tuple(float(v) for v in st.game_variables))
            game.close()
        finally:
            os.chdir(old)
    return frames, got


def open_direction(maze, r: int, c: int) -> float:
    """Angle (degrees) of the first open side of cell (r, c), to face along a corridor."""
    for (dr, dc), ang in (((0, 1), 0.0), ((1, 0), 90.0), ((0, -1), 180.0), ((-1, 0), 270.0)):
        if maze.cells[2 * r + 1 + dr, 2 * c + 1 + dc]:
            return ang
    return 0.0


def bench(seed: int, sizes=((9, 9), (15, 15), (25, 25)), repeats: int = 3) -> None:
    """Median wall time of each step for mazes of several sizes (loops=0.1, 4 texture variants)."""
    import vizdoom as vzd

    from torchrl_sfl.envs.geometry import MapGeometry
    from torchrl_sfl.envs.wad import freedoom2_textures
    from torchrl_sfl.envs.mazes import generate_maze

    freedoom2_textures()  # parse the IWAD's texture list once, outside the timings
    print("| maze | linedefs | WAD KiB | generate | write_wad | vizdoom init | occupancy (8 u) | "
          "distance_field (1st: + adjacency) | geodesic_distance (cached field) | from_wad + occupancy |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    old = os.getcwd()
    for rows, cols in sizes:
        t = {k: [] for k in ("gen", "wad", "init", "occ", "field", "geo", "read")}
        for rep in range(repeats):
            with tempfile.TemporaryDirectory() as tmp:
                os.chdir(tmp)
                try:
                    t0 = time.perf_counter()
                    maze = generate_maze(rows, cols, seed=seed + rep, loops=0.1, texture_variants=4)
                    t["gen"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    wad = maze.write_wad(Path(tmp) / "m.wad")
                    t["wad"].append(time.perf_counter() - t0)
                    game = vzd.DoomGame()
                    game.set_doom_scenario_path(str(wad))
                    game.set_doom_map("map01")
                    game.set_window_visible(False)
                    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
                    t0 = time.perf_counter()
                    game.init()
                    t["init"].append(time.perf_counter() - t0)
                    game.close()
                    t0 = time.perf_counter()
                    geo = maze.geometry
                    geo.occupancy()
                    t["occ"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    geo.distance_field(maze.cell_center(0, 0))
                    t["field"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    geo.geodesic_distance(maze.cell_center(0, 0), maze.cell_center(rows - 1, cols - 1))
                    t["geo"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    MapGeometry.from_wad(wad, "MAP03").occupancy()
                    t["read"].append(time.perf_counter() - t0)
                    n_lines, size = len(maze.linedefs(0)[0]), wad.stat().st_size / 1024
                finally:
                    os.chdir(old)
        ms = {k: 1e3 * float(np.median(v)) for k, v in t.items()}
        print(f"| {rows}x{cols} | {n_lines} | {size:.0f} | {ms['gen']:.0f} ms | {ms['wad']:.0f} ms | "
              f"{ms['init']:.0f} ms | {ms['occ']:.0f} ms | {ms['field']:.0f} ms | {ms['geo']:.0f} ms | "
              f"{ms['read']:.0f} ms |")

    sptm = ROOT.parent / "shared" / "maps" / "sptm"
    if not sptm.is_dir():
        print(f"(no SPTM maps at {sptm}: skipping the reference-map rows)")
        return
    print()
    print("| map | occupancy + adjacency | distance_field | geodesic grid-only (A*) | exact refinement | "
          "grid-only / exact - 1: mean, max | pairs |")
    print("|---|---|---|---|---|---|---|")
    for f, m in (("D3_battle_navigation_split.wad", "MAP01"), ("deepmind_small.wad_manymaps_test.wad", "MAP05"),
                 ("open_space_five.wad_manymaps_test.wad", "MAP05"), ("office1.wad_manymaps_test.wad", "MAP05"),
                 ("office2.wad_manymaps_test.wad", "MAP05")):
        g = MapGeometry.from_wad(sptm / f, m)
        t0 = time.perf_counter()
        g._adjacency(g.occupancy())
        t_occ = time.perf_counter() - t0
        pts = g.sample_free(np.random.default_rng(seed), 40)
        t0 = time.perf_counter()
        grid_d = np.array([g.geodesic_distance(pts[i], pts[i + 20], exact=False) for i in range(20)])
        t_grid = (time.perf_counter() - t0) / 20
        t0 = time.perf_counter()
        exact_d = np.array([g.geodesic_distance(pts[i], pts[i + 20]) for i in range(20)])
        t_exact = (time.perf_counter() - t0) / 20 - t_grid  # the A* part is repeated inside
        t0 = time.perf_counter()
        for i in range(5):
            g.distance_field(pts[i])
        t_field = (time.perf_counter() - t0) / 5
        ok = np.isfinite(exact_d) & (exact_d > 0)
        rel = grid_d[ok] / exact_d[ok] - 1
        print(f"| {f.split('.')[0]} {m} | {t_occ * 1e3:.0f} ms | {t_field * 1e3:.0f} ms | {t_grid * 1e3:.0f} ms | "
              f"{max(t_exact, 0) * 1e3:.0f} ms | {100 * rel.mean():.2f}%, {100 * rel.max():.2f}% | {ok.sum()} |")


def accuracy(n_pairs: int = 40) -> None:
    """geodesic_distance (exact refinement and grid-only) and distance_field vs the exact answer."""
    from torchrl_sfl.envs.geometry import visibility_shortest_paths
    from torchrl_sfl.envs.mazes import generate_maze

    print("| maze (5x5) | pairs | refined - exact: mean, max | grid-only - exact: mean, max | "
          "distance_field / exact - 1: mean, max |")
    print("|---|---|---|---|---|")
    for seed, loops, objects in ((0, 0.0, False), (1, 0.0, True), (2, 0.3, False), (3, 0.3, True), (4, 0.6, True)):
        maze = generate_maze(5, 5, seed=seed, loops=loops, objects=objects)
        geo = maze.geometry
        rng = np.random.default_rng(seed)
        cells = [(r, c) for r in range(5) for c in range(5)]
        pairs = [tuple(np.array(maze.cell_center(*cells[i])) for i in rng.choice(25, 2, replace=False))
                 for _ in range(n_pairs)]
        truth = visibility_shortest_paths(geo, pairs)
        refined = np.array([geo.geodesic_distance(p, q) for p, q in pairs]) - truth
        grid = np.array([geo.geodesic_distance(p, q, exact=False) for p, q in pairs]) - truth
        field = np.array([float(geo.lookup(geo.distance_field(p), q)) for p, q in pairs]) / truth - 1
        print(f"| seed={seed} loops={loops} objects={objects} | {n_pairs} | "
              f"{refined.mean():.3f}, {refined.max():.3f} | "
              f"{grid.mean():.2f}, {grid.max():.2f} | {100 * field.mean():.2f}%, {100 * field.max():.2f}% |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=9)
    ap.add_argument("--cols", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--loops", type=float, default=0.1)
    ap.add_argument("--cell-size", type=float, default=96.0)
    ap.add_argument("--goal-distance", type=float, default=500.0)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    ap.add_argument("--sptm", action="store_true", help="also draw the SPTM reference maps")
    ap.add_argument("--bench", action="store_true",
                    help="only time generation, WAD writing, engine load and geometry queries")
    ap.add_argument("--accuracy", action="store_true",
                    help="only compare geodesic_distance with brute-force exact shortest paths")
    args = ap.parse_args()
    if args.bench:
        bench(args.seed)
        return
    if args.accuracy:
        accuracy()
        return

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_sfl.envs.geometry import MapGeometry
    from torchrl_sfl.envs.mazes import generate_maze
    from torchrl_sfl.plotting.maps import plot_map, plot_trajectories

    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    maze = generate_maze(args.rows, args.cols, seed=args.seed, loops=args.loops, cell_size=args.cell_size)
    geo = maze.geometry
    t_gen = time.perf_counter() - t0
    start_cell = (0, 0)
    start = maze.cell_center(*start_cell)
    t0 = time.perf_counter()
    field = geo.distance_field(start)
    t_field = time.perf_counter() - t0
    centres = np.array([maze.cell_center(r, c) for r in range(maze.rows) for c in range(maze.cols)])
    d = geo.lookup(field, centres)
    k = int(np.argmin(np.abs(d - args.goal_distance)))
    goal = tuple(float(v) for v in centres[k])
    goal_cell = maze.cell_of(*goal)
    t0 = time.perf_counter()
    path = geo.geodesic_path(start, goal)
    t_path = time.perf_counter() - t0
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.6))
    plot_map(geo, ax=axes[0], start=start, start_angle=open_direction(maze, *start_cell), goal=goal,
             goal_radius=63, title=f"generate_maze({args.rows}, {args.cols}, seed={args.seed}, loops={args.loops})")
    plot_trajectories(axes[0], [path], colors=["tab:purple"], mark_ends=False)
    plot_map(geo, ax=axes[1], start=start, goal=goal, distance_from=start,
             title=f"geodesic distance from start; goal at {length:.0f} units "
                   f"({maze.bfs_steps(start_cell, goal_cell)} cells)")
    fig.tight_layout()
    fig.savefig(args.out / "maze_topdown.png", dpi=110)
    plt.close(fig)

    with tempfile.TemporaryDirectory() as tmp:
        wad = maze.write_wad(Path(tmp) / "maze.wad")
        poses = [(start[0], start[1], open_direction(maze, *start_cell)),
                 (goal[0], goal[1], open_direction(maze, *goal_cell))]
        frames, got = first_person_frames(wad, poses)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.3))
    for ax, img, name, pose in zip(axes, frames, ("start", "goal"), got):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(f"{name}: x={pose[0]:.0f} y={pose[1]:.0f} angle={pose[2]:.0f}")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(args.out / "maze_frame.png", dpi=110)
    plt.close(fig)

    print(f"maze {args.rows}x{args.cols} seed={args.seed} loops={args.loops}: {len(geo.walls)} linedefs, "
          f"{len(maze.objects)} objects, generate+geometry {t_gen * 1e3:.1f} ms")
    grid = geo.occupancy()
    print(f"occupancy 8 units: {grid.shape}, {int(grid.free.sum())} free cells; distance field {t_field * 1e3:.1f} ms; "
          f"geodesic path {t_path * 1e3:.1f} ms")
    print(f"start {start} -> goal {goal}: geodesic {length:.1f} units, {maze.bfs_steps(start_cell, goal_cell)} cells "
          f"x {maze.cell_size:.0f} = {maze.bfs_steps(start_cell, goal_cell) * maze.cell_size:.0f} along cell centres, "
          f"straight line {math.dist(start, goal):.1f}")
    print(f"engine poses after warp: {got}")
    print(f"wrote {args.out / 'maze_topdown.png'} and {args.out / 'maze_frame.png'}")

    if args.sptm:
        sptm = ROOT.parent / "shared" / "maps" / "sptm"
        maps = [("D3_battle_navigation_split.wad", "MAP01", "SGM-Map (SPTM train)"),
                ("deepmind_small.wad_manymaps_test.wad", "MAP05", "Test-1"),
                ("open_space_five.wad_manymaps_test.wad", "MAP05", "Test-2"),
                ("office1.wad_manymaps_test.wad", "MAP05", "Test-4"),
                ("office2.wad_manymaps_test.wad", "MAP05", "Test-6")]
        fig, axes = plt.subplots(1, 5, figsize=(22, 4.8))
        for ax, (f, m, name) in zip(axes, maps):
            g = MapGeometry.from_wad(sptm / f, m)
            starts = g.things[g.things[:, 3] == 1]
            plot_map(g, ax=ax, start=tuple(starts[0, :2]) if len(starts) else None,
                     title=f"{name}: {f.split('.')[0]} {m}\nbbox {tuple(int(v) for v in g.bbox)}")
            print(f"{name}: bbox {g.bbox}, {len(g.walls)} blocking lines, "
                  f"{int(g.occupancy().largest_component().sum()) * 64} sq units reachable")
        fig.tight_layout()
        fig.savefig(args.out / "sptm_maps.png", dpi=90)
        plt.close(fig)
        print(f"wrote {args.out / 'sptm_maps.png'}")


if __name__ == "__main__":
    main()
