"""Tests of torchrl_sfl.envs.geometry: WAD map reading, free space, geodesic distances."""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from torchrl_sfl.envs.geometry import MapGeometry, visibility_shortest_paths
from torchrl_sfl.envs.wad import read_map, read_wad, wad_map_names, write_wad
from torchrl_sfl.envs.mazes import generate_maze

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"
needs_sptm = pytest.mark.skipif(not SPTM.is_dir(), reason=f"SPTM reference maps not found at {SPTM}")

# bounding boxes from shared/maps/README.md
SPTM_BBOX = {
    ("deepmind_small.wad_manymaps_test.wad", "MAP05"): (-512, -384, 768, 256),
    ("open_space_five.wad_manymaps_test.wad", "MAP05"): (0, 0, 1856, 1856),
    ("office1.wad_manymaps_test.wad", "MAP05"): (-384, -640, 1280, 256),
    ("office2.wad_manymaps_test.wad", "MAP05"): (-576, -640, 832, 320),
    ("D3_battle_navigation_split.wad", "MAP01"): (0, 0, 1856, 1856),
}
# object goals from the README (things standing in free space)
SPTM_GOALS = {
    "deepmind_small.wad_manymaps_test.wad": [(-64, -192), (64, 64), (320, -64), (192, 64)],
    "open_space_five.wad_manymaps_test.wad": [(1728, 896), (832, 1728), (832, 128), (1728, 1152)],
    "office1.wad_manymaps_test.wad": [(320, 192), (192, 192), (960, -64), (832, -576)],
    "office2.wad_manymaps_test.wad": [(-384, -256), (0, 0), (352, -480), (768, 32)],
}


def _box(w: float, h: float) -> np.ndarray:
    """A closed rectangular room, one-sided walls with the inside on their right."""
    return np.array([[[0, 0], [0, h]], [[0, h], [w, h]], [[w, h], [w, 0]], [[w, 0], [0, 0]]], float)


def test_rectangle_free_space_counts():
    geo = MapGeometry(_box(512, 128), one_sided=np.ones(4, bool))
    grid = geo.occupancy(resolution=8.0, player_radius=16.0)
    # cell centres 4, 12, ...; a centre is free when it is >= 16 from every wall:
    # x in {20..492} -> 60 columns, y in {20..108} -> 12 rows
    assert grid.free.shape == (16, 64)
    assert int(grid.free.sum()) == 60 * 12
    assert geo.is_free(16, 64) and not geo.is_free(15.9, 64)
    assert not geo.is_free(-100, 64) and not geo.is_free(600, 64)


def test_inside_test_uses_one_sided_orientation():
    # a room with a solid pillar: the pillar's walls face outwards (open side right = outside)
    outer = _box(512, 512)
    p0, p1 = 192.0, 320.0
    pillar = np.array([[[p0, p0], [p1, p0]], [[p1, p0], [p1, p1]], [[p1, p1], [p0, p1]], [[p0, p1], [p0, p0]]])
    geo = MapGeometry(np.concatenate([outer, pillar]), one_sided=np.ones(8, bool))
    grid = geo.occupancy(resolution=8.0, player_radius=0.0)
    iy, ix = grid.world_to_cell((256, 256))
    assert not grid.inside[iy, ix], "the inside of a solid pillar is void"
    iy, ix = grid.world_to_cell((100, 100))
    assert grid.inside[iy, ix]
    # free area = room minus pillar, all in one component
    assert grid.largest_component().sum() == grid.free.sum() == 64 * 64 - 16 * 16


def test_unoriented_walls_outside_is_border_connected():
    # walls without orientation: only space connected to the grid border is outside
    geo = MapGeometry(_box(256, 256), bbox=(-64, -64, 320, 320))
    grid = geo.occupancy(resolution=8.0, player_radius=16.0)
    cell = lambda x, y: tuple(grid.world_to_cell((x, y)))  # noqa: E731
    assert grid.inside[cell(128, 128)] and grid.free[cell(128, 128)]
    assert not grid.inside[cell(-40, 128)] and not grid.free[cell(300, 300)]
    assert grid.free.sum() == 28 * 28  # centres 20..236 inside the room
    assert not geo.is_free(-40, 128) and geo.is_free(128, 128)


def test_distance_field_straight_corridor_exact():
    geo = MapGeometry(_box(640, 64), one_sided=np.ones(4, bool))
    f = geo.distance_field((20, 36))
    grid = geo.occupancy()
    for x in (28, 100, 300, 620):
        iy, ix = grid.world_to_cell((x, 36))
        assert f[iy, ix] == pytest.approx(x - 20)
    assert np.isinf(f[~grid.free]).all()


