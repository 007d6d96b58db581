"""A resumed run is the same run: stopped at a fixed step and resumed, SFL on FourRoom ends with
the graph, replay, weights and losses of the uninterrupted run; so does the MSS example."""

from __future__ import annotations

import functools
import os
import signal
from pathlib import Path

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import CatFrames, Compose, InitTracker, SerialEnv, TransformedEnv

from torchrl_sfl.agents import (
    SFLConfig,
    SFLTrainer,
    SignalStop,
    TrainingInterrupted,
    build_sfl_modules,
    load_checkpoint,
    save_checkpoint,
)
from torchrl_sfl.agents.run_state import collection_state, load_collection_state
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder

ROOT = Path(__file__).resolve().parents[1]
STOP = 512  # env steps of the first segment
TOTAL = 1024


def _trainer(ckpt, total: int = TOTAL, eval_fn=None) -> SFLTrainer:
    """A tiny FourRoom run whose graph grows and whose losses train in both segments."""
    cfg = SFLConfig.preset(
        "minigrid-fourroom",
        total_frames=total,
        num_envs=4,
        frames_per_batch=64,
        frames_per_update=16,
        n_add=192,
        n_update=192,
        n_form_edges=192,
        init_random_frames=256,
        batch_size=64,
        slice_len=16,
        seed=0,
        eval_interval=64 if eval_fn else 0,
    )
    torch.manual_seed(0)
    m, g, p, _ = build_sfl_modules(
        cfg, encoder=MiniGridEncoder(grid_size=9, feature_dim=cfg.feature_dim), obs_shape=(9, 9, 3), num_actions=4
    )
    return SFLTrainer(
        cfg,
        env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom", random_start=True),
        sf_model=m,
        graph=g,
        policy=p,
        progress=False,
        checkpoint_path=ckpt,
        eval_fn=eval_fn,
    )


@pytest.fixture(scope="module")
def threads():
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # float sums in one order in every run
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, threads):
    trainer = _trainer(tmp_path_factory.mktemp("full") / "checkpoint.pt")
    trainer.train()
    return trainer


LOSSES = ("loss_sf", "loss_tcl", "sf_td_error", "tcl_accuracy", "landmarks", "edges", "explore_frac")


def _differences(a: SFLTrainer, b: SFLTrainer) -> list[str]:
    """What differs between two trainers at the same env step: graph, weights, replay, logged figures."""
    diff = []
    ga, gb = a.graph.state_dict(), b.graph.state_dict()
    diff += [f"graph.{k}" for k in ga if torch.is_tensor(ga[k]) and not torch.equal(ga[k], gb[k])]
    sa, sb = a.sf_model.state_dict(), b.sf_model.state_dict()
    diff += [f"sf_model.{k}" for k in sa if not torch.equal(sa[k], sb[k])]
    ra, rb = a.replay.storage[: len(a.replay)], b.replay.storage[: len(b.replay)]
    diff += [f"replay.{k}" for k in ra.keys(True, True) if not torch.equal(ra.get(k), rb.get(k))]
    rows_a = [r for r in a.history if r["frames"] > STOP]
    rows_b = [r for r in b.history if r["frames"] > STOP]
    if [r["frames"] for r in rows_a] != [r["frames"] for r in rows_b]:
        diff.append("logged steps")
    diff += [f"{k}@{x['frames']}" for x, y in zip(rows_a, rows_b) for k in LOSSES if x.get(k) != y.get(k)]
    return diff


def _stop_at(step: int):
    """An eval hook that sends SIGTERM to this process at ``step`` (the trainer's handler records it)."""

    def hook(trainer: SFLTrainer) -> dict:
        if trainer.frames == step:
            if isinstance(signal.getsignal(signal.SIGTERM), SignalStop):
                os.kill(os.getpid(), signal.SIGTERM)
            else:  # (not in the main thread: no handler could be installed)
                trainer.request_stop()
        return {}

    return hook


def test_a_run_stopped_by_sigterm_at_a_fixed_step_resumes_as_the_uninterrupted_run(tmp_path, uninterrupted):
    ckpt = tmp_path / "checkpoint.pt"
    first = _trainer(ckpt, eval_fn=_stop_at(STOP))
    with pytest.raises(TrainingInterrupted) as info:
        first.train()
    assert (info.value.frames, info.value.checkpoint, info.value.exit_code) == (STOP, ckpt, 143)
    assert load_checkpoint(ckpt)["frames"] == STOP
    assert int(first.graph.num_landmarks) >= 2 and first.updates > 0  # both segments grow the graph and learn
    resumed = _trainer(ckpt)
    assert resumed.frames == STOP
    resumed.train()
    assert resumed.resumed_exactly and resumed.frames == TOTAL
    assert int(resumed.graph.num_landmarks) > int(first.graph.num_landmarks)
    assert _differences(uninterrupted, resumed) == []
    assert int(resumed.graph.num_landmarks) == int(uninterrupted.graph.num_landmarks)

    # the same checkpoint without its RNG and collection state (as written before they were saved):
    # the resumed run reseeds and starts new episodes, and no longer is the uninterrupted run
    state = load_checkpoint(ckpt)
    state.pop("run_state")
    old = tmp_path / "old" / "checkpoint.pt"
    save_checkpoint(state, old, meta={"frames": STOP, "run_args": {}})
    other = _trainer(old)
    other.train()
    assert not other.resumed_exactly and other.frames == TOTAL
    assert _differences(uninterrupted, other) != []


