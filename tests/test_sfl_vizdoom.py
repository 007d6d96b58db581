"""SFL on ViZDoom: learned per-frame encoder, median localisation, end-to-end agent."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_sfl.landmarks.graph import LandmarkGraph
from torchrl_sfl.modules.vizdoom_encoder import VIZDOOM_ENCODER_PRESETS, ViZDoomEncoder
from torchrl_sfl.objectives.contrastive import TimeContrastiveLoss, sample_triplet_indices
from torchrl_sfl.transforms.landmark import LandmarkGraphTransform

ROOT = Path(__file__).resolve().parents[1]
SPTM = ROOT.parent / "shared" / "maps" / "sptm"


def _example(argv: list[str]) -> dict:
    """``python examples/sfl_vizdoom.py argv`` as a user runs it; its ``summary.json``."""
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), *argv],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((Path(argv[argv.index("--out") + 1]) / "summary.json").read_text())


def _stacked_env(**kwargs):
    """The example's env: 4-frame stack, goal frame stacked 4 times, no InitTracker."""
    from torchrl_sfl.envs.vizdoom import make_vizdoom_env

    return make_vizdoom_env(init_tracker=False, **kwargs)


# ------------------------------------------------------------------------------ encoder
def test_encoder_shapes_norm_and_per_frame_sharing():
    torch.manual_seed(0)
    enc = ViZDoomEncoder.preset("cpu")
    assert enc.feature_dim == 128 and enc.obs_shape == (4, 60, 80)
    x = torch.randint(0, 256, (3, 4, 60, 80), dtype=torch.uint8)
    f = enc(x)
    assert f.shape == (3, 128)
    torch.testing.assert_close(f.norm(dim=-1), torch.full((3,), 10.0))
    # the same frame network on every frame, features concatenated in stack order
    raw = ViZDoomEncoder.preset("cpu", out_norm=None)
    raw.load_state_dict(enc.state_dict())
    per = raw.frame_features(x.reshape(12, 1, 60, 80)).reshape(3, 4, 32)
    torch.testing.assert_close(raw(x).reshape(3, 4, 32), per)
    swapped = x[:, [1, 0, 2, 3]]
    torch.testing.assert_close(raw(swapped).reshape(3, 4, 32), per[:, [1, 0, 2, 3]])
    # batch dims are kept
    assert enc(x.reshape(3, 1, 4, 60, 80)).shape == (3, 1, 128)


def _overlapping_slices(B: int, L: int, seed: int = 0) -> torch.Tensor:
    """``(B, L, 4, 60, 80)`` slices of CatFrames-like stacks: stack t + 1 is stack t shifted by a frame."""
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (B, L + 3, 1, 60, 80), dtype=torch.uint8, generator=gen)
    return torch.stack([frames[:, t : t + 4].flatten(2, 3) for t in range(L)], 1)


def test_slice_features_encode_each_frame_once_and_equal_encoding_the_stacks():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    enc = ViZDoomEncoder.preset("cpu")
    seen = []
    enc.trunk.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    B, L = 3, 9
    slices = _overlapping_slices(B, L)
    with torch.no_grad():
        ref = enc(slices.flatten(0, 1))
        seen.clear()
        got = enc.slice_features(slices)
        assert seen == [B * (L + 3)]  # 36 distinct frames instead of 4 x 27
        # the same bits: each frame's features do not depend on the batch that computes them
        assert torch.equal(got, ref)
        index = torch.tensor([0, 4, 5, 13, 26])
        seen.clear()
        assert torch.equal(enc.slice_features(slices, index), ref[index])
        assert seen == [9 + 4 + 4]  # stacks 0, 4 and 5 of slice 0 hold frames 0..8; 13 and 26 four each
        # stacks that do not overlap (another slice's stack swapped in) are encoded as stacks
        mixed = slices.clone()
        mixed[1, 4] = slices[2, 4]
        seen.clear()
        assert torch.equal(enc.slice_features(mixed), enc(mixed.flatten(0, 1)))
        assert seen[0] == 4 * B * L
    # a frame network whose output depends on the batch (BatchNorm in training mode) is not regrouped
    paper = ViZDoomEncoder.preset("paper")
    assert not paper.batch_independent() and paper.eval().batch_independent() and enc.batch_independent()
    enc.batch_independent = lambda: False
    seen.clear()
    with torch.no_grad():
        enc.slice_features(slices)
    assert seen == [4 * B * L]


