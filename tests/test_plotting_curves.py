"""torchrl_sfl.plotting.curves and ``python -m torchrl_sfl.plotting curves``: metric names old and
new (``eval/success/<level>`` as CSVLogger nests them), grouping, the figure's pixel size."""

from __future__ import annotations

from pathlib import Path

import pytest

from torchrl_sfl.plotting import curves as C
from torchrl_sfl.plotting.__main__ import main

matplotlib = pytest.importorskip("matplotlib")
PIL = pytest.importorskip("PIL.Image")


def _log(run: Path, metric: str, rows: list[str], log: str = "log") -> None:
    f = (run / log / "scalars" if log else run / "scalars") / f"{metric}.csv"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text("".join(r + "\n" for r in rows))


def _png_size(path: Path) -> tuple[int, int]:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 1000
    with PIL.open(path) as im:
        return im.size


def test_levels_of_torchrl_style_names_are_found_and_drawn(tmp_path):
    root = tmp_path / "runs" / "vizdoom"
    for k, (easy, hard) in enumerate((("0.5", "0.0"), ("1.0", "0.5"))):
        run = root / f"seed{k}"
        _log(run, "eval/success/easy", ["1000,0.0", f"2000,{easy}"])
        _log(run, "eval/success/hard", ["1000,0.0", f"2000,{hard}"])
        _log(run, "eval/success_rate", ["2000,0.9"])  # not a level: a sibling name, not drawn by default
        _log(run, "train/loss_sf", ["1000,3.0", "2000,1.0"])
        _log(run, "eval_success", ["2000,0.1"])  # an old name beside the new ones: the new ones win
    assert C.run_metrics(root / "seed0", "eval/success/*") == ["eval/success/easy", "eval/success/hard"]
    curves = C.load_curves([root])
    assert list(curves) == ["vizdoom"]
    assert list(curves["vizdoom"]) == ["eval/success/easy", "eval/success/hard"]
    assert C.mean_curve(curves["vizdoom"]["eval/success/easy"]) == ([1000, 2000], [0.0, 0.75])
    assert C.mean_curve(curves["vizdoom"]["eval/success/hard"]) == ([1000, 2000], [0.0, 0.25])
    # other scalars by name or pattern
    train = C.load_curves([root], ["train/*"])
    assert list(train["vizdoom"]) == ["train/loss_sf"]
    assert C.summary_lines(curves) == ["vizdoom easy: 2 runs, mean 75.0 at 2000 env steps",
                                       "vizdoom hard: 2 runs, mean 25.0 at 2000 env steps"]
    out = C.plot_curves(curves, tmp_path / "img" / "levels.png")
    assert _png_size(out) == C.curves_figure_size(1) == (504, 408)


def test_old_names_are_the_fallback_and_each_path_picks_its_own(tmp_path):
    _log(tmp_path / "fourroom" / "seed0", "eval_success", ["512,0.25", "1024,0.5"])
    _log(tmp_path / "fourroom" / "seed1", "eval_success", ["512,0.75", "1024,1.0"])
    _log(tmp_path / "mss_logs" / "mss_fourroom_seed0", "eval/success_rate", ["1024,0.5"], log="")
    _log(tmp_path / "new" / "seed0", "eval/success/fourroom", ["1024,1.0"])
    curves = C.load_curves([tmp_path / "fourroom", tmp_path / "mss_logs", tmp_path / "new"])
    assert {k: list(v) for k, v in curves.items()} == {"fourroom": ["eval_success"],
                                                       "mss_fourroom": ["eval/success_rate"],
                                                       "new": ["eval/success/fourroom"]}
    assert C.mean_curve(curves["fourroom"]["eval_success"]) == ([512, 1024], [0.5, 0.75])
    out = C.plot_curves(curves, tmp_path / "three.png", dpi=100)
    assert _png_size(out) == C.curves_figure_size(3, dpi=100) == (1260, 340)


def test_a_folder_without_logs_is_refused_with_the_fix(tmp_path, capsys):
    (tmp_path / "empty" / "seed0").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"no log of 'eval/success/\*' or 'eval_success'.*"
                                                r"--eval-interval N.*--metric NAME"):
        C.load_curves([tmp_path / "empty"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        C.load_curves([tmp_path / "missing"])
    with pytest.raises(ValueError, match="curves is empty"):
        C.plot_curves({}, tmp_path / "x.png")
    assert main(["curves", str(tmp_path / "empty"), "--out", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err
    assert "curves: error: no log of" in err and str(tmp_path / "empty") in err
    assert not (tmp_path / "x.png").exists()
    assert main(["curves"]) == 2  # argparse: a run folder is needed


def test_command_draws_the_levels_and_prints_the_means(tmp_path, capsys):
    for k in range(2):
        _log(tmp_path / "runs" / "maze" / f"seed{k}", "eval/success/easy", ["100,0.0", f"200,{0.5 * k}"])
    out = tmp_path / "curves.png"
    assert main(["curves", str(tmp_path / "runs"), "--out", str(out), "--title", "test", "--dpi", "50"]) == 0
    assert capsys.readouterr().out.splitlines() == ["maze: 2 runs, mean 25.0 at 200 env steps", f"wrote {out}"]
    assert _png_size(out) == C.curves_figure_size(1, dpi=50)
