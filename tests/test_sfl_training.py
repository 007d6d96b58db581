"""SFLTrainer end to end on FourRoom: it learns, resumes, refuses what it cannot use, and a
loop assembled from the public pieces (the README's) learns exactly as it does."""

from __future__ import annotations

import copy
import functools

import pytest
import torch

from torchrl_sfl.agents import SFLConfig, SFLTrainer, build_sfl_modules, load_checkpoint, parse_overrides
from torchrl_sfl.envs import MiniGridGoalEnv
from torchrl_sfl.modules import MiniGridEncoder
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss


def _bellman_residual(model, batch, gamma: float) -> float:
    """Mean |psi(s, a) - (phi(s) + gamma mean_a' psi(s', a'))| on random-policy steps,
    each model against itself (gamma: the preset's)."""
    obs, nxt, act = batch["pixels"], batch["next", "pixels"], batch["action"].long()
    with torch.no_grad():
        model.eval()
        phi = model.features(obs)
        psi = model(obs).gather(1, act.view(-1, 1, 1).expand(-1, 1, phi.shape[-1])).squeeze(1)
        boot = model(nxt).mean(dim=1)
    return float((psi - (phi + gamma * boot)).abs().mean())


@pytest.fixture(scope="module")
def trained():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small nets: one thread is faster and leaves the other core free
    torch.manual_seed(0)
    cfg = SFLConfig.preset(
        "minigrid-fourroom",
        total_frames=3072,
        num_envs=4,
        frames_per_batch=64,
        frames_per_update=16,
        n_add=500,
        n_update=500,
        n_form_edges=500,
        init_random_frames=256,
        batch_size=64,
        slice_len=16,
        seed=0,
    )
    env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom")
    encoder = MiniGridEncoder(grid_size=9, feature_dim=cfg.feature_dim)
    sf_model, graph, train_policy, _ = build_sfl_modules(cfg, encoder=encoder, obs_shape=(9, 9, 3), num_actions=4)
    untrained = copy.deepcopy(sf_model)
    trainer = SFLTrainer(cfg, env_fn=env_fn, sf_model=sf_model, graph=graph, policy=train_policy, progress=False)
    try:
        history = trainer.train()
    finally:
        torch.set_num_threads(threads)
    return trainer, untrained, history


def test_training_runs_and_grows_the_graph(trained):
    trainer, _, history = trained
    assert trainer.frames == 3072 and trainer.updates > 0
    assert history[0]["landmarks"] == 1  # the first observation seeds the graph
    g = trainer.graph
    assert int(g.num_landmarks) >= 3, history[-1]
    assert int(g.adjacency.sum()) >= 2, history[-1]
    # planning works on the learned graph: some pair of landmarks is >= 1 hop apart
    assert (g.hops[g.valid][:, g.valid] >= 1).any()
    # with an empty graph the first batch only explores; later batches follow landmarks
    assert history[0]["explore_frac"] == 1.0
    assert min(h["explore_frac"] for h in history[-10:]) < 1.0


