"""Pictures of a real tiny ViZDoom run (the example with the oracle encoder on a generated 3x3
maze): the graph at the landmarks' recorded poses, an SFS map, an episode GIF; and the frames
an SFS map renders for a frame encoder. Engines run from temporary folders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_sfl.plotting.__main__ import main
from torchrl_sfl.plotting.graph_map import graph_figure_size
from torchrl_sfl.plotting.runs import load_run
from torchrl_sfl.plotting.sfs_map import sfs_figure_size, sfs_to_places
from torchrl_sfl.plotting.video import video_frame_size

pytest.importorskip("vizdoom")
pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """``examples/sfl_vizdoom.py --encoder oracle`` for 512 env steps on a 3x3 maze (about 20 s)."""
    base = tmp_path_factory.mktemp("plotting_vizdoom")
    out = base / "run"
    argv = ["--encoder", "oracle", "--maze", "3x3", "--maze-seed", "1", "--frames", "512", "--pairs", "1",
            "--num-envs", "2", "--eval-envs", "2", "--out", str(out), "--no-progress",
            "--set", "init_random_frames=64", "--set", "n_add=64", "--set", "n_update=64",
            "--set", "n_form_edges=64", "--set", "frames_per_update=32", "--set", "replay_size=512"]
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), *argv],
                          capture_output=True, text=True, cwd=base)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out / "seed0"


@pytest.fixture(autouse=True)
def _engine_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the engine writes _vizdoom.ini to the working directory


def _size(path: Path, fmt: str) -> tuple[int, int]:
    assert path.stat().st_size > 1000
    with Image.open(path) as im:
        assert im.format == fmt
        return im.size


def test_landmarks_are_at_their_recorded_poses(run_dir):
    run = load_run(run_dir)
    assert run.kind == "vizdoom" and run.obs_key == "pose" and run.world.name == "maze3x3-s1"
    g = run.graph
    pos = run.landmark_positions()
    valid = g.valid.numpy()
    # the oracle's observation is the pose; the trainer recorded the same poses for the diagnostics
    np.testing.assert_allclose(pos[valid], g.obs[g.valid, :2].numpy())
    np.testing.assert_allclose(pos[valid].round(1), np.array(run.result["graph"]["xy"]), atol=0.06)
    assert np.isnan(pos[~valid]).all()
    geo = run.world.geometry
    assert all(geo.is_free(x, y, 0.0) for x, y in pos[valid])


def test_graph_with_an_episode(run_dir, tmp_path, capsys):
    out = tmp_path / "graph.png"
    assert main(["graph", str(run_dir), "--out", str(out), "--episode", "--level", "easy",
                 "--max-steps", "40"]) == 0
    assert "episode [48.0, 48.0, 0.0] -> " in capsys.readouterr().out
    assert _size(out, "PNG") == graph_figure_size()
    assert main(["graph", str(run_dir), "--out", str(out), "--episode", "--level", "nightmare"]) == 1
    assert "level 'nightmare' is not one of this protocol's levels ['easy', 'medium', 'hard']" in \
        capsys.readouterr().err


def test_sfs_map_of_oracle_features(run_dir, tmp_path):
    run = load_run(run_dir)
    source = run.world.places(32.0)[5]
    m = sfs_to_places(run, source=source, resolution=32.0)
    assert len(m.places) == len(run.world.places(32.0)) and m.source.startswith("position (")
    at_source = m.values[(m.places == np.asarray(source)).all(1)]
    assert at_source.tolist() == pytest.approx([1.0], abs=1e-5)
    out = tmp_path / "sfs.png"
    assert main(["sfs", str(run_dir), "--out", str(out), "--landmark", "0", "--resolution", "24"]) == 0
    assert _size(out, "PNG") == sfs_figure_size()


def test_video_of_an_episode(run_dir, tmp_path):
    out = tmp_path / "episode.gif"
    assert main(["video", str(run_dir), "--out", str(out), "--level", "easy", "--max-steps", "10"]) == 0
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == video_frame_size()
        assert 2 <= im.n_frames <= 11


def test_frame_encoder_places_are_rendered_as_the_encoder_reads_them():
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder
    from torchrl_sfl.plotting.worlds import ViZDoomWorld

    kw, name, _, encoder = vizdoom_env_settings(maze="3x3", maze_seed=1)
    world = ViZDoomWorld(env_kwargs=kw, name=name, obs_key="pixels", frame_stack=4)
    places = world.places(48.0)[:3]
    obs = world.observations(places, heading=90.0)
    assert obs.dtype == torch.uint8 and tuple(obs.shape) == (3, *ViZDoomEncoder.preset(encoder).obs_shape)
    assert torch.equal(obs[0, 0], obs[0, 3])  # the first frame of an episode, stacked
    assert not torch.equal(obs[0], obs[1])  # another place, another view
    with pytest.raises(ValueError, match="expected a ViZDoom position 'x,y' or a pose 'x,y,angle'"):
        world.parse_place("1,2,3,4")


def test_result_json_graph_is_the_checkpoint_graph(run_dir):
    run = load_run(run_dir)
    result = json.loads((run_dir / "result.json").read_text())
    assert result["graph"]["slots"] == run.graph.valid.nonzero().squeeze(1).tolist()
