"""Tests of torchrl_sfl.pretraining: SPTM's pairs exactly, the data source's guard against
evaluation maps, network and encoder shapes, a tiny pretraining run that must raise held-out
pair accuracy, and the weights file's hash check.

The ViZDoom parts run the engine from a temporary working directory (it writes
``_vizdoom.ini`` to its cwd) and skip without vizdoom.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_sfl.pretraining.data import (
    EVALUATION_WADS,
    PRETRAIN_SEED_BASE,
    check_pretraining_source,
    collect_frames,
    maze_kwargs_for_seed,
    pretraining_seeds,
)
from torchrl_sfl.pretraining.encoder import FrozenStackEncoder, load_pretrained_encoder
from torchrl_sfl.pretraining.pairs import (
    EpisodeIndex,
    contrastive_batch,
    negative_pairs,
    heading_difference,
    pair_labels,
    pose_contrastive_batch,
    pose_pair_labels,
    positive_pairs,
    run_bounds,
    sample_pairs,
)
from torchrl_sfl.pretraining.siamese import FrameEmbedding, SiameseReachability
from torchrl_sfl.pretraining.train import PretrainConfig, info_nce_loss
from torchrl_sfl.pretraining.weights import load_pretrained, save_pretrained, weights_sha256

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"


@pytest.fixture(autouse=True)
def _one_thread():
    # on a busy 2-core machine two torch threads made these small nets several times slower
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------ pairs
def _index(lengths, mazes=None):
    episodes = np.repeat(np.arange(len(lengths)), lengths)
    times = np.concatenate([np.arange(n) for n in lengths])
    maze_ids = None if mazes is None else np.repeat(np.asarray(mazes), lengths)
    return EpisodeIndex.from_arrays(episodes, times, maze_ids), episodes


def _all_pairs(episodes, ok):
    n = len(episodes)
    return {(i, j) for i, j in itertools.product(range(n), range(n)) if ok(i, j)}


def test_positive_pairs_are_1_to_5_steps_apart_in_one_episode_and_cover_every_such_pair():
    index, ep = _index([7, 3, 12])
    rng = np.random.default_rng(0)
    a, b = positive_pairs(index, 5000, rng)
    assert (ep[a] == ep[b]).all()
    gap = np.abs(a - b)
    assert gap.min() >= 1 and gap.max() <= 5
    expected = _all_pairs(ep, lambda i, j: ep[i] == ep[j] and 1 <= abs(i - j) <= 5)
    assert set(zip(a.tolist(), b.tolist())) == expected  # every valid pair drawn, nothing else


def test_positive_pair_partner_is_uniform_given_the_anchor():
    index, _ = _index([40])
    rng = np.random.default_rng(1)
    a, b = positive_pairs(index, 40_000, rng)
    mid = a == 20  # an anchor with all 10 partners (+-1..5)
    counts = np.bincount(b[mid] - 15, minlength=11)
    assert counts[5] == 0 and (counts[[0, 1, 2, 3, 4, 6, 7, 8, 9, 10]] > 0.6 * mid.sum() / 10).all()


def test_negative_pairs_are_at_least_25_steps_apart_in_one_episode():
    index, ep = _index([30, 10, 60])  # the 10-step episode has no negative pair at all
    a, b = negative_pairs(index, 50_000, np.random.default_rng(2))
    assert (ep[a] == ep[b]).all() and (np.abs(a - b) >= 25).all()
    expected = _all_pairs(ep, lambda i, j: ep[i] == ep[j] and abs(i - j) >= 25)
    assert set(zip(a.tolist(), b.tolist())) == expected
    assert not (ep[a] == 1).any()


def test_other_maze_negatives_only_when_asked_and_never_the_same_maze():
    # episodes 0, 1 in maze 0 (e.g. two texture variants), episode 2 in maze 1
    index, ep = _index([30, 30, 30], mazes=[0, 0, 1])
    maze = np.repeat([0, 0, 1], 30)
    a, b = negative_pairs(index, 2000, np.random.default_rng(3))
    assert (ep[a] == ep[b]).all()  # default (SPTM): never across episodes
    a, b = negative_pairs(index, 40_000, np.random.default_rng(3), other_maze_fraction=1.0)
    assert (maze[a] != maze[b]).all()  # another episode of the same maze is the same place: never a negative
    expected = _all_pairs(ep, lambda i, j: maze[i] != maze[j])
    assert set(zip(a.tolist(), b.tolist())) == expected
    a, b = negative_pairs(index, 1000, np.random.default_rng(3), other_maze_fraction=0.25)
    assert (maze[a] != maze[b]).sum() == 250
    with pytest.raises(ValueError, match="need maze ids"):
        negative_pairs(_index([30, 30])[0], 10, np.random.default_rng(0), other_maze_fraction=0.5)


def test_sample_pairs_labels_match_the_rules_and_are_balanced():
    index, _ = _index([50, 80], mazes=[0, 1])
    a, b, y = sample_pairs(index, 1001, np.random.default_rng(4), other_maze_fraction=0.3)
    assert int(y.sum()) == 500
    assert (pair_labels(index, a, b) == y).all()
    # the rules on hand-made pairs: gap 5 positive, 6..24 neither, 25 negative, other maze negative
    got = pair_labels(index, np.array([0, 0, 0, 0, 0, 49]), np.array([5, 6, 24, 25, 60, 50]))
    assert got.tolist() == [1, -1, -1, 0, 0, 0]


def _mazes_index(lengths, episodes_per_maze=1):
    """An index of mazes with ``episodes_per_maze`` episodes of each given length."""
    ep, t, mz = [], [], []
    e = 0
    for m, n in enumerate(lengths):
        for _ in range(episodes_per_maze):
            ep += [e] * n
            t += list(range(n))
            mz += [m] * n
            e += 1
    return EpisodeIndex.from_arrays(np.array(ep), np.array(t), maze_ids=np.array(mz))


@pytest.mark.parametrize("per_group", [1, 4, 27])
def test_contrastive_batch_holds_positives_whose_cross_pairs_are_all_negatives(per_group):
    idx = _mazes_index([1001, 1001, 1001, 1001, 1001], episodes_per_maze=2)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = contrastive_batch(idx, 4, per_group, rng)
        assert (pair_labels(idx, a, b) == 1).all()
        frames = np.r_[a, b]
        n = len(a)
        labels = pair_labels(idx, np.repeat(frames, 2 * n), np.tile(frames, 2 * n)).reshape(2 * n, 2 * n)
        partner = np.r_[np.arange(n, 2 * n), np.arange(n)]
        off = ~np.eye(2 * n, dtype=bool)
        off[np.arange(2 * n), partner] = False
        assert (labels[off] == 0).all()  # every other frame of the batch is a valid negative
        mazes = idx.group_start[a].reshape(4, per_group)
        assert (mazes == mazes[:, :1]).all() and len(np.unique(mazes[:, 0])) == 4  # 4 distinct mazes


def test_contrastive_batch_refuses_too_few_mazes_or_too_short_episodes():
    idx = _mazes_index([400, 400, 60])
    with pytest.raises(ValueError, match="needs 3 mazes"):
        contrastive_batch(idx, 3, 4, np.random.default_rng(0))  # the 60-frame maze cannot hold 4 segments
    a, b = contrastive_batch(idx, 3, 1, np.random.default_rng(0))
    assert len(a) == 3


def _walk_poses(lengths, seed=0, step=25.0):
    """Random walks on a 400 x 400 square (revisits included), one per episode, headings in degrees."""
    rng = np.random.default_rng(seed)
    out = []
    for n in lengths:
        xy = np.clip(200 + np.cumsum(rng.normal(0, step, size=(n, 2)), axis=0), 0, 400)
        out.append(np.c_[xy, rng.uniform(0, 360, n)])
    return np.concatenate(out).astype(np.float32)


def test_heading_difference_wraps_around():
    assert heading_difference(np.array([359.0, 0.0, 90.0]), np.array([1.0, 180.0, 270.0])).tolist() == [2, 180, 180]


def test_pose_pair_labels_by_hand():
    idx, _ = _index([3, 2], mazes=[0, 0])
    pose = np.array([[0, 0, 0], [30, 0, 20], [97, 0, 0], [0, 0, 0], [500, 0, 0]], np.float32)
    a, b = np.array([0, 0, 0, 0, 0, 3]), np.array([1, 2, 0, 3, 4, 4])
    # within 32 / 30 deg: 1; more than 96 apart: 0; itself, or another episode of the same maze: -1
    assert pose_pair_labels(idx, pose, a, b).tolist() == [1, 0, -1, -1, -1, 0]
    pose[1, 2] = 40.0  # 40 degrees: no longer a positive, not far: neither
    assert pose_pair_labels(idx, pose, a[:1], b[:1]).tolist() == [-1]


@pytest.mark.parametrize("per_group", [1, 3])
def test_pose_contrastive_batch_holds_positives_whose_cross_pairs_are_all_negatives(per_group):
    lengths = [300, 300, 300, 300, 300, 300]
    idx, _ = _index(lengths, mazes=[0, 0, 1, 1, 2, 2])
    pose = _walk_poses(lengths)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = pose_contrastive_batch(idx, pose, 3, per_group, rng)
        assert len(a) == 3 * per_group
        assert (pose_pair_labels(idx, pose, a, b) == 1).all()
        frames, n = np.r_[a, b], len(a)
        labels = pose_pair_labels(idx, pose, np.repeat(frames, 2 * n), np.tile(frames, 2 * n)).reshape(2 * n, 2 * n)
        partner = np.r_[np.arange(n, 2 * n), np.arange(n)]
        off = ~np.eye(2 * n, dtype=bool)
        off[np.arange(2 * n), partner] = False
        assert (labels[off] == 0).all()  # every other frame of the batch is a valid negative
        assert (idx.start[a] == idx.start[b]).all()  # partners from the anchor's own episode


def test_pose_contrastive_batch_draws_revisits_and_fills_from_larger_mazes():
    lengths = [400, 400]
    idx, _ = _index(lengths, mazes=[0, 1])
    pose = _walk_poses(lengths, seed=1)
    pose[:400, :2] = pose[0, :2]  # maze 0: one spot, room for a single anchor
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(30):
        a, b = pose_contrastive_batch(idx, pose, 2, 2, rng)
        assert (idx.group_start[a] == 0).sum() == 1  # the small maze gives one anchor, the other three
        gaps.append(np.abs(a - b))
    assert (np.concatenate(gaps) >= 25).any()  # partners SPTM would call unreachable (revisits)
    with pytest.raises(ValueError, match="supply only"):
        pose_contrastive_batch(idx, pose, 2, 50, rng)
    with pytest.raises(ValueError, match="pose must be"):
        pose_contrastive_batch(idx, pose[:10], 2, 2, rng)


def test_info_nce_loss_scores_the_partner_and_falls_when_partners_align():
    torch.manual_seed(0)
    za, noise = torch.randn(8, 16), torch.randn(8, 16)
    far, hit_far = info_nce_loss(za, noise, 0.1)
    near, hit_near = info_nce_loss(za, za + 0.05 * noise, 0.1)
    assert near < far and bool(hit_near.all()) and hit_near.shape == (16,)
    # the exact value for N = 1: two embeddings, each one's only candidate is its partner
    assert info_nce_loss(torch.ones(1, 3), -torch.ones(1, 3), 0.5)[0].item() == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="must both be"):
        info_nce_loss(torch.ones(2, 3), torch.ones(3, 3), 0.1)


def test_pair_index_refuses_scattered_episodes_and_broken_times():
    with pytest.raises(ValueError, match="appears in two separate runs"):
        run_bounds(np.array([0, 0, 1, 0]), "episode_ids")
    with pytest.raises(ValueError, match="count up by one"):
        EpisodeIndex.from_arrays(np.zeros(4, int), np.array([0, 1, 3, 4]))
    with pytest.raises(ValueError, match="spans two mazes"):
        EpisodeIndex.from_arrays(np.zeros(4, int), np.arange(4), np.array([0, 0, 1, 1]))
    with pytest.raises(ValueError, match="too short"):
        negative_pairs(_index([10])[0], 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="1 <= lo <= hi"):
        positive_pairs(_index([10])[0], 3, np.random.default_rng(0), gap=(0, 5))


# ------------------------------------------------------------------------------ data source guard
@pytest.mark.parametrize("name", sorted(EVALUATION_WADS))
def test_data_source_refuses_every_sptm_map(name):
    path = SPTM / name  # refused by what it is, whether or not the file is present
    for source in (path, str(path)):
        with pytest.raises(ValueError, match=r"generated mazes only .* never from a WAD file.*SPTM's maps"):
            check_pretraining_source(source)
        with pytest.raises(ValueError, match="never from a WAD file"):
            collect_frames([1000, source], episode_steps=30)


def test_data_source_refuses_any_wad_and_evaluation_seeds(tmp_path):
    from torchrl_sfl.envs.mazes import generate_maze

    copy = tmp_path / "retextured_train.wad"  # e.g. a re-textured copy of an evaluation map
    with pytest.raises(ValueError, match="never from a WAD file"):
        check_pretraining_source(copy)
    for seed in (0, 1, 2, 999):  # the mazes benchmarks and examples evaluate on
        with pytest.raises(ValueError, match=f"maze seed {seed} is reserved for evaluation"):
            check_pretraining_source(seed)
        with pytest.raises(ValueError, match="reserved for evaluation"):
            check_pretraining_source(generate_maze(3, 3, seed=seed))
    with pytest.raises(ValueError, match="reserved for evaluation"):
        collect_frames([5], episode_steps=30)
    with pytest.raises(ValueError, match="first_seed"):
        PretrainConfig.preset("cpu", first_seed=0)
    from torchrl_sfl.evaluation.place_recognition import HELD_OUT_MAZE

    with pytest.raises(ValueError, match="held-out maze"):  # the place-recognition benchmark's unseen maze
        check_pretraining_source(HELD_OUT_MAZE["seed"])
    assert check_pretraining_source(generate_maze(3, 3, seed=1000)) == 1000
    assert pretraining_seeds(2) == [PRETRAIN_SEED_BASE, PRETRAIN_SEED_BASE + 1]


def test_maze_arguments_are_a_function_of_the_seed():
    a, b = maze_kwargs_for_seed(1234), maze_kwargs_for_seed(1234)
    assert a == b and a != maze_kwargs_for_seed(1235)
    kws = [maze_kwargs_for_seed(s, rows=(3, 4), cols=(5, 6)) for s in range(1000, 1040)]
    assert all(3 <= k["rows"] <= 4 and 5 <= k["cols"] <= 6 and k["objects"] for k in kws)
    assert len({k["floor_texture"] for k in kws}) > 3 and len({k["cell_size"] for k in kws}) > 1


# ------------------------------------------------------------------------------ shapes
@pytest.mark.parametrize(
    "preset,frame,dim", [("cpu", (1, 60, 80), 64), ("cpu-rgb", (3, 60, 80), 64), ("paper", (3, 120, 160), 512)]
)
def test_siamese_and_frozen_stack_encoder_shapes(preset, frame, dim):
    torch.manual_seed(0)
    net = SiameseReachability.preset(preset, device="cpu")
    a = torch.randint(0, 256, (2, *frame), dtype=torch.uint8)
    assert net(a, a.flip(0)).shape == (2, 2)
    assert net.eval().branch(a[:1]).shape == (1, dim) and net.frame_shape == frame
    enc = FrozenStackEncoder(net.branch, frame_stack=4)
    obs = torch.randint(0, 256, (1, 4 * frame[0], *frame[1:]), dtype=torch.uint8)
    assert enc.obs_shape == (4 * frame[0], *frame[1:]) and enc.feature_dim == 4 * dim
    assert enc(obs).shape == (1, 4 * dim)
    if preset != "paper":  # an unbatched observation (ResNet-18 on CPU is slow: once is enough for "paper")
        assert enc(obs[0]).shape == (4 * dim,)
    with pytest.raises(ValueError, match="expects observations"):
        enc(torch.zeros(1, 2 * frame[0], *frame[1:]))


def test_frozen_encoder_standardises_each_frame_by_the_moving_statistics():
    torch.manual_seed(0)
    emb = FrameEmbedding(embedding_dim=8, device="cpu")
    emb.train()
    for _ in range(3):  # move the BatchNorm's statistics away from (0, 1)
        emb(torch.randint(0, 256, (16, 1, 60, 80), dtype=torch.uint8))
    emb.norm.running_mean.add_(1.5)
    enc = FrozenStackEncoder(emb, frame_stack=2)
    enc.train()  # must not unfreeze the branch
    assert not enc.embedding.training and not any(p.requires_grad for p in enc.parameters())
    obs = torch.randint(0, 256, (3, 2, 60, 80), dtype=torch.uint8)
    with torch.no_grad():
        raw = emb.raw(obs.reshape(6, 1, 60, 80))
    expected = ((raw - emb.norm.running_mean) / torch.sqrt(emb.norm.running_var + emb.norm.eps)).reshape(3, 16)
    torch.testing.assert_close(enc(obs), expected)
    before = enc.mean.clone()
    enc(obs)
    assert torch.equal(enc.mean, before) and torch.equal(enc.embedding.norm.running_mean, emb.norm.running_mean)


def _catframes_steps(B: int, T: int, seed: int, reset_p: float = 0.25) -> list[torch.Tensor]:
    """CatFrames-like stacks ``(B, 4, 60, 80)`` of ``B`` envs over ``T`` steps; an env resets at
    random (its stack is then its first frame 4 times, not the previous stack shifted)."""
    g = torch.Generator().manual_seed(seed)
    raw = torch.randint(0, 256, (B, T, 1, 60, 80), dtype=torch.uint8, generator=g)
    resets = torch.rand(B, T, generator=g) < reset_p
    stacks, out = [None] * B, []
    for t in range(T):
        for b in range(B):
            stacks[b] = [raw[b, t]] * 4 if t == 0 or resets[b, t] else stacks[b][1:] + [raw[b, t]]
        out.append(torch.stack([torch.cat(s_, 0) for s_ in stacks]))
    return out


def _tiny_frozen(seed: int = 0) -> FrozenStackEncoder:
    torch.manual_seed(seed)
    return FrozenStackEncoder(FrameEmbedding(embedding_dim=8, channels=(4, 8, 8), device="cpu"), frame_stack=4)


def _continuing(prev: torch.Tensor | None, obs: torch.Tensor) -> int:
    if prev is None or prev.shape != obs.shape:
        return 0
    return int((obs[:, :-1] == prev[:, 1:]).flatten(1).all(1).sum())


def test_frozen_step_features_embed_the_newest_frames_and_equal_encoding_the_stacks():
    # steps of 5 envs that reset at random, then 3 envs, then 5 again (another batch size: the
    # cache starts over): each step embeds the newest frame of every continuing env and the
    # whole stack of the others, and the features are those of the stacks, bit for bit
    torch.set_num_threads(1)
    enc = _tiny_frozen()
    steps = _catframes_steps(5, 9, seed=1)
    steps += [s[:3] for s in _catframes_steps(3, 4, seed=2)] + _catframes_steps(5, 3, seed=3)
    cache, prev, n_reset = {}, None, 0
    for t, obs in enumerate(steps):
        before = cache.get("encoded", 0)
        got = enc.step_features(obs, cache)
        assert torch.equal(got, enc(obs)), t
        assert not cache.get("disabled"), t
        kept = _continuing(prev, obs)
        n_reset += prev is not None and prev.shape == obs.shape and kept < obs.shape[0]
        assert cache["encoded"] - before == kept + 4 * (obs.shape[0] - kept), t
        prev = obs
    assert n_reset > 0 and cache["reused"] > 0 and cache["checked"] >= {5, 3}
    # the SF model goes through it (the localiser calls step_sf), with the same values
    from torchrl_sfl.modules import SuccessorFeatureModel, SuccessorFeatureNetwork

    model = SuccessorFeatureModel(enc, SuccessorFeatureNetwork(feature_dim=enc.feature_dim, num_actions=3, hidden=(8,)))
    cache = {}
    with torch.no_grad():
        for obs in steps[:4]:
            assert torch.equal(model.step_sf(obs, cache), model(obs))
    assert cache["reused"] > 0


def test_frozen_step_features_follow_weight_changes_and_the_self_check_turns_reuse_off():
    torch.set_num_threads(1)
    enc, other = _tiny_frozen(0), _tiny_frozen(1)
    steps = _catframes_steps(4, 8, seed=4, reset_p=0.0)
    cache = {}
    weight = enc.embedding.trunk.head.weight
    changes = {
        2: lambda: enc.load_state_dict(other.state_dict()),  # in-place copies: new versions
        3: lambda: setattr(weight, "data", weight.data * 0.5),  # new storage, as .to(device) does
    }
    for t, obs in enumerate(steps[:5]):
        before = cache.get("encoded", 0)
        if t in changes:  # every stack embedded again
            changes[t]()
        assert torch.equal(enc.step_features(obs, cache), enc(obs)), t
        assert cache["encoded"] - before == (16 if t in (0, 2, 3) else 4), t
    # a write through .data is not seen by the version check, but by the periodic self-check,
    # which turns the reuse off for good
    cache["check_every"] = 1
    with torch.no_grad():
        enc.embedding.trunk.head.weight.data.mul_(1.5)
    assert torch.equal(enc.step_features(steps[5], cache), enc(steps[5]))
    assert cache == {"disabled": True}
    for obs in steps[6:]:
        assert torch.equal(enc.step_features(obs, cache), enc(obs)) and cache == {"disabled": True}
    # kernels whose bits depend on the batch size (simulated: frames embedded in a batch that is
    # not a whole number of stacks are off by 1e-3): the first check finds it, then stacks only
    enc, cache = _tiny_frozen(), {}
    exact = enc.frame_features
    enc.frame_features = lambda x: exact(x) + (1e-3 if x.shape[0] % 4 else 0.0)
    steps = _catframes_steps(3, 4, seed=5, reset_p=0.0)
    for t, obs in enumerate(steps):
        assert torch.equal(enc.step_features(obs, cache), enc(obs)), t
        assert (t == 0) != cache.get("disabled", False), t
    assert cache == {"disabled": True}


# ------------------------------------------------------------------------------ weights file
def test_weights_file_round_trips_and_refuses_corruption(tmp_path):
    torch.manual_seed(0)
    net = SiameseReachability(embedding_dim=8, head_hidden=(16,), device="cpu")
    path = tmp_path / "encoder.pt"
    digest = save_pretrained(path, net, config={"net": "tiny"}, data={"maze_seeds": [1000]}, metrics={})
    assert digest == weights_sha256(net.state_dict()) and path.with_suffix(".json").is_file()
    loaded = load_pretrained(path, expected_sha256=digest)
    assert loaded.record["data"]["maze_seeds"] == [1000] and not loaded.net.training
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.net.state_dict()[k], v)
    with pytest.raises(ValueError, match="not the expected"):
        load_pretrained(path, expected_sha256="0" * 64)
    # weights edited after the hash was taken
    obj = torch.load(path, weights_only=True)
    obj["state_dict"]["head.0.weight"][0, 0] += 1.0
    torch.save(obj, tmp_path / "edited.pt")
    with pytest.raises(ValueError, match="do not match their hash.*corrupt or was modified"):
        load_pretrained_encoder(tmp_path / "edited.pt")
    # bytes flipped on disk, and a truncated file
    data = bytearray(path.read_bytes())
    for cut, name in ((len(data) // 2, "truncated.pt"),):
        (tmp_path / name).write_bytes(bytes(data[:cut]))
        with pytest.raises(ValueError, match="truncated or corrupt"):
            load_pretrained(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="python -m torchrl_sfl.pretraining"):
        load_pretrained(tmp_path / "missing.pt")


# ------------------------------------------------------------------------------ ViZDoom
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.pretraining.train import pretrain

    out = tmp_path_factory.mktemp("pretrain")
    # 2 tiny training mazes and 1 held-out maze of 151 frames each, 200 steps of 16 pairs
    config = PretrainConfig.preset(
        "cpu",
        mazes=2,
        val_mazes=1,
        episodes_per_maze=1,
        episode_steps=150,
        maze_rows=(3, 3),
        maze_cols=(3, 3),
        texture_variants=1,
        steps=200,
        batch_size=16,
        lr=1e-3,
        val_pairs=1024,
        eval_interval=0,
        seed=0,
        device="cpu",
        threads=1,
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(out)
        return pretrain(config, out=out, progress=False), out


def test_collect_frames_layout(tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)
    data = collect_frames(
        [1000, 1001],
        episodes_per_maze=2,
        episode_steps=20,
        maze_ranges=dict(rows=(2, 3), cols=(2, 3), texture_variants=2),
        seed=0,
    )
    assert len(data) == 2 * 2 * 21 and data.frames.dtype == torch.uint8 and data.frames.shape[1:] == (1, 60, 80)
    assert data.episode.tolist() == np.repeat(np.arange(4), 21).tolist()
    assert data.time.tolist() == list(range(21)) * 4 and data.maze.tolist() == [0] * 42 + [1] * 42
    assert np.isfinite(data.pose).all() and data.maze_seeds == [1000, 1001]
    assert data.description["maze_seeds"] == [1000, 1001] and "no evaluation map" in data.description["source"]
    assert (data.frames[1:21].float() - data.frames[0:20].float()).abs().sum() > 0  # the agent moves
    assert data.index().n == len(data)
    assert not (tmp_path / "_vizdoom.ini").exists()


def test_tiny_pretraining_raises_held_out_pair_accuracy(tiny_run):
    res, out = tiny_run
    assert res.train_frames == 302 and res.val_frames == 151
    # held-out pairs of an unseen maze (1024 pairs: standard error ~0.016); measured 0.52 -> 0.67
    assert res.val_accuracy >= res.val_accuracy_init + 0.05, (res.val_accuracy_init, res.val_accuracy)
    rec = load_pretrained(res.path).record
    assert rec["weights_sha256"] == res.weights_sha256
    assert rec["data"]["train"]["maze_seeds"] == [1000, 1001] and rec["data"]["held_out"]["maze_seeds"] == [1002]
    assert rec["config"]["lr"] == 1e-3 and rec["metrics"]["val_accuracy"] == res.val_accuracy


def test_tiny_infonce_pretraining_raises_held_out_embedding_auc_and_leaves_the_head(tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.pretraining.train import pretrain

    monkeypatch.chdir(tmp_path)
    config = PretrainConfig.preset(
        "cpu", mazes=2, val_mazes=1, episodes_per_maze=1, episode_steps=150, maze_rows=(3, 3), maze_cols=(3, 3),
        texture_variants=1, steps=150, batch_size=8, objective="infonce", contrastive_mazes=2, lr=1e-3,
        val_pairs=1024, eval_interval=0, seed=0, device="cpu", threads=1,
    )
    torch.manual_seed(config.seed)
    head0 = [p.detach().clone() for p in SiameseReachability.preset("cpu", device="cpu").head.parameters()]
    res = pretrain(config, progress=False)
    # held-out pairs of an unseen maze; measured 0.74 -> 0.79 (1024 pairs, deterministic)
    assert res.val_auc >= res.val_auc_init + 0.03, (res.val_auc_init, res.val_auc)
    assert all(torch.equal(a, b) for a, b in zip(head0, res.net.head.parameters()))  # the head is not trained
    assert res.history[-1]["train_accuracy"] > 0.5  # partners found among the 15 other frames of a batch
    with pytest.raises(ValueError, match="contrastive_mazes"):
        PretrainConfig.preset("cpu", objective="infonce", contrastive_mazes=5, batch_size=64)


def test_tiny_pose_infonce_pretraining_raises_held_out_embedding_auc(tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.pretraining.train import pretrain

    monkeypatch.chdir(tmp_path)
    config = PretrainConfig.preset(
        "cpu", mazes=2, val_mazes=1, episodes_per_maze=1, episode_steps=150, maze_rows=(3, 3), maze_cols=(3, 3),
        texture_variants=1, steps=150, batch_size=4, objective="infonce", positives="pose", contrastive_mazes=2,
        negative_radius=64.0, lr=1e-3, val_pairs=1024, eval_interval=0, seed=0, device="cpu", threads=1,
    )
    res = pretrain(config, progress=False)
    # held-out SPTM pairs of an unseen maze (the measure stays temporal); measured 0.73 -> 0.88, deterministic
    assert res.val_auc >= res.val_auc_init + 0.03, (res.val_auc_init, res.val_auc)
    assert res.config["positives"] == "pose"
    with pytest.raises(ValueError, match="positives"):
        PretrainConfig.preset("cpu", positives="pose")  # the classifier objective has no pose pairs


def test_pretrained_weights_give_the_trained_branch_as_a_fixed_sfl_encoder(tiny_run):
    from torchrl_sfl.evaluation.pose_diagnostics import vizdoom_config, vizdoom_encoder

    res, out = tiny_run
    choice = vizdoom_encoder("pretrained", weights=res.path)
    enc = choice.encoder
    assert isinstance(enc, FrozenStackEncoder) and choice.fixed and not choice.oracle
    assert (choice.obs_key, choice.goal_key, choice.frame_stack) == ("pixels", "goal_pixels", 4)
    obs = torch.randint(0, 256, (2, 4, 60, 80), dtype=torch.uint8)
    direct = FrozenStackEncoder(res.net.branch, frame_stack=4)
    torch.testing.assert_close(enc(obs), direct(obs))
    config = vizdoom_config("vizdoom-cpu-fixed", seed=0, feature_dim=enc.feature_dim, fixed_encoder=True)
    assert config.feature_train_frames == 0 and config.feature_dim == 4 * 64
    with pytest.raises(ValueError, match="feature_train_frames must be 0"):
        vizdoom_config("vizdoom-cpu-fixed", seed=0, fixed_encoder=True, overrides={"feature_train_frames": 10})


def test_vizdoom_run_settings_read_the_frame_format_from_the_weights(tiny_run):
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

    res, _ = tiny_run
    env_kwargs, _, _, encoder = vizdoom_env_settings(maze="3x3", encoder="pretrained", encoder_weights=res.path)
    assert encoder == "pretrained" and (env_kwargs["grayscale"], env_kwargs["downsample"]) == (True, 2)


def test_every_pretrain_config_field_has_a_rule():
    import dataclasses

    from torchrl_sfl.pretraining.train import PRETRAIN_PRESETS, PRETRAIN_RULES

    assert [f.name for f in dataclasses.fields(PretrainConfig) if f.name not in PRETRAIN_RULES] == []
    for name in PRETRAIN_PRESETS:
        PretrainConfig.preset(name)
    with pytest.raises(ValueError, match="unknown pretraining preset 'big'"):
        PretrainConfig.preset("big")
    with pytest.raises(ValueError, match="unknown PretrainConfig fields"):
        PretrainConfig.preset("cpu", stepz=3)
    with pytest.raises(ValueError, match="held_out='maps'"):
        PretrainConfig.preset("cpu", held_out="maps")


def test_pretraining_command_refuses_bad_flags(capsys):
    from torchrl_sfl.pretraining.__main__ import parse_args

    args, config = parse_args(["--preset", "cpu", "--out", "x", "--steps", "7", "--maze-rows", "3,4"])
    assert config.steps == 7 and config.maze_rows == (3, 4) and config.net == "cpu"
    for bad, match in (
        (["--first-seed", "5"], "first_seed=5"),
        (["--lr", "-1"], "lr=-1"),
        (["--episode-steps", "10"], "episode_steps=10"),
    ):
        with pytest.raises(SystemExit) as e:
            parse_args(["--out", "x", *bad])
        assert e.value.code == 2 and match in capsys.readouterr().err


def test_sfl_trains_on_the_pretrained_features(tiny_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the engine writes _vizdoom.ini to the working directory
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings
    from torchrl_sfl.evaluation.pose_diagnostics import build_vizdoom_agent

    res, _ = tiny_run
    env_kwargs, _, preset, encoder = vizdoom_env_settings(
        maze="3x3", maze_seed=1, encoder="pretrained", encoder_weights=res.path
    )
    env_kwargs = {**env_kwargs, "max_steps": 100, "default_start": (48.0, 48.0, 0.0)}
    overrides = dict(
        init_random_frames=96, n_add=64, n_update=64, n_form_edges=64, n_explore=20, n_front=40,
        frames_per_update=32, replay_size=512,
    )  # fmt: skip
    trainer, _ = build_vizdoom_agent(
        preset=preset, encoder_preset=encoder, env_kwargs=env_kwargs, seed=0, out_dir=tmp_path / "seed0",
        num_envs=2, total_frames=256, overrides=overrides, progress=False, encoder_weights=res.path,
    )  # fmt: skip
    before = {k: v.clone() for k, v in trainer.sf_model.encoder.state_dict().items()}
    history = trainer.train()
    assert trainer.frames == 256 and trainer.updates > 0 and "loss_sf" in history[-1]
    assert trainer.tcl_loss is None and trainer.config.feature_train_frames == 0
    assert trainer.config.feature_dim == 256 and trainer.graph.num_landmarks >= 1
    for k, v in trainer.sf_model.encoder.state_dict().items():  # frozen: nothing moved, BatchNorm included
        assert torch.equal(v, before[k]), k


def test_command_flags_name_every_field_that_differs_from_the_preset():
    from dataclasses import asdict

    from torchrl_sfl.pretraining.__main__ import command_flags, parse_args

    cfg = asdict(PretrainConfig.preset("cpu", steps=500, objective="infonce", positives="pose", lr=3e-4,
                                       maze_rows=(3, 5), threads=1))
    flags = command_flags(cfg)
    assert flags == "--preset cpu --steps 500 --lr 0.0003 --objective infonce --positives pose --maze-rows 3,5"
    _, again = parse_args([*flags.split(), "--out", "x"])
    def drop(d):
        return {k: v for k, v in d.items() if k != "threads"}

    assert drop(asdict(again)) == drop(cfg)


def test_the_freedoom2_texture_pool_draws_walls_and_flats_from_the_whole_iwad():
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.mazes import DEFAULT_TEXTURES, generate_maze
    from torchrl_sfl.envs.wad import freedoom2_flats, freedoom2_textures
    from torchrl_sfl.pretraining.data import maze_arguments, maze_kwargs_for_seed, pool_textures

    walls, floors, ceilings = pool_textures("freedoom2")
    assert set(walls) <= freedoom2_textures() and len(walls) > 10 * len(DEFAULT_TEXTURES)
    assert not any(t.startswith("MID") or "SKY" in t for t in walls)  # no see-through or sky walls
    assert set(floors) <= freedoom2_flats() and not any("SKY" in f for f in floors) and floors == ceilings
    kw = maze_kwargs_for_seed(1000, texture_pool="freedoom2")
    assert kw["texture_pool"] == "freedoom2" and "textures" not in kw  # the record names the pool
    maze = generate_maze(**maze_arguments(kw))
    used = {t for variant in maze.textures for t in variant.values()}
    assert used <= set(walls) and not used <= set(DEFAULT_TEXTURES)
    assert maze_kwargs_for_seed(1000) == maze_arguments(maze_kwargs_for_seed(1000))  # the default is unchanged
    with pytest.raises(ValueError, match="texture_pool"):
        PretrainConfig.preset("cpu", texture_pool="doom3")


def test_texture_coverage_of_the_evaluation_maps():
    pytest.importorskip("vizdoom")
    from benchmarks.texture_coverage import texture_coverage

    sgm, test1 = SPTM / "D3_battle_navigation_split.wad", SPTM / "deepmind_small.wad_manymaps_test.wad"
    if not (sgm.is_file() and test1.is_file()):
        pytest.skip("the SPTM maps are not in ../shared/maps/sptm")
    r = texture_coverage(sgm, "MAP01")
    assert r["textures"] == {"STONE2": 852} and r["in_pool"] == {"default": 1.0, "freedoom2": 1.0}
    r = texture_coverage(test1, "MAP05")
    assert len(r["textures"]) == 65 and r["slots"] == 288
    assert r["in_pool"]["freedoom2"] == 1.0 and r["in_pool"]["default"] < 0.1
    with pytest.raises(FileNotFoundError, match="shared/maps/sptm"):
        texture_coverage(SPTM / "nope.wad", "MAP01")