def test_training_improves_features_and_successor_features(trained):
    trainer, untrained, history = trained
    assert sum("tcl_accuracy" in h for h in history) >= 10  # both losses were trained
    torch.manual_seed(1)
    sample = trainer.replay.sample(1024).reshape(-1, trainer.config.slice_len)
    tcl = {}
    for name, model in (("before", untrained), ("after", trainer.sf_model)):
        loss = TimeContrastiveLoss(model.encoder, triplets_per_slice=32, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            out = loss(sample)
        tcl[name] = (out["loss_tcl"].item(), out["tcl_accuracy"].item())
    # time-contrastive features: the triplet loss on the same 2048 replay triplets falls
    # (seed 0: 1.30 -> 0.54) and the ranking accuracy rises
    assert tcl["after"][0] < 0.75 * tcl["before"][0], tcl
    assert tcl["after"][1] > tcl["before"][1], tcl
    # successor features: the logged TD error falls over training (seed 0: ~1.25 -> ~0.40) ...
    td = [h["sf_td_error"] for h in history if "sf_td_error" in h]
    assert sum(td[-3:]) / 3 < 0.7 * sum(td[:3]) / 3, td
    # ... and the Bellman residual of psi on random-policy replay transitions, each model
    # against itself, is lower than the untrained model's (seed 0: 4.75 -> 0.91)
    batch = sample.reshape(-1)
    batch = batch[batch["exploring"]]
    assert batch.numel() > 500
    gamma = trainer.config.gamma
    before, after = _bellman_residual(untrained, batch, gamma), _bellman_residual(trainer.sf_model, batch, gamma)
    assert after < 0.95 * before, (before, after)


def test_checkpoint_with_other_buffer_sizes_is_refused_with_the_fix(tmp_path):
    env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom")

    def trainer(ckpt, **kw):
        cfg = SFLConfig.preset("minigrid-fourroom", total_frames=256, num_envs=2, frames_per_batch=128, **kw)
        m, g, p, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
        return SFLTrainer(cfg, env_fn=env_fn, sf_model=m, graph=g, policy=p, progress=False, checkpoint_path=ckpt)

    ckpt = tmp_path / "checkpoint.pt"
    trainer(None).save(ckpt)
    with pytest.raises(ValueError, match=r"max_landmarks=20 \(this config: 10\).*--set max_landmarks=20"):
        trainer(ckpt, max_landmarks=10)
    with pytest.raises(ValueError, match="sf_output_scale"):
        trainer(ckpt, sf_output_scale=1.0)
    # another discount is another SF (and, with sf_output_scale="horizon", another output scale)
    with pytest.raises(ValueError, match=r"gamma=0.95 \(this config: 0.99\).*--set gamma=0.95"):
        trainer(ckpt, gamma=0.99)
    assert trainer(ckpt).frames == 0  # the same settings load
    # a checkpoint of another format version is refused, naming the way out: one written by
    # torch.save alone (format version 2 and before) ...
    from torchrl_sfl.agents import FORMAT_VERSION

    sd = load_checkpoint(ckpt)
    assert sd["format_version"] == FORMAT_VERSION
    for version in (FORMAT_VERSION - 1, None):
        sd["format_version"] = version
        torch.save(sd, ckpt)
        with pytest.raises(ValueError, match=rf"format version {version!r}.*reads format version {FORMAT_VERSION} "
                                             r"only \(this file is a plain torch.save file.*--fresh, or another --out"):
            trainer(ckpt)
    # ... and one whose header names another version
    trainer(None).save(ckpt)
    raw = bytearray(ckpt.read_bytes())
    head = raw.index(b"format ") + len(b"format ")
    raw[head:head + 4] = b"0007"
    ckpt.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=rf"format version 7, but this torchrl-sfl reads format version "
                                         rf"{FORMAT_VERSION} only; start a fresh run"):
        trainer(ckpt)


def test_killed_run_resumes_from_its_last_checkpoint_with_its_training_time(tmp_path):
    # a run killed between checkpoints resumes from the last one: frames, training time and
    # the last logged row come back, its CSV log continues without repeated steps, and the
    # resumed run finishes the budget
    from torchrl.record.loggers import CSVLogger

    env_fn = functools.partial(MiniGridGoalEnv, layout="fourroom")

    class Killed(Exception):
        pass

    def kill_at_512(trainer):
        raise Killed  # the eval hook runs before that batch's checkpoint: the last one is at 256

    def trainer(ckpt, eval_fn=None):
        cfg = SFLConfig.preset("minigrid-fourroom", total_frames=768, num_envs=2, frames_per_batch=128,
                               init_random_frames=128, frames_per_update=128, checkpoint_interval=256,
                               eval_interval=512,
                               seed=0)
        m, g, p, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
        return SFLTrainer(cfg, env_fn=env_fn, sf_model=m, graph=g, policy=p, progress=False, checkpoint_path=ckpt,
                          eval_fn=eval_fn, logger=CSVLogger(exp_name="log", log_dir=str(tmp_path)))

    def logged_steps(name="landmarks"):  # (train/<name>: the trimming on resume goes into metric folders)
        csv = tmp_path / "log" / "scalars" / "train" / f"{name}.csv"
        return [int(line.split(",")[0]) for line in csv.read_text().split()]

    ckpt = tmp_path / "checkpoint.pt"
    first = trainer(ckpt, eval_fn=kill_at_512)
    with pytest.raises(Killed):
        first.train()
    saved = load_checkpoint(ckpt)
    assert saved["frames"] == 256 and saved["train_time"] > 0 and saved["last_row"]["frames"] == 256
    assert logged_steps() == [128, 256, 384]  # the row of step 384 was logged after the last checkpoint
    with open(tmp_path / "log" / "scalars" / "train" / "edges.csv", "a") as f:
        f.write("128,0.")  # and a row cut off mid-write
    resumed = trainer(ckpt)
    assert resumed.frames == 256 and resumed.train_time == saved["train_time"]
    assert resumed.last_row == saved["last_row"]
    assert logged_steps() == logged_steps("edges") == [128, 256]  # the log continues from the checkpoint
    resumed.train()
    assert resumed.frames == 768 and resumed.train_time > saved["train_time"]
    assert load_checkpoint(ckpt)["frames"] == 768
    # each step logged once, in order (before: 384 twice, and the cut-off row glued to the next one)
    assert logged_steps() == logged_steps("edges") == [128, 256, 384, 512, 640, 768]