def test_a_run_lengthened_after_it_finished_is_the_longer_run(tmp_path, uninterrupted):
    ckpt = tmp_path / "checkpoint.pt"
    short = _trainer(ckpt, total=STOP)
    short.train()
    longer = _trainer(ckpt)
    longer.train()
    assert longer.resumed_exactly
    assert _differences(uninterrupted, longer) == []
    # and so is a trainer trained on in memory, with a longer budget
    short.config.total_frames = TOTAL
    short.train()
    assert _differences(uninterrupted, short) == []


def test_minigrid_episode_state_continues_an_episode_in_a_new_env():
    a = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=1, random_start=True)
    a.set_seed(3)
    td = a.reset()
    actions = torch.tensor([2, 3, 2, 0, 2, 3, 1, 2, 2, 3] * 3)  # forwards and toggles: doors change
    for act in actions[:15]:
        td = a.step(td.set("action", act))["next"]
    b = MiniGridGoalEnv(layout="multiroom", num_rooms=3, layout_seed=1, random_start=True)
    b.load_episode_state(a.episode_state())
    tb = td.clone()
    for act in actions[15:]:
        td = a.step(td.set("action", act))["next"]
        tb = b.step(tb.set("action", act))["next"]
        assert torch.equal(td["pixels"], tb["pixels"]) and torch.equal(td["done"], tb["done"])
    assert a.reset()["agent_pos"].tolist() == b.reset()["agent_pos"].tolist()  # the RNG of random starts too
    with pytest.raises(ValueError, match="another layout"):
        MiniGridGoalEnv(layout="fourroom").load_episode_state(a.episode_state())


def test_collection_state_is_exact_only_when_every_env_and_transform_can_be_restored():
    make = functools.partial(MiniGridGoalEnv, layout="fourroom")
    exact = TransformedEnv(SerialEnv(2, make), Compose(InitTracker()))
    stacked = TransformedEnv(SerialEnv(2, make), Compose(InitTracker(), CatFrames(N=2, dim=-3, in_keys=["pixels"])))
    for env, want in ((exact, True), (stacked, False)):
        env.set_seed(0)
        collector = Collector(env, None, frames_per_batch=8, total_frames=-1)
        next(iter(collector))
        saved = collection_state(collector, env, 0)
        assert saved["exact"] is want and len(saved["envs"]) == 2
        if want:  # a new collector continues the episodes under way
            env2 = TransformedEnv(SerialEnv(2, make), Compose(InitTracker()))
            env2.set_seed(5)
            c2 = Collector(env2, None, frames_per_batch=8, total_frames=-1)
            assert load_collection_state(c2, env2, saved)
            assert torch.equal(c2._carrier["pixels"], saved["carrier"]["pixels"])
            c2.shutdown()
        collector.shutdown()


# ---------------------------------------------------------------------------------- MSS example
def _mss_example():
    import torchrl_sfl.recipes.mss_minigrid as recipe  # what examples/mss_minigrid.py runs

    return recipe


def test_the_mss_example_checkpoints_and_a_resumed_run_is_the_uninterrupted_one(tmp_path, threads, capsys):
    example = _mss_example()
    base = ["--eval-episodes", "2", "--checkpoint-interval", "0"]
    runs = {}
    for name, segments in (("full", [1600]), ("resumed", [1200, 1600])):
        for steps in segments:
            example.main(base + ["--total-steps", str(steps), "--log-dir", str(tmp_path / name)])
        runs[name] = tmp_path / name / "mss_fourroom_seed0"
    full, resumed = (load_checkpoint(runs[n] / "checkpoint.pt") for n in ("full", "resumed"))
    assert (runs["resumed"] / "checkpoint.pt.prev").exists()  # the checkpoint of the first segment, kept
    assert load_checkpoint(runs["resumed"] / "checkpoint.pt.prev")["run"]["steps"] == 1200
    assert resumed["run"]["steps"] == full["run"]["steps"] == 1600
    assert resumed["run"]["updates"] == full["run"]["updates"] > 100
    for part in ("uvfa", "planner"):
        assert all(torch.equal(full[part][k], resumed[part][k]) for k in full[part]), part
    assert resumed["run"]["stats"] == full["run"]["stats"]  # the last DQN loss
    for f in ("loss", "episodes", "updates"):  # each step logged once, as by the uninterrupted run
        lines = (runs["resumed"] / "scalars" / "train" / f"{f}.csv").read_text().split()
        assert lines == (runs["full"] / "scalars" / "train" / f"{f}.csv").read_text().split()
    # a finished run is evaluated again without training; --fresh starts over
    example.main(base + ["--total-steps", "1600", "--log-dir", str(tmp_path / "resumed")])
    assert load_checkpoint(runs["resumed"] / "checkpoint.pt")["run"] == resumed["run"]
    assert "1600 env steps" in capsys.readouterr().out
    example.main(base + ["--total-steps", "16", "--log-dir", str(tmp_path / "resumed"), "--fresh"])
    assert load_checkpoint(runs["resumed"] / "checkpoint.pt")["run"]["steps"] == 16
    assert not (runs["resumed"] / "scalars" / "train").exists()  # a new log (nothing logged before step 1000)