def test_losses_encode_frame_stacks_once_with_the_same_values():
    # the SF loss encodes each distinct frame of its slices once: the same loss, bit for bit; the
    # time-contrastive loss too: the same loss, and its gradient up to rounding (a frame shared by
    # several stacks sums their gradients before the frame network's backward pass)
    from torchrl_sfl.modules import SuccessorFeatureModel, SuccessorFeatureNetwork
    from torchrl_sfl.objectives import SuccessorFeatureLoss

    torch.set_num_threads(1)
    torch.manual_seed(0)
    B, T = 4, 16
    enc = ViZDoomEncoder.preset("cpu")
    model = SuccessorFeatureModel(enc, SuccessorFeatureNetwork(feature_dim=128, num_actions=7, hidden=(32,)))
    slices = _overlapping_slices(B, T + 1, seed=1)
    td = TensorDict({"pixels": slices[:, :T], "action": torch.randint(0, 7, (B, T)),
                     "exploring": torch.ones(B, T, dtype=torch.bool),
                     "next": {"pixels": slices[:, 1:], "terminated": torch.zeros(B, T, 1, dtype=torch.bool)}}, [B, T])
    sf_loss = SuccessorFeatureLoss(model, gamma=0.95, n_steps=5)
    tcl = lambda: TimeContrastiveLoss(enc, triplets_per_slice=4, generator=torch.Generator().manual_seed(2))  # noqa: E731

    def run():
        model.zero_grad()
        sf = sf_loss(td)["loss_sf"]
        t = tcl()(td)["loss_tcl"]
        t.backward()
        return sf.detach(), t.detach(), [p.grad.clone() for p in enc.parameters()]

    sf_new, tcl_new, grads_new = run()
    enc.slice_features = None  # encode_slices then calls the encoder on the stacks
    sf_old, tcl_old, grads_old = run()
    assert torch.equal(sf_new, sf_old) and torch.equal(tcl_new, tcl_old)
    for a, b in zip(grads_new, grads_old):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_with_shared_features_same_features_gradient_up_to_rounding():
    # the trainer's shared pass (with gradient) over the T + 1 stacks of each slice
    from torchrl_sfl.agents.trainer import with_shared_features

    torch.set_num_threads(1)
    torch.manual_seed(0)
    B, T = 3, 12
    enc = ViZDoomEncoder.preset("cpu")
    slices = _overlapping_slices(B, T + 1, seed=6)
    td = TensorDict({"pixels": slices[:, :T], "next": {"pixels": slices[:, 1:]}}, [B, T])

    def run():
        enc.zero_grad()
        out = with_shared_features(td, enc)
        (out["features"].square().sum() + out["next", "features"].sin().sum()).backward()
        return out["features"].detach(), out["next", "features"].detach(), [p.grad.clone() for p in enc.parameters()]

    new = run()
    enc.slice_features = None
    old = run()
    assert torch.equal(new[0], old[0]) and torch.equal(new[1], old[1])
    assert torch.equal(new[0][:, 1:], new[1][:, :-1])
    # the gradients sum the same terms in another order: float32 rounding, relative to their size
    # (they reach hundreds to thousands here; a wrong gradient differs by O(1) of its norm)
    for a, b in zip(new[2], old[2]):
        assert (a - b).norm() <= 1e-5 * a.norm(), float((a - b).norm() / a.norm())


def test_step_features_reuse_the_previous_frames_and_equal_encoding_the_stacks():
    # CatFrames-like stacks of 5 envs that reset at random: each step encodes the newest frame of
    # every continuing env and the whole stack of the others; the features are those of the stacks
    torch.set_num_threads(1)
    torch.manual_seed(0)
    enc = ViZDoomEncoder.preset("cpu")
    B, T = 5, 12
    g = torch.Generator().manual_seed(1)
    raw = torch.randint(0, 256, (B, T, 1, 60, 80), dtype=torch.uint8, generator=g)
    resets = torch.rand(B, T, generator=g) < 0.2
    cache, stacks = {}, [None] * B
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)
    for t in range(T):
        for b in range(B):
            stacks[b] = [raw[b, t]] * 4 if t == 0 or resets[b, t] else stacks[b][1:] + [raw[b, t]]
        obs = torch.stack([torch.cat(s_, 0) for s_ in stacks])
        before = dict(cache)
        with torch.no_grad():
            got = enc.step_features(obs, cache)
            assert torch.equal(got, enc(obs)), t
        if t and t != 7:  # continuing envs: their newest frame only
            continuing = int((~resets[:, t]).sum())
            assert cache["encoded"] - before["encoded"] == continuing + 4 * (B - continuing), t
        if t == 6:  # a weight update: the next step encodes every stack again
            enc(obs).sum().backward()
            opt.step()
        if t == 7:
            assert cache["encoded"] - before["encoded"] == 4 * B
    assert not cache.get("disabled") and cache["reused"] > 0
    # with gradient, the stacks are encoded (nothing kept)
    assert torch.equal(enc.step_features(obs, {}), enc(obs))
    # the SF model and the localiser go through it; another model's forward is kept
    from torchrl_sfl.modules import SuccessorFeatureModel, SuccessorFeatureNetwork

    model = SuccessorFeatureModel(enc, SuccessorFeatureNetwork(feature_dim=128, num_actions=7, hidden=(16,)))
    with torch.no_grad():
        assert torch.equal(model.step_sf(obs, {}), model(obs))

    class Shifted(SuccessorFeatureModel):
        def forward(self, o):
            return super().forward(o) + 1.0

    with torch.no_grad():
        assert torch.equal(Shifted(enc, model.sf_net).step_sf(obs, {}), model(obs) + 1.0)


def _bn_encoder() -> ViZDoomEncoder:
    """The "cpu" encoder with a BatchNorm in front of its trunk (a batch-dependent frame network in training mode)."""
    torch.manual_seed(3)
    enc = ViZDoomEncoder.preset("cpu")
    enc.trunk = torch.nn.Sequential(torch.nn.BatchNorm2d(1), *enc.trunk)
    return enc


