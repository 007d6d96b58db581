"""The MiniGrid example end to end (a tiny run), and the benchmark's check on finished runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import benchmarks.sfl_minigrid as bench

ROOT = Path(__file__).resolve().parents[1]


def _example(argv: list[str]) -> subprocess.CompletedProcess:
    """``python examples/sfl_minigrid.py argv`` as a user runs it."""
    return subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_minigrid.py"), *argv],
                          capture_output=True, text=True)


def test_example_trains_evaluates_records_its_overrides_and_reevaluates(tmp_path):
    out = tmp_path / "run"
    argv = ["--layout", "fourroom", "--frames", "512", "--eval-episodes", "4", "--num-envs", "2",
            "--seed", "3", "--out", str(out), "--no-progress",
            "--set", "train_terminate_on_goal=False"]
    proc = _example(argv)
    assert proc.returncode == 0, proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert json.dumps(result) in proc.stdout  # and prints it
    assert result["layout"] == "fourroom" and result["seed"] == 3
    assert 0.0 <= result["success"] <= 1.0
    assert result["env_steps"] >= 512
    assert result["landmarks"] >= 1
    assert result["train_set"] == ["train_terminate_on_goal=False"]
    on_disk = result
    assert not (out / "result.json.tmp").exists()
    assert (out / "checkpoint.pt").exists()

    # the benchmark reuses it only under the same overrides
    bench.check_finished_run(on_disk, out / "result.json", ["train_terminate_on_goal=False"])
    with pytest.raises(SystemExit, match="train_terminate_on_goal=False.*asks no --set.*--reevaluate"):
        bench.check_finished_run(on_disk, out / "result.json", [])
    bench.check_finished_run({"success": 0.5}, out / "result.json", [])  # older record: unchecked
    # parsed, not spelt: the same value in another spelling passes, the last repeat wins
    bench.check_finished_run(on_disk, out / "result.json", ["train_terminate_on_goal=false"])
    bench.check_finished_run({"train_set": ["n_add=1", "n_add=2"]}, out / "result.json", ["n_add=2"])
    with pytest.raises(SystemExit):
        bench.check_finished_run({"train_set": ["n_add=1", "n_add=2"]}, out / "result.json",
                                 ["n_add=2", "n_add=1"])
    # with the layout, overrides are compared as the preset resolves them: the MultiRoom
    # preset's value needs no --set, the FourRoom preset's other value does
    mr = {"train_set": ["train_terminate_on_goal=False"]}
    bench.check_finished_run(mr, out / "result.json", [], "multiroom-3")
    bench.check_finished_run({"train_set": []}, out / "result.json", ["train_terminate_on_goal=False"], "multiroom-2")
    with pytest.raises(SystemExit):
        bench.check_finished_run(mr, out / "result.json", [], "fourroom")
    with pytest.raises(SystemExit):
        bench.check_finished_run(mr, out / "result.json", ["n_add=7"], "multiroom-3")
    # with the layout, the env steps must be the ones this command's --frames asks
    steps = {"train_set": [], "env_steps": 119936}  # 937 batches of 128: the MultiRoom preset's 120K
    bench.check_finished_run(steps, out / "result.json", [], "multiroom-3")
    bench.check_finished_run(steps, out / "result.json", [], "multiroom-3", 120_000)
    # --set total_frames wins over --frames, as in the example
    cut = {"train_set": ["total_frames=4000"], "env_steps": 3968}
    bench.check_finished_run(cut, out / "result.json", ["total_frames=4000"], "multiroom-3", 100_000)
    with pytest.raises(SystemExit, match="trained 119936 env steps, but this command asks 99968 .--frames 100000"):
        bench.check_finished_run(steps, out / "result.json", [], "multiroom-3", 100_000)
    with pytest.raises(SystemExit, match="asks 240000 .the preset's total_frames"):
        bench.check_finished_run(steps, out / "result.json", [], "fourroom")
    odd = {"train_set": ["total_frames=50000"], "env_steps": 40000}
    with pytest.raises(SystemExit, match=r"asks 49920 \(--set total_frames=50000\)"):
        bench.check_finished_run(odd, out / "result.json", ["total_frames=50000"], "multiroom-3")
    # --reevaluate checks the length too (the example would otherwise train on to it), before
    # any training or evaluation
    fake = tmp_path / "fake" / "multiroom-3" / "seed0"
    fake.mkdir(parents=True)
    (fake / "result.json").write_text(json.dumps(steps))
    with pytest.raises(SystemExit, match="trained 119936 env steps, but this command asks 59904"):
        bench.run_one("multiroom-3", 0, fake, 60_000, [], reevaluate=True)
    # a re-evaluated run stands for its evaluation overrides too
    with pytest.raises(SystemExit, match="re-evaluated with --set eps_eval=0.0"):
        bench.check_finished_run({"train_set": [], "eval_set": ["eps_eval=0.0"]}, out / "result.json", [])

    # the same command again: nothing left to train, evaluated again with the training figures kept
    # (through the benchmark, which runs the example and reads its result.json)
    again = bench.run_example(argv[:-2] + ["--set", "eps_eval=0.0"], out)
    assert again["env_steps"] == result["env_steps"]
    assert again["train_wall_s"] == result["train_wall_s"]
    assert again["train_set"] == ["train_terminate_on_goal=False"]
    assert again["eval_set"] == ["eps_eval=0.0"]
    assert "reevaluated_utc" in again

    # training on (more frames) under other overrides is refused with the fix
    proc = _example(["--layout", "fourroom", "--frames", "1024", "--eval-episodes", "4",
                     "--num-envs", "2", "--seed", "3", "--out", str(out), "--no-progress"])
    assert proc.returncode == 2  # before any env is made
    assert "trained with --set train_terminate_on_goal=False, but this command asks no --set" in proc.stderr
    assert "--fresh" in proc.stderr


def test_benchmark_passes_eval_interval_and_its_flags_to_the_example(tmp_path):
    argv = bench.example_argv("multiroom-3", 2, tmp_path / "o", 4000, ["n_add=7"], eval_interval=1000)
    assert argv == ["--out", str(tmp_path / "o"), "--seed", "2", "--no-progress", "--layout", "multiroom",
                    "--num-rooms", "3", "--frames", "4000", "--eval-interval", "1000", "--set", "n_add=7"]
    assert "--eval-interval" not in bench.example_argv("fourroom", 0, tmp_path, None, [])


def test_diagnostics_failure_filter_stats_counts_cut_pairs_off_the_diagonal():
    import torch

    import benchmarks.sfl_minigrid_diagnostics as diag

    counts = torch.tensor([[9.0, 5, 2, 0], [5, 0, 0, 1], [2, 0, 0, 0], [0, 1, 0, 0]])
    failures = torch.tensor([[3.0, 1, 0, 0], [0, 0, 0, 0.5], [0, 0, 0, 0], [2, 0, 0, 0]])
    adjacency = torch.tensor([[0, 0, 1, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    # seen pairs: (0,1) (1,0) (0,2) (2,0) (1,3) (3,1); the self-loop (0,0) and the failure on
    # (3,0), which has no transitions, do not count; cut: (0,1) with 5 transitions, (1,3) with 1
    # strongly connected components: {0, 2}, {1}, {3} as they are; with (0,1) and (1,3) put
    # back, {0, 1, 2} (1 -> 0 is an edge) and {3} (no edge leaves 3)
    assert diag.failure_filter_stats(counts, failures, adjacency) == {
        "pairs": 6, "edges": 3, "cut": 2, "cut_transitions": 6.0, "components": 3, "components_uncut": 2}
    # landmark 3 not valid: it is left out of the components
    valid = torch.tensor([True, True, True, False])
    got = diag.failure_filter_stats(counts, failures, adjacency, valid)
    assert (got["components"], got["components_uncut"]) == (2, 1)


def _load_example():
    """The recipe ``examples/sfl_minigrid.py`` runs, to run its ``main`` in this process."""
    import torchrl_sfl.recipes.sfl_minigrid as recipe

    return recipe


def test_a_resume_continues_the_log_refuses_other_flags_and_fresh_starts_a_new_log(tmp_path, capsys):
    import torch

    from torchrl_sfl.agents import load_checkpoint, read_checkpoint_meta

    example = _load_example()
    out = tmp_path / "run"
    base = ["--num-envs", "1", "--eval-episodes", "1", "--eval-interval", "16", "--out", str(out), "--no-progress",
            "--set", "checkpoint_interval=16"]
    log = out / "log" / "scalars" / "eval" / "success" / "fourroom.csv"

    def steps() -> list[int]:
        return [int(line.split(",")[0]) for line in log.read_text().split()]

    threads = torch.get_num_threads()
    try:
        example.main(base + ["--frames", "32"])
        assert steps() == [16, 32]
        ckpt = out / "checkpoint.pt"
        assert read_checkpoint_meta(ckpt) == {"frames": 32, "run_args": {
            "--layout": "fourroom", "--num-rooms": None, "--seed": 0, "--num-envs": 1,
            "--set": ["checkpoint_interval=16"]}}
        # a run killed after its checkpoint at 32 had logged step 48; the resume logs it once
        with open(log, "a") as f:
            f.write("48,0.25\n")
        assert example.main(base + ["--frames", "64"])["env_steps"] == 64
        assert steps() == [16, 32, 48, 64]

        # flags that change the run are refused by name before any env is made; --frames may grow
        for flag, value, then in (("--seed", "1", "--seed 0"), ("--num-envs", "2", "--num-envs 1"),
                                  ("--layout", "fourroom13", "--layout fourroom")):
            with pytest.raises(SystemExit) as info:
                example.parse_args(base + ["--frames", "128", flag, value])
            assert info.value.code == 2
            err = capsys.readouterr().err
            assert f"({64} env steps) was trained with {then}, but this command asks {flag} {value}: resume it" in err
            assert "--fresh" in err
        with pytest.raises(SystemExit):
            example.parse_args(base[:-2] + ["--frames", "128"])  # without its --set
        err = capsys.readouterr().err
        assert "was trained with --set checkpoint_interval=16, but this command asks no --set" in err
        example.parse_args(base + ["--frames", "64", "--num-envs", "2"])  # a finished run, evaluated again: allowed
        with pytest.raises(SystemExit):
            example.parse_args(base + ["--frames", "64", "--seed", "1"])  # but not reported under another seed
        assert "evaluate it again with the same flags" in capsys.readouterr().err

        # --fresh: a new run, a new log (and no checkpoint of the old run kept as .prev)
        assert read_checkpoint_meta(out / "checkpoint.pt.prev")["run_args"]["--seed"] == 0
        example.main(base + ["--frames", "32", "--seed", "1", "--fresh"])
        assert steps() == [16, 32]
        assert read_checkpoint_meta(ckpt)["run_args"]["--seed"] == 1
        prev = load_checkpoint(out / "checkpoint.pt.prev")
        assert prev["frames"] <= 32 and prev["run_args"]["--seed"] == 1

        # a damaged checkpoint is refused by name, with the way out (before any training)
        raw = bytearray(ckpt.read_bytes())
        raw[len(raw) // 2:len(raw) // 2 + 64] = bytes(b ^ 0xFF for b in raw[len(raw) // 2:len(raw) // 2 + 64])
        ckpt.write_bytes(bytes(raw))
        with pytest.raises(SystemExit, match=rf"checkpoint {ckpt} is corrupt: .*the previous checkpoint "
                                             rf"{ckpt}.prev is intact: to resume from it, move it over this one"):
            example.main(base + ["--frames", "64", "--seed", "1"])
        ckpt.write_bytes(b"PK\x03\x04 half a zip")  # and one that is not a checkpoint at all, when the flags are read
        with pytest.raises(SystemExit) as info:
            example.parse_args(base + ["--frames", "64", "--seed", "1"])
        assert info.value.code == 2 and "format version 'unknown'" in capsys.readouterr().err
    finally:
        torch.set_num_threads(threads)
