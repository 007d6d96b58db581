"""Pictures of a real tiny MiniGrid run: curves, graph, SFS map and episode GIF through
``python -m torchrl_sfl.plotting``, each checked for its file type and pixel size; the run folder
errors; the graph statistics and plans exactly on hand-made tables."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_sfl.plotting.__main__ import main
from torchrl_sfl.plotting.curves import curves_figure_size
from torchrl_sfl.plotting.episode import plan_path, record_episode
from torchrl_sfl.plotting.graph_map import cut_pair_statistics, edge_statistics, graph_figure_size, plot_graph
from torchrl_sfl.plotting.runs import find_checkpoint, load_run
from torchrl_sfl.plotting.sfs_map import sfs_figure_size, sfs_to_places
from torchrl_sfl.plotting.video import frame_indices, video_frame_size

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """``examples/sfl_minigrid.py`` for 2048 env steps on FourRoom (about 15 s), evaluated every 512."""
    out = tmp_path_factory.mktemp("plotting") / "fourroom"
    argv = ["--layout", "fourroom", "--frames", "2048", "--eval-episodes", "4", "--eval-interval", "512",
            "--num-envs", "2", "--seed", "0", "--out", str(out), "--no-progress",
            "--set", "n_add=128", "--set", "n_update=128", "--set", "n_form_edges=128",
            "--set", "init_random_frames=256", "--set", "delta_edge=0"]
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_minigrid.py"), *argv],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def _size(path: Path, fmt: str) -> tuple[int, int]:
    assert path.stat().st_size > 1000
    with Image.open(path) as im:
        assert im.format == fmt
        return im.size


def test_curves_of_the_run(run_dir, tmp_path, capsys):
    out = tmp_path / "curves.png"
    assert main(["curves", str(run_dir), "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("fourroom: 1 run, mean ") and lines[0].endswith(" at 2048 env steps")
    assert _size(out, "PNG") == curves_figure_size(1)


def test_run_is_read_back_with_true_landmark_cells(run_dir):
    run = load_run(run_dir)
    assert run.kind == "minigrid" and run.frames == 2048 and run.world.name == "fourroom"
    g = run.graph
    n = int(g.num_landmarks)
    assert n >= 3 and int(g.adjacency.sum()) >= 1
    pos = run.landmark_positions()
    valid = g.valid.numpy()
    assert np.isnan(pos[~valid]).all() and np.isfinite(pos[valid]).all()
    free = set(run.world.places())
    for i in np.flatnonzero(valid):  # within a quarter cell of a free cell, towards the heading
        cell = tuple(int(v) for v in pos[i].round())
        assert cell in free and np.abs(pos[i] - cell).max() == pytest.approx(0.22)
    # the networks are the checkpoint's: the stored landmark SFs come back from the stored observations
    # (as of the last refresh, n_update=128 steps before the end at most)
    sf = run.state_sf(g.obs[g.valid])
    assert (sf * g.sf[g.valid]).sum(1).min() > 0.9


def test_graph_with_an_episode(run_dir, tmp_path, capsys):
    out = tmp_path / "graph.png"
    assert main(["graph", str(run_dir), "--out", str(out), "--episode", "--labels", "--max-steps", "30"]) == 0
    printed = capsys.readouterr().out
    assert "episode [1, 1, 0] -> [6, 7]: " in printed and f"wrote {out}" in printed
    assert _size(out, "PNG") == graph_figure_size() == (700, 700)
    for colour in ("transitions", "failures"):
        assert main(["graph", str(run_dir), "--out", str(tmp_path / f"{colour}.png"), "--edge-color", colour]) == 0
        assert _size(tmp_path / f"{colour}.png", "PNG") == (700, 700)


def test_graph_draws_the_pairs_the_failure_filter_cut(run_dir, tmp_path):
    run = load_run(run_dir)
    g = run.graph
    valid = g.valid.nonzero().squeeze(1).tolist()
    i, j = next((a, b) for a in valid for b in valid if a < b and not g.adjacency[a, b] and not g.adjacency[b, a])
    g.counts[i, j], g.failures[i, j] = 4.0, 2.0  # transitions, then failures: cut by the filter
    assert [i, j] in cut_pair_statistics(g.counts, g.failures, g.adjacency)["pairs"].tolist()
    out = plot_graph(run, tmp_path / "cut.png", cut=True, edge_color="failures", dpi=50)
    assert _size(out, "PNG") == graph_figure_size(dpi=50) == (350, 350)


def test_episode_record_is_seeded_and_its_plans_follow_the_graph(run_dir):
    run = load_run(run_dir)
    a = record_episode(run, max_steps=40)
    b = record_episode(run, max_steps=40)
    assert np.array_equal(a.positions, b.positions) and a.plans == b.plans
    assert a.steps == len(a.modes) == len(a.plans) == len(a.positions) - 1 <= 40
    assert a.positions[0].tolist() == [1.0, 1.0]
    steps = np.abs(np.diff(a.positions, axis=0)).sum(1)
    assert set(steps.tolist()) <= {0.0, 1.0}  # MiniGrid moves one cell at most
    planned = [t for t, p in enumerate(a.plans) if p]
    assert planned, "the policy never planned through the graph"
    for t in planned:
        p = a.plans[t]
        assert p[-1] == a.targets[t] or len(p) == run.graph.capacity
        assert all(bool(run.graph.valid[k]) for k in p)
    c = record_episode(run, start=(5, 7, 0), max_steps=5)
    assert c.success and c.steps <= 5 and c.positions[-1].tolist() == [6.0, 7.0]


def test_sfs_map_from_the_start_and_from_a_landmark(run_dir, tmp_path):
    run = load_run(run_dir)
    m = sfs_to_places(run)  # the task's start (1, 1) facing 0: the same observation as the place (1, 1)
    assert m.source == "cell (1, 1) facing 0" and len(m.places) == 40
    at_source = m.values[(m.places == [1.0, 1.0]).all(1)]
    assert at_source.tolist() == pytest.approx([1.0], abs=1e-5)
    assert (m.values <= 1.0 + 1e-5).all() and (m.values >= -1.0 - 1e-5).all()
    out = tmp_path / "sfs.png"
    assert main(["sfs", str(run_dir), "--out", str(out), "--landmark", "1", "--heading", "2"]) == 0
    assert _size(out, "PNG") == sfs_figure_size() == (650, 550)
    assert main(["sfs", str(run_dir), "--out", str(out), "--source", "3,1"]) == 0


def test_video_of_an_episode(run_dir, tmp_path, capsys):
    out = tmp_path / "episode.gif"
    assert main(["video", str(run_dir), "--out", str(out), "--max-steps", "12", "--fps", "10"]) == 0
    printed = capsys.readouterr().out
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == video_frame_size() == (720, 360)
        assert im.n_frames == 13 and f"({im.n_frames} frames)" in printed
        assert im.info.get("loop") == 0
    assert main(["video", str(run_dir), "--out", str(out), "--max-steps", "12", "--max-frames", "5"]) == 0
    with Image.open(out) as im:
        assert im.n_frames == 5


def test_bad_run_folders_and_places_name_the_path_and_the_fix(run_dir, tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match=f"run folder {tmp_path / 'nope'} does not exist.*--out folder"):
        find_checkpoint(tmp_path / "nope")
    parent = run_dir.parent
    with pytest.raises(FileNotFoundError, match=f"{parent} holds no checkpoint.pt; it holds runs: pass one of "
                                                f"{run_dir}"):
        find_checkpoint(parent)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no checkpoint.pt.*examples/sfl_minigrid.py --frames"):
        find_checkpoint(tmp_path / "empty")
    bad = tmp_path / "corrupt"
    bad.mkdir()
    data = bytearray((run_dir / "checkpoint.pt").read_bytes())
    data[-100] ^= 0xFF
    (bad / "checkpoint.pt").write_bytes(bytes(data))
    assert main(["graph", str(bad), "--out", str(tmp_path / "g.png")]) == 1
    assert "SHA-256 checksum" in capsys.readouterr().err  # the package's checkpoint loader checked it
    assert main(["sfs", str(run_dir), "--out", str(tmp_path / "s.png"), "--landmark", "99"]) == 1
    assert "landmark 99 is not in use; this graph's landmarks are slots [0, " in capsys.readouterr().err
    assert main(["sfs", str(run_dir), "--out", str(tmp_path / "s.png"), "--source", "0,0"]) == 1
    assert "source (0, 0) is not a free place of fourroom: " in capsys.readouterr().err
    assert main(["video", str(run_dir), "--out", str(tmp_path / "v.gif"), "--start", "1"]) == 1
    assert "expected a MiniGrid cell 'x,y' or a pose 'x,y,dir'" in capsys.readouterr().err
    assert main(["video", str(run_dir), "--out", str(tmp_path / "v.gif"), "--max-frames", "1"]) == 1
    assert not any(tmp_path.glob("*.png")) and not any(tmp_path.glob("*.gif"))


def test_edge_statistics_and_plans_on_hand_made_tables():
    counts = torch.tensor([[0.0, 3.0, 0.0, 0.0], [1.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0]])
    failures = torch.zeros(4, 4)
    failures[2, 1] = 2.0
    failures[0, 3] = 0.5  # a failed pair without an edge in the adjacency below is left out
    adjacency = torch.zeros(4, 4, dtype=torch.bool)
    adjacency[0, 1] = adjacency[1, 2] = True
    s = edge_statistics(counts, failures, adjacency)
    assert s["pairs"].tolist() == [[0, 1], [1, 2]]
    assert s["transitions"].tolist() == [4.0, 2.0] and s["failures"].tolist() == [0.0, 2.0]
    assert s["success"].tolist() == [1.0, 0.5]
    cut = cut_pair_statistics(counts, failures, adjacency)
    assert cut["pairs"].tolist() == [[0, 3]] and cut["transitions"].tolist() == [5.0]
    assert cut["success"].tolist() == [5.0 / 5.5]
    none = edge_statistics(torch.zeros(2, 2), torch.zeros(2, 2), torch.tensor([[False, True], [False, False]]))
    assert np.isnan(none["success"]).all()
    next_hop = torch.tensor([[0, 1, 1, -1], [0, 1, 2, -1], [1, 1, 2, -1], [-1, -1, -1, 3]])
    assert plan_path(next_hop, start=0, waypoint=1, target=2) == [0, 1, 2]
    assert plan_path(next_hop, start=2, waypoint=-1, target=0) == [2, 1, 0]
    assert plan_path(next_hop, start=1, waypoint=1, target=1) == [1]
    assert plan_path(next_hop, start=0, waypoint=1, target=3) == [0, 1]  # unreachable: breaks off
    assert plan_path(next_hop, start=0, waypoint=1, target=-1) == []
    assert frame_indices(3, 2) == [0, 2]
