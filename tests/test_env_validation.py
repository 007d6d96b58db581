"""Bad input to the envs and the WAD reader: actions, episode limits, closed envs, broken WADs.

The ViZDoom tests run a generated maze (no SPTM map needed) from a temporary working
directory, and skip without the ``vizdoom`` package.
"""

from __future__ import annotations

import struct
from functools import partial

import pytest
import torch
from torchrl.envs import SerialEnv

from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.envs.mazes import generate_maze
from torchrl_sfl.envs.wad import read_map, read_wad, wad_map_names, write_wad


def _step(env, action):
    td = env.reset()
    td["action"] = action
    return env.step(td)


# ------------------------------------------------------------------------------ MiniGrid
@pytest.mark.parametrize("max_steps", [2.7, 0, -1, "100", True])
def test_minigrid_max_steps_must_be_a_positive_int(max_steps):
    with pytest.raises(ValueError, match=rf"max_steps={max_steps!r} must be an int >= 1"):
        MiniGridGoalEnv(layout="fourroom", max_steps=max_steps)


@pytest.mark.parametrize("action,match", [
    (torch.tensor(2.7), r"action=2\.7.* must be an integer tensor \(int64\) in 0\.\.3"),
    (torch.tensor(2.0), r"action=2\.0.* must be an integer tensor"),
    (torch.tensor(True), r"action=True must be an integer tensor"),
    (torch.tensor(4), r"action=4 is out of range; allowed 0\.\.3"),
    (torch.tensor(-1), r"action=-1 is out of range; allowed 0\.\.3"),
], ids=["2.7", "2.0", "True", "4", "-1"])
def test_minigrid_refuses_a_bad_action(action, match):
    with pytest.raises(ValueError, match=match):
        _step(MiniGridGoalEnv(layout="fourroom"), action)


def test_minigrid_step_and_reset_after_close_raise():
    env = MiniGridGoalEnv(layout="fourroom")
    td = env.reset()
    td["action"] = torch.tensor(2)
    env.close()
    with pytest.raises(RuntimeError, match="MiniGridGoalEnv is closed"):
        env.step(td)
    with pytest.raises(RuntimeError, match="MiniGridGoalEnv is closed"):
        env.reset()


def test_minigrid_batched_env_restarts_after_close():
    # SerialEnv closes its envs and makes new ones on the next reset: that keeps working
    env = SerialEnv(2, partial(MiniGridGoalEnv, layout="fourroom"))
    env.rollout(3)
    env.close()
    assert env.rollout(3).shape == (2, 3)
    env.close()


# ------------------------------------------------------------------------------ WAD files
def _binary_map_lumps(linedefs: bytes) -> list[tuple[str, bytes]]:
    vertexes = struct.pack("<4h", 0, 0, 64, 0)
    sidedefs = struct.pack("<hh8s8s8sH", 0, 0, b"-", b"-", b"STARTAN3", 0)
    sectors = struct.pack("<hh8s8shhh", 0, 128, b"FLOOR0_1", b"CEIL1_1", 160, 0, 0)
    return [("MAP01", b""), ("THINGS", b""), ("LINEDEFS", linedefs), ("SIDEDEFS", sidedefs),
            ("VERTEXES", vertexes), ("SECTORS", sectors)]


def test_a_truncated_wad_is_refused_by_name(tmp_path):
    wad = generate_maze(rows=2, cols=2, seed=0).write_wad(tmp_path / "maze.wad")
    data = wad.read_bytes()
    for cut in (len(data) - 5, len(data) // 2, 20):
        bad = tmp_path / f"cut{cut}.wad"
        bad.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=rf"cut{cut}\.wad' is truncated or not a WAD"):
            read_wad(bad)
        with pytest.raises(ValueError, match="truncated or not a WAD"):
            wad_map_names(bad)


def test_a_wad_that_is_not_a_wad_is_refused(tmp_path):
    bad = tmp_path / "notes.wad"
    bad.write_bytes(b"hello, this is text")
    with pytest.raises(ValueError, match=r"notes\.wad' is not a WAD file"):
        read_wad(bad)


def test_a_lump_outside_the_file_is_refused(tmp_path):
    wad = write_wad(tmp_path / "lump.wad", [("MAP01", b""), ("TEXTMAP", b"x" * 32), ("ENDMAP", b"")])
    data = bytearray(wad.read_bytes())
    _, off = struct.unpack_from("<ii", data, 4)
    struct.pack_into("<i", data, off + 16 + 4, 10**6)  # the TEXTMAP lump's size
    wad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"lump\.wad' is truncated or not a WAD: lump 1 \('TEXTMAP'\)"):
        read_wad(wad)