def test_geodesic_goes_around_a_wall():
    # a 512x512 room split by a wall from x=256, y=0 to y=384: the path bends around (256, 384)
    walls = np.concatenate([_box(512, 512), np.array([[[256, 0], [256, 384]], [[256, 384], [256, 0]]])])
    geo = MapGeometry(walls, one_sided=np.r_[np.ones(4, bool), False, False])
    p, q = (128.0, 64.0), (384.0, 64.0)
    # exact shortest path of a 16-box player: around the corner of the inflated wall,
    # through (240, 400) and (272, 400)
    exact = 2 * math.hypot(112, 336) + 32
    d = geo.geodesic_distance(p, q)
    assert exact - 1e-6 <= d <= exact + 0.01
    assert exact - 1e-6 <= geo.geodesic_distance(p, q, exact=False) <= exact + 2 * 8.0
    f = geo.distance_field(p)
    fd = float(geo.lookup(f, np.array(q)))
    assert exact <= fd <= 1.03 * exact + 16
    assert geo.geodesic_distance(p, (384.0, 64.0)) > 2.0 * math.dist(p, q)


def _cell_path(maze, a, b):
    prev = {a: None}
    q = deque([a])
    while q:
        u = q.popleft()
        for v in maze.neighbours(*u):
            if v not in prev:
                prev[v] = u
                q.append(v)
    path = [b]
    while path[-1] != a:
        path.append(prev[path[-1]])
    return path[::-1]


def test_geodesic_equals_bfs_cell_path_on_a_maze():
    """Cell-centre to cell-centre geodesic vs the maze's BFS path.

    Straight runs: the continuous shortest path is the centre line, exactly
    ``cell_size * steps``; the string-pulled path is exact there (tolerance 1e-6).
    One bend: the exact shortest path of a 16-box player bends around the inflated inner corner
    at ``c = (cell_size - wall_thickness) / 2 - 16`` from the corner cell's centre, length
    ``hypot(a*S - c, c) + hypot(c, b*S - c)``. The exact refinement puts the bend on that corner,
    offset outwards by 1e-3 units so it is strictly free: error in [0, 0.01]. Without refinement
    (``exact=False``) the occupancy grid (8 units) shrinks free space by up to half a cell per
    axis, so the bend is up to ~4*sqrt(2) further in: 0 <= error <= 1.25 * resolution.
    Any path: Euclidean <= geodesic <= S * steps, and every segment is collision-free.
    """
    maze = generate_maze(6, 6, seed=4, objects=False)
    geo = maze.geometry
    s = maze.cell_size
    c = (s - maze.wall_thickness) / 2 - 16
    cells = [(r, k) for r in range(6) for k in range(6)]
    rng = np.random.default_rng(0)
    n_straight = n_bend = 0
    for i in rng.permutation(len(cells))[:12]:
        a = cells[i]
        for b in cells:
            if b <= a:
                continue
            path = _cell_path(maze, a, b)
            steps = len(path) - 1
            assert steps == maze.bfs_steps(a, b)
            d = np.diff(np.array(path), axis=0)
            bends = [j for j in range(1, len(d)) if (d[j] != d[j - 1]).any()]
            pa, pb = maze.cell_center(*a), maze.cell_center(*b)
            gpath = geo.geodesic_path(pa, pb)
            assert all(geo.segment_free(u, v) for u, v in zip(gpath[:-1], gpath[1:]))
            geod = float(np.linalg.norm(np.diff(gpath, axis=0), axis=-1).sum())
            grid_only = geo.geodesic_distance(pa, pb, exact=False)
            assert math.dist(pa, pb) - 1e-6 <= geod <= grid_only + 1e-9
            assert geod <= s * steps + 1e-6
            if not bends:
                assert geod == pytest.approx(s * steps, abs=1e-6)
                assert grid_only == pytest.approx(s * steps, abs=1e-6)
                n_straight += 1
            elif len(bends) == 1:
                k = bends[0]
                exact = math.hypot(k * s - c, c) + math.hypot(c, (steps - k) * s - c)
                assert 0.0 <= geod - exact <= 0.01
                assert 0.0 <= grid_only - exact <= 1.25 * 8.0
                n_bend += 1
    assert n_straight >= 10 and n_bend >= 10


