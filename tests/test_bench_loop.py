"""The whole-loop benchmark at a tiny size: it runs, its shares and ratios add up, and
``--num-envs`` fits the scaling exponents."""

from __future__ import annotations

import json

import pytest

from benchmarks.bench_loop import main, render, scaling_exponents


def test_bench_loop_runs_fourroom_at_two_env_counts(tmp_path):
    path = tmp_path / "b.json"
    results = main(["--preset", "minigrid-fourroom", "--phase", "learning", "--frames", "128", "--warmup", "128",
                    "--num-envs", "2", "4", "--json", str(path)])
    assert [(r["num_envs"], r["phase"]) for r in results] == [(2, "learning"), (4, "learning")]
    for r in results:
        assert r["frames"] == 128 and r["random_frames"] == 128  # one random batch after each loop batch
        assert r["learner_steps"] == 128 // 8 and r["learner_steps_per_env_step"] == pytest.approx(1 / 8)
        assert sum(r["share"].values()) == pytest.approx(1.0, abs=3e-3) and all(v >= 0 for v in r["share"].values())
        assert r["ratio_to_random"] == pytest.approx(r["loop_steps_per_s"] / r["random_collection_steps_per_s"],
                                                     rel=1e-2, abs=1e-3)  # (rounded to 3 decimals)
        ms = r["ms_per_vector_step"]
        assert ms["loop"] == pytest.approx(sum(ms[k] for k in ("env", "policy", "learner", "graph", "replay")),
                                           rel=1e-2)
        assert 0 < ms["env_step"] <= ms["env"] + 1e-3 and r["cpu_ratio_to_random"] > 0
    saved = json.loads(path.read_text())
    assert set(saved["scaling_exponents"]) == {"minigrid-fourroom/learning"}
    assert "k (loop)" in render(results) and "| minigrid-fourroom | learning | 4 |" in render(results)


def test_scaling_exponents_fit_power_laws_per_preset_and_phase():
    rows = [{"preset": "p", "phase": ph, "num_envs": n, "ms_per_vector_step": {"loop": 3.0 * n ** 0.5, "env": 1.0 * n}}
            for ph in ("learning", "frozen") for n in (4, 8, 16)]
    rows.append({"preset": "q", "phase": "learning", "num_envs": 8, "ms_per_vector_step": {"loop": 1.0, "env": 1.0}})
    fits = scaling_exponents(rows)
    assert set(fits) == {"p/learning", "p/frozen"}  # one env count: nothing to fit
    assert fits["p/frozen"]["loop"] == pytest.approx(0.5) and fits["p/frozen"]["env"] == pytest.approx(1.0)


def test_stack_encoding_switches_frame_sharing_and_the_row_copy_storage_off_and_back():
    from benchmarks.bench_loop import stack_encoding

    import torchrl_sfl.agents.build as build
    from torchrl_sfl.agents.replay_storage import RowCopyTensorStorage
    from torchrl_sfl.modules.vizdoom_encoder import ViZDoomEncoder

    before = ViZDoomEncoder.slice_features, ViZDoomEncoder.step_features
    with stack_encoding():
        assert ViZDoomEncoder.slice_features is None and ViZDoomEncoder.step_features is None
        replay = build.build_sfl_replay(build.SFLConfig.preset("minigrid-fourroom"))
        assert type(replay.storage) is not RowCopyTensorStorage
    assert (ViZDoomEncoder.slice_features, ViZDoomEncoder.step_features) == before
    assert build.RowCopyTensorStorage is RowCopyTensorStorage
    with stack_encoding(False):
        assert ViZDoomEncoder.slice_features is before[0]


def test_vizdoom_cpu_presets_bench_with_the_shipped_frozen_encoder_by_default():
    # as examples/sfl_vizdoom.py runs them: the frozen pretrained encoder, fixed-feature agent settings
    from benchmarks.bench_loop import features, make_setup, uses_pretrained

    from torchrl_sfl.agents.config import FIXED_FEATURE_AGENT_SETTINGS
    from torchrl_sfl.pretraining import FrozenStackEncoder

    env_fn, make_encoder, num_actions, extra = make_setup("vizdoom-cpu-fixed", seed=0)  # no engine started
    enc = make_encoder(None)
    assert isinstance(enc, FrozenStackEncoder) and num_actions == 7
    assert extra["feature_train_frames"] == 0 and extra["feature_dim"] == enc.feature_dim
    assert {k: extra[k] for k in FIXED_FEATURE_AGENT_SETTINGS} == FIXED_FEATURE_AGENT_SETTINGS
    assert env_fn.keywords["grayscale"] and not env_fn.keywords["random_start"]
    _, make_cpu, _, extra_cpu = make_setup("vizdoom-cpu-random", seed=0, encoder="cpu")
    assert extra_cpu == {} and not isinstance(make_cpu(None), FrozenStackEncoder)
    assert uses_pretrained("vizdoom-cpu-random", "pretrained")
    assert not uses_pretrained("minigrid-fourroom", "pretrained")
    assert features({"encoder": "pretrained", "phase": "fixed"}) == "pretrained encoder, fixed"
    assert features({"encoder": "minigrid", "phase": "frozen"}) == "frozen"
    with pytest.raises(ValueError, match="--encoder"):
        make_setup("vizdoom-cpu-fixed", seed=0, encoder="paper")



def test_result_rows_name_the_encoder_they_ran():
    from benchmarks.bench_loop import encoder_label

    assert encoder_label("vizdoom-cpu-random", "pretrained") == "pretrained"
    assert encoder_label("vizdoom-cpu-random", "cpu") == "cpu"
    assert encoder_label("vizdoom-fixed", "pretrained") == "paper"
    assert encoder_label("minigrid-multiroom", "cpu") == "minigrid"