def test_a_map_lump_cut_mid_record_is_refused(tmp_path):
    line = struct.pack("<7H", 0, 1, 1, 0, 0, 0, 0xFFFF)  # 14 bytes, a one-sided Doom line
    wad = write_wad(tmp_path / "map.wad", _binary_map_lumps(line))
    assert read_map(wad, "MAP01").lines.shape == (1, 4)
    cut = write_wad(tmp_path / "cutmap.wad", _binary_map_lumps(line[:13]))
    with pytest.raises(ValueError, match=r"'MAP01' in .*cutmap\.wad' is truncated or corrupt: its LINEDEFS lump"):
        read_map(cut, "MAP01")


# ------------------------------------------------------------------------------ ViZDoom
@pytest.fixture
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the engine writes _vizdoom.ini to its cwd


@pytest.fixture(scope="module")
def doom(tmp_path_factory):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("vizdoom_cwd"))
        env = ViZDoomGoalEnv(maze_kwargs=dict(rows=2, cols=2, seed=0), grayscale=True, downsample=2, seed=0)
        yield env
        env.close()


@pytest.mark.parametrize("action,match", [
    (torch.tensor(9), r"action=9 is out of range; allowed 0\.\.6 \(noop, forward"),
    (torch.tensor(7), r"action=7 is out of range; allowed 0\.\.6"),
    (torch.tensor(-1), r"action=-1 is out of range; allowed 0\.\.6"),
    (torch.tensor(1.5), r"action=1\.5 must be an integer tensor \(int64\) in 0\.\.6"),
    (torch.tensor(False), r"action=False must be an integer tensor"),
], ids=["9", "7", "-1", "1.5", "False"])
def test_vizdoom_refuses_a_bad_action(doom, action, match):
    with pytest.raises(ValueError, match=match):
        _step(doom, action)
    assert _step(doom, torch.tensor(1))["next", "pixels"].shape == (1, 60, 80)  # the env still steps


@pytest.mark.parametrize("max_steps", [2.5, 0, "100", True])
def test_vizdoom_max_steps_must_be_a_positive_int(_tmp_cwd, max_steps):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    with pytest.raises(ValueError, match=rf"max_steps={max_steps!r} must be an int >= 1"):
        ViZDoomGoalEnv(maze_kwargs=dict(rows=2, cols=2, seed=0), max_steps=max_steps)


def test_vizdoom_step_and_reset_after_close_raise(_tmp_cwd):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    env = ViZDoomGoalEnv(maze_kwargs=dict(rows=2, cols=2, seed=0), grayscale=True, downsample=2)
    td = env.reset()
    td["action"] = torch.tensor(1)
    env.close()
    with pytest.raises(RuntimeError, match="ViZDoomGoalEnv is closed"):
        env.step(td)
    with pytest.raises(RuntimeError, match="ViZDoomGoalEnv is closed"):
        env.reset()


def test_vizdoom_refuses_a_truncated_wad_before_the_engine_starts(_tmp_cwd, tmp_path):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    data = generate_maze(rows=2, cols=2, seed=0).write_wad(tmp_path / "maze.wad").read_bytes()
    bad = tmp_path / "half.wad"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"half\.wad' is truncated or not a WAD"):
        ViZDoomGoalEnv(wad=bad)


# ------------------------------------------------------------------------------ ViZDoom run settings
@pytest.mark.parametrize("kwargs,match", [
    (dict(preset="minigrid-fourroom"), r"preset='minigrid-fourroom' is a MiniGrid preset; a ViZDoom run takes one of"),
    (dict(preset="vizdoom-big"), r"preset='vizdoom-big' is not an SFL preset"),
    (dict(encoder="big"), r"unknown encoder preset 'big'; choose one of \['cpu', 'paper', 'oracle', 'pretrained'\]"),
    (dict(protocol="fixed-ish"), r"protocol='fixed-ish': use 'fixed' or 'random'"),
    (dict(maze="5x"), r"maze='5x': expected ROWSxCOLS"),
    (dict(maze="0x3"), r"maze='0x3': expected ROWSxCOLS with two positive integers"),
], ids=["preset=minigrid-fourroom", "preset=vizdoom-big", "encoder=big", "protocol=fixed-ish", "maze=5x", "maze=0x3"])
def test_vizdoom_run_settings_refuse_bad_choices(kwargs, match):
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

    with pytest.raises(ValueError, match=match):
        vizdoom_env_settings(**kwargs)
