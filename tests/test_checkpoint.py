"""Checkpoint files: a checksum and a format version; damaged files refused by name; the
previous checkpoint kept until the next one is complete; resume arguments compared."""

from __future__ import annotations

import functools

import pytest
import torch

from torchrl_sfl.agents import (
    FORMAT_VERSION,
    SFLConfig,
    SFLTrainer,
    build_sfl_modules,
    check_resume,
    delete_checkpoint,
    load_checkpoint,
    previous_checkpoint,
    read_checkpoint_meta,
    run_args_differences,
    save_checkpoint,
    verify_checkpoint,
)
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder


def _state(seed: int = 0) -> dict:
    """A checkpoint-like state: networks' weights and a 'replay' of 64 KiB of observations."""
    g = torch.Generator().manual_seed(seed)
    return {
        "frames": 256 + seed,
        "sf_model": {"w": torch.randn(32, 16, generator=g), "b": torch.zeros(16)},
        "replay": {"pixels": torch.randint(0, 11, (256, 16, 16), dtype=torch.uint8, generator=g)},
        "config": {"seed": seed},
    }


def _assert_same(a: dict, b: dict) -> None:
    assert a["frames"] == b["frames"] and a["config"] == b["config"]
    assert torch.equal(a["sf_model"]["w"], b["sf_model"]["w"])
    assert torch.equal(a["replay"]["pixels"], b["replay"]["pixels"])


def _flip(path, start: int, n: int = 64) -> None:
    raw = bytearray(path.read_bytes())
    raw[start : start + n] = bytes(b ^ 0xFF for b in raw[start : start + n])
    path.write_bytes(bytes(raw))


