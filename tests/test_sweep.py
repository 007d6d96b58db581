"""``torchrl-sfl sweep``: the grid, its run folders, the table over seeds, and (with Ray) a
2-trial grid on a local 2-CPU Ray instance in which one trial's worker is killed mid-run and
the retried trial resumes its checkpoint."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from torchrl_sfl.cli import main as cli_main
from torchrl_sfl.sweep import Cell, aggregate, expand, load_grid, parse_axis, prepare, to_markdown

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--frames", "512", "--num-envs", "2", "--eval-episodes", "4"]


def test_axes_cross_into_cells_with_deterministic_folders():
    cells = expand({"layout": ["fourroom", "multiroom"], "seed": [0, 1]}, ["--frames", "512"])
    assert [c.label() for c in cells] == ["layout=fourroom seed=0", "layout=fourroom seed=1",
                                          "layout=multiroom seed=0", "layout=multiroom seed=1"]
    assert cells[1].train_argv == ["--layout", "fourroom", "--seed", "1", "--frames", "512"]
    again = expand({"layout": ["fourroom", "multiroom"], "seed": ["0", "1"]}, ["--frames", "512"])
    assert [c.name for c in again] == [c.name for c in cells]  # 0 from a file, "0" from --axis: one folder
    assert cells[0].name.startswith("sfl-minigrid/layout=fourroom,seed=0-")
    longer = expand({"layout": ["fourroom"], "seed": [0]}, ["--frames", "1024"])
    assert longer[0].name != cells[0].name  # the fixed arguments are part of the cell
    assert expand({"agent": ["mss"], "seed": [0]})[0].recipe == "mss-minigrid"
    assert parse_axis("n-add=3000, 4000") == ("n_add", ["3000", "4000"])


@pytest.mark.parametrize("axes,args,message", [
    ({"seed": []}, [], "no values"),
    ({"seed": [0, 0]}, [], "repeats a value"),
    ({"seed": [0]}, ["--fresh"], "--fresh: set by the sweep"),
    ({"out": ["x"]}, [], "--out: set by the sweep"),
])
def test_a_bad_grid_is_refused_by_name(axes, args, message):
    with pytest.raises(ValueError, match=message):
        expand(axes, args)


def test_grid_files_json_and_yaml(tmp_path):
    (tmp_path / "g.json").write_text(json.dumps({"axes": {"layout": ["fourroom"], "seed": [0, 1]},
                                                 "args": ["--frames", "512"]}))
    assert load_grid(tmp_path / "g.json") == ({"layout": ["fourroom"], "seed": [0, 1]}, ["--frames", "512"])
    pytest.importorskip("yaml")
    (tmp_path / "g.yaml").write_text("axes:\n  n_add: [3000, 4000]\n  seed: 0\nargs: --frames 512\n")
    assert load_grid(tmp_path / "g.yaml") == ({"n_add": [3000, 4000], "seed": [0]}, ["--frames", "512"])
    (tmp_path / "bad.json").write_text(json.dumps({"axis": {}}))
    with pytest.raises(ValueError, match="unknown keys"):
        load_grid(tmp_path / "bad.json")


def test_each_cell_is_checked_by_its_recipe_and_gets_its_run_folder(tmp_path):
    cell = expand({"seed": [3], "rebuild_graph": [True]}, TINY)[0]
    trial = prepare(cell, tmp_path)
    assert trial.run_folder == trial.cell_dir == tmp_path.resolve() / cell.name
    argv = list(trial.argv)
    assert argv[:3] == ["--seed", "3", "--rebuild-graph"]  # a flag without a value, given when true
    assert argv[-3:] == ["--no-progress", "--out", str(trial.cell_dir)]
    assert trial.status() == "new"
    mss = prepare(expand({"agent": ["mss"], "seed": [2]}, ["--total-steps", "64"])[0], tmp_path)
    assert mss.run_folder == mss.cell_dir / "mss_fourroom_seed2"
    with pytest.raises(ValueError, match="cell n_add=abc: .*n_add='abc' must be an integer"):
        prepare(expand({"n_add": ["abc"]})[0], tmp_path)
    with pytest.raises(ValueError, match="no recipe for agent=mss env=vizdoom"):
        prepare(expand({"agent": ["mss"], "env": ["vizdoom"]})[0], tmp_path)


def test_the_table_gives_mean_and_se_over_seeds_per_level():
    cells = expand({"layout": ["fourroom", "multiroom"], "seed": [0, 1]})
    results = [{"layout": "fourroom", "seed": 0, "success": 0.5, "env_steps": 512},
               {"layout": "fourroom", "seed": 1, "success": 0.75, "env_steps": 512},
               {"layout": "multiroom-3", "seed": 0, "success": 0.25, "env_steps": 512}, None]
    rows = aggregate(list(zip(cells, results)))
    assert [(r["axes"], r["level"], r["seeds"]) for r in rows] == [
        ({"layout": "fourroom"}, "fourroom", ["0", "1"]), ({"layout": "multiroom"}, "multiroom-3", ["0"])]
    assert rows[0]["mean"] == pytest.approx(0.625) and rows[0]["se"] == pytest.approx(0.125)
    assert rows[1]["missing"] == ["1"]
    md = to_markdown(rows)
    assert "| sfl-minigrid | fourroom | fourroom | 2 | 62.5 ± 12.5 | 0: 50, 1: 75 | 512 | - |" in md
    assert "| sfl-minigrid | multiroom | multiroom-3 | 1 | 25.0 | 0: 25 | 512 | 1 |" in md
    # ViZDoom's result holds a success per level
    viz = aggregate([(Cell((("env", "vizdoom"), ("seed", 0))), {"success": {"easy": 1.0, "hard": 0.0}})])
    assert [(r["recipe"], r["level"], r["mean"]) for r in viz] == [("sfl-vizdoom", "easy", 1.0),
                                                                   ("sfl-vizdoom", "hard", 0.0)]


def test_without_ray_the_command_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as when it is not installed
    assert cli_main(["sweep", "--storage", str(tmp_path), "--axis", "seed=0", "--", *TINY]) == 2
    assert "pip install 'torchrl-sfl[ray]'" in capsys.readouterr().err
    # the dry run and the report need no Ray
    assert cli_main(["sweep", "--storage", str(tmp_path), "--axis", "seed=0", "--dry-run", "--", *TINY]) == 0
    assert "1 trials in" in capsys.readouterr().out
    assert cli_main(["sweep", "--storage", str(tmp_path), "--axis", "seed=0", "--report", "--", *TINY]) == 0
    out = capsys.readouterr().out
    assert "| sfl-minigrid | - | 0 | - | - | - | 0 |" in out  # the table of no result yet: seed 0 missing
    assert "0 of 1 trials finished" in (tmp_path / "sweep_results.md").read_text()


def _kill_after_first_checkpoint(storage: Path, killed: dict, stop: threading.Event) -> None:
    """SIGKILL the worker of the first trial that has written a checkpoint (its PID from trial.json)."""
    while not stop.is_set():
        for ckpt in sorted(storage.glob("sfl-minigrid/*/checkpoint.pt")):
            record = json.loads((ckpt.parent / "trial.json").read_text()) if (ckpt.parent / "trial.json").exists() \
                else {}
            if record.get("status") == "running" and not (ckpt.parent / "result.json").exists():
                pid = record["attempts"][-1]["pid"]
                os.kill(pid, signal.SIGKILL)
                killed.update(pid=pid, folder=ckpt.parent)
                return
        time.sleep(0.05)


def test_a_grid_on_ray_resumes_a_killed_trial_from_its_checkpoint_and_tables_both(tmp_path, capsys):
    ray = pytest.importorskip("ray")
    storage = tmp_path / "sweep"
    frames = 1024
    argv = ["sweep", "--storage", str(storage), "--axis", "seed=0,1", "--max-retries", "2", "--",
            "--frames", str(frames), "--num-envs", "2", "--eval-episodes", "4", "--checkpoint-interval", "128"]
    path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    killed, stop = {}, threading.Event()
    killer = threading.Thread(target=_kill_after_first_checkpoint, args=(storage, killed, stop), daemon=True)
    killer.start()
    try:
        assert cli_main(argv) == 0
        stop.set()
        killer.join()
        out = capsys.readouterr().out
        assert killed, "no trial was killed: it finished before its first checkpoint was seen"
        # the killed trial ran twice: the second attempt resumed its checkpoint, not from zero
        record = json.loads((killed["folder"] / "trial.json").read_text())
        first, second = record["attempts"]
        assert first["pid"] == killed["pid"] and "exit_status" not in first and second["pid"] != killed["pid"]
        assert first["resume_env_steps"] == 0
        assert 0 < second["resume_env_steps"] < frames and second["resume_env_steps"] % 128 == 0
        assert record["status"] == "done"
        assert "resuming the checkpoint at" in (killed["folder"] / "trial.log").read_text()
        run = json.loads((killed["folder"] / "run.json").read_text())
        assert len(run["previous"]) == 1  # the recipe's own record of the earlier segment
        result = json.loads((killed["folder"] / "result.json").read_text())
        assert result["env_steps"] == frames
        steps = [int(line.split(",")[0]) for line in
                 (killed["folder"] / "log/scalars/time/fps.csv").read_text().split()]
        assert steps == sorted(set(steps)) and steps[-1] == frames  # the log goes on without repeated steps
        # the other trial ran once
        others = [p for p in storage.glob("sfl-minigrid/*/trial.json") if p.parent != killed["folder"]]
        assert len(others) == 1 and len(json.loads(others[0].read_text())["attempts"]) == 1
        # the table lists both trials: one row of two seeds
        table = json.loads((storage / "sweep_results.json").read_text())
        assert [t["done"] for t in table["trials"]] == [True, True]
        (row,) = table["rows"]
        assert row["level"] == "fourroom" and row["seeds"] == ["0", "1"] and row["env_steps"] == [frames, frames]
        md = (storage / "sweep_results.md").read_text()
        assert "| sfl-minigrid | fourroom | 2 |" in md and "2 of 2 trials finished" in md
        # and the learning curves of both seeds, from their logs (torchrl-sfl plot curves <storage>)
        from PIL import Image

        from torchrl_sfl.plotting.curves import curves_figure_size
        from torchrl_sfl.sweep import expand, write_curves

        with Image.open(storage / "sweep_curves.png") as im:  # one panel: the row of two seeds
            assert im.format == "PNG" and im.size == curves_figure_size(1)
        cells = expand({"seed": [0, 1]}, argv[argv.index("--") + 1:])
        assert write_curves(storage, cells) == storage / "sweep_curves.png"
        assert write_curves(tmp_path / "empty", expand({"seed": [0]})) is None  # no logs: no picture
        assert "sweep_curves.png" in out
        assert "[2/2" in out
        # the same command again reruns nothing
        assert cli_main(argv) == 0
        assert "2 trials in" in capsys.readouterr().out
        assert len(json.loads((killed["folder"] / "trial.json").read_text())["attempts"]) == 2
    finally:
        stop.set()
        ray.shutdown()
