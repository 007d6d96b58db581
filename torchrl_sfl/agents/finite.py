"""The non-finite guard: a NaN or infinite loss, gradient or weight stops training by name.

The trainers check each loss before its backward pass and the gradient norm before the
optimiser step, so that the step that would make the weights NaN is never taken; they raise
:class:`NonFiniteError` naming the loss and the env step. :func:`first_non_finite` names the
first non-finite tensor of a model's state (weights that turned NaN some other way).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import torch

__all__ = ["NonFiniteError", "check_finite", "first_non_finite"]


class NonFiniteError(RuntimeError):
    """Training met a non-finite loss, gradient or weight and stopped.

    Attributes:
        key: what was not finite: a loss key (``"loss_sf"``), ``"gradient of loss_sf"``, or a
            weight's name.
        frames: the env steps collected when it happened.
        checkpoint: the checkpoint written with the last finite state, or ``None`` when none
            was written (no checkpoint path, or the weights were not finite).
    """

    def __init__(self, message: str, *, key: str, frames: int, checkpoint: str | os.PathLike | None = None) -> None:
        super().__init__(message)
        self.key, self.frames = key, int(frames)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None


def first_non_finite(named: Iterable[tuple[str, torch.Tensor]]) -> str | None:
    """The name of the first floating-point tensor holding a NaN or an infinity, else ``None``.

    Example:
        >>> first_non_finite([("a", torch.ones(2)), ("b", torch.tensor([1.0, float("nan")]))])
        'b'
    """
    for name, t in named:
        if torch.is_tensor(t) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            return name
    return None


def check_finite(key: str, value: torch.Tensor, *, frames: int, what: str = "training") -> None:
    """Raise :class:`NonFiniteError` if the scalar ``value`` (a loss or a gradient norm) is not finite.

    Args:
        key: its name, e.g. ``"loss"`` or ``"gradient of loss"``.
        value: a scalar tensor.

    Keyword Args:
        frames: the env steps collected so far (named in the message).
        what: what stops, for the message.

    Example:
        >>> try:
        ...     check_finite("loss", torch.tensor(float("inf")), frames=64, what="MSS training")
        ... except NonFiniteError as e:
        ...     print(e.key, e.frames)
        loss 64
    """
    value = value.detach()
    if not bool(torch.isfinite(value)):
        raise NonFiniteError(
            f"{key} is {float(value)} at env step {frames}: {what} stopped before the optimiser step; look for "
            "NaN or infinite observations or rewards, or lower the learning rate",
            key=key,
            frames=frames,
        )