def test_slice_features_batchnorm_resets_and_fixed_encoders_are_exact():
    from torchrl_sfl.modules import OraclePoseEncoder, SuccessorFeatureModel, SuccessorFeatureNetwork
    from torchrl_sfl.objectives._common import encode_slices
    from torchrl_sfl.pretraining.encoder import FrameEmbedding, FrozenStackEncoder

    torch.set_num_threads(1)
    B, L = 2, 7
    slices = _overlapping_slices(B, L, seed=4)
    # BatchNorm in training mode: the stacks are encoded as before (same batch statistics, same
    # running statistics afterwards); in eval mode the frames are shared, with the same features
    train, ref = _bn_encoder().train(), _bn_encoder().train()
    got, want = train.slice_features(slices), ref(slices.flatten(0, 1))
    assert torch.equal(got, want)
    for a, b in zip(train.buffers(), ref.buffers()):
        assert torch.equal(a, b)
    train.eval(), ref.eval()
    with torch.no_grad():
        assert torch.equal(train.slice_features(slices), ref(slices.flatten(0, 1)))
    # an episode reset inside a slice (CatFrames repeats the first frame): no shift, stacks encoded
    enc = ViZDoomEncoder.preset("cpu")
    reset = slices.clone()
    reset[0, 3:] = reset[0, 3:, -1:].expand(-1, 4, -1, -1).clone()  # a stack [f, f, f, f], then more of it
    with torch.no_grad():
        assert torch.equal(enc.slice_features(reset), enc(reset.flatten(0, 1)))
        index = torch.tensor([1, 5, 9])
        assert torch.equal(enc.slice_features(reset, index), enc(reset.flatten(0, 1)[index]))
    # the frozen pretrained encoder and the oracle have no frame sharing in the learner: encoded as
    # given; in the policy step the oracle is called as given, the frozen encoder reuses frames
    # (FrozenStackEncoder.step_features, tests/test_pretraining.py) with the same values
    frozen = FrozenStackEncoder(FrameEmbedding(embedding_dim=4, device="cpu"), frame_stack=4)
    oracle = OraclePoseEncoder(torch.tensor([[0.0, 0.0], [40.0, 0.0]]), sigma=20.0)
    poses = torch.rand(B, L, 3) * 100
    with torch.no_grad():
        for e, x in ((frozen, slices), (oracle, poses)):
            assert torch.equal(encode_slices(e, x), e(x.flatten(0, 1)))
            assert torch.equal(encode_slices(e, x, torch.tensor([0, 3])), e(x.flatten(0, 1)[[0, 3]]))
            model = SuccessorFeatureModel(e, SuccessorFeatureNetwork(feature_dim=e(x[0, :1]).shape[-1], num_actions=3))
            cache = {}
            for t in range(3):
                assert torch.equal(model.step_sf(x[:, t], cache), model(x[:, t]))
            # (B = 2 envs: on a CPU whose kernels give other bits for so few rows the self-check turns it off)
            assert (cache.get("reused", 0) > 0 or cache.get("disabled")) if e is frozen else not cache


def test_step_features_follow_every_weight_change_and_batchnorm_mode():
    # a weight change, however written (load_state_dict, a collector's sync through .data, a buffer),
    # makes every stack be encoded again; BatchNorm in training mode is never regrouped
    torch.set_num_threads(1)
    enc = _bn_encoder().eval()
    B, T = 4, 8
    raw = torch.randint(0, 256, (B, T + 3, 1, 60, 80), dtype=torch.uint8, generator=torch.Generator().manual_seed(5))
    other = _bn_encoder()
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.01)
    changes = {
        2: lambda: enc.load_state_dict(other.state_dict()),
        3: lambda: [p.data.mul_(1.5) for p in enc.parameters()],
        4: lambda: enc.trunk[0].running_mean.data.add_(0.25),
        5: lambda: enc.train(),  # BatchNorm in training mode: the stacks, as forward
        6: lambda: enc.eval(),
    }
    cache = {}
    for t in range(T):
        obs = raw[:, t : t + 4].flatten(1, 2)
        if t in changes:
            changes[t]()
        before = cache.get("encoded", 0)
        with torch.no_grad():
            want = enc(obs) if t != 5 else None
            got = enc.step_features(obs, cache)
            if t == 5:  # (training mode: forward updated the running statistics; compare with a copy)
                assert cache.get("encoded", 0) == before
                continue
            assert torch.equal(got, want), t
        if t in changes or t in (0, 6):
            assert cache["encoded"] - before == 4 * B, t
        else:
            assert cache["encoded"] - before == B, t
    assert not cache.get("disabled")


def test_encoder_paper_preset_is_resnet18_2048():
    cfg = VIZDOOM_ENCODER_PRESETS["paper"]
    assert cfg["frame_channels"] == 3 and cfg["frame_size"] == (120, 160)
    enc = ViZDoomEncoder.preset("paper").eval()
    assert enc.feature_dim == 2048 and enc.obs_shape == (12, 120, 160)
    n_params = sum(p.numel() for p in enc.trunk.parameters())
    assert 11_000_000 < n_params < 11_300_000  # ResNet-18 without its classifier: 11.18M
    with torch.no_grad():
        assert enc(torch.zeros(1, 12, 120, 160, dtype=torch.uint8)).shape == (1, 2048)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(frame_stack=0), "frame_stack"),
        (dict(frame_channels=2), "frame_channels"),
        (dict(frame_size=(20, 80)), "frame_size"),
        (dict(arch="vit"), "arch"),
        (dict(per_frame_dim=0), "per_frame_dim"),
        (dict(out_norm=-1.0), "out_norm"),
    ],
)
def test_encoder_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ViZDoomEncoder(**kwargs)


def test_encoder_rejects_mismatched_frames():
    enc = ViZDoomEncoder.preset("cpu")
    with pytest.raises(ValueError, match="grayscale/downsample"):
        enc(torch.zeros(2, 12, 120, 160, dtype=torch.uint8))
    with pytest.raises(ValueError, match="unknown encoder preset"):
        ViZDoomEncoder.preset("huge")


