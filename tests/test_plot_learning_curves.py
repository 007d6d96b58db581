"""benchmarks/plot_learning_curves.py: parsing CSVLogger run folders, grouping, the figure."""

from __future__ import annotations

from pathlib import Path

import pytest

import benchmarks.plot_learning_curves as plc


def _run(root: Path, rows: list[str], metric: str = "eval_success", log: str = "log") -> Path:
    """A run folder as the SFL examples write it: ``root/log/scalars/<metric>.csv``."""
    f = root / log / "scalars" / f"{metric}.csv" if log else root / "scalars" / f"{metric}.csv"
    f.parent.mkdir(parents=True)
    f.write_text("".join(r + "\n" for r in rows))
    (root / log / "scalars" / "landmarks.csv" if log else root / "scalars" / "landmarks.csv").write_text("128,1.0\n")
    return root


def test_read_scalar_csv_sorted_last_value_wins(tmp_path):
    f = _run(tmp_path / "r", ["4096,0.5", "2048,0.0", "", "4096,0.75", "6144,1.0"]) / "log/scalars/eval_success.csv"
    # 4096 logged twice (a resumed run logs again from its checkpoint): the last value is kept
    assert plc.read_scalar_csv(f) == ([2048, 4096, 6144], [0.0, 0.75, 1.0])


def test_read_scalar_csv_refuses_a_bad_line(tmp_path):
    f = _run(tmp_path / "r", ["2048,0.0", "step,value"]) / "log/scalars/eval_success.csv"
    with pytest.raises(ValueError, match="eval_success.csv:2"):
        plc.read_scalar_csv(f)


def test_groups_by_layout_in_natural_seed_order(tmp_path):
    root = tmp_path / "runs" / "curves"
    _run(root / "fourroom" / "seed10", ["100,0.2", "200,0.6"])
    _run(root / "fourroom" / "seed2", ["100,0.0", "200,1.0", "300,1.0"])
    _run(root / "multiroom-3" / "seed0", ["100,0.1"])
    (root / "multiroom-3" / "seed1").mkdir()  # no log of the metric: not a run
    # one folder per layout, and a run folder passed itself
    groups = plc.load_groups([root / "fourroom", root / "multiroom-3" / "seed0"], "eval_success")
    assert list(groups) == ["fourroom", "multiroom-3"]
    assert list(groups["fourroom"]) == ["seed2", "seed10"]
    assert groups["fourroom"]["seed2"] == ([100, 200, 300], [0.0, 1.0, 1.0])
    assert groups["fourroom"]["seed10"] == ([100, 200], [0.2, 0.6])
    assert groups["multiroom-3"] == {"seed0": ([100], [0.1])}
    # the parent of both layouts gives the same groups
    assert plc.load_groups([root], "eval_success") == groups
    # the mean is taken at the steps every run logged
    assert plc.mean_curve(groups["fourroom"]) == ([100, 200], [0.1, 0.8])


def test_the_recipes_metric_folders_and_older_flat_names(tmp_path):
    # the recipes log eval/success/<level> (a folder per name part); older runs logged eval_success
    new, old = tmp_path / "runs" / "fourroom" / "seed0", tmp_path / "runs" / "fourroom" / "seed1"
    _run(new, ["100,0.5", "200,1.0"], metric="eval/success/fourroom")
    _run(old, ["100,0.0", "200,0.5"])
    for metric in ("eval/success", "eval/success/fourroom", "eval_success"):
        groups = plc.load_groups([tmp_path / "runs"], metric)
        assert groups == {"fourroom": {"seed0": ([100, 200], [0.5, 1.0]), "seed1": ([100, 200], [0.0, 0.5])}}, metric
    assert plc.metric_file(old, "train/landmarks") == old / "log" / "scalars" / "landmarks.csv"  # an older name
    # a run with several levels needs one named
    vz = tmp_path / "vz" / "seed0"
    _run(vz, ["100,0.5"], metric="eval/success/easy")
    (vz / "log" / "scalars" / "eval" / "success" / "hard.csv").write_text("100,0.25\n")
    with pytest.raises(SystemExit, match=r"holds 2 metrics \(easy, hard\): name one, e.g. --metric eval/success/easy"):
        plc.load_groups([vz], "eval/success")
    assert plc.load_groups([vz], "eval/success/hard") == {"vz": {"seed0": ([100], [0.25])}}


def test_mss_layout_and_sub_path_metric(tmp_path):
    # the MSS recipe: CSVLogger(exp_name=f"mss_{name}_seed{k}", log_dir=...) and "eval/success/<layout>"
    # (older runs: "eval/success_rate")
    for k, v in ((0, "0.25"), (1, "0.75")):
        _run(tmp_path / "mss_logs" / f"mss_fourroom_seed{k}", [f"120000,{v}"], metric="eval/success_rate", log="")
    groups = plc.load_groups([tmp_path / "mss_logs"], "eval/success_rate")
    assert groups == {"mss_fourroom": {"mss_fourroom_seed0": ([120000], [0.25]),
                                       "mss_fourroom_seed1": ([120000], [0.75])}}
    assert plc.mean_curve(groups["mss_fourroom"]) == ([120000], [0.5])


def test_no_log_is_refused(tmp_path):
    (tmp_path / "empty" / "seed0").mkdir(parents=True)
    with pytest.raises(SystemExit, match="no log of 'eval_success'"):
        plc.load_groups([tmp_path / "empty"], "eval_success")


def test_main_writes_the_figure(tmp_path, capsys):
    root = tmp_path / "runs"
    _run(root / "fourroom" / "seed0", ["2048,0.0", "4096,0.5"])
    _run(root / "fourroom" / "seed1", ["2048,0.5", "4096,1.0"])
    _run(root / "multiroom-3" / "seed0", ["2048,0.0", "4096,0.25"])
    out = tmp_path / "images" / "curves_minigrid.png"
    plc.main([str(root / "fourroom"), str(root / "multiroom-3"), "--metric", "eval_success",
              "--out", str(out), "--title", "test"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 1000
    printed = capsys.readouterr().out.splitlines()
    assert printed == ["fourroom: 2 runs, mean 75.0 at 4096 env steps",
                       "multiroom-3: 1 run, mean 25.0 at 4096 env steps", f"wrote {out}"]
