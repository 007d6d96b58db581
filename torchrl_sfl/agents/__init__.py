"""Agents: SFL (config, builders, trainer, checkpoints, clean shutdown) and the MSS baseline."""

from torchrl_sfl.agents.build import (
    FEATURE_LR,
    build_sfl_losses,
    build_sfl_modules,
    build_sfl_optimizers,
    build_sfl_replay,
    build_sfl_target_updater,
)
from torchrl_sfl.agents.checkpoint import (
    FORMAT_VERSION,
    atomic_save,
    atomic_write_text,
    check_resume,
    delete_checkpoint,
    load_checkpoint,
    previous_checkpoint,
    read_checkpoint_meta,
    run_args_differences,
    save_checkpoint,
    trim_csv_log,
    verify_checkpoint,
)
from torchrl_sfl.agents.config import PRESETS, SFLConfig, format_overrides, parse_overrides
from torchrl_sfl.agents.finite import NonFiniteError, check_finite, first_non_finite
from torchrl_sfl.agents.mss import MSS_PRESETS, MSSConfig, MSSTrainer, evaluate_mss, make_mss_env
from torchrl_sfl.agents.shutdown import SignalStop, TrainingInterrupted, exit_interrupted, interrupted_message
from torchrl_sfl.agents.trainer import SFLTrainer, check_categorical_actions, with_shared_features

__all__ = [
    "FEATURE_LR",
    "FORMAT_VERSION",
    "MSS_PRESETS",
    "MSSConfig",
    "MSSTrainer",
    "NonFiniteError",
    "PRESETS",
    "SFLConfig",
    "SFLTrainer",
    "SignalStop",
    "TrainingInterrupted",
    "atomic_save",
    "atomic_write_text",
    "build_sfl_losses",
    "build_sfl_modules",
    "build_sfl_optimizers",
    "build_sfl_replay",
    "build_sfl_target_updater",
    "check_categorical_actions",
    "check_finite",
    "check_resume",
    "delete_checkpoint",
    "evaluate_mss",
    "exit_interrupted",
    "first_non_finite",
    "format_overrides",
    "interrupted_message",
    "load_checkpoint",
    "make_mss_env",
    "parse_overrides",
    "previous_checkpoint",
    "read_checkpoint_meta",
    "run_args_differences",
    "save_checkpoint",
    "trim_csv_log",
    "verify_checkpoint",
    "with_shared_features",
]