def _synthetic_trajectory(T: int = 400, places: int = 40):
    """Frames of a slow walk over ``places`` textured places, each frame overlaid with a
    stronger independent random distractor: telling near from far frames needs learning
    to ignore the distractor."""
    g = torch.Generator().manual_seed(0)
    tex = torch.rand(places, 1, 6, 8, generator=g)
    place = (torch.arange(T) // 4) % places
    sig = F.interpolate(tex[place], size=(60, 80), mode="bilinear", align_corners=False)
    dis = F.interpolate(torch.rand(T, 1, 6, 8, generator=g), size=(60, 80), mode="bilinear", align_corners=False)
    frames = (70 * sig + 160 * dis).clamp(0, 255).to(torch.uint8)
    idx = (torch.arange(T)[:, None] + torch.arange(-3, 1)[None]).clamp_min(0)
    stacks = frames[idx].reshape(T, 4, 60, 80)  # CatFrames layout, oldest first
    return frames, stacks


def _triplet_accuracy(enc: ViZDoomEncoder, frames: torch.Tensor) -> float:
    """Fraction of (anchor, +-2-step positive, 10..15-step negative) triplets of single-frame
    stacks (no frames shared between stacks) with d(anchor, pos) < d(anchor, neg)."""
    with torch.no_grad():
        f = enc(frames.repeat(1, 4, 1, 1))
    a, p, n = sample_triplet_indices(frames.shape[0], 400, generator=torch.Generator().manual_seed(1))
    return float(((f[a] - f[p]).norm(dim=1) < (f[a] - f[n]).norm(dim=1)).float().mean())


def test_time_contrastive_training_separates_near_from_far_frames():
    torch.set_num_threads(1)
    frames, stacks = _synthetic_trajectory()
    torch.manual_seed(0)
    enc = ViZDoomEncoder.preset("cpu")
    before = _triplet_accuracy(enc, frames)
    loss = TimeContrastiveLoss(enc, triplets_per_slice=8, generator=torch.Generator().manual_seed(2))
    opt = torch.optim.Adam(enc.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(3)
    L = 32
    for _ in range(120):
        starts = torch.randint(0, stacks.shape[0] - L, (8,), generator=g)
        td = TensorDict({"pixels": stacks[starts[:, None] + torch.arange(L)]}, [8, L])
        out = loss(td)
        opt.zero_grad()
        out["loss_tcl"].backward()
        opt.step()
    after = _triplet_accuracy(enc, frames)
    assert before < 0.65, before  # the distractor hides the place from a random encoder
    assert after > 0.8, after
    assert after - before > 0.2


# ------------------------------------------------------------------ median localisation
def _reference_landmarks(S_seq, init_seq, W):
    """Plain-Python Algorithm-2 localisation with a lower-median window reset at episode starts."""
    out, hist = [], []
    for S, init in zip(S_seq, init_seq):
        if init:
            hist = []
        hist = (hist + [S])[-W:]
        med = []
        for j in range(len(S)):
            col = sorted(h[j] for h in hist)
            med.append(col[(len(col) - 1) // 2])
        out.append(max(range(len(S)), key=lambda j: med[j]))
    return out


def test_window_median_localisation_w8_resets_on_is_init():
    lm = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    graph = LandmarkGraph(capacity=4, obs_shape=(1,), sf_dim=3)
    graph.add(torch.zeros(3, 1, dtype=torch.uint8), lm)
    tr = LandmarkGraphTransform(graph, None, in_key="obs", window=8, delta_local=0.5)
    one = LandmarkGraphTransform(graph, None, in_key="obs", window=1, delta_local=0.5)
    g = torch.Generator().manual_seed(0)
    # 6 steps near landmark 0 with one outlier step at landmark 2, then near 1, a reset, near 2
    near = [0, 0, 0, 2, 0, 0, 1, 1, 1, 1, 1, 1, 2, 2, 0, 2, 2]
    init = [1] + [0] * 11 + [1] + [0] * 4
    S_seq, lw8, lw1 = [], [], []
    state = {}
    for k, i in zip(near, init):
        v = lm[k] * 0.9 + 0.1 * torch.rand(3, generator=g)
        v = v / v.norm()
        sf = v.expand(7, 3).reshape(1, 7, 3)  # psi(s, a) equal over 7 actions -> state SF v
        S_seq.append((lm @ v).tolist())
        td = TensorDict({"sf": sf, "is_init": torch.tensor([[bool(i)]]), **state}, [1])
        out = tr(td)
        lw8.append(int(out["landmark"]))
        state = {k2: out[k2] for k2 in ("sfs_history", "sfs_count", "landmark_last")}
        lw1.append(int(one(TensorDict({"sf": sf, "is_init": torch.tensor([[bool(i)]])}, [1]))["landmark"]))
    assert lw8 == _reference_landmarks(S_seq, init, 8)
    assert lw1 == near  # W=1 follows every step, outliers included
    assert lw8[3] == 0  # the single outlier step is voted down by the median
    assert lw8[6] == 0 and lw8[9] == 1  # the median switches after half the window moved on
    assert lw8[12] == 2  # is_init: the window restarts at the reset step, no memory of landmark 1
    assert int(out["sfs_count"]) == 5


# ------------------------------------------------------------------ end-to-end agent
def test_sfl_vizdoom_agent_runs_end_to_end_on_tiny_maze(tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from torchrl_sfl.agents import SFLConfig, build_sfl_modules
    from torchrl_sfl.evaluation import Evaluator, Task
    from torchrl_sfl.evaluation.pose_diagnostics import PoseDiagnosticsTrainer

    enc = ViZDoomEncoder.preset("cpu")
    cfg = SFLConfig.preset(
        "vizdoom-cpu-fixed", num_envs=2, frames_per_batch=32, total_frames=384, init_random_frames=96,
        n_add=64, n_update=64, n_form_edges=64, n_explore=20, n_front=40, frames_per_update=32,
        replay_size=512, seed=0,
    )
    sf_model, graph, train_policy, eval_policy = build_sfl_modules(
        cfg, encoder=enc, obs_shape=enc.obs_shape, num_actions=7
    )
    env_kwargs = dict(grayscale=True, downsample=2, maze_kwargs=dict(rows=3, cols=3, seed=1),
                      max_steps=100, default_start=(48.0, 48.0, 0.0))
    trainer = PoseDiagnosticsTrainer(
        cfg, env_fn=functools.partial(_stacked_env, seed=0, **env_kwargs), sf_model=sf_model, graph=graph,
        policy=train_policy, progress=False, checkpoint_path=tmp_path / "ckpt.pt",
    )
    enc_before = [p.detach().clone() for p in enc.parameters()]
    history = trainer.train()
    assert trainer.frames == 384 and len(history) == 12
    assert trainer.updates > 0 and "loss_tcl" in history[-1] and "loss_sf" in history[-1]
    # landmark SFs were refreshed with the final encoder at the last N_update
    torch.testing.assert_close(graph.sf[graph.valid], sf_model.state_sf(graph.obs[graph.valid]), atol=0.2, rtol=0)
    assert any((a != p).any() for a, p in zip(enc_before, enc.parameters()))  # features learned
    assert int(graph.num_landmarks) >= 1 and len(trainer.replay) == 384
    assert (tmp_path / "ckpt.pt").exists()
    # every landmark's true pose is known and lies inside the 3x3 maze (288 x 288 units)
    poses = trainer.landmark_pose[graph.valid]
    assert torch.isfinite(poses).all() and ((poses > 0) & (poses < 288)).all()
    from torchrl_sfl.envs.mazes import generate_maze

    diag = trainer.diagnostics(generate_maze(rows=3, cols=3, seed=1).geometry)
    assert 0.0 < diag["coverage_r96"] <= 1.0 and diag["landmarks_with_pose"] == int(graph.num_landmarks)
    # evaluation: one goal one cell away (48 units), the eval-mode policy within its budget
    eval_env = TransformedEnv(_stacked_env(seed=1, **env_kwargs), Compose(InitTracker(), eval_policy.make_primer()))
    res = Evaluator(eval_env, [Task(start=(48.0, 48.0, 0.0), goal=(144.0, 48.0, 0.0), budget=50)]).run(
        eval_policy, seed=0
    )
    eval_env.close()
    assert len(res.success[0]) == 1 and isinstance(res.success[0][0], bool)


def test_packed_evaluation_gives_each_vizdoom_env_its_own_pair(tmp_path, monkeypatch):
    # the example evaluates start-goal pairs side by side (SerialEnv, pack_tasks=True): every env
    # must get its own start and goal. With the no-op action, a pair succeeds after one step iff
    # its goal is at its start; a mix-up of starts or goals across envs would change the result.
    pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)
    from torchrl.envs import SerialEnv

    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv
    from torchrl_sfl.evaluation import Evaluator, Task

    kw = dict(grayscale=True, downsample=2, maze_kwargs=dict(rows=3, cols=3, seed=1), max_steps=100)
    a, b = (48.0, 48.0, 0.0), (240.0, 240.0, 0.0)
    tasks = [Task(start=a, goal=a, budget=1), Task(start=b, goal=a, budget=1),
             Task(start=b, goal=b, budget=1), Task(start=a, goal=b, budget=1), Task(start=b, goal=b, budget=1)]

    def noop(td):
        td.set("action", torch.zeros(td.batch_size, dtype=torch.int64))
        return td

    env = SerialEnv(2, functools.partial(_stacked_env, seed=0, **kw))
    res = Evaluator(env, tasks, pack_tasks=True, start_key=ViZDoomGoalEnv.start_key,
                    goal_key=ViZDoomGoalEnv.goal_key).run(noop, seed=0)
    env.close()
    assert res.success == [[True], [False], [True], [False], [True]]


def test_example_resumes_a_finished_run_with_its_training_stats(tmp_path, monkeypatch):
    # a second call on the same --out loads the finished checkpoint, trains no further and
    # reports the first call's training time, speed and pose diagnostics (not NaN / zero)
    pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)
    argv = ["--maze", "3x3", "--maze-seed", "1", "--frames", "256", "--pairs", "1", "--num-envs", "2",
            "--eval-envs", "2", "--out", str(tmp_path / "run"), "--no-progress",
            "--set", "init_random_frames=64", "--set", "n_add=64", "--set", "n_update=64",
            "--set", "n_form_edges=64", "--set", "frames_per_update=32", "--set", "replay_size=512"]
    summary = _example(argv)
    first = summary["runs"][0]
    # random actions are evaluated on the same tasks by default, and printed beside SFL
    assert set(summary["random_actions_mean"]) == set(summary["success_mean"])
    assert first["random_actions_success"] is not None
    seed_dir = tmp_path / "run" / "seed0"
    (seed_dir / "result.json").unlink()  # the checkpoint alone must carry the training figures
    assert (seed_dir / "checkpoint.pt").exists()
    assert first["env_steps"] == 256 and first["train_wall_s"] > 0 and first["landmarks_with_pose"] >= 1
    second = _example(argv)["runs"][0]
    for key in ("env_steps", "train_wall_s", "train_fps", "landmarks", "landmarks_with_pose", "coverage_r96",
                "loc_err_median", "last"):
        assert second[key] == first[key], key
    # another --num-envs is another run: refused by name before any engine starts
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), *argv[:9], "4", *argv[10:],
                           "--frames", "512"], capture_output=True, text=True)
    assert proc.returncode == 2 and "was trained with --num-envs 2, but this command asks --num-envs 4" in proc.stderr
    # --fresh starts over: a new training segment with a measured time, and a new log
    third = _example(argv + ["--fresh"])["runs"][0]
    assert third["env_steps"] == 256 and third["train_wall_s"] is not None and third["train_wall_s"] > 0
    log = seed_dir / "log" / "scalars" / "train" / "landmarks.csv"
    steps = [int(line.split(",")[0]) for line in log.read_text().split()]
    assert steps == list(range(32, 257, 32))  # 2 envs x 16 steps per batch