def test_distance_field_matches_geodesic_within_metric_error():
    maze = generate_maze(5, 5, seed=2, loops=0.2, objects=False)
    geo = maze.geometry
    p = maze.cell_center(0, 0)
    f = geo.distance_field(p)
    for r in range(5):
        for k in range(5):
            q = maze.cell_center(r, k)
            path = geo.geodesic_path(p, q)
            g = float(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())
            bends = len(path) - 2
            fq = float(geo.lookup(f, np.array(q)))
            # the grid field is never much shorter than the exact path (snapping: < 1 cell) and
            # longer by at most the 16-neighbour metric's 2.7%, plus ~1 cell of free-space
            # quantisation per bend and for snapping the end points
            assert g - 8.0 <= fq <= 1.03 * g + 8.0 * (1 + 1.25 * bends)
            # grid-only geodesic (no exact refinement) lies between the two
            gg = geo.geodesic_distance(p, q, exact=False)
            assert g - 1e-6 <= gg <= fq + 8.0


def test_sample_free_deterministic_and_free():
    maze = generate_maze(4, 4, seed=1, loops=0.3)
    geo = maze.geometry
    a = geo.sample_free(np.random.default_rng(3), 50)
    b = geo.sample_free(np.random.default_rng(3), 50)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (50, 2)
    assert all(geo.is_free(x, y) for x, y in a)
    grid = geo.occupancy()
    comp = grid.largest_component()
    cells = grid.world_to_cell(a)
    assert comp[cells[:, 0], cells[:, 1]].all()
    assert not np.allclose(a, geo.sample_free(np.random.default_rng(4), 50))


def test_udmf_roundtrip_same_walls(tmp_path):
    maze = generate_maze(4, 5, seed=9)
    path = maze.write_wad(tmp_path / "m.wad")
    assert wad_map_names(path) == ["MAP01"]
    geo = MapGeometry.from_wad(path, "map01")
    ref = maze.geometry.walls
    key = lambda w: sorted(map(tuple, w.reshape(-1, 4).round(6).tolist()))  # noqa: E731
    assert key(geo.walls) == key(ref)
    assert geo.one_sided.all()
    data = read_map(path, "MAP01")
    assert data.things[0, 3] == 1 and tuple(data.things[0, :2]) == maze.start[:2]


@needs_sptm
@pytest.mark.parametrize("name,map_name", sorted(SPTM_BBOX))
def test_sptm_maps_bbox_and_free_space(name, map_name):
    geo = MapGeometry.from_wad(SPTM / name, map_name)
    assert geo.bbox == tuple(float(v) for v in SPTM_BBOX[(name, map_name)])
    grid = geo.occupancy()
    comp = grid.largest_component()
    assert comp.sum() > 0.5 * grid.free.sum()
    for gx, gy in SPTM_GOALS.get(name, []):
        # goal objects stand in free space that the player can reach
        iy, ix = grid.world_to_cell((gx, gy))
        assert grid.inside[iy, ix]
        assert comp[max(iy - 3, 0):iy + 4, max(ix - 3, 0):ix + 4].any()
    # player start of the manymaps files is free and in the main component
    starts = geo.things[geo.things[:, 3] == 1]
    for x, y, *_ in starts:
        assert geo.is_free(x, y)
        iy, ix = grid.world_to_cell((x, y))
        assert comp[iy, ix]


@needs_sptm
def test_sptm_hexen_format_detected():
    data = read_map(SPTM / "deepmind_small.wad_manymaps_test.wad", "MAP05")
    assert data.fmt == "hexen"
    assert len(data.lines) == 63 and len(data.vertices) == 64


def test_missing_wad_and_unknown_map(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.wad"):
        MapGeometry.from_wad(tmp_path / "nope.wad")
    path = generate_maze(2, 3, seed=0, objects=False).write_wad(tmp_path / "m.wad")
    with pytest.raises(ValueError, match=r"MAP07.*MAP01"):
        MapGeometry.from_wad(path, "MAP07")
    bad = tmp_path / "bad.wad"
    bad.write_bytes(b"hello world, not a wad")
    with pytest.raises(ValueError, match="not a WAD"):
        read_wad(bad)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"shape \(N, 2, 2\)"):
        MapGeometry(np.zeros((3, 4)))
    geo = MapGeometry(_box(64, 64), one_sided=np.ones(4, bool))
    with pytest.raises(ValueError, match="resolution=0"):
        geo.occupancy(resolution=0)
    with pytest.raises(ValueError, match="bbox"):
        MapGeometry(_box(64, 64), bbox=(0, 0, -1, 5))