def test_boolean_overrides_parse_and_misspelt_flags_are_refused():
    # `--set eval_replan=false` must mean False (a string "false" is truthy)
    assert parse_overrides(["eval_replan=false", "sf_center=True", "n_add=5"]) == {
        "eval_replan": False, "sf_center": True, "n_add": 5}
    assert SFLConfig.preset("minigrid-multiroom", **parse_overrides(["eval_replan=FALSE"])).eval_replan is False
    assert SFLConfig.preset("minigrid-multiroom", **parse_overrides(["sf_center=TRUE"])).sf_center is True
    with pytest.raises(ValueError, match=r"eval_replan='no' must be True or False.*--set eval_replan=False"):
        SFLConfig(eval_replan="no")
    with pytest.raises(ValueError, match="sf_center=1 must be True or False"):
        SFLConfig(sf_center=1)


def test_update_graph_counts_the_transitions_of_random_steps():
    # one env, 5 steps localised at landmarks 0 1 2 1 0; only the actions at steps 1 and 2 are
    # random: the random action at step 1 led to step 2 (1->2), the one at step 2 to step 3 (2->1)
    from tensordict import TensorDict

    cfg = SFLConfig.preset("minigrid-fourroom", total_frames=64, num_envs=1, frames_per_batch=16,
                           n_add=10**9, n_update=10**9, n_form_edges=10**9)
    sf_model, graph, policy, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3),
                                                   num_actions=4)
    trainer = SFLTrainer(cfg, env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"), sf_model=sf_model,
                         graph=graph, policy=policy, progress=False)
    graph.add(torch.zeros(3, 9, 9, 3, dtype=torch.uint8), torch.eye(3, graph.sf_dim))
    batch = TensorDict({
        "landmark": torch.tensor([[0, 1, 2, 1, 0]]), "localized": torch.ones(1, 5, dtype=torch.bool),
        "landmark_from": torch.tensor([[-1, 0, 1, 2, 1]]),
        "exploring": torch.tensor([[False, True, True, False, False]]),
        "failed_edge": torch.full((1, 5, 2), -1), "landmark_sfs": torch.ones(1, 5),
        "pixels": torch.zeros(1, 5, 9, 9, 3, dtype=torch.uint8),
    }, [1, 5])
    trainer.update_graph(batch)
    got = {(i, j): int(graph.counts[i, j]) for i, j in graph.counts.nonzero().tolist()}
    assert got == {(1, 2): 1, (2, 1): 1}
    assert graph.visits[:3].tolist() == [2.0, 2.0, 1.0]


def test_frozen_encoder_features_are_cached_exactly_and_rebuilt_on_resume(tmp_path):
    # past feature_train_frames the encoder no longer changes: every replay entry's features
    # are cached (built once, then extended with each batch), and the SF steps read them
    # instead of encoding; a resumed run rebuilds the cache from its replay
    cfg = SFLConfig.preset("minigrid-fourroom", total_frames=512, num_envs=4, frames_per_batch=64,
                           init_random_frames=128, batch_size=64, slice_len=16, seed=0, frames_per_update=32,
                           feature_train_frames=256, checkpoint_interval=10**9)

    def make(ckpt=None):
        sf_model, graph, policy, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9),
                                                       obs_shape=(9, 9, 3), num_actions=4)
        return SFLTrainer(cfg, env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"), sf_model=sf_model,
                          graph=graph, policy=policy, progress=False, checkpoint_path=ckpt)

    torch.manual_seed(0)
    trainer = make()
    assert not trainer.features_frozen()
    trainer.train()
    assert trainer.features_frozen() and trainer._feature_cache is not None
    n = len(trainer.replay)
    assert n == 512
    data = trainer.replay.storage[:n]
    with torch.no_grad():
        enc = trainer.sf_model.encoder
        torch.testing.assert_close(trainer._feature_cache[:n, 0], enc(data["pixels"]))
        torch.testing.assert_close(trainer._feature_cache[:n, 1], enc(data["next", "pixels"]))
    mb = trainer.sample(3)
    assert mb.shape == (3, 4, 16)
    with torch.no_grad():
        torch.testing.assert_close(mb["features"], enc(mb["pixels"]))
        torch.testing.assert_close(mb["next", "features"], enc(mb["next", "pixels"]))
    calls = []
    hook = enc.register_forward_hook(lambda m, i, o: calls.append(1))
    out = trainer.learn(mb[0])
    hook.remove()
    assert calls == [] and "loss_sf" in out and "loss_tcl" not in out

    ckpt = tmp_path / "ckpt.pt"
    trainer.save(ckpt)
    resumed = make(ckpt)
    assert resumed._feature_cache is None and resumed.features_frozen()
    resumed.config.total_frames = 576
    resumed.train()
    assert resumed.frames == 576
    data = resumed.replay.storage[: len(resumed.replay)]
    with torch.no_grad():
        torch.testing.assert_close(resumed._feature_cache[: len(resumed.replay), 0],
                                   resumed.sf_model.encoder(data["pixels"]))


