"""Evaluation of goal-conditioned policies: tasks, per-seed results, success tables."""

from torchrl_sfl.evaluation.evaluator import (
    EvalResult,
    EvalTable,
    Evaluator,
    Task,
    aggregate,
    format_mean_se,
    mean_se,
)

__all__ = ["Task", "EvalResult", "EvalTable", "Evaluator", "aggregate", "mean_se", "format_mean_se"]
