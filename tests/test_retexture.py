"""Tests of torchrl_sfl.envs.retexture: random re-texturing of existing maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from torchrl_sfl.envs.geometry import MapGeometry
from torchrl_sfl.envs.wad import _MAP_LUMPS, read_map, read_wad, wad_map_names
from torchrl_sfl.envs.mazes import generate_maze
from torchrl_sfl.envs.retexture import retexture_wad

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"
needs_sptm = pytest.mark.skipif(not SPTM.is_dir(), reason=f"SPTM reference maps not found at {SPTM}")
POOL = ["BRICK1", "WOOD1", "STONE2", "METAL1", "MARBLE1", "TEKGREN2"]


def _map_lumps(path, map_name):
    """The ordered lumps of one binary map (after its marker, up to the next map)."""
    lumps = read_wad(path)
    i = [n for n, _ in lumps].index(map_name)
    out = []
    for name, data in lumps[i + 1:]:
        if name not in _MAP_LUMPS or name in {n for n, _ in out}:
            break
        out.append((name, data))
    return out


def _frame(tmp_path, wad, map_name, x, y):
    vzd = pytest.importorskip("vizdoom")
    game = vzd.DoomGame()
    game.set_doom_scenario_path(str(wad))
    game.set_doom_map(map_name)
    game.set_window_visible(False)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.add_game_args("+sv_cheats 1")
    game.set_episode_start_time(10)
    game.set_available_buttons([vzd.Button.MOVE_FORWARD])
    game.set_available_game_variables([vzd.GameVariable.POSITION_X, vzd.GameVariable.POSITION_Y])
    game.init()
    try:
        game.new_episode()
        game.send_game_command(f"warp {x} {y}")
        game.make_action([0], 1)
        st = game.get_state()
        return tuple(st.game_variables), st.screen_buffer.copy()
    finally:
        game.close()


@needs_sptm
def test_sptm_train_maze_retexture_only_textures_change(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    src = SPTM / "D3_battle_navigation_split.wad"
    out = retexture_wad(src, tmp_path / "d3.wad", seed=3, n_variants=3, textures=POOL)
    assert wad_map_names(out) == ["MAP01", "MAP02", "MAP03"]
    base = _map_lumps(src, "MAP01")
    for m in ("MAP01", "MAP02", "MAP03"):
        new = _map_lumps(out, m)
        assert [n for n, _ in new] == [n for n, _ in base]
        for (name, a), (_, b) in zip(base, new):
            if name != "SIDEDEFS":
                assert a == b, f"{name} changed"
                continue
            sa = np.frombuffer(a, np.uint8).reshape(-1, 30)
            sb = np.frombuffer(b, np.uint8).reshape(-1, 30)
            # offsets (0:4) and sector (28:30) unchanged; only texture names (4:28) differ
            assert np.array_equal(sa[:, :4], sb[:, :4]) and np.array_equal(sa[:, 28:], sb[:, 28:])
        ra, rb = read_map(src, "MAP01"), read_map(out, m)
        np.testing.assert_array_equal(ra.vertices, rb.vertices)
        np.testing.assert_array_equal(ra.lines, rb.lines)
        used = {t for side in rb.side_textures for t in side} - {"-"}
        assert used <= set(POOL) and len(used) >= 4
        # slots that showed no texture still show none
        assert [[t == "-" for t in s] for s in ra.side_textures] == [[t == "-" for t in s] for s in rb.side_textures]
    t1, t2 = read_map(out, "MAP01").side_textures, read_map(out, "MAP02").side_textures
    assert t1 != t2
    # geometry for sampling/distances is identical
    ga, gb = MapGeometry.from_wad(src, "MAP01"), MapGeometry.from_wad(out, "MAP02")
    np.testing.assert_array_equal(ga.walls, gb.walls)
    # the re-textured map loads in the engine, the player stands where warped, and it looks different
    pos_a, img_a = _frame(tmp_path, src, "map01", 900, 900)
    pos_b, img_b = _frame(tmp_path, out, "map02", 900, 900)
    assert pos_a == pos_b == (900.0, 900.0)
    assert np.abs(img_a.astype(int) - img_b.astype(int)).mean() > 5


def test_retexture_deterministic_and_udmf(tmp_path):
    src = generate_maze(4, 4, seed=1, objects=False).write_wad(tmp_path / "base.wad")
    a = retexture_wad(src, tmp_path / "a.wad", seed=5, n_variants=2).read_bytes()
    b = retexture_wad(src, tmp_path / "b.wad", seed=5, n_variants=2).read_bytes()
    c = retexture_wad(src, tmp_path / "c.wad", seed=6, n_variants=2).read_bytes()
    assert a == b and a != c
    r0, r1 = read_map(src, "MAP01"), read_map(tmp_path / "a.wad", "MAP02")
    np.testing.assert_array_equal(r0.vertices, r1.vertices)
    np.testing.assert_array_equal(r0.lines, r1.lines)
    assert r0.side_textures != r1.side_textures


def test_retexture_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.wad"):
        retexture_wad(tmp_path / "missing.wad", tmp_path / "o.wad", seed=0)
    src = generate_maze(2, 2, seed=0, objects=False).write_wad(tmp_path / "base.wad")
    with pytest.raises(ValueError, match=r"MAP05.*MAP01"):
        retexture_wad(src, tmp_path / "o.wad", seed=0, map_name="MAP05")
    with pytest.raises(ValueError, match="FOOBAR"):
        retexture_wad(src, tmp_path / "o.wad", seed=0, textures=["FOOBAR"])
    with pytest.raises(ValueError, match="n_variants=0"):
        retexture_wad(src, tmp_path / "o.wad", seed=0, n_variants=0)
    with pytest.raises(ValueError, match="must differ from src"):
        retexture_wad(src, src, seed=0)
    with pytest.raises(FileNotFoundError, match="nodir"):
        retexture_wad(src, tmp_path / "nodir" / "o.wad", seed=0)
