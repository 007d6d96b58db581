"""Evaluation of goal-conditioned policies: tasks, per-seed results, success tables, and
ground-truth pose diagnostics of a landmark graph (``PoseDiagnosticsTrainer``, imported
lazily: it needs the agents package)."""

from torchrl_sfl.evaluation.evaluator import (
    EvalResult,
    EvalTable,
    Evaluator,
    Task,
    aggregate,
    format_mean_se,
    mean_se,
)

__all__ = ["Task", "EvalResult", "EvalTable", "Evaluator", "aggregate", "mean_se", "format_mean_se",
           "PoseDiagnosticsTrainer"]


def __getattr__(name: str):
    if name == "PoseDiagnosticsTrainer":
        from torchrl_sfl.evaluation.pose_diagnostics import PoseDiagnosticsTrainer

        return PoseDiagnosticsTrainer
    raise AttributeError(f"module 'torchrl_sfl.evaluation' has no attribute {name!r}")
