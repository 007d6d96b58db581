"""Validation of SFLConfig and MSSConfig: one rule per field, one test per bad input.

Every bad value raises a ``ValueError`` that names the field (``SFLConfig.<field>=``) with its
value and what is allowed; ``--set`` values of the wrong kind are refused while parsing.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from torchrl_sfl.agents import MSSConfig, SFLConfig, parse_overrides
from torchrl_sfl.agents.config import PRESETS, SFL_CROSS_RULES, SFL_RULES
from torchrl_sfl.agents.mss import MSS_CROSS_RULES, MSS_PRESETS, MSS_RULES


# ------------------------------------------------------------------------ every field has a rule
@pytest.mark.parametrize("cls,rules,cross", [(SFLConfig, SFL_RULES, SFL_CROSS_RULES),
                                             (MSSConfig, MSS_RULES, MSS_CROSS_RULES)], ids=["SFLConfig", "MSSConfig"])
def test_every_config_field_has_a_rule(cls, rules, cross):
    fields = [f.name for f in dataclasses.fields(cls)]
    missing = [name for name in fields if name not in rules]
    assert not missing, f"{cls.__name__} fields without a rule in its table: {missing}; add one for each"
    stale = sorted(set(rules) - set(fields))
    assert not stale, f"rules for fields {cls.__name__} no longer has: {stale}"
    assert {r.field for r in cross} <= set(fields)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_passes_the_rules(name):
    SFLConfig.preset(name)


def test_mss_presets_pass_the_rules():
    for cfg in MSS_PRESETS.values():
        dataclasses.replace(cfg)


# ------------------------------------------------------------------------ SFLConfig: bad inputs
# (field, bad value, extra fields): each must raise ValueError naming "SFLConfig.<field>="
SFL_BAD = [
    # types: int fields refuse floats, strings and bools; float fields refuse strings and bools
    ("lr", "abc", {}),
    ("lr", float("nan"), {}),
    ("lr", float("inf"), {}),
    ("gamma", True, {}),
    ("batch_size", 64.0, {}),
    ("n_add", 4000.0, {}),
    ("total_frames", 1e5, {}),
    ("num_envs", "8", {}),
    ("max_landmarks", 1e3, {}),
    ("window", 2.5, {}),
    ("seed", 1.5, {}),
    ("target_update", True, {}),
    ("sf_hidden", 512, {}),
    ("sf_hidden", (512.0,), {}),
    ("sf_hidden", ("a",), {}),
    ("sf_batch_norm", 1, {}),
    ("sf_center", "yes", {}),
    ("symmetric_counts", None, {}),
    ("eval_replan", "no", {}),
    ("train_terminate_on_goal", 0, {}),
    ("eval_n_land", 2.5, {}),
    ("edge_filter", 2.0, {}),
    ("delta_edge", None, {}),
    ("delta_local", "high", {}),
    ("max_transition_gap", 1.5, {}),
    ("tcl_triplets_per_slice", "4", {}),
    ("rules", None, {}),
    # ranges
    ("lr", 0, {}),
    ("lr", -1e-3, {}),
    ("gamma", 1.0, {}),
    ("gamma", 0.0, {}),
    ("gamma", -0.5, {}),
    ("n_steps", 0, {}),
    ("replay_size", 0, {}),
    ("target_update", 0, {}),
    ("grad_clip", 0.0, {}),
    ("sf_delta_clip", 0.0, {}),
    ("sf_output_scale", "big", {}),
    ("sf_output_scale", -1.0, {}),
    ("sf_hidden", (512, 0), {}),
    ("feature_dim", 0, {}),
    ("tcl_triplets_per_slice", 0, {}),
    ("feature_train_frames", -1, {}),
    ("max_landmarks", 0, {}),
    ("delta_add", 1.5, {}),
    ("delta_add", -2.0, {}),
    ("delta_local", 1.5, {}),
    ("delta_edge", -1, {}),
    ("delta_edge", "mean", {}),
    ("n_cand", 0, {}),
    ("n_add", 0, {}),
    ("n_update", 0, {}),
    ("n_form_edges", 0, {}),
    ("window", 0, {}),
    ("edge_filter", 0, {}),
    ("edge_filter", "none", {}),
    ("rules", "paper", {}),
    ("max_transition_gap", -1, {}),
    ("replace", "foo", {}),
    ("candidate_order", "oldest", {}),
    ("candidate_capacity", 0, {}),
    ("n_front", 0, {}),
    ("n_explore", 0, {}),
    ("n_land", 0, {}),
    ("eps_train", 1.5, {}),
    ("eps_eval", -0.1, {}),
    ("eval_goal_link", "far", {}),
    ("eval_goal_steps", 0, {}),
    ("eval_n_land", 0, {}),
    ("eval_avoid_loops", -1, {}),
    ("num_envs", 0, {}),
    ("frames_per_update", 0, {}),
    ("init_random_frames", -5, {}),
    ("slice_len", 8, {}),
    ("eval_interval", -1, {}),
    ("checkpoint_interval", -1, {}),
    ("seed", -1, {}),
    # rules between fields
    ("frames_per_batch", 100, {"num_envs": 8}),
    ("total_frames", 64, {"num_envs": 8, "frames_per_batch": 128}),
    ("slice_len", 16, {"n_steps": 20}),
    ("batch_size", 100, {"slice_len": 16}),
    ("replay_size", 64, {"batch_size": 128}),
    ("replay_size", 64, {"batch_size": 64, "slice_len": 16}),
]


@pytest.mark.parametrize("field,value,extra", SFL_BAD, ids=[f"{f}={v!r}" for f, v, _ in SFL_BAD])
def test_sfl_config_refuses_a_bad_value_by_name(field, value, extra):
    with pytest.raises(ValueError, match=rf"SFLConfig\.{field}=") as info:
        SFLConfig.preset("minigrid-fourroom", **{**extra, field: value})
    msg = str(info.value)
    assert repr(value) in msg and "expected" in msg or "True or False" in msg


def test_sfl_type_messages_say_the_kind_and_the_fix():
    with pytest.raises(ValueError, match=r"SFLConfig\.lr='abc' must be a number; expected a learning rate > 0"):
        SFLConfig(lr="abc")
    with pytest.raises(ValueError, match=r"SFLConfig\.n_add=4000\.0 must be an integer"):
        SFLConfig(n_add=4000.0)
    with pytest.raises(ValueError, match=r"SFLConfig\.eval_n_land=2\.5 must be an integer or None"):
        SFLConfig(eval_n_land=2.5)
    with pytest.raises(ValueError, match=r"sf_center=1 must be True or False.*--set sf_center=False"):
        SFLConfig(sf_center=1)
    with pytest.raises(ValueError, match=r"gamma=1\.0 is invalid; expected a discount with 0 < gamma < 1"):
        SFLConfig(gamma=1.0)
    # a rule between fields quotes the other field's value
    with pytest.raises(ValueError, match=r"replay_size=100 is invalid; expected >= batch_size=128"):
        SFLConfig(replay_size=100)


def test_sfl_config_accepts_what_the_rules_allow():
    cfg = SFLConfig.preset("minigrid-fourroom", lr=1, gamma=0.5, delta_local=1, delta_add=-1, sf_output_scale=2,
                           edge_filter=5, eval_n_land=None, feature_train_frames=0, sf_hidden=[64, 32],
                           n_add=np.int64(500), eps_train=0, checkpoint_interval=0)
    assert cfg.sf_hidden == (64, 32)  # a list is stored as the tuple it means
    assert SFLConfig(sf_hidden=()).sf_hidden == ()
    assert SFLConfig(edge_filter="temporal-slot", delta_edge="median").edge_filter == "temporal-slot"


# ------------------------------------------------------------------------ --set parsing
PARSE_BAD = [
    ("lr=abc", r"--set lr=abc: SFLConfig\.lr='abc' must be a number"),
    ("n_add=4e3", r"--set n_add=4e3: SFLConfig\.n_add=4000\.0 must be an integer"),
    ("batch_size=64.0", r"SFLConfig\.batch_size=64\.0 must be an integer"),
    ("sf_hidden=512", r"SFLConfig\.sf_hidden=512 must be a tuple of integers.*sf_hidden=\(512, 256\)"),
    ("eval_replan=no", r"SFLConfig\.eval_replan='no' must be True or False"),
    ("gamma=high", r"SFLConfig\.gamma='high' must be a number"),
    ("n_add", r"expected FIELD=VALUE"),
]


@pytest.mark.parametrize("item,match", PARSE_BAD, ids=[item for item, _ in PARSE_BAD])
def test_parse_overrides_refuses_a_value_of_the_wrong_kind(item, match):
    with pytest.raises(ValueError, match=match):
        parse_overrides([item])


def test_parse_overrides_reads_none_and_booleans_in_any_case():
    assert parse_overrides(["edge_filter=none", "delta_local=NULL", "sf_center=True", "eval_replan=FALSE"]) == {
        "edge_filter": None, "delta_local": None, "sf_center": True, "eval_replan": False}
    # ranges and unknown names are the config's: parsing keeps them for SFLConfig.preset to refuse
    assert parse_overrides(["gamma=1.0", "top_k=none"]) == {"gamma": 1.0, "top_k": None}
    with pytest.raises(ValueError, match=r"unknown SFLConfig fields \['top_k'\]"):
        SFLConfig.preset("minigrid-fourroom", **parse_overrides(["top_k=none"]))


# ------------------------------------------------------------------------ MSSConfig: bad inputs
MSS_BAD = [
    ("lr", "x"), ("lr", 0.0), ("batch_size", 2.5), ("batch_size", 0), ("buffer_size", 10), ("gamma", 1.0),
    ("gamma", -0.5), ("target_update_interval", 0), ("clip_threshold", 3.0), ("max_landmarks", True),
    ("max_landmarks", 0), ("her_future_limit", 0), ("eps_plan", 1.5), ("eps_explore", -0.1), ("eps_eval", 2),
    ("her_relabel_ratio", 1.5), ("landmark_pool_size", 5), ("landmark_interval", 0), ("warmup_steps", -1),
    ("warmup_steps", 1.5), ("frames_per_batch", 0), ("updates_per_step", -1), ("updates_per_step", "1"),
    ("loss_function", "l3"), ("grad_clip", 0.0), ("feature_dim", 0), ("hidden", 0), ("hidden", 512.0),
    ("reach_distance", -1.0), ("eps_plan_act", 1.2), ("target_clamp", 1), ("forward_coef", -0.5),
    ("planner_rule", "soft"), ("planner_heat", 0.0), ("fps_space", "pixels"), ("train_terminate_on_goal", "no"),
]


@pytest.mark.parametrize("field,value", MSS_BAD, ids=[f"{f}={v!r}" for f, v in MSS_BAD])
def test_mss_config_refuses_a_bad_value_by_name(field, value):
    with pytest.raises(ValueError, match=rf"MSSConfig\.{field}="):
        MSSConfig.fourroom(**{field: value})
    with pytest.raises(ValueError, match=rf"MSSConfig\.{field}="):  # dataclasses.replace checks too
        dataclasses.replace(MSS_PRESETS["multiroom"], **{field: value})


def test_mss_config_accepts_ints_for_float_fields():
    cfg = MSSConfig.fourroom(lr=1, clip_threshold=-3, updates_per_step=1, reach_distance=0)
    assert (cfg.lr, cfg.clip_threshold) == (1, -3)
