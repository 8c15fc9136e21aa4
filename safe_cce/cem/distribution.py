"""Gaussian search distribution over flattened policy parameters for (constrained) CEM."""
from __future__ import annotations

from typing import Literal

import torch
from torch import nn

__all__ = ["GaussianSearchDistribution"]


class GaussianSearchDistribution(nn.Module):
    """Axis-aligned Gaussian ``N(mean, diag(std^2))`` refit to weighted elites.

    The mean follows Algorithm 1 line 9 of Off-Pol-CCE, a smoothed weighted elite mean
    ``v <- s_p * sum_k w_k theta_k + (1 - s_p) * v``. With ``covariance="identity"`` the
    standard deviation stays fixed (the paper uses ``N(v, I)``, i.e. ``std=1``); with
    ``"diagonal"`` it is refit per coordinate as
    ``std <- max(min_std, s_std * sqrt(sum_k w_k (theta_k - m)^2) + (1 - s_std) * std)``,
    where ``m = sum_k w_k theta_k`` is the (unsmoothed) weighted elite mean, so the spread is
    the weighted maximum-likelihood fit of the elites; the floor keeps the search alive.

    It is an ``nn.Module`` with buffers ``mean`` and ``std`` only, so ``.to(device)``,
    ``state_dict()`` and ``load_state_dict()`` work as usual.

    Args:
        mean: ``[d]`` initial mean ``v_1``.
        std: initial standard deviation, a float or a ``[d]`` tensor. Default 1.0.

    Keyword Args:
        covariance: ``"identity"`` (fixed std, the paper) or ``"diagonal"`` (refit std).
        smoothing: ``s_p`` in ``(0, 1]`` for the mean; 1 means no smoothing. Default 0.9.
        std_smoothing: smoothing of the std refit in ``(0, 1]``. Default 0.5: shrinking the
            std more slowly than the mean moves guards against the premature collapse CEM is
            prone to (on the test problems, 0.9 stalled short of the optimum for some seeds).
        min_std: floor on every std after a diagonal refit. Default 1e-2.

    Examples:
        >>> dist = GaussianSearchDistribution(torch.zeros(3), 0.5, covariance="diagonal")
        >>> g = torch.Generator().manual_seed(0)
        >>> theta = dist.sample(20, g)
        >>> theta.shape
        torch.Size([20, 3])
        >>> dist.update(theta[:4])  # uniform weights
        >>> dist.mean.shape, bool((dist.std >= 1e-2).all())
        (torch.Size([3]), True)
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(
        self,
        mean: torch.Tensor,
        std: float | torch.Tensor = 1.0,
        *,
        covariance: Literal["identity", "diagonal"] = "identity",
        smoothing: float = 0.9,
        std_smoothing: float = 0.5,
        min_std: float = 1e-2,
    ) -> None:
        super().__init__()
        mean = torch.as_tensor(mean)
        if not mean.is_floating_point():
            mean = mean.to(torch.get_default_dtype())
        if mean.dim() != 1 or mean.numel() == 0:
            raise ValueError(f"mean must be a non-empty 1-D tensor [d]; got shape {tuple(mean.shape)}.")
        std_t = torch.as_tensor(std, dtype=mean.dtype, device=mean.device)
        if std_t.dim() == 0:
            std_t = std_t.expand_as(mean)
        if std_t.shape != mean.shape:
            raise ValueError(f"std must be a float or have shape {tuple(mean.shape)}; got {tuple(std_t.shape)}.")
        if not (torch.isfinite(mean).all() and torch.isfinite(std_t).all() and (std_t > 0).all()):
            raise ValueError("mean must be finite and std finite and positive.")
        if covariance not in ("identity", "diagonal"):
            raise ValueError(f"covariance must be 'identity' or 'diagonal'; got {covariance!r}.")
        for name, s in (("smoothing", smoothing), ("std_smoothing", std_smoothing)):
            if not 0.0 < s <= 1.0:
                raise ValueError(f"{name} must lie in (0, 1]; got {s}.")
        if not min_std >= 0.0:
            raise ValueError(f"min_std must be >= 0; got {min_std}.")
        self.covariance = covariance
        self.smoothing = float(smoothing)
        self.std_smoothing = float(std_smoothing)
        self.min_std = float(min_std)
        self.register_buffer("mean", mean.detach().clone())
        self.register_buffer("std", std_t.detach().clone())

    @property
    def dim(self) -> int:
        """Number of searched parameters ``d``."""
        return self.mean.shape[0]

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``n`` i.i.d. parameter vectors.

        Args:
            n: number of samples.
            generator: a ``torch.Generator`` on the distribution's device, for reproducible
                draws without touching the global RNG.

        Returns:
            ``[n, d]`` samples ``mean + std * eps``, ``eps ~ N(0, I)``.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int; got {n!r}.")
        eps = torch.randn(
            n, self.dim, generator=generator, dtype=self.mean.dtype, device=self.mean.device
        )
        return self.mean + self.std * eps

    @torch.no_grad()
    def update(self, elites: torch.Tensor, weights: torch.Tensor | None = None) -> None:
        """Refit to weighted elites in place (see the class docstring for the formulas).

        Args:
            elites: ``[E, d]`` elite parameter vectors.
            weights: ``[E]`` non-negative weights (normalised here); default uniform.
        """
        if elites.dim() != 2 or elites.shape[1] != self.dim or elites.shape[0] == 0:
            raise ValueError(f"elites must have shape [E, {self.dim}] with E >= 1; got {tuple(elites.shape)}.")
        elites = elites.to(self.mean)
        if weights is None:
            weights = torch.ones(elites.shape[0], dtype=self.mean.dtype, device=self.mean.device)
        weights = weights.to(self.mean)
        if weights.shape != elites.shape[:1]:
            raise ValueError(f"weights must have shape [{elites.shape[0]}]; got {tuple(weights.shape)}.")
        if not torch.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError("weights must be finite, non-negative and not all zero.")
        if not torch.isfinite(elites).all():
            raise ValueError("elites contain NaN or inf.")
        w = (weights / weights.sum())[:, None]
        elite_mean = (w * elites).sum(0)
        if self.covariance == "diagonal":
            elite_std = (w * (elites - elite_mean) ** 2).sum(0).sqrt()
            s = self.std_smoothing
            self.std.copy_((s * elite_std + (1.0 - s) * self.std).clamp_min(self.min_std))
        s = self.smoothing
        self.mean.copy_(s * elite_mean + (1.0 - s) * self.mean)

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, covariance={self.covariance!r}, smoothing={self.smoothing}, "
            f"std_smoothing={self.std_smoothing}, min_std={self.min_std}"
        )
