"""The non-finite guard: a NaN loss, gradient or weight stops training by name and step,
the checkpoint on disk stays finite, and logs keep non-finite values."""

from __future__ import annotations

import dataclasses
import functools

import pytest
import torch
from torchrl.record.loggers import CSVLogger

from torchrl_sfl.agents import (
    MSSConfig,
    MSSTrainer,
    NonFiniteError,
    SFLConfig,
    SFLTrainer,
    build_sfl_modules,
    check_finite,
    first_non_finite,
    load_checkpoint,
    previous_checkpoint,
)
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder

NAN = float("nan")


def _config(**kw) -> SFLConfig:
    """FourRoom, 2 envs, a batch of 128 steps, a gradient step per batch from 128 steps on."""
    return SFLConfig.preset(
        "minigrid-fourroom",
        total_frames=768,
        num_envs=2,
        frames_per_batch=128,
        init_random_frames=128,
        frames_per_update=128,
        checkpoint_interval=256,
        seed=0,
        **kw,
    )


def _trainer(cls, cfg, ckpt, **kw) -> SFLTrainer:
    torch.manual_seed(0)
    m, g, p, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
    return cls(
        cfg,
        env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"),
        sf_model=m,
        graph=g,
        policy=p,
        progress=False,
        checkpoint_path=ckpt,
        **kw,
    )


def _finite_weights(state: dict) -> bool:
    return first_non_finite(state["sf_model"].items()) is None and first_non_finite(state["sf_loss"].items()) is None


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_a_nan_weight_stops_training_by_loss_and_step_and_the_last_good_checkpoint_stays(tmp_path, one_thread):
    # the evaluation hook at env step 384 turns one SF weight into NaN (and logs a NaN and an
    # infinity); the next gradient step, at 512, meets a NaN SF loss. The in-memory state is
    # not finite, so nothing is saved: the checkpoint on disk is the one of step 256.
    ckpt = tmp_path / "checkpoint.pt"

    def poison(trainer):
        with torch.no_grad():
            next(trainer.sf_model.sf_net.parameters()).view(-1)[0] = NAN
        return {"eval_probe": NAN, "eval_big": float("inf")}

    logger = CSVLogger(exp_name="log", log_dir=str(tmp_path))
    trainer = _trainer(SFLTrainer, _config(eval_interval=384), ckpt, eval_fn=poison, logger=logger)
    with pytest.raises(
        NonFiniteError,
        match=r"loss_sf is nan at env step 512 \(gradient step \d+\): SFL training "
        r"stopped before the optimiser step; the weights are not finite either "
        r"\(sf_model\.sf_net\..*\), so nothing was saved; .*checkpoint.pt holds "
        r"the last good checkpoint \(env step 256\)",
    ) as info:
        trainer.train()
    err = info.value
    assert (err.key, err.frames, err.checkpoint) == ("loss_sf", 512, None)
    saved = load_checkpoint(ckpt)
    assert saved["frames"] == 256 and _finite_weights(saved)
    assert _trainer(SFLTrainer, _config(), ckpt).frames == 256  # and it resumes
    # the logger kept the non-finite values of step 384 (torchrl's CSVLogger writes 'nan' / 'inf')
    scalars = tmp_path / "log" / "scalars"
    assert (scalars / "eval" / "probe.csv").read_text() == "384,nan\n"
    assert (scalars / "eval" / "big.csv").read_text() == "384,inf\n"
    assert trainer.history[-1]["eval_probe"] != trainer.history[-1]["eval_probe"]  # NaN kept in the history too


class NaNObservations(SFLTrainer):
    """Minibatches drawn from env step 384 on carry a frame of NaN pixels."""

    def sample(self, num_batches: int = 1):
        out = super().sample(num_batches)
        if self.frames >= 384:
            pixels = out.get("pixels").float()
            pixels[0, 0, 0] = NAN
            out.set("pixels", pixels)
        return out


def test_a_nan_observation_stops_training_and_saves_the_finite_state_before_the_step(tmp_path, one_thread):
    ckpt = tmp_path / "checkpoint.pt"
    trainer = _trainer(NaNObservations, _config(), ckpt)
    before = {k: v.clone() for k, v in trainer.sf_model.state_dict().items()}
    with pytest.raises(
        NonFiniteError,
        match=rf"loss_tcl is nan at env step 384 .*the last finite state \(from "
        rf"before that step\) is saved in {ckpt}, the checkpoint before it in "
        rf"{ckpt}.prev. Look for NaN or infinite observations",
    ) as info:
        trainer.train()
    err = info.value
    assert (err.key, err.frames, err.checkpoint) == ("loss_tcl", 384, ckpt)
    saved = load_checkpoint(ckpt)
    assert saved["frames"] == 384 and _finite_weights(saved)
    assert load_checkpoint(previous_checkpoint(ckpt))["frames"] == 256
    # the weights trained up to the bad step and are finite: it was never taken
    assert first_non_finite(trainer.sf_model.state_dict().items()) is None
    assert any(not torch.equal(before[k], v) for k, v in trainer.sf_model.state_dict().items())


def test_a_checkpoint_with_non_finite_weights_is_never_written(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    trainer = _trainer(SFLTrainer, _config(), None)
    trainer.save(ckpt)
    with torch.no_grad():
        trainer.sf_model.encoder.head.bias[0] = float("-inf")
    with pytest.raises(
        NonFiniteError,
        match=r"sf_model\.encoder\.head\.bias is not finite at env step 0: no "
        r"checkpoint written",
    ):
        trainer.save(ckpt)
    assert _finite_weights(load_checkpoint(ckpt)) and not previous_checkpoint(ckpt).exists()


def test_check_finite_and_first_non_finite():
    check_finite("loss", torch.tensor(1.5), frames=3)
    with pytest.raises(NonFiniteError, match="gradient of loss is inf at env step 7: MSS training stopped") as info:
        check_finite("gradient of loss", torch.tensor(float("inf")), frames=7, what="MSS training")
    assert isinstance(info.value, RuntimeError) and (info.value.key, info.value.frames) == ("gradient of loss", 7)
    assert first_non_finite([("a", torch.ones(3)), ("n", torch.arange(3)), ("b", torch.tensor([0.0, NAN]))]) == "b"
    assert first_non_finite([("a", torch.ones(3))]) is None


def test_mss_training_stops_at_a_nan_loss_before_the_step(one_thread):
    cfg = dataclasses.replace(
        MSSConfig.fourroom(),
        warmup_steps=32,
        batch_size=16,
        landmark_interval=32,
        landmark_pool_size=32,
        hidden=32,
        feature_dim=16,
    )
    trainer = MSSTrainer(lambda: MiniGridGoalEnv(layout="fourroom"), cfg, seed=0)
    trainer.train(48, progress=False)  # finite: it learns
    assert trainer.updates > 0
    with torch.no_grad():
        next(trainer.uvfa.parameters()).view(-1)[0] = NAN
    updates = trainer.updates
    with pytest.raises(
        NonFiniteError,
        match=r"loss is nan at env step \d+: MSS training stopped before the "
        r"optimiser step",
    ) as info:
        trainer.train(32, progress=False)
    assert info.value.key == "loss" and info.value.frames > 48 and trainer.updates == updates
