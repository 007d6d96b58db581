"""Progress bars of the long jobs beside training's own (:class:`~torchrl_sfl.agents.SFLTrainer`
shows steps/s, landmarks, edges and the last evaluation's success): evaluations, through
:meth:`~torchrl_sfl.evaluation.Evaluator.run`'s ``callback``.
"""

from __future__ import annotations

import torch

__all__ = ["EvalProgress"]


class EvalProgress:
    """A tqdm bar over an evaluation's episodes, with the running success rate.

    Pass it as ``Evaluator.run(..., callback=bar)`` inside ``with EvalProgress(...) as bar``;
    ``enabled=False`` (``--no-progress``) shows nothing.

    Args:
        total: episodes the evaluation runs (tasks x episodes per task).
        desc: the bar's label.
        enabled: show the bar.

    Example:
        >>> with EvalProgress(4, enabled=False) as bar:
        ...     bar.episodes
        0
    """

    def __init__(self, total: int, desc: str = "eval", *, enabled: bool = True, success_key: str = "success"):
        self.total, self.desc, self.enabled, self.success_key = int(total), desc, enabled, success_key
        self.episodes = 0
        self.successes = 0
        self._bar = None

    def __enter__(self) -> "EvalProgress":
        if self.enabled:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, desc=self.desc, unit="ep", leave=False)
        return self

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.close()
        return False

    def __call__(self, tasks, rollout, mask: torch.Tensor) -> None:
        """``Evaluator.run``'s callback: count the rollout's episodes (padding envs have no task)."""
        real = [i for i, t in enumerate(tasks) if t is not None]
        n = min(len(real), self.total - self.episodes)
        if n <= 0:
            return
        succ = (rollout.get(("next", self.success_key)).reshape(*rollout.shape, -1).any(-1) & mask).any(-1)
        self.episodes += n
        self.successes += int(succ[real[:n]].sum())
        if self._bar is not None:
            self._bar.update(n)
            self._bar.set_postfix(success=f"{self.successes / self.episodes:.0%}")
