"""Tests of torchrl_sfl.envs.tasks: difficulty binning, protocols, pair files, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from torchrl_sfl.envs.geometry import MapGeometry
from torchrl_sfl.envs.tasks import (
    FIXED_SPAWN_BUDGETS,
    FIXED_SPAWN_DISCS,
    FIXED_SPAWN_START,
    RANDOM_SPAWN_BUDGETS,
    RANDOM_SPAWN_RINGS,
    difficulty_of,
    fixed_spawn_pairs,
    load_pairs,
    load_tasks,
    pairs_to_tasks,
    random_spawn_pairs,
    save_pairs,
)
from torchrl_sfl.evaluation import Task

SPTM = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "sptm"


def _box(x0, y0, x1, y1):
    """Closed room, one-sided walls with the inside on their right (clockwise)."""
    pts = [(x0, y0), (x0, y1), (x1, y1), (x1, y0)]
    return [[pts[i], pts[(i + 1) % 4]] for i in range(4)]


@pytest.fixture(scope="module")
def u_map():
    """A 600x700 room split by a wall at x=290..310 from the top down to y=100 (a U shape):
    points left and right of the wall are near in a straight line but far by walking."""
    walls = _box(0, 0, 600, 700)
    # the divider: a thin solid block from y=100 to the top wall (open side on the right)
    walls += [[(290, 700), (290, 100)], [(290, 100), (310, 100)], [(310, 100), (310, 700)]]
    walls = np.array(walls, float)
    return MapGeometry(walls, one_sided=np.ones(len(walls), bool))


def test_difficulty_binning_boundaries():
    assert difficulty_of(0.0) == "easy"
    assert difficulty_of(199.99) == "easy"
    assert difficulty_of(200.0) == "medium"
    assert difficulty_of(399.99) == "medium"
    assert difficulty_of(400.0) == "hard"
    assert difficulty_of(599.99) == "hard"
    assert difficulty_of(600.0) is None
    assert difficulty_of(50.0, {"near": (0, 100)}) == "near"
    with pytest.raises(ValueError, match="distance"):
        difficulty_of(-1.0)


def test_random_spawn_pairs_use_geodesic_distance(u_map):
    pairs = random_spawn_pairs(u_map, n_per_level=12, seed=0)
    assert list(pairs) == ["easy", "medium", "hard"]
    euclid_short = 0
    for lv, ps in pairs.items():
        lo, hi = RANDOM_SPAWN_RINGS[lv]
        assert len(ps) == 12
        for s, g in ps:
            for x, y, a in (s, g):
                assert x == int(x) and y == int(y) and 0 <= a < 360
                assert u_map.is_free(x, y)
            d = u_map.geodesic_distance(s[:2], g[:2])
            # ring membership is decided on the grid field (<= 2.7% over, ~1 cell snapping)
            assert lo - 12 <= d < hi + 12, (lv, s, g, d)
            assert difficulty_of(float(u_map.lookup(u_map.distance_field(s[:2]), np.array(g[:2])))) == lv
            euclid_short += math.dist(s[:2], g[:2]) < lo - 50
    # around the divider a straight-line distance would put some goals in an easier ring
    assert euclid_short >= 1


def test_random_spawn_pairs_deterministic(u_map):
    a = random_spawn_pairs(u_map, n_per_level=5, seed=7)
    b = random_spawn_pairs(u_map, n_per_level=5, seed=7)
    c = random_spawn_pairs(u_map, n_per_level=5, seed=8)
    assert a == b and a != c


def test_random_spawn_ring_too_large_raises():
    walls = np.array(_box(0, 0, 256, 256), float)
    geo = MapGeometry(walls, one_sided=np.ones(4, bool))
    with pytest.raises(ValueError, match="too small"):
        random_spawn_pairs(geo, n_per_level=2, seed=0, levels=["hard"], max_starts=20)
    with pytest.raises(ValueError, match="levels"):
        random_spawn_pairs(geo, n_per_level=2, levels=["extreme"])
    with pytest.raises(ValueError, match="n_per_level"):
        random_spawn_pairs(geo, n_per_level=0)


@pytest.mark.skipif(not (SPTM / "deepmind_small.wad_manymaps_test.wad").is_file(),
                    reason=f"SPTM maps not found at {SPTM}")
def test_fixed_spawn_pairs_on_test1():
    geo = MapGeometry.from_wad(SPTM / "deepmind_small.wad_manymaps_test.wad", "MAP05")
    pairs = fixed_spawn_pairs(geo, n_per_level=20, seed=0)
    assert list(pairs) == ["easy", "medium", "hard", "hardest"]
    for lv, ps in pairs.items():
        assert len(ps) == 20
        for s, g in ps:
            assert s == FIXED_SPAWN_START
            assert geo.is_free(g[0], g[1])
            # inside one of the level's discs (up to the integer truncation)
            assert any(math.dist(g[:2], d[:2]) <= d[2] + 1.5 for d in FIXED_SPAWN_DISCS[lv])
    tasks = pairs_to_tasks(pairs, FIXED_SPAWN_BUDGETS)
    assert [t.budget for t in tasks[::20]] == [100, 200, 300, 400]


def test_fixed_spawn_bad_start_raises(u_map):
    with pytest.raises(ValueError, match="not in free space"):
        fixed_spawn_pairs(u_map, start=(300.0, 500.0, 0.0), discs={"a": [(100, 100, 20)]})
    with pytest.raises(ValueError, match="no free goal"):
        fixed_spawn_pairs(u_map, start=(100.0, 100.0, 0.0), discs={"a": [(300, 600, 5)]}, max_tries=50)


def test_pair_file_round_trip(u_map, tmp_path):
    pairs = random_spawn_pairs(u_map, n_per_level=4, seed=1)
    path = save_pairs(tmp_path / "pairs.json", pairs, RANDOM_SPAWN_BUDGETS, meta={"seed": 1})
    doc = json.loads(path.read_text())
    assert doc["format"] == "torchrl_sfl.tasks/1" and doc["budgets"] == RANDOM_SPAWN_BUDGETS
    assert doc["pairs"]["easy"][0] == [list(pairs["easy"][0][0]), list(pairs["easy"][0][1])]
    loaded, budgets, meta_doc = load_pairs(path)
    assert loaded == pairs and budgets == RANDOM_SPAWN_BUDGETS and meta_doc["meta"] == {"seed": 1}
    tasks = load_tasks(path)
    assert tasks == pairs_to_tasks(pairs, RANDOM_SPAWN_BUDGETS)
    assert all(isinstance(t, Task) for t in tasks)
    assert [t.difficulty for t in tasks] == ["easy"] * 4 + ["medium"] * 4 + ["hard"] * 4
    assert tasks[5].budget == 200 and tasks[5].start == pairs["medium"][1][0]


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


def test_pair_file_bad_input(tmp_path):
    good = {"format": "torchrl_sfl.tasks/1", "budgets": {"easy": 100},
            "pairs": {"easy": [[[1, 2, 0], [3, 4, 90]]]}}
    assert len(load_tasks(_write(tmp_path / "ok.json", good))) == 1
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_tasks(tmp_path / "missing.json")
    (tmp_path / "garbage.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_tasks(tmp_path / "garbage.json")
    with pytest.raises(ValueError, match="'pairs' is empty"):
        load_tasks(_write(tmp_path / "empty.json", {**good, "pairs": {}}))
    with pytest.raises(ValueError, match="'easy' has no pairs"):
        load_tasks(_write(tmp_path / "empty_level.json", {**good, "pairs": {"easy": []}}))
    bad = {**good, "pairs": {"easy": [[[1, 2, 0], [3, 4, 90]], [[1, 2], [3, 4, 90]]]}}
    with pytest.raises(ValueError, match=r"pair easy\[1\].*malformed"):
        load_tasks(_write(tmp_path / "malformed.json", bad))
    with pytest.raises(ValueError, match="no budget for difficulty 'easy'"):
        load_tasks(_write(tmp_path / "nobudget.json", {**good, "budgets": {}}))
    with pytest.raises(ValueError, match="format"):
        load_tasks(_write(tmp_path / "noformat.json", {"pairs": good["pairs"], "budgets": good["budgets"]}))
    with pytest.raises(ValueError, match="budget of 'easy'"):
        load_tasks(_write(tmp_path / "badbudget.json", {**good, "budgets": {"easy": 0}}))


def test_euclidean_metric_bins_by_straight_line(u_map):
    pairs = random_spawn_pairs(u_map, n_per_level=6, seed=2, metric="euclidean")
    longer = 0
    for lv, ps in pairs.items():
        lo, hi = RANDOM_SPAWN_RINGS[lv]
        for s, g in ps:
            assert lo <= math.dist(s[:2], g[:2]) < hi
            longer += u_map.geodesic_distance(s[:2], g[:2]) > hi + 12
    assert longer >= 1  # goals behind the divider are farther by walking
    with pytest.raises(ValueError, match="metric"):
        random_spawn_pairs(u_map, n_per_level=1, metric="manhattan")


def test_euclidean_radial_sampler(u_map):
    pairs = random_spawn_pairs(u_map, n_per_level=8, seed=4, metric="euclidean_radial")
    for lv, ps in pairs.items():
        lo, hi = RANDOM_SPAWN_RINGS[lv]
        assert len(ps) == 8
        for s, g in ps:
            assert lo <= math.dist(s[:2], g[:2]) < hi
            assert u_map.is_free(g[0], g[1]) and math.isfinite(u_map.geodesic_distance(s[:2], g[:2]))