def test_segment_free_exact():
    walls = np.concatenate([_box(512, 512), np.array([[[256, 0], [256, 384]], [[256, 384], [256, 0]]])])
    geo = MapGeometry(walls, one_sided=np.r_[np.ones(4, bool), False, False])
    assert not geo.segment_free((128, 64), (384, 64))  # through the wall
    assert geo.segment_free((128, 450), (384, 450))  # above its end (box clears 384 + 16)
    assert geo.segment_free((128, 400), (384, 400))  # box exactly touching the end: allowed
    assert not geo.segment_free((128, 399), (384, 399))
    assert geo.segment_free((239.5, 20), (239.5, 300)) and not geo.segment_free((240.5, 20), (240.5, 300))
    assert not geo.segment_free((100, 15), (200, 15))  # box crosses the outer wall y = 0
    assert geo.segment_free((100, 100), (100, 100))


def test_write_wad_roundtrip(tmp_path):
    lumps = [("MAP01", b""), ("TEXTMAP", b'namespace = "zdoom";\n'), ("ENDMAP", b""), ("DATA", b"\x01\x02")]
    p = write_wad(tmp_path / "x.wad", lumps)
    assert read_wad(p) == lumps
    with pytest.raises(ValueError, match="longer than 8"):
        write_wad(tmp_path / "y.wad", [("TOOLONGNAME", b"")])


def test_rasterize_and_map_plots():
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_sfl.plotting.maps import plot_landmark_graph, plot_map, plot_trajectories

    maze = generate_maze(3, 3, seed=0, n_objects=2)
    img, extent = maze.geometry.rasterize(4.0, player_radius=16.0)
    assert extent == (-8.0, 296.0, -8.0, 296.0)
    assert set(np.unique(img).tolist()) == {0, 1, 2}
    # cell centres are free (1), pillar centres are void (0)
    col = lambda x: int((x + 8) // 4)  # noqa: E731
    assert img[col(48), col(48)] == 1 and img[col(96), col(96)] == 0
    ax = plot_map(maze.geometry, start=maze.cell_center(0, 0), start_angle=0, goal=maze.cell_center(2, 2),
                  goal_radius=63)
    pos = np.array([maze.cell_center(0, 0), maze.cell_center(1, 1), maze.cell_center(2, 2)])
    n_coll = len(ax.collections)
    plot_landmark_graph(ax, pos, edges=[(0, 1), (1, 2)], weights=np.array([1.0, 3.0]), path=[0, 1, 2])
    plot_trajectories(ax, [pos])
    assert len(ax.collections) == n_coll + 2  # edges + nodes
    with pytest.raises(ValueError, match=r"outside \[0, 3\)"):
        plot_landmark_graph(ax, pos, edges=[(0, 3)])
    with pytest.raises(ValueError, match="weights has 1 entries for 2 edges"):
        plot_landmark_graph(ax, pos, edges=[(0, 1), (1, 2)], weights=np.array([1.0]))
    plt.close("all")


@needs_sptm
def test_engine_collision_agrees_with_free_space(tmp_path, monkeypatch):
    """Walk into walls of Test-1 (deepmind_small MAP05) in ViZDoom and compare with is_free.

    From 10 sampled free positions, run 40 steps east/north/west/south. Wherever the engine
    ends, our geometry must call the position free; where the player has stopped (no motion in
    two more steps) away from the map's solid goal objects, one more unit forward must be
    blocked: the engine stops the 16-unit box within 1 unit of where our walls say.
    """
    vzd = pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)
    path = SPTM / "deepmind_small.wad_manymaps_test.wad"
    geo = MapGeometry.from_wad(path, "MAP05")
    objects = geo.things[geo.things[:, 3] != 1][:, :2]
    game = vzd.DoomGame()
    game.set_doom_scenario_path(str(path))
    game.set_doom_map("map05")
    game.set_window_visible(False)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.add_game_args("+sv_cheats 1 +cl_run 1")
    game.set_episode_start_time(10)
    game.set_available_buttons([vzd.Button.MOVE_FORWARD, vzd.Button.TURN_LEFT_RIGHT_DELTA])
    game.set_available_game_variables([vzd.GameVariable.POSITION_X, vzd.GameVariable.POSITION_Y,
                                       vzd.GameVariable.ANGLE])
    game.init()
    try:
        game.new_episode()
        n_stopped = 0
        for x, y in geo.sample_free(np.random.default_rng(0), 10).astype(int):
            for ang in (0, 90, 180, 270):
                game.send_game_command(f"warp {x} {y}")
                game.make_action([0, 0], 1)
                cur = game.get_state().game_variables[2]
                game.make_action([0, (cur - ang + 180) % 360 - 180], 1)
                for _ in range(40):
                    game.make_action([1, 0], 1)
                a = game.get_state().game_variables[:2].copy()
                game.make_action([1, 0], 2)
                b = game.get_state().game_variables[:2]
                assert geo.is_free(*b), f"engine at {tuple(b)} where geometry says blocked"
                d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
                if np.linalg.norm(b - a) < 1e-3 and np.min(np.linalg.norm(objects - b, axis=1)) > 48:
                    assert not geo.is_free(*(b + d)), f"stopped at {tuple(b)} heading {ang} with free space ahead"
                    n_stopped += 1
        assert n_stopped >= 20
    finally:
        game.close()


