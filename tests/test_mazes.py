"""Tests of torchrl_sfl.envs.mazes: generator, UDMF WAD writer, loading in ViZDoom."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_sfl.envs.geometry import MapGeometry
from torchrl_sfl.envs.wad import freedoom2_textures, read_map, wad_map_names
from torchrl_sfl.envs.mazes import DEFAULT_TEXTURES, LANDMARK_THINGS, generate_maze


def _game(wad, map_name="map01", objects=False):
    vzd = pytest.importorskip("vizdoom")
    game = vzd.DoomGame()
    game.set_doom_scenario_path(str(wad))
    game.set_doom_map(map_name)
    game.set_window_visible(False)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.set_screen_format(vzd.ScreenFormat.RGB24)
    game.add_game_args("+sv_cheats 1")
    game.set_episode_start_time(10)
    game.set_available_buttons([vzd.Button.MOVE_FORWARD, vzd.Button.TURN_LEFT_RIGHT_DELTA])
    game.set_available_game_variables([vzd.GameVariable.POSITION_X, vzd.GameVariable.POSITION_Y,
                                       vzd.GameVariable.ANGLE])
    game.set_objects_info_enabled(objects)
    game.set_mode(vzd.Mode.PLAYER)
    game.init()
    game.new_episode()
    return game


def _warp(game, x, y, angle):
    game.send_game_command(f"warp {int(x)} {int(y)}")
    game.make_action([0, 0], 1)
    cur = game.get_state().game_variables[2]
    game.make_action([0, (cur - angle + 180) % 360 - 180], 1)
    return game.get_state().game_variables


def test_same_seed_identical_bytes(tmp_path):
    kw = dict(cell_size=128.0, loops=0.25, texture_variants=3, objects=True)
    a = generate_maze(7, 9, seed=11, **kw).write_wad(tmp_path / "a.wad").read_bytes()
    b = generate_maze(7, 9, seed=11, **kw).write_wad(tmp_path / "b.wad").read_bytes()
    c = generate_maze(7, 9, seed=12, **kw).write_wad(tmp_path / "c.wad").read_bytes()
    assert a == b
    assert a != c


def test_perfect_maze_is_spanning_tree_and_loops_add_passages():
    for seed in range(5):
        m = generate_maze(6, 8, seed=seed, objects=False)
        g = m.graph()
        import networkx as nx

        assert nx.is_connected(g) and g.number_of_edges() == 6 * 8 - 1
        total = 6 * 7 + 5 * 8  # interior walls of a 6x8 grid
        remaining = total - (6 * 8 - 1)
        ml = generate_maze(6, 8, seed=seed, loops=0.5, objects=False)
        assert ml.graph().number_of_edges() == 6 * 8 - 1 + round(0.5 * remaining)
        assert generate_maze(6, 8, seed=seed, loops=1.0, objects=False).graph().number_of_edges() == total
        # loops only remove walls: the perfect maze's passages are kept
        assert set(g.edges()) <= set(ml.graph().edges())


@pytest.mark.parametrize("loops,objects", [(0.0, False), (0.3, True)])
def test_every_free_cell_reachable(loops, objects):
    m = generate_maze(6, 7, seed=5, loops=loops, objects=objects)
    geo = m.geometry
    grid = geo.occupancy(resolution=8.0, player_radius=16.0)
    comp = grid.largest_component()
    assert comp.sum() == grid.free.sum(), "every free occupancy cell is in one component"
    for r in range(m.rows):
        for c in range(m.cols):
            x, y = m.cell_center(r, c)
            assert geo.is_free(x, y)
            iy, ix = grid.world_to_cell((x, y))
            assert comp[iy, ix]
    assert (m.bfs_steps_from(0, 0) >= 0).all()


def test_objects_against_walls_one_per_cell():
    m = generate_maze(6, 6, seed=3, n_objects=8)
    assert len(m.objects) == 8
    assert set(m.objects[:, 2].astype(int)) <= set(LANDMARK_THINGS)
    cells = {m.cell_of(x, y) for x, y, _ in m.objects}
    assert len(cells) == 8
    assert len(generate_maze(6, 6, seed=3, objects=False).objects) == 0
    # cell centres stay free with the objects' collision boxes
    assert all(m.geometry.is_free(*m.cell_center(r, c)) for r in range(6) for c in range(6))


def test_texture_variants_differ_and_use_pool():
    m = generate_maze(5, 5, seed=0, texture_variants=3, textures=["BRICK1", "WOOD1", "STONE2", "METAL1"])
    names = [set(m.linedefs(v)[1]) for v in range(3)]
    assert all(n <= {"BRICK1", "WOOD1", "STONE2", "METAL1"} for n in names)
    tm = [m.textmap(v) for v in range(3)]
    assert tm[0] != tm[1] != tm[2]
    # same geometry in every variant (linedefs split differently where textures change)
    grids = [MapGeometry(m.linedefs(v)[0], one_sided=np.ones(len(m.linedefs(v)[0]), bool))
             .occupancy(resolution=4.0, player_radius=1.0).free for v in range(3)]
    assert all(np.array_equal(grids[0], g) for g in grids)
    length = [np.linalg.norm(np.diff(m.linedefs(v)[0], axis=1), axis=-1).sum() for v in range(3)]
    assert length[0] == pytest.approx(length[1]) and length[0] == pytest.approx(length[2])
    assert set(DEFAULT_TEXTURES) <= freedoom2_textures()


def test_wad_lumps_and_udmf_content(tmp_path):
    m = generate_maze(3, 4, seed=2, texture_variants=2)
    p = m.write_wad(tmp_path / "m.wad")
    assert wad_map_names(p) == m.map_names == ["MAP01", "MAP02"]
    data = read_map(p, "MAP02")
    assert data.fmt == "udmf"
    assert (data.lines[:, 3] == -1).all() and (data.line_flags == 1).all()
    assert len(data.sectors) == 1 and tuple(data.sectors[0]) == (0.0, 128.0)
    assert {t for t, _, _ in data.side_textures} == {"-"}
    assert {mid for _, _, mid in data.side_textures} <= set(DEFAULT_TEXTURES)


def test_wad_loads_warps_and_walls_block(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = generate_maze(4, 5, seed=7, loops=0.2, texture_variants=2, n_objects=3)
    wad = m.write_wad(tmp_path / "maze.wad")
    game = _game(wad, "map02", objects=True)
    try:
        # warps to every cell centre land exactly there
        for r in range(m.rows):
            for c in range(m.cols):
                x, y = m.cell_center(r, c)
                gx, gy, _ = _warp(game, x, y, 0)
                assert (gx, gy) == (x, y)
        # the objects are in the level where the maze says
        objs = {(o.position_x, o.position_y) for o in game.get_state().objects if o.name != "DoomPlayer"}
        assert objs == {(x, y) for x, y, _ in m.objects}
        # walk into walls: from every cell, towards every closed side; the player stops with its
        # 16-unit box touching the wall face at (cell_size - wall_thickness) / 2 from the centre
        face = (m.cell_size - m.wall_thickness) / 2 - 16
        n = 0
        for r in range(m.rows):
            for c in range(m.cols):
                for (dr, dc), ang in (((0, 1), 0), ((1, 0), 90), ((0, -1), 180), ((-1, 0), 270)):
                    if m.cells[2 * r + 1 + dr, 2 * c + 1 + dc]:
                        continue
                    x, y = m.cell_center(r, c)
                    near_obj = any(abs(ox - x) < m.cell_size / 2 and abs(oy - y) < m.cell_size / 2
                                   for ox, oy, _ in m.objects)
                    if near_obj:
                        continue
                    _warp(game, x, y, ang)
                    for _ in range(20):
                        game.make_action([1, 0], 1)
                    gx, gy, _ = game.get_state().game_variables
                    assert gx == pytest.approx(x + dc * face, abs=0.1)
                    assert gy == pytest.approx(y + dr * face, abs=0.1)
                    n += 1
        assert n >= 10
    finally:
        game.close()


def test_open_side_walk_reaches_next_cells(tmp_path, monkeypatch):
    """Walking along a straight corridor passes cell boundaries (no invisible walls)."""
    monkeypatch.chdir(tmp_path)
    m = generate_maze(3, 6, seed=0, loops=1.0, objects=False)  # no interior walls
    game = _game(m.write_wad(tmp_path / "open.wad"))
    try:
        x, y = m.cell_center(1, 0)
        _warp(game, x, y, 0)
        for _ in range(80):
            game.make_action([1, 0], 1)
        gx, gy, _ = game.get_state().game_variables
        assert gx == pytest.approx(m.cols * m.cell_size - m.wall_thickness / 2 - 16, abs=0.1)
        assert gy == pytest.approx(y)
    finally:
        game.close()


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(rows=1, cols=5), "rows=1"),
        (dict(rows=5, cols=0), "cols=0"),
        (dict(rows=3, cols=3, loops=1.5), "loops=1.5"),
        (dict(rows=3, cols=3, cell_size=40.0), "cell_size=40.0"),
        (dict(rows=3, cols=3, cell_size=80.0), "objects=True needs"),
        (dict(rows=3, cols=3, textures=["BRICK1", "NOTATEX"]), "NOTATEX"),
        (dict(rows=3, cols=3, textures=[]), "textures is empty"),
        (dict(rows=3, cols=3, texture_variants=0), "texture_variants=0"),
        (dict(rows=3, cols=3, floor_texture="NOFLAT"), "NOFLAT"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        generate_maze(**kwargs)


def test_bad_cells_and_paths(tmp_path):
    m = generate_maze(3, 3, seed=0, objects=False)
    with pytest.raises(ValueError, match=r"cell \(3, 0\)"):
        m.cell_center(3, 0)
    with pytest.raises(FileNotFoundError, match="no_such_dir"):
        m.write_wad(tmp_path / "no_such_dir" / "m.wad")
    with pytest.raises(ValueError, match="variant=5"):
        m.linedefs(5)
