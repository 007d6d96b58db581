"""Tests of torchrl_sfl.evaluation.place_recognition: exact scores on hand-built cases, geodesic
distances, frame formats, checkpoint encoders, bad input, and the oracle on a tiny maze.

The ViZDoom parts run the engine from a temp working directory (it writes ``_vizdoom.ini``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_sfl.envs.geometry import MapGeometry
from torchrl_sfl.evaluation.place_recognition import (
    HELD_OUT_MAZE,
    PixelExtractor,
    Views,
    encoder_extractor,
    encoder_from_checkpoint,
    extract_features,
    pairwise_distances,
    place_recognition_scores,
    scores_from_similarity,
    similarity_matrix,
    to_frame_format,
)

LINE = torch.arange(10.0)[:, None] * torch.tensor([[100.0, 0.0]])  # 10 positions 100 units apart


def _corridor() -> MapGeometry:
    """A U-shaped corridor: (32, 32) and (32, 224) are 192 apart in a line but about 460 along it
    (around the inner wall's corner at x = 192, keeping 16 units from it)."""
    w = np.array(
        [
            [[0, 0], [0, 256]],
            [[0, 256], [256, 256]],
            [[256, 256], [256, 0]],
            [[256, 0], [0, 0]],  # box
            [[0, 96], [192, 96]],
            [[192, 96], [192, 160]],
            [[192, 160], [0, 160]],  # inner wall block
        ],
        float,
    )
    return MapGeometry(w)


# -- exact scores ---------------------------------------------------------------------------
@pytest.mark.parametrize("similarity", ["dot", "cosine", "centred"])
def test_identical_features_retrieve_themselves(similarity):
    f = torch.randn(10, 16, generator=torch.Generator().manual_seed(0))
    s = place_recognition_scores(f, f, LINE, LINE, similarity=similarity)
    assert s["within"] == 1.0 and s["median_error"] == 0.0 and s["bound_within"] == 1.0
    assert s["retrieved"].tolist() == list(range(10))
    assert s["distance"] == "euclidean" and s["n_queries"] == 10 and s["n_memory"] == 10


@pytest.mark.parametrize("similarity", ["dot", "cosine"])
def test_shuffled_features_give_the_known_fraction(similarity):
    # query i carries the features of memory view perm[i]: 3 fixed points -> 30 % within 96 units
    perm = torch.tensor([0, 1, 2, 4, 3, 6, 5, 9, 7, 8])
    f = torch.eye(10)
    s = place_recognition_scores(f[perm], f, LINE, LINE, similarity=similarity)
    assert s["retrieved"].tolist() == perm.tolist()
    assert s["within"] == pytest.approx(0.3)
    errors = (perm - torch.arange(10)).abs() * 100.0  # 0 0 0 100 100 100 100 200 100 100
    assert s["median_error"] == pytest.approx(float(np.median(errors.numpy()))) == 100.0


def test_radius_is_inclusive_and_changes_the_fraction():
    f = torch.eye(10)
    shifted = f[(torch.arange(10) + 1) % 10]  # each query retrieves its neighbour (the last wraps around)
    assert place_recognition_scores(shifted, f, LINE, LINE, radius=100.0)["within"] == pytest.approx(0.9)
    assert place_recognition_scores(shifted, f, LINE, LINE, radius=99.0)["within"] == 0.0


def test_spearman_sign():
    d = torch.cdist(LINE, LINE)
    assert scores_from_similarity(-d, d)["spearman"] == pytest.approx(-1.0)
    assert scores_from_similarity(d, d)["spearman"] == pytest.approx(1.0)
    # RBF features of the position: similarity falls with distance
    rbf = torch.exp(-(torch.cdist(LINE, LINE) ** 2) / (2 * 150.0**2))
    assert place_recognition_scores(rbf, rbf, LINE, LINE, similarity="cosine")["spearman"] < -0.5
    # a constant similarity has no rank order
    assert np.isnan(scores_from_similarity(torch.ones(10, 10), d)["spearman"])


def test_bound_counts_queries_with_a_memory_view_in_radius():
    mem = LINE[:5]
    q = torch.tensor([[0.0, 50.0], [0.0, 500.0]])  # near memory 0; far from all
    s = place_recognition_scores(torch.eye(2, 5), torch.eye(5), q, mem)
    assert s["bound_within"] == 0.5 and s["within"] == 0.5
    assert s["chance_within"] == pytest.approx(1 / 10)  # 1 of 5 views near the first query, none near the second


def test_seen_bound_also_needs_a_memory_view_facing_about_the_same_way():
    mem = torch.tensor([[0.0, 0.0, 350.0], [300.0, 0.0, 90.0]])
    q = torch.tensor([[0.0, 40.0, 30.0], [0.0, 40.0, 180.0], [300.0, 40.0, 135.0], [300.0, 40.0, 136.0]])
    s = place_recognition_scores(torch.eye(4, 2), torch.eye(2), q, mem)
    # every query has a view within 96; facing within 45 degrees (across 0/360 too): the first and third
    assert s["bound_within"] == 1.0 and s["bound_seen_within"] == 0.5
    assert np.isnan(place_recognition_scores(torch.eye(4, 2), torch.eye(2), q[:, :2], mem[:, :2])["bound_seen_within"])


def test_similarity_is_one_matmul_of_standardised_features():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(4, 6, generator=g, dtype=torch.float64) * 5 + 3
    m = torch.randn(7, 6, generator=g, dtype=torch.float64) * 5 + 3
    mu, sd = m.mean(0), m.std(0, unbiased=False)
    var = sd**2
    scale = (var + 1e-3 * var.mean() + 1e-12).sqrt()
    expect = ((q - mu) / scale) @ ((m - mu) / scale).T / 6
    torch.testing.assert_close(similarity_matrix(q, m, "dot"), expect)
    cos = similarity_matrix(q, m, "cosine")
    torch.testing.assert_close(cos[1, 2], torch.nn.functional.cosine_similarity(q[1], m[2], dim=0))
    # a shift of all features changes the cosine but not the standardised or centred dot product
    torch.testing.assert_close(similarity_matrix(q + 100, m + 100, "dot"), similarity_matrix(q, m, "dot"))
    torch.testing.assert_close(similarity_matrix(q + 100, m + 100, "centred"), (q - m.mean(0)) @ (m - m.mean(0)).T / 6)


# -- distances ------------------------------------------------------------------------------
def test_geodesic_distances_go_around_walls():
    geo = _corridor()
    a, b = [[32.0, 32.0]], [[32.0, 224.0], [40.0, 32.0]]
    d = pairwise_distances(a, b, geo)
    # the shortest path of the player's box: (32, 32) -> (208, 80) -> (208, 176) -> (32, 224)
    exact = 2 * float(np.hypot(176, 48)) + 96
    assert exact <= float(d[0, 0]) <= exact * 1.05
    assert d[0, 1] == pytest.approx(8.0)  # same cell: the straight-line distance, not 0
    assert pairwise_distances(a, b)[0, 0] == pytest.approx(192.0)
    f = torch.eye(2)
    s = place_recognition_scores(f[:1], f, a, b, geo, similarity="cosine")
    assert s["distance"] == "geodesic" and s["median_error"] == pytest.approx(float(d[0, 0]))


# -- bad input ------------------------------------------------------------------------------
def test_mismatched_inputs_name_the_problem():
    f = torch.eye(10)
    with pytest.raises(ValueError, match="query_feats have 5 features but memory_feats 10"):
        place_recognition_scores(torch.zeros(10, 5), f, LINE, LINE)
    with pytest.raises(ValueError, match="query_pos has 9 rows but query_feats 10"):
        place_recognition_scores(f, f, LINE[:9], LINE)
    with pytest.raises(ValueError, match="memory_pos has 9 rows but memory_feats 10"):
        place_recognition_scores(f, f, LINE, LINE[:9])
    with pytest.raises(ValueError, match=r"query_pos must be \(N, 2\) positions or \(N, 3\) poses"):
        place_recognition_scores(f, f, torch.zeros(10, 4), LINE)
    with pytest.raises(ValueError, match=r"query_feats must be a non-empty \(N, D\)"):
        place_recognition_scores(torch.zeros(10), f, LINE, LINE)
    with pytest.raises(ValueError, match="non-finite features"):
        place_recognition_scores(f * float("nan"), f, LINE, LINE)
    with pytest.raises(ValueError, match="similarity='l2'"):
        place_recognition_scores(f, f, LINE, LINE, similarity="l2")
    with pytest.raises(ValueError, match="radius=0"):
        place_recognition_scores(f, f, LINE, LINE, radius=0)
    with pytest.raises(ValueError, match=r"distances \(3, 3\) must be \(queries, memory\)"):
        place_recognition_scores(f, f, LINE, LINE, distances=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="must have the shape of sim"):
        scores_from_similarity(torch.zeros(2, 3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="non-finite position"):
        pairwise_distances([[float("nan"), 0.0]], [[0.0, 0.0]])


def test_views_check_their_parts():
    frames = torch.zeros(3, 1, 4, 4, dtype=torch.uint8)
    with pytest.raises(ValueError, match="frames must be uint8"):
        Views(frames.float(), torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"pose must be \(N, 3\) with N = 3"):
        Views(frames, torch.zeros(3, 2, dtype=torch.long), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="outside 0..2"):
        Views(frames, torch.full((3, 2), 3), torch.zeros(3, 3))


# -- frames and extractors ------------------------------------------------------------------
def test_views_stack_frames_oldest_first():
    frames = torch.arange(3, dtype=torch.uint8).reshape(3, 1, 1, 1).expand(3, 1, 2, 2).contiguous()
    v = Views(frames, torch.tensor([[0, 0, 0], [0, 0, 1], [0, 1, 2]]), torch.zeros(3, 3))
    assert v.observations()[2, :, 0, 0].tolist() == [0, 1, 2]
    assert v.observations(torch.tensor([1]))[0, :, 0, 0].tolist() == [0, 0, 1]


def test_to_frame_format_matches_the_env_conventions():
    rgb = torch.randint(0, 256, (2, 12, 120, 160), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    out = to_frame_format(rgb, frame_stack=4, channels=1, size=(60, 80))
    assert out.shape == (2, 4, 60, 80) and out.dtype == torch.uint8
    r, g, b = (rgb[0, 3 + i, ::2, ::2].float() for i in range(3))  # second frame, every second pixel
    torch.testing.assert_close(out[0, 1].float(), (0.21 * r + 0.72 * g + 0.07 * b).round(), atol=0, rtol=0)
    assert to_frame_format(rgb, frame_stack=4, channels=3, size=(30, 40)).shape == (2, 12, 30, 40)
    with pytest.raises(ValueError, match="RGB -> gray only"):
        to_frame_format(out, frame_stack=4, channels=3, size=(60, 80))


def test_extractors_give_one_row_per_view():
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    frames = torch.randint(0, 256, (5, 3, 120, 160), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    stacks = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4]])
    v = Views(frames, stacks, torch.zeros(5, 3))
    torch.manual_seed(0)
    assert extract_features(encoder_extractor(ViZDoomEncoder.preset("cpu")), v, batch_size=2).shape == (5, 128)
    assert extract_features(PixelExtractor(size=(15, 20)), v).shape == (5, 4 * 15 * 20)
    with pytest.raises(ValueError, match=r"must return \(N, D\) features"):
        extract_features(lambda obs: obs.float().mean((1, 2, 3)), v)


def test_encoder_from_checkpoint_restores_the_online_encoder(tmp_path):
    from torchrl_sfl.agents.checkpoint import save_checkpoint
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    torch.manual_seed(3)
    enc = ViZDoomEncoder.preset("cpu")
    sd = {f"encoder.{k}": v for k, v in enc.state_dict().items()}
    sd["sf_offset"] = torch.zeros(128)
    save_checkpoint({"sf_model": sd, "frames": 0}, tmp_path / "checkpoint.pt")
    loaded = encoder_from_checkpoint(tmp_path / "checkpoint.pt")
    x = torch.randint(0, 256, (2, 4, 60, 80), dtype=torch.uint8)
    torch.testing.assert_close(loaded(x), enc.eval()(x))
    save_checkpoint({"sf_model": {"encoder.centers": torch.zeros(3, 2)}}, tmp_path / "oracle.pt")
    with pytest.raises(ValueError, match="oracle-encoder run"):
        encoder_from_checkpoint(tmp_path / "oracle.pt")
    save_checkpoint({"sf_model": {"encoder.head.weight": torch.zeros(3, 2)}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="fit no ViZDoomEncoder preset"):
        encoder_from_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        encoder_from_checkpoint(tmp_path / "missing.pt")


def test_held_out_maze_seed_is_used_nowhere_else():
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[1]
    hits = [
        p
        for p in [*root.glob("torchrl_sfl/**/*.py"), *root.glob("benchmarks/*.py"), *root.glob("examples/*.py")]
        if re.search(rf"seed\s*=\s*{HELD_OUT_MAZE['seed']}\b|\b20_005\b", p.read_text())
    ]
    assert [p.name for p in hits] == ["place_recognition.py"]  # its own definition only


# -- ViZDoom --------------------------------------------------------------------------------
@pytest.fixture
def maze_env(tmp_path, monkeypatch):
    pytest.importorskip("vizdoom")
    from torchrl_sfl.envs.vizdoom import ViZDoomGoalEnv

    monkeypatch.chdir(tmp_path)
    env = ViZDoomGoalEnv(maze_kwargs=dict(rows=3, cols=3, seed=1), max_steps=100, seed=0)
    yield env
    env.close()


def test_memory_and_queries_on_a_tiny_maze(maze_env):
    from torchrl_sfl.evaluation.place_recognition import (
        OracleExtractor,
        collect_memory,
        sample_queries,
    )

    env = maze_env
    mem = collect_memory(env, 150, seed=0, episodes=3)  # max_steps=100 also splits nothing here
    assert len(mem) == 150 and mem.frames.shape == (150, 3, 120, 160) and mem.pose.shape == (150, 3)
    # a new episode starts a new stack padded with its own first frame
    assert mem.stacks[50].tolist() == [50, 50, 50, 50] and mem.stacks[53].tolist() == [50, 51, 52, 53]
    assert mem.observations(torch.tensor([53])).shape == (1, 12, 120, 160)
    assert mem.newest_frames().stacks[53].tolist() == [53, 53, 53, 53]
    again = collect_memory(env, 150, seed=0, episodes=3)
    assert torch.equal(again.pose, mem.pose)  # seeded
    queries, coverage = sample_queries(env, 40, seed=0, memory=mem, max_dist=48.0)
    assert len(queries) == 40 and 0 < coverage <= 1
    assert queries.stacks[7].tolist() == [7, 7, 7, 7]  # one frame repeated, as goal observations
    d = pairwise_distances(queries.pose, mem.pose, env.geometry)
    assert float(d.min(1).values.max()) <= 48.0 + 16.0  # within reach, to the grid's resolution
    ex = OracleExtractor(env.geometry)
    fq, fm = extract_features(ex, queries), extract_features(ex, mem)
    # the oracle's own similarity is the cosine (the standardised dot product reweights its heading block)
    s = place_recognition_scores(fq, fm, queries.pose, mem.pose, env.geometry, distances=d, similarity="cosine")
    assert s["distance"] == "geodesic" and s["within"] >= 0.9 and s["spearman"] < -0.5
    # headings from the nearest memory view: the same positions, each facing as that view did
    facing, _ = sample_queries(env, 40, seed=0, memory=mem, max_dist=48.0, heading_jitter=0.0)
    assert torch.equal(facing.pose[:, :2], queries.pose[:, :2])
    near = torch.cdist(facing.pose[:, :2], mem.pose[:, :2]).argmin(1)
    diff = (facing.pose[:, 2] - mem.pose[near, 2] + 180) % 360 - 180
    assert float(diff.abs().max()) < 1.0  # the env rounds angles to its own resolution
    with pytest.raises(ValueError, match="heading_jitter"):
        sample_queries(env, 4, seed=0, memory=mem, max_dist=48.0, heading_jitter=200.0)
    with pytest.raises(ValueError, match="pass memory=... and max_dist=... together"):
        sample_queries(env, 4, seed=0, memory=mem)
    with pytest.raises(ValueError, match="episodes=200 must be <= steps=150"):
        collect_memory(env, 150, seed=0, episodes=200)
    with pytest.raises(ValueError, match="must be a ViZDoomGoalEnv"):
        collect_memory(object(), 10, seed=0)


# -- the benchmark script -------------------------------------------------------------------
def test_benchmark_renders_a_record_with_its_provenance(tmp_path):
    import json

    from benchmarks import place_recognition as bench

    row = dict(
        within=0.5, median_error=120.0, spearman=-0.25, bound_within=1.0, bound_seen_within=0.8, chance_within=0.05,
        distance="geodesic",
    )
    results = [
        {
            "map": "test1",
            "seed": s,
            "coverage": 0.3,
            "rows": [
                {"extractor": "oracle", "similarity": sim, **row, "within": w}
                for sim, w in (("dot", 0.5 + 0.1 * s), ("cosine", 1.0))
            ],
        }
        for s in (0, 1)
    ]
    record = {
        "config": dict(
            maps=["test1"],
            memory_steps=2000,
            episodes=1,
            queries=200,
            extractors=["oracle"],
            similarities=["dot", "cosine"],
            checkpoint=None,
            radius=96.0,
            reach=48.0,
            seed_list=[0, 1],
        ),
        "provenance": dict(
            command="python benchmarks/place_recognition.py --maps test1",
            commit="abc1234",
            date="2026-12-22",
            machine="2-core CPU",
        ),
        "results": results,
    }
    path = tmp_path / "record.json"
    path.write_text(json.dumps(record))
    body = bench.render(bench.main(["--from-json", str(path)]))
    assert "| oracle pose (privileged) | 55.0 / 100.0 % |" in body  # mean over the two seeds
    for needle in (
        "`python benchmarks/place_recognition.py --maps test1`",
        "Mean over seeds 0, 1",
        "Not in this run: Test-4 (office1 MAP05); ",
        "; online encoder (checkpoint).",
        "2-core CPU",
        "2026-12-22",
        "`abc1234`",
        "| Test-1 (deepmind_small MAP05) | oracle pose (privileged) | dot | "
        "55.0 % | 120 | -0.25 | 100 % | 80 % | 5.0 % | 30 % |",
    ):
        assert needle in body


def test_pretrained_extractor_embeds_views_in_any_frame_format(tmp_path):
    """The 'pretrained' row: a weights file of the pretraining stage becomes an extractor that
    converts RGB 160x120 views to its gray 80x60 frames and returns 4 x embedding features."""
    from torchrl_sfl.evaluation.place_recognition import pretrained_extractor
    from torchrl_sfl.pretraining.siamese import SiameseReachability
    from torchrl_sfl.pretraining.weights import save_pretrained

    torch.manual_seed(0)
    net = SiameseReachability(embedding_dim=8, head_hidden=(16,), device="cpu")
    path = tmp_path / "encoder.pt"
    save_pretrained(path, net, config={"net": "tiny"}, data={"maze_seeds": [1000]}, metrics={})
    extract = pretrained_extractor(path)
    rgb = torch.randint(0, 256, (5, 12, 120, 160), dtype=torch.uint8)
    f = extract(rgb)
    assert f.shape == (5, 32) and torch.isfinite(f).all()
    # the same frames already in the network's format give the same features
    from torchrl_sfl.evaluation.place_recognition import to_frame_format

    gray = to_frame_format(rgb, frame_stack=4, channels=1, size=(60, 80))
    torch.testing.assert_close(extract(gray), f)


def test_benchmark_renders_one_row_per_weights_file(tmp_path):
    import json
    from dataclasses import asdict

    from benchmarks import place_recognition as bench
    from torchrl_sfl.pretraining.train import PretrainConfig

    row = dict(within=0.5, median_error=90.0, spearman=-0.2, bound_within=1.0, bound_seen_within=0.85,
               chance_within=0.05, distance="geodesic")
    rows = [{"extractor": f"pretrained#{i}", "similarity": "dot", **row, "within": w} for i, w in ((1, 0.4), (2, 0.7))]
    wrec = [dict(preset="cpu", mazes=64, steps=10000, sha256=h, objective="infonce", lr=3e-4, val_auc=0.94,
                 val_auc_init=0.79, val_accuracy=0.5, val_accuracy_init=0.5,
                 config=asdict(PretrainConfig.preset("cpu", steps=10000, objective="infonce", texture_pool=pool)))
            for h, pool in (("a" * 64, "default"), ("b" * 64, "freedoom2"))]
    record = {
        "config": dict(maps=["maze"], memory_steps=2000, episodes=1, queries=200, extractors=["pretrained"],
                       similarities=["dot"], checkpoint=None, radius=96.0, reach=48.0, seed_list=[0],
                       weights=["w1.pt", "w2.pt"], weights_records=wrec),
        "provenance": dict(command="python benchmarks/place_recognition.py", commit="abc1234", date="2026-12-22",
                           machine="2-core CPU"),
        "results": [{"map": "maze", "seed": 0, "coverage": 0.3, "rows": rows}],
    }
    path = tmp_path / "record.json"
    path.write_text(json.dumps(record))
    body = bench.render(bench.main(["--from-json", str(path)]))
    assert "| pretrained encoder #1 (frozen, generated mazes) | 40.0 % |" in body
    assert "| pretrained encoder #2 (frozen, generated mazes) | 70.0 % |" in body
    assert "Pretrained encoder #2: `w2.pt` (`python -m torchrl_sfl.pretraining --preset cpu --steps 10000 " in body
    assert "--texture-pool freedoom2" in body and "`bbbbbbbbbbbb`" in body
