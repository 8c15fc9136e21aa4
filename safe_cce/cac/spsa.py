"""Simultaneous-perturbation gradient estimates (SPSA), the actor's gradient in CAC."""
from __future__ import annotations

from typing import Callable, Sequence

import torch

__all__ = ["rademacher", "spsa_gradient"]


def rademacher(shape: Sequence[int], generator: torch.Generator, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Independent +-1 entries with probability 1/2 each, drawn from ``generator``."""
    bits = torch.randint(0, 2, tuple(shape), generator=generator, device=device)
    return (2 * bits - 1).to(dtype)


def spsa_gradient(
    f: Callable[[torch.Tensor], torch.Tensor],
    theta: torch.Tensor,
    delta: float,
    generator: torch.Generator,
    num_samples: int = 1,
    *,
    two_sided: bool = False,
) -> torch.Tensor:
    """Average of ``num_samples`` SPSA estimates of the gradient of ``f`` at ``theta``.

    One estimate is ``(f(theta + delta Delta) - f(theta)) / (delta Delta_i)`` for every
    coordinate ``i`` with Rademacher ``Delta`` (the one-sided form the actor uses: nominal and
    perturbed simulation), or ``(f(theta + delta Delta) - f(theta - delta Delta)) / (2 delta Delta_i)``
    when ``two_sided``. All perturbations are evaluated in one batched call of ``f``.

    Args:
        f: maps ``[..., d]`` to ``[...]``.
        theta: ``[*B, d]`` points (each row gets its own estimate).
        delta: perturbation size > 0.
        generator: source of the perturbations.
        num_samples: number of perturbations averaged.
        two_sided: use the symmetric difference.

    Returns:
        ``[*B, d]`` gradient estimates.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> est = spsa_gradient(lambda x: x @ torch.tensor([1.0, -2.0]), torch.zeros(2), 0.1, g, 8)
        >>> torch.allclose(est, torch.tensor([1.0, -2.0]), atol=1.5)
        True
    """
    if not delta > 0:
        raise ValueError(f"delta must be > 0; got {delta}.")
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples must be a positive int; got {num_samples!r}.")
    Delta = rademacher((num_samples, *theta.shape), generator, dtype=theta.dtype, device=theta.device)
    plus = f(theta + delta * Delta)  # [M, *B]
    if two_sided:
        diff = (plus - f(theta - delta * Delta)) / 2
    else:
        diff = plus - f(theta).unsqueeze(0)
    return (diff.unsqueeze(-1) / (delta * Delta)).mean(0)