@pytest.mark.parametrize("seed,loops,objects,max_err", [(0, 0.0, False, 0.01), (2, 0.3, True, 8.0)])
def test_geodesic_vs_visibility_graph(seed, loops, objects, max_err):
    """Against the exact shortest path (visibility graph of all grown-wall corners, 5x5 maze).

    Perfect maze: one route, every bend at a corner -> exact (0.01). With loops and objects the
    grid search can pick a route around an obstacle that is longer in continuous space by less
    than the grid's error; the result is never shorter than the truth and at most one cell longer.
    """
    maze = generate_maze(5, 5, seed=seed, loops=loops, objects=objects)
    geo = maze.geometry
    rng = np.random.default_rng(seed)
    cells = [(r, c) for r in range(5) for c in range(5)]
    pairs = [tuple(np.array(maze.cell_center(*cells[i])) for i in rng.choice(25, 2, replace=False))
             for _ in range(25)]
    truth = visibility_shortest_paths(geo, pairs)
    ours = np.array([geo.geodesic_distance(p, q) for p, q in pairs])
    err = ours - truth
    assert err.min() >= -1e-6
    assert err.max() <= max_err


def test_a_pillar_closed_by_two_sided_impassable_lines_is_not_free_space():
    # a room and a pillar whose walls are two-sided (no orientation): the ray test alone calls
    # the pillar's inside "inside"; reachability from a point in the room puts it in the void
    outer = _box(512, 512)
    p0, p1 = 192.0, 320.0
    pillar = np.array([[[p0, p0], [p1, p0]], [[p1, p0], [p1, p1]], [[p1, p1], [p0, p1]], [[p0, p1], [p0, p0]]])
    walls = np.concatenate([outer, pillar])
    one_sided = np.array([True] * 4 + [False] * 4)
    plain = MapGeometry(walls, one_sided=one_sided)
    assert plain.is_free(256, 256), "without reachability the pillar's inside counts as free"
    geo = MapGeometry(walls, one_sided=one_sided, reachable_from=(64, 64))
    assert not geo.is_free(256, 256) and geo.is_free(64, 64) and geo.is_free(400, 256)
    assert geo.reachable(256, 256) is False and geo.reachable(100, 100) is True
    grid = geo.occupancy(resolution=8.0, player_radius=16.0)
    iy, ix = grid.world_to_cell((256, 256))
    assert not grid.inside[iy, ix] and not grid.free[iy, ix]
    assert grid.largest_component().sum() == grid.free.sum() == plain.occupancy(8.0, 16.0).largest_component().sum()
    # a point on the pillar's wall cells counts when the room beside it is reachable (r = 0 grids)
    assert geo.reachable(p0 - 1.0, 256.0)
    with pytest.raises(ValueError, match="reachable_from"):
        MapGeometry(walls, reachable_from=(1.0, float("nan")))


@needs_sptm
@pytest.mark.parametrize("name,pillar", [("office1.wad_manymaps_test.wad", (1172.0, -508.0))])
def test_sptm_pillars_and_closed_rooms_are_not_free(name, pillar):
    # office1 (Test-4) has sectors closed by impassable two-sided lines: before reachability
    # they were free islands (10 components); the start's component is now all the free space
    from scipy import ndimage

    geo = MapGeometry.from_wad(SPTM / name, "MAP05")
    assert geo.reachable_from is not None
    grid = geo.occupancy(8.0, 16.0)
    _, n = ndimage.label(grid.free)
    assert n == 1
    assert not geo.is_free(*pillar)
    data = read_map(SPTM / name, "MAP05")
    plain = MapGeometry(*data.blocking_walls()[:1], one_sided=data.blocking_walls()[1], bbox=geo.bbox)
    assert plain.is_free(*pillar)
    assert int(grid.free.sum()) == int(plain.occupancy(8.0, 16.0).largest_component().sum())