def test_a_checkpoint_round_trips_with_its_format_version_and_meta(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    save_checkpoint(_state(), ckpt, meta={"frames": 256, "run_args": {"--seed": 0}})
    loaded = load_checkpoint(ckpt)
    _assert_same(loaded, _state())
    assert loaded["format_version"] == FORMAT_VERSION == 3
    assert read_checkpoint_meta(ckpt) == {"frames": 256, "run_args": {"--seed": 0}}
    verify_checkpoint(ckpt)
    assert ckpt.read_bytes().startswith(b"torchrl-sfl checkpoint\nformat 0003 sha256 ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temporary file left


@pytest.mark.parametrize("where", ["middle", "end", "meta"])
def test_flipped_bytes_are_refused_by_name(tmp_path, where):
    ckpt = tmp_path / "checkpoint.pt"
    save_checkpoint(_state(), ckpt, meta={"frames": 256})
    size = ckpt.stat().st_size
    header = len(b"torchrl-sfl checkpoint\n") + len(ckpt.read_bytes().split(b"\n")[1]) + 1
    start = {"middle": size // 2, "end": size - 64, "meta": header}[where]
    _flip(ckpt, start, 64 if where != "meta" else 4)
    for check in (load_checkpoint, verify_checkpoint):
        with pytest.raises(
            ValueError,
            match=rf"checkpoint {ckpt} is corrupt: its contents do not match the SHA-256 "
            r"checksum.*delete it and start a fresh run \(--fresh",
        ):
            check(ckpt)


@pytest.mark.parametrize("keep", [0.5, -1, 40, 0])
def test_a_truncated_checkpoint_is_refused_by_name(tmp_path, keep):
    ckpt = tmp_path / "checkpoint.pt"
    save_checkpoint(_state(), ckpt)
    raw = ckpt.read_bytes()
    n = int(len(raw) * keep) if isinstance(keep, float) else (len(raw) + keep if keep < 0 else keep)
    ckpt.write_bytes(raw[:n])
    match = {
        0.5: rf"checkpoint {ckpt} is truncated: it has {n} of the {len(raw)} bytes",
        -1: rf"checkpoint {ckpt} is truncated: it has {n} of the {len(raw)} bytes",
        40: rf"checkpoint {ckpt} has a damaged or truncated header",
        0: rf"checkpoint {ckpt} is not a torchrl-sfl checkpoint",
    }[keep]
    with pytest.raises(ValueError, match=match + r".*--fresh"):
        load_checkpoint(ckpt)


def test_the_previous_checkpoint_is_kept_and_named_when_the_new_one_is_damaged(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    save_checkpoint(_state(0), ckpt, meta={"frames": 256})
    save_checkpoint(_state(1), ckpt, meta={"frames": 257})
    prev = previous_checkpoint(ckpt)
    assert prev == tmp_path / "checkpoint.pt.prev"
    _assert_same(load_checkpoint(ckpt), _state(1))
    _assert_same(load_checkpoint(prev), _state(0))  # the one before, intact
    _flip(ckpt, ckpt.stat().st_size // 2)
    with pytest.raises(
        ValueError,
        match=rf"{ckpt} is corrupt.*the previous checkpoint {prev} is intact: to resume "
        rf"from it, move it over this one \(mv {prev} {ckpt}\)",
    ):
        load_checkpoint(ckpt)
    # the damaged file is never replaced by the previous one behind the caller's back
    with pytest.raises(ValueError):
        load_checkpoint(ckpt)
    _flip(prev, prev.stat().st_size // 2)
    with pytest.raises(ValueError, match=rf"the previous checkpoint {prev} is damaged too.*--fresh"):
        load_checkpoint(ckpt)
    delete_checkpoint(ckpt)
    assert list(tmp_path.iterdir()) == []


def test_a_write_cut_off_midway_leaves_the_last_checkpoint_in_place(tmp_path, monkeypatch):
    ckpt = tmp_path / "checkpoint.pt"
    save_checkpoint(_state(0), ckpt, meta={"frames": 256})

    def killed_save(obj, f, *args, **kwargs):  # half a payload written, then the run is interrupted
        f.write(b"PK\x03\x04" + b"\0" * 1000)
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(_state(1), ckpt, meta={"frames": 257})
    monkeypatch.undo()
    _assert_same(load_checkpoint(ckpt), _state(0))
    assert not previous_checkpoint(ckpt).exists()  # the current one is moved to .prev only once the new is complete
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    # a temporary file a SIGKILL left behind is neither read nor in the way of the next write
    (tmp_path / "checkpoint.pt.tmp").write_bytes(b"half a checkpoint")
    _assert_same(load_checkpoint(ckpt), _state(0))
    save_checkpoint(_state(1), ckpt, meta={"frames": 257})
    _assert_same(load_checkpoint(ckpt), _state(1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "checkpoint.pt.prev"]


def _trainer(ckpt, **kw) -> SFLTrainer:
    cfg = SFLConfig.preset("minigrid-fourroom", total_frames=256, num_envs=2, frames_per_batch=128, seed=0)
    m, g, p, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
    return SFLTrainer(
        cfg,
        env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"),
        sf_model=m,
        graph=g,
        policy=p,
        progress=False,
        checkpoint_path=ckpt,
        **kw,
    )


def test_a_trainer_refuses_a_damaged_checkpoint_by_name_and_records_its_meta(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    trainer = _trainer(None, run_args={"--seed": 0, "--set": ("n_add=7",)})
    trainer.frames = 128
    trainer.save(ckpt)
    assert read_checkpoint_meta(ckpt) == {"frames": 128, "run_args": {"--seed": 0, "--set": ["n_add=7"]}}
    resumed = _trainer(ckpt)
    assert resumed.frames == 128 and resumed.checkpoint_run_args == {"--seed": 0, "--set": ["n_add=7"]}
    _flip(ckpt, ckpt.stat().st_size // 2)
    with pytest.raises(ValueError, match=rf"checkpoint {ckpt} is corrupt"):
        _trainer(ckpt)
    with pytest.raises(ValueError, match="run_args=.* must hold JSON values"):
        _trainer(None, run_args={"--seed": object()})


def test_a_trainer_refuses_to_train_on_under_other_run_arguments(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    first = _trainer(None, run_args={"--seed": 0, "--num-envs": 2})
    first.frames = 128
    first.save(ckpt)
    with pytest.raises(
        ValueError,
        match=rf"checkpoint {ckpt} was trained with --seed 0, but this run asks --seed 1: "
        r"resume it with the same arguments, or start over \(--fresh",
    ):
        _trainer(ckpt, run_args={"--seed": 1, "--num-envs": 2}).train()  # refused before any env is made


def test_run_args_differences_spell_the_flags():
    saved = {"--seed": 0, "--num-envs": 8, "--set": ["n_add=7"], "--map": None}
    assert run_args_differences(saved, dict(saved)) == ("", "")
    assert run_args_differences(saved, {**saved, "--set": [], "--num-envs": 2}) == (
        "--num-envs 8, --set n_add=7",
        "--num-envs 2, no --set",
    )
    assert run_args_differences(saved, {**saved, "--map": "map05"}) == ("no --map", "--map map05")
    assert run_args_differences(saved, {**saved, "--seed": 1}, keys=["--set"]) == ("", "")


def test_check_resume_reads_the_meta_and_lets_a_finished_run_change_evaluation_flags(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    saved = {"--seed": 0, "--num-envs": 2, "--set": ["n_add=7"]}
    kw = dict(frames_per_batch=32, evaluation_only=("--set", "--num-envs"))
    assert check_resume(ckpt, saved, total_frames=512, **kw) == 0  # no checkpoint: nothing to compare
    save_checkpoint({}, ckpt, meta={"frames": 256, "run_args": saved})
    assert check_resume(ckpt, saved, total_frames=512, **kw) == 256
    assert check_resume(ckpt, saved, total_frames=10_000, **kw) == 256  # a longer run is the same run
    with pytest.raises(
        ValueError,
        match=rf"checkpoint {ckpt} \(256 env steps\) was trained with --num-envs 2, "
        r"--set n_add=7, but this command asks --num-envs 4, no --set: resume it",
    ):
        check_resume(ckpt, {**saved, "--num-envs": 4, "--set": []}, total_frames=512, **kw)
    # nothing left to train: evaluated again, possibly under other evaluation flags, but not another seed
    assert check_resume(ckpt, {**saved, "--set": ["eps_eval=0.0"]}, total_frames=256, **kw) == 256
    with pytest.raises(ValueError, match=r"was trained with --seed 0, but this command asks --seed 1: evaluate it"):
        check_resume(ckpt, {**saved, "--seed": 1}, total_frames=256, **kw)
    # a damaged header is refused by name before anything is built
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=rf"{ckpt} is not a torchrl-sfl checkpoint"):
        check_resume(ckpt, saved, total_frames=512, **kw)