def test_fixed_start_env_resets_to_default_start(tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    monkeypatch.chdir(tmp_path)
    env = _stacked_env(grayscale=True, downsample=2, maze_kwargs=dict(rows=3, cols=3, seed=1),
                       default_start=(144.0, 48.0, 90.0))
    td = env.reset()
    assert td["pose"].tolist() == [144.0, 48.0, 90.0] and td["pixels"].shape == (4, 60, 80)
    # an explicit start still wins
    td = env.reset(TensorDict({"start_pose": torch.tensor([48.0, 144.0, 0.0])}, []))
    assert td["pose"].tolist()[:2] == [48.0, 144.0]
    env.close()


def test_test1_fixed_spawn_start_is_free():
    if not SPTM.is_dir():
        pytest.skip(f"SPTM maps not found at {SPTM}")
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.geometry import MapGeometry
    from torchrl_sfl.envs.tasks import FIXED_SPAWN_START

    geo = MapGeometry.from_wad(SPTM / "deepmind_small.wad_manymaps_test.wad", "MAP05")
    assert geo.is_free(FIXED_SPAWN_START[0], FIXED_SPAWN_START[1], 16.0)


def test_fixed_start_ring_pairs_lie_in_their_geodesic_rings():
    import numpy as np

    from torchrl_sfl.envs.mazes import generate_maze
    from torchrl_sfl.envs.tasks import RANDOM_SPAWN_RINGS, fixed_start_ring_pairs

    geo = generate_maze(rows=5, cols=5, seed=0).geometry
    start = (48.0, 48.0, 0.0)
    pairs = fixed_start_ring_pairs(geo, start, n_per_level=5, seed=0)
    assert list(pairs) == ["easy", "medium", "hard"]
    field = geo.distance_field(start[:2], resolution=8.0, player_radius=16.0)
    for lv, ps in pairs.items():
        lo, hi = RANDOM_SPAWN_RINGS[lv]
        assert len(ps) == 5
        for s, g in ps:
            assert s == start and geo.is_free(g[0], g[1], 16.0)
            d = float(geo.lookup(field, np.array(g[:2]), resolution=8.0, player_radius=16.0))
            assert lo - 16 <= d < hi + 16, (lv, g, d)  # cell centre vs truncated point: < 1 cell
    assert pairs == fixed_start_ring_pairs(geo, start, n_per_level=5, seed=0)  # deterministic


# ----------------------------------------------------------------------------- the run's protocol and agent
def test_vizdoom_env_settings_follow_the_encoder_preset_and_the_map():
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

    kw, name, preset, enc = vizdoom_env_settings(maze="3X4", maze_seed=2)
    assert (name, preset, enc) == ("maze3x4-s2", "vizdoom-cpu-fixed", "cpu")
    assert kw == dict(grayscale=True, downsample=2, random_start=False, maze_kwargs=dict(rows=3, cols=4, seed=2))
    kw, name, preset, enc = vizdoom_env_settings(protocol="random", wad="maps/office2.wad_manymaps_test.wad",
                                                 map_name="map05", preset="vizdoom-random")
    assert (name, preset, enc) == ("office2-map05", "vizdoom-random", "paper")
    assert kw["wad"] == str(Path("maps/office2.wad_manymaps_test.wad").resolve()) and kw["map"] == "map05"
    assert (kw["grayscale"], kw["downsample"], kw["random_start"]) == (False, 1, True)
    assert vizdoom_env_settings(wad="x.wad")[1] == "x-first"


def test_vizdoom_protocol_pairs_pick_the_start_and_budgets_of_each_protocol():
    from torchrl_sfl.envs.mazes import generate_maze
    from torchrl_sfl.envs.tasks import RANDOM_SPAWN_BUDGETS, fixed_start_ring_pairs, random_spawn_pairs
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_protocol_pairs

    geo = generate_maze(rows=5, cols=5, seed=0).geometry
    spawn = [48.0, 48.0, 0.0]
    pairs, budgets, start = vizdoom_protocol_pairs(geo, protocol="random", name="maze5x5-s0", spawn=spawn, pairs=3)
    assert start is None and budgets == RANDOM_SPAWN_BUDGETS
    assert pairs == random_spawn_pairs(geo, n_per_level=3, seed=0)
    # fixed spawn off Test-1: rings from the map's spawn, or from an explicit start
    pairs, budgets, start = vizdoom_protocol_pairs(geo, protocol="fixed", name="maze5x5-s0", spawn=spawn, pairs=3)
    assert start == (48.0, 48.0, 0.0) and budgets == RANDOM_SPAWN_BUDGETS
    assert pairs == fixed_start_ring_pairs(geo, start, n_per_level=3, seed=0)
    # an explicit start on Test-1 leaves its discs for the rings
    explicit = ("80", 48, 90)
    pairs, budgets, start = vizdoom_protocol_pairs(geo, protocol="fixed", name="deepmind_small-map05",
                                                   spawn=spawn, start=explicit, pairs=3)
    assert start == (80.0, 48.0, 90.0) and budgets == RANDOM_SPAWN_BUDGETS
    assert pairs == fixed_start_ring_pairs(geo, start, n_per_level=3, seed=0)


def test_test1_fixed_protocol_uses_its_start_and_discs():
    if not SPTM.is_dir():
        pytest.skip(f"SPTM maps not found at {SPTM}")
    from torchrl_sfl.envs.geometry import MapGeometry
    from torchrl_sfl.envs.tasks import FIXED_SPAWN_BUDGETS, FIXED_SPAWN_START, fixed_spawn_pairs
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_protocol_pairs

    geo = MapGeometry.from_wad(SPTM / "deepmind_small.wad_manymaps_test.wad", "MAP05")
    pairs, budgets, start = vizdoom_protocol_pairs(geo, protocol="fixed", name="deepmind_small-map05",
                                                   spawn=[0.0, 0.0, 0.0], pairs=2)
    assert start == FIXED_SPAWN_START and budgets == FIXED_SPAWN_BUDGETS
    assert pairs == fixed_spawn_pairs(geo, n_per_level=2, seed=0)


@pytest.mark.parametrize("preset", ["vizdoom-cpu-fixed", "vizdoom-cpu-random", "vizdoom-fixed", "vizdoom-random"])
def test_vizdoom_runs_checkpoint_at_least_every_20k_env_steps(preset):
    # a killed default run loses at most 20K env steps (the interval was the CPU presets' whole budget)
    from torchrl_sfl.evaluation.pose_diagnostics import VIZDOOM_CHECKPOINT_INTERVAL, vizdoom_config

    assert VIZDOOM_CHECKPOINT_INTERVAL == 20_000
    for oracle in (False, True):
        config = vizdoom_config(preset, seed=0, oracle=oracle)
        assert 0 < config.checkpoint_interval <= 20_000 < config.total_frames
    assert vizdoom_config(preset, seed=0, overrides={"checkpoint_interval": 5000}).checkpoint_interval == 5000


def test_build_vizdoom_agent_config_checkpoint_and_feature_dim(tmp_path):
    from torchrl_sfl.evaluation.pose_diagnostics import PoseDiagnosticsTrainer, build_vizdoom_agent

    kw = dict(preset="vizdoom-cpu-fixed", encoder_preset="cpu", env_kwargs=dict(maze_kwargs=dict(rows=3, cols=3)),
              seed=3, out_dir=tmp_path / "seed3", progress=False)
    trainer, eval_policy = build_vizdoom_agent(num_envs=2, total_frames=640, overrides={"n_add": 7}, **kw)
    c = trainer.config
    assert isinstance(trainer, PoseDiagnosticsTrainer) and eval_policy is not trainer.policy
    assert (c.seed, c.num_envs, c.frames_per_batch, c.checkpoint_interval, c.total_frames) == (3, 2, 32, 20_000, 640)
    assert (c.n_add, c.feature_dim) == (7, 128)
    assert trainer.checkpoint_path == tmp_path / "seed3" / "checkpoint.pt"
    assert trainer.env_fn.keywords == dict(seed=3, maze_kwargs=dict(rows=3, cols=3))
    # overrides win over the run's settings; a feature_dim the encoder does not emit is refused
    assert build_vizdoom_agent(overrides={"frames_per_batch": 64}, **kw)[0].config.frames_per_batch == 64
    with pytest.raises(ValueError, match="feature_dim=64 but encoder 'cpu' emits 128"):
        build_vizdoom_agent(overrides={"feature_dim": 64}, **kw)
    # fresh deletes the checkpoint (and the one before it) and the log instead of resuming them
    trainer.checkpoint_path.parent.mkdir(parents=True, exist_ok=True)
    trainer.checkpoint_path.write_bytes(b"not a checkpoint")
    trainer.checkpoint_path.with_name("checkpoint.pt.prev").write_bytes(b"not a checkpoint")
    (tmp_path / "seed3" / "log" / "scalars" / "old.csv").write_text("64,1.0\n")
    build_vizdoom_agent(fresh=True, **kw)
    assert not trainer.checkpoint_path.exists() and not (tmp_path / "seed3" / "checkpoint.pt.prev").exists()
    assert not (tmp_path / "seed3" / "log" / "scalars" / "old.csv").exists()
    # the run's arguments go with its checkpoints
    trainer, _ = build_vizdoom_agent(run_args={"--seed": 3}, **kw)
    assert trainer.run_args == {"--seed": 3}


def test_vizdoom_diagnostics_reads_a_run_command_as_the_example_does(tmp_path):
    import benchmarks.sfl_vizdoom_diagnostics as diag

    cmd = ("python examples/sfl_vizdoom.py --wad m.wad --map map05 --protocol random --frames 1000 --seeds 2 "
           "--set n_add=4 --set lr=0.1 --random-baseline --eval-envs 4 --fresh --out runs/x")
    (tmp_path / "summary.json").write_text(json.dumps({"command": cmd}))  # an older run: no "argv"
    argv = diag.run_args(tmp_path)
    assert "--fresh" not in argv
    args = diag.parse_run_args(argv)
    assert (args.wad, args.map, args.protocol, args.frames, args.eval_envs, args.out) == (
        "m.wad", "map05", "random", 1000, 4, "runs/x")
    assert args.overrides == {"n_add": 4, "lr": 0.1} and (args.num_envs, args.pairs, args.maze) == (8, 50, "5x5")
    # a run of torchrl-sfl records its argv; field options count as --set does
    rec = ["--env", "vizdoom", "--protocol", "random", "--n-add", "4", "--num-envs", "2", "--set", "lr=0.1"]
    (tmp_path / "summary.json").write_text(json.dumps({"command": "torchrl-sfl train " + " ".join(rec), "argv": rec}))
    args = diag.parse_run_args(diag.run_args(tmp_path))
    assert args.overrides == {"n_add": 4, "lr": 0.1} and (args.num_envs, args.protocol) == (2, "random")
    # every flag it reads is one of the example's
    helptext = subprocess.run([sys.executable, str(ROOT / "examples" / "sfl_vizdoom.py"), "--help"],
                              capture_output=True, text=True, check=True).stdout
    flags = [a.option_strings[0] for a in diag.run_parser()._actions if a.option_strings[0].startswith("--")]
    assert flags and all(f in helptext for f in flags)


def test_diagnostics_hops_by_distance_bins_decided_hops():
    import benchmarks.sfl_vizdoom_diagnostics as diag

    def hop(outcome, geo, closest=200.0, steps=5):
        return dict(outcome=outcome, geo=geo, closest=closest, steps=steps, edge=geo + 10.0, off=20.0)

    hops = [hop("reached", 30.0, steps=4), hop("reached", 40.0, steps=8), hop("failed", 45.0, closest=30.0),
            hop("failed", 120.0, closest=100.0), hop("reached", 130.0, steps=12), hop("other", 10.0)]
    rows = diag.hops_by_distance(hops)
    # "other" hops (arrived at the target, episode over) are not decided: not counted
    assert [(r["from"], r["to"], r["hops"]) for r in rows] == [(0, 50, 3), (100, 150, 2)]
    assert rows[0]["reached"] == pytest.approx(2 / 3) and rows[0]["failed_near"] == 1.0
    assert rows[0]["steps"] == 4.0  # torch's median of an even count is the lower one
    assert rows[1]["reached"] == 0.5 and rows[1]["failed_near"] == 0.0 and rows[1]["steps"] == 12.0
    assert rows[1]["edge"] == 130.0 and rows[1]["off"] == 20.0  # edges 130 and 140: the lower median


def test_diagnostics_trace_hops_splits_an_episode_into_hops():
    import torch

    import benchmarks.sfl_vizdoom_diagnostics as diag
    from torchrl_sfl.policies.frontier import EXPLORE, LANDMARK

    lm_xy = torch.tensor([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    pose = torch.tensor([[0.0, 0.0], [40.0, 0.0], [80.0, 0.0], [100.0, 0.0], [120.0, 0.0], [110.0, 0.0],
                         [100.0, 0.0], [90.0, 0.0]])
    L, E = LANDMARK, EXPLORE
    mode = torch.tensor([L, L, L, L, L, E, E, E])
    hop_from = torch.tensor([0, 0, 0, 1, 1, -1, -1, -1])
    waypoint = torch.tensor([1, 1, 1, 2, 2, -1, -1, -1])
    failed = torch.tensor([False] * 5 + [True] + [False] * 2)

    def euclid(slot, xy):
        return float((lm_xy[slot] - xy).norm())

    hops = diag.trace_hops(pose, mode, hop_from, waypoint, failed, 8, lm_xy, euclid)
    assert [(h["outcome"], h["steps"]) for h in hops] == [("reached", 3), ("failed", 2)]
    assert (hops[0]["geo"], hops[0]["edge"], hops[0]["off"], hops[0]["closest"]) == (100.0, 100.0, 0.0, 20.0)
    assert (hops[1]["geo"], hops[1]["closest"], hops[1]["off"]) == (100.0, 80.0, 0.0)
    # cut off before the failure step: the second hop is undecided
    assert [h["outcome"] for h in diag.trace_hops(pose, mode, hop_from, waypoint, failed, 5, lm_xy, euclid)] == [
        "reached", "other"]


def test_diagnostics_set_changes_evaluation_fields_only(capsys):
    import benchmarks.sfl_vizdoom_diagnostics as diag

    # a field that changes training (the run's checkpoint would not be the run) is refused by name
    with pytest.raises(SystemExit):
        diag.main(["runs/none", "--set", "lr=0.1"])
    err = capsys.readouterr().err
    assert "--set lr" in err and "eval_n_land" in err
    from torchrl_sfl.agents.config import SFLConfig

    assert set(diag.EVAL_FIELDS) <= set(SFLConfig.__dataclass_fields__)


def test_diagnostics_failure_kind_in_order():
    import benchmarks.sfl_vizdoom_diagnostics as diag

    assert diag.failure_kind(True, float("nan"), False, False) is None
    assert diag.failure_kind(False, float("nan"), True, True) == "goal link"  # no landmark for the goal
    assert diag.failure_kind(False, 120.0, True, True) == "goal link"
    assert diag.failure_kind(False, 30.0, False, True) == "no path"
    assert diag.failure_kind(False, 30.0, True, False) == "path"
    assert diag.failure_kind(False, 30.0, True, True) == "final approach"


def test_diagnostics_oracle_steering_moves_down_the_geodesic_field():
    import numpy as np
    import torch
    from tensordict import TensorDict

    import benchmarks.sfl_vizdoom_diagnostics as diag
    from torchrl_sfl.envs.geometry import MapGeometry
    from torchrl_sfl.policies.frontier import EXPLORE, GOAL, LANDMARK

    # a 512 x 256 room split by a wall from (256, 0) to (256, 160): the way east is through the gap at the top
    walls = np.array([[[0, 0], [0, 256]], [[0, 256], [512, 256]], [[512, 256], [512, 0]], [[512, 0], [0, 0]]], float)
    geo = MapGeometry(np.concatenate([walls, [[[256, 0], [256, 160]]]]), one_sided=np.array([True] * 4 + [False]))
    lm_xy = torch.tensor([[400.0, 64.0], [64.0, 100.0]])
    mode = torch.tensor([LANDMARK, LANDMARK, GOAL, EXPLORE, LANDMARK])
    waypoint = torch.tensor([0, 0, -1, -1, 1])

    def policy(td):
        return td.update({"action": torch.zeros(5, 1, dtype=torch.long), "sfl_mode": mode, "sfl_waypoint": waypoint})

    steer = diag.OracleSteering(policy, geo, lm_xy, eps=0.0)
    pose = torch.tensor([[100.0, 200.0, 0.0],    # heading east, waypoint east through the gap: forward
                         [100.0, 200.0, 90.0],   # heading north: east is to its right
                         [100.0, 150.0, 0.0],    # goal mode: the goal is south, to its right
                         [100.0, 150.0, 0.0],    # exploring: the policy's own action
                         [100.0, 100.0, 180.0],  # heading west, waypoint 36 units west: forward
                         ])
    # the straight line east from (100, 100) meets the wall: heading east, the first move is not forward
    assert diag.OracleSteering(policy, geo, lm_xy, eps=0.0)(TensorDict(
        {"pose": torch.tensor([[200.0, 64.0, 0.0]]).expand(5, 3).clone(), "goal_pose": torch.zeros(5, 3),
         "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5]))["action"][0].item() != 1
    goal = torch.tensor([[100.0, 40.0, 0.0]]).expand(5, 3)
    td = TensorDict({"pose": pose, "goal_pose": goal, "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    assert steer(td)["action"].reshape(-1).tolist() == [1, 4, 4, 0, 1]
    # later steps keep the episode's goal (the env writes it at reset only)
    td = TensorDict({"pose": pose}, [5])
    assert steer(td)["action"].reshape(-1).tolist() == [1, 4, 4, 0, 1]
    # hops only: goal mode keeps the policy's action
    hops_only = diag.OracleSteering(policy, geo, lm_xy, eps=0.0, goal_mode=False)
    td = TensorDict({"pose": pose, "goal_pose": goal, "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    assert hops_only(td)["action"].reshape(-1).tolist() == [1, 4, 0, 0, 1]