def test_eval_n_land_sets_only_the_evaluation_policy():
    cfg = SFLConfig.preset("minigrid-fourroom", eval_n_land=4)
    _, _, train_policy, eval_policy = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9),
                                                        obs_shape=(9, 9, 3), num_actions=4)
    assert (train_policy.n_land, eval_policy.n_land) == (8, 4)
    _, _, _, default = build_sfl_modules(SFLConfig.preset("minigrid-fourroom"), encoder=MiniGridEncoder(grid_size=9),
                                         obs_shape=(9, 9, 3), num_actions=4)
    assert default.n_land == 8
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="eval_n_land"):
            SFLConfig(eval_n_land=bad)


def test_minigrid_presets_replan_in_evaluation_only():
    # eval_replan is an evaluation setting: the MiniGrid presets turn it on for the evaluation
    # policy, the training policy never bans hops (its failures go to the graph instead)
    for name in ("minigrid-fourroom", "minigrid-multiroom"):
        cfg = SFLConfig.preset(name)
        assert cfg.eval_replan is True
        _, _, train_policy, eval_policy = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9),
                                                            obs_shape=(9, 9, 3), num_actions=4)
        assert (train_policy.replan, eval_policy.replan) == (False, True)
    assert SFLConfig().eval_replan is False  # the generic default is the authors' evaluation
    _, _, _, off = build_sfl_modules(SFLConfig.preset("minigrid-fourroom", eval_replan=False),
                                     encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
    assert off.replan is False


def test_removed_options_are_refused_by_name():
    for name in ("success_credit", "tcl_cross_negatives", "feature_update_every", "eval_replan_cost",
                 "edges_from_random_steps", "train_features", "eval_episodes"):
        with pytest.raises(ValueError, match=rf"unknown SFLConfig fields \['{name}'\].*docs/ablations.md"):
            SFLConfig.preset("minigrid-fourroom", **{name: 1})
    import dataclasses

    assert len(dataclasses.fields(SFLConfig)) <= 53
    with pytest.raises(ValueError, match="max_transition_gap=-1.*or None"):
        SFLConfig(max_transition_gap=-1)
    with pytest.raises(ValueError, match="feature_train_frames=-1.*0: a fixed encoder"):
        SFLConfig(feature_train_frames=-1)


def test_a_fixed_encoder_builds_no_feature_loss():
    from torchrl_sfl.agents import build_sfl_losses, build_sfl_optimizers

    cfg = SFLConfig.preset("minigrid-fourroom", feature_train_frames=0)
    sf_model, _, _, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
    sf_loss, tcl_loss = build_sfl_losses(cfg, sf_model)
    assert tcl_loss is None and build_sfl_optimizers(cfg, sf_model)[1] is None
    # the trainer's SF loss is configured from the config (not the loss's defaults)
    assert (sf_loss.gamma, sf_loss.n_steps, sf_loss.ignore_terminal, sf_loss.delta_clip) == (0.95, 1, True, 1.0)
    vz = SFLConfig.preset("vizdoom-cpu-fixed")  # lr 1e-3 and a squared-error SF loss (docs/sfl_vizdoom.md)
    assert vz.lr == 1e-3
    sf_model, _, _, _ = build_sfl_modules(vz, encoder=MiniGridEncoder(grid_size=9, feature_dim=128),
                                          obs_shape=(9, 9, 3), num_actions=4)
    sf_loss, tcl_loss = build_sfl_losses(vz, sf_model)
    assert (sf_loss.n_steps, sf_loss.delta_clip, tcl_loss.triplets_per_slice) == (5, 1000.0, 4)


@pytest.mark.parametrize("bad", [0.0, -1.0, "5", True, None])
def test_sf_delta_clip_must_be_a_positive_number(bad):
    with pytest.raises(ValueError, match="sf_delta_clip"):
        SFLConfig.preset("vizdoom-cpu-fixed", sf_delta_clip=bad)


def test_an_env_with_one_hot_actions_is_refused_with_the_fix():
    from torchrl.data import OneHot

    class OneHotFourRoom(MiniGridGoalEnv):
        def __init__(self, **kw):
            super().__init__(**kw)
            self.action_spec = OneHot(4)

    cfg = SFLConfig.preset("minigrid-fourroom", total_frames=64, num_envs=1, frames_per_batch=16)
    m, g, p, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
    trainer = SFLTrainer(cfg, env_fn=functools.partial(OneHotFourRoom, layout="fourroom"), sf_model=m, graph=g,
                         policy=p, progress=False)
    with pytest.raises(ValueError, match="one-hot action spec.*categorical_action_encoding=True"):
        trainer.train()


def test_user_parts_are_used_and_checkpoints_resume_with_them(tmp_path):
    from torchrl_sfl.agents import build_sfl_replay
    from torchrl_sfl.landmarks import LandmarkGraphUpkeep

    def make(ckpt, total_frames):
        cfg = SFLConfig.preset("minigrid-fourroom", total_frames=total_frames, num_envs=2, frames_per_batch=128,
                               init_random_frames=128, frames_per_update=64, seed=0)
        torch.manual_seed(0)
        m, g, p, _ = build_sfl_modules(cfg, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
        parts = dict(replay_buffer=build_sfl_replay(cfg), sf_optim=torch.optim.SGD(m.sf_net.parameters(), lr=1e-3),
                     upkeep=LandmarkGraphUpkeep(g, n_add=256, n_update=256, n_form_edges=256))
        return SFLTrainer(cfg, env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"), sf_model=m, graph=g,
                          policy=p, progress=False, checkpoint_path=ckpt, **parts), parts

    ckpt = tmp_path / "ckpt.pt"
    trainer, parts = make(ckpt, 256)
    assert all(getattr(trainer, k if k != "replay_buffer" else "replay") is v for k, v in parts.items())
    assert trainer.tcl_loss is not None and trainer.feature_optim is not None  # the rest is built
    trainer.train()
    assert trainer.updates > 0 and isinstance(trainer.sf_optim, torch.optim.SGD)
    assert trainer.upkeep.last == {"add": 256, "update": 256, "edges": 256}
    resumed, parts = make(ckpt, 512)
    assert resumed.frames == 256 and len(resumed.replay) == 256 and resumed.upkeep.last["add"] == 256
    assert resumed.sf_optim.state_dict()["param_groups"][0]["lr"] == 1e-3
    resumed.train()
    assert resumed.frames == 512


def _readme_snippet() -> str:
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("## Composing the pieces", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_readme_loop_assembled_from_the_pieces_learns_exactly_as_the_trainer():
    # the README's hand-written loop (own replay, optimisers, target updater, graph upkeep)
    # against SFLTrainer with the same config and the same initial weights: the same landmarks,
    # edges, replay and, after ~100 gradient steps of both losses, the same parameters
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        scope: dict = {}
        exec(compile(_readme_snippet(), "README.md", "exec"), scope)
        # torchrl's SerialEnv.close() (the collector's shutdown) raises torch's thread count: the
        # trainer must run single-threaded too, or float sums run in another order
        torch.set_num_threads(1)
        config = scope["config"]
        torch.manual_seed(0)
        m, g, p, _ = build_sfl_modules(config, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3),
                                       num_actions=4)
        trainer = SFLTrainer(config, env_fn=functools.partial(MiniGridGoalEnv, layout="fourroom"), sf_model=m,
                             graph=g, policy=p, progress=False)
        trainer.train()
    finally:
        torch.set_num_threads(threads)
    assert trainer.updates == 8 * (2048 - 1024) // 64 + 8  # learning from init_random_frames on
    mine, theirs = scope["sf_model"].state_dict(), trainer.sf_model.state_dict()
    assert mine.keys() == theirs.keys()
    for k in mine:
        assert torch.equal(mine[k], theirs[k]), k
    for k in ("valid", "obs", "counts", "adjacency", "visits"):
        assert torch.equal(getattr(scope["graph"], k), getattr(trainer.graph, k)), k
    assert int(trainer.graph.num_landmarks) == 1  # landmark 0; N_add = 3000 is past this budget
    assert len(scope["replay"]) == len(trainer.replay) == 2048
    # and the SF model learned: it moved from its initial weights
    torch.manual_seed(0)
    init, _, _, _ = build_sfl_modules(config, encoder=MiniGridEncoder(grid_size=9), obs_shape=(9, 9, 3), num_actions=4)
    assert any(not torch.equal(a, b) for a, b in zip(init.sf_net.parameters(), trainer.sf_model.sf_net.parameters()))
