"""The ``run(iterations, callback)`` loop shared by the trainers."""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict

__all__ = ["run_steps"]


def run_steps(step: Callable[[], TensorDict], iterations: int,
              callback: Callable[[TensorDict], bool | None] | None = None) -> TensorDict:
    """Call ``step()`` ``iterations`` times and stack its metrics (batch ``[steps]``).

    ``callback`` sees each step's metrics (e.g. to update a progress bar); returning True
    stops early.
    """
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be a non-negative int; got {iterations!r}.")
    history = []
    for _ in range(iterations):
        metrics = step()
        history.append(metrics)
        if callback is not None and callback(metrics):
            break
    if not history:
        return TensorDict({}, batch_size=[0])
    return torch.stack(history)
