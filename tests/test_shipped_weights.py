"""The pretrained encoder weights shipped in the package: present, intact, made by the command
the docs name, from generated mazes only, and the ViZDoom CPU presets' default encoder."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_sfl.pretraining import FrozenStackEncoder
from torchrl_sfl.pretraining.data import PRETRAIN_SEED_BASE
from torchrl_sfl.pretraining.weights import (SHIPPED_COMMAND, SHIPPED_LABEL, SHIPPED_SHA256, SHIPPED_WEIGHTS,
                                             load_pretrained, read_record, resolve_weights, shipped_weights,
                                             weights_label)


def test_shipped_weights_load_with_their_published_hash_and_small():
    assert SHIPPED_WEIGHTS.is_file() and shipped_weights() == SHIPPED_WEIGHTS
    assert SHIPPED_WEIGHTS.stat().st_size < 3_000_000  # a small file may ship (bytes)
    loaded = load_pretrained(SHIPPED_WEIGHTS, expected_sha256=SHIPPED_SHA256)  # recomputes the hash
    assert loaded.record["weights_sha256"] == SHIPPED_SHA256
    sidecar = json.loads(SHIPPED_WEIGHTS.with_suffix(".json").read_text())
    assert sidecar["weights_sha256"] == SHIPPED_SHA256


def test_shipped_weights_were_made_by_the_documented_command():
    """The record's config holds every value that :data:`SHIPPED_COMMAND` sets."""
    config = read_record(SHIPPED_WEIGHTS)["config"]
    tokens = SHIPPED_COMMAND.split()
    flags = {tokens[i].lstrip("-").replace("-", "_"): tokens[i + 1]
             for i in range(len(tokens) - 1) if tokens[i].startswith("--") and tokens[i] not in ("--out",)}
    assert flags.pop("preset") == "cpu"
    for name, value in flags.items():
        assert str(config[name]) == value or float(config[name]) == float(value), name


def test_shipped_weights_saw_generated_mazes_only():
    """No evaluation map is in the data: every maze seed is a pretraining seed (>= the base),
    and no WAD file is named anywhere in the data record."""
    data = read_record(SHIPPED_WEIGHTS)["data"]
    text = json.dumps(data).lower()
    assert ".wad" not in text
    seeds = [s for part in data.values() for s in part["maze_seeds"]]
    assert seeds and min(seeds) >= PRETRAIN_SEED_BASE
    assert not set(data["train"]["maze_seeds"]) & set(data["held_out"]["maze_seeds"])


def test_the_pretrained_encoder_without_weights_is_the_shipped_one():
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings
    from torchrl_sfl.evaluation.pose_diagnostics import vizdoom_encoder

    choice = vizdoom_encoder("pretrained")
    assert isinstance(choice.encoder, FrozenStackEncoder) and choice.fixed and not choice.oracle
    assert choice.encoder.record["weights_sha256"] == SHIPPED_SHA256
    obs = torch.randint(0, 256, (3, *choice.encoder.obs_shape), dtype=torch.uint8)
    assert choice.encoder(obs).shape == (3, choice.encoder.feature_dim)
    env_kwargs, _, _, encoder = vizdoom_env_settings(maze="3x3", encoder="pretrained")
    c, h, _ = read_record(SHIPPED_WEIGHTS)["net_kwargs"]["frame_channels"], *read_record(SHIPPED_WEIGHTS)[
        "net_kwargs"]["frame_size"]
    assert encoder == "pretrained" and env_kwargs["grayscale"] == (c == 1) and env_kwargs["downsample"] == 120 // h


def test_the_vizdoom_example_defaults_to_the_shipped_encoder_on_cpu_presets(tmp_path):
    import torchrl_sfl.recipes.sfl_vizdoom as recipe

    args = recipe.parse_args(["--out", str(tmp_path)])
    assert args.encoder == "pretrained" and recipe.encoder_weights(args) == SHIPPED_WEIGHTS
    assert args.overrides == {}  # the fixed-feature agent settings come from vizdoom_config, not --set
    config = recipe.make_config(args, "vizdoom-cpu-fixed", seed=0, fixed_encoder=True)
    assert (config.frames_per_update, config.delta_add, config.feature_train_frames) == (8, 0.9, 0)
    from torchrl_sfl.envs.vizdoom_protocol import vizdoom_env_settings

    env_kwargs, _, preset, encoder = vizdoom_env_settings(maze="5x5", encoder=args.encoder)
    recorded = recipe.run_args(args, 0, env_kwargs, preset, encoder)
    assert recorded["--encoder"] == "pretrained" and recorded["--encoder-weights"] == SHIPPED_LABEL
    assert recipe.parse_args(["--out", str(tmp_path), "--encoder", "cpu"]).encoder == "cpu"
    assert recipe.parse_args(["--out", str(tmp_path), "--preset", "vizdoom-fixed"]).encoder is None  # paper


def test_missing_shipped_weights_name_the_command(monkeypatch, tmp_path):
    import torchrl_sfl.pretraining.weights as weights

    monkeypatch.setattr(weights, "SHIPPED_WEIGHTS", tmp_path / "none.pt")
    with pytest.raises(FileNotFoundError, match="python -m torchrl_sfl.pretraining"):
        weights.shipped_weights()


def test_shipped_encoder_policy_step_embeds_the_newest_frames_with_the_same_bits():
    # 8 envs (the ViZDoom CPU presets' policy step), one of which resets: the features equal
    # encoding the stacks, and each continuing env's newest frame is the only one embedded
    torch.set_num_threads(1)
    enc = FrozenStackEncoder.from_file(SHIPPED_WEIGHTS, device="cpu", expected_sha256=SHIPPED_SHA256)
    g = torch.Generator().manual_seed(0)
    raw = torch.randint(0, 256, (8, 9, *enc.embedding.frame_shape), dtype=torch.uint8, generator=g)
    cache = {}
    with torch.no_grad():
        for t in range(6):
            obs = raw[:, t : t + 4].flatten(1, 2).clone()
            if t == 4:  # env 2 starts an episode: its first frame 4 times
                obs[2] = raw[2, t + 3].expand(4, -1, -1)
            before = cache.get("encoded", 0)
            assert torch.equal(enc.step_features(obs, cache), enc(obs)), t
            assert cache["encoded"] - before == {0: 32, 4: 7 + 4, 5: 7 + 4}.get(t, 8), t
    assert not cache.get("disabled") and cache["reused"] == 3 * (8 * 3 + 7 * 2)  # t = 1, 2, 3; t = 4, 5


def test_runs_record_the_shipped_weights_by_hash_and_read_them_back(tmp_path):
    """A run records the shipped file as ``shipped:<hash>`` (it resumes after a reinstall moves
    the package), any other file by its path; both resolve to the file."""
    assert weights_label(SHIPPED_WEIGHTS) == SHIPPED_LABEL and resolve_weights(SHIPPED_LABEL) == SHIPPED_WEIGHTS
    other = tmp_path / "encoder.pt"
    other.write_bytes(SHIPPED_WEIGHTS.read_bytes())  # the same bytes elsewhere: a user's file, by path
    assert weights_label(other) == str(other) and resolve_weights(str(other)) == other
    with pytest.raises(ValueError, match="another torchrl-sfl"):
        resolve_weights("shipped:000000000000")
