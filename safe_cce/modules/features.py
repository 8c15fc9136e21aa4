"""Feature maps phi(s) (for prediction) and the state part of psi(s, a) (for policies).

Every map is a TensorDict module reading one observation key and writing one feature key,
and also a plain tensor function through :meth:`StateFeatures.features`. State-action
features psi(s, a) are "one block per action": psi(s, a) = onehot(a) (x) f(s), so a policy
parameter theta of size ``num_actions * dim`` is an ``[A, dim]`` matrix and the softmax
logits are ``theta[a] . f(s)`` (see :func:`state_action_features`).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, TensorSpec

__all__ = [
    "StateFeatures",
    "OneHotFeatures",
    "ChebyshevFeatures",
    "PolynomialFeatures",
    "RadialBasisFeatures",
    "SelectedFeatures",
    "state_action_features",
    "bounds_from_spec",
]


def bounds_from_spec(spec: TensorSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper bounds of an observation spec, per observation dimension.

    A Categorical spec of ``n`` values (a finite env's state index) spans ``[0, n - 1]``; a
    Bounded spec gives its own ``low`` / ``high``. Unbounded specs have no usable bounds.

    Args:
        spec: the observation spec (``env.observation_spec["observation"]``).

    Returns:
        ``(low, high)``, each ``[D]`` (``D = 1`` for a scalar observation).
    """
    if isinstance(spec, Categorical):
        n = spec.space.n
        return torch.zeros(1), torch.full((1,), float(n - 1))
    space = getattr(spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError(
            f"cannot read finite bounds from a {type(spec).__name__} spec; pass low= and high= explicitly."
        )
    # a batched env's spec repeats the same box per copy: keep one copy of the last dimension
    d = spec.shape[-1] if len(spec.shape) else 1
    low, high = low.expand(spec.shape).reshape(-1, d)[0].float(), high.expand(spec.shape).reshape(-1, d)[0].float()
    return low.clone(), high.clone()


class StateFeatures(TensorDictModuleBase):
    """Base class: a map from an observation tensor ``[..., D]`` (or ``[...]`` for a state index) to ``[..., dim]``.

    Subclasses implement :meth:`features`. Calling the module on a TensorDict reads
    ``in_key`` and writes ``out_key``; calling it on a tensor returns the features.

    Args:
        in_key: observation key to read (default ``"observation"``).
        out_key: feature key to write (default ``"phi"``).
    """

    dim: int

    def __init__(self, *, in_key="observation", out_key="phi") -> None:
        super().__init__()
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    def features(self, obs: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase | torch.Tensor):
        if isinstance(tensordict, torch.Tensor):
            return self.features(tensordict)
        tensordict.set(self.out_keys[0], self.features(tensordict.get(self.in_keys[0])))
        return tensordict


class OneHotFeatures(StateFeatures):
    """Tabular features: phi(s) = e_s for a state index ``s`` in ``[0, num_states)``.

    Args:
        num_states: number of states S (``dim = S``).

    Examples:
        >>> OneHotFeatures(3)(torch.tensor([0, 2]))
        tensor([[1., 0., 0.],
                [0., 0., 1.]])
    """

    def __init__(self, num_states: int, **keys) -> None:
        super().__init__(**keys)
        if num_states < 1:
            raise ValueError(f"num_states must be >= 1, got {num_states}.")
        self.num_states = self.dim = int(num_states)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.is_floating_point():
            raise TypeError("OneHotFeatures expects integer state indices, got a floating-point tensor.")
        if obs.numel() and (obs.min() < 0 or obs.max() >= self.num_states):
            raise ValueError(
                f"state index out of range [0, {self.num_states}): got min {obs.min().item()}, max {obs.max().item()}. "
                f"These OneHotFeatures were built for {self.num_states} states; build them (and the population over "
                "them) with the env's number of states (its observation spec's n).")
        return torch.nn.functional.one_hot(obs.long(), self.num_states).float()


class _ScaledFeatures(StateFeatures):
    """Features of the observation scaled affinely to ``[-1, 1]`` per dimension."""

    def __init__(self, low, high, **keys) -> None:
        super().__init__(**keys)
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape:
            raise ValueError(f"low {tuple(low.shape)} and high {tuple(high.shape)} must have the same shape.")
        if not (high > low).all():
            raise ValueError("every high bound must exceed its low bound.")
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.obs_dim = low.numel()

    @classmethod
    def from_spec(cls, spec: TensorSpec, *args, **kwargs):
        """Build with scaling bounds read from an observation spec (see :func:`bounds_from_spec`)."""
        low, high = bounds_from_spec(spec)
        return cls(*args, low=low, high=high, **kwargs)

    def scale(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float()
        if self.obs_dim == 1 and (x.dim() == 0 or x.shape[-1] != 1):
            x = x.unsqueeze(-1)
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has last dimension {x.shape[-1]}, expected {self.obs_dim}.")
        # clamp: a state outside the declared bounds must not blow the polynomials up
        return (2 * (x - self.low) / (self.high - self.low) - 1).clamp(-1, 1)


class ChebyshevFeatures(_ScaledFeatures):
    """Chebyshev polynomials T_0..T_order of each scaled state coordinate.

    Per dimension: T_0 = 1, T_1 = x, T_{k+1} = 2x T_k - T_{k-1}; the constant T_0 appears
    once, so ``dim = 1 + order * D``.

    Args:
        order: highest polynomial degree (>= 1).
        low, high: ``[D]`` scaling bounds of the observation (see :meth:`from_spec`).

    Examples:
        >>> f = ChebyshevFeatures(2, low=[0.0], high=[4.0])
        >>> f(torch.tensor([0, 2, 4]))  # x = -1, 0, 1 -> [1, x, 2x^2 - 1]
        tensor([[ 1., -1.,  1.],
                [ 1.,  0., -1.],
                [ 1.,  1.,  1.]])
    """

    def __init__(self, order: int, *, low, high, **keys) -> None:
        super().__init__(low, high, **keys)
        if order < 1:
            raise ValueError(f"order must be >= 1, got {order}.")
        self.order = int(order)
        self.dim = 1 + self.order * self.obs_dim

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        x = self.scale(obs)
        terms = [torch.ones_like(x), x]
        for _ in range(2, self.order + 1):
            terms.append(2 * x * terms[-1] - terms[-2])
        return torch.cat([terms[0][..., :1]] + terms[1:], dim=-1)


class PolynomialFeatures(_ScaledFeatures):
    """Powers x^0..x^degree of each scaled state coordinate (constant once): ``dim = 1 + degree * D``.

    Args:
        degree: highest power (>= 1).
        low, high: ``[D]`` scaling bounds.
    """

    def __init__(self, degree: int, *, low, high, **keys) -> None:
        super().__init__(low, high, **keys)
        if degree < 1:
            raise ValueError(f"degree must be >= 1, got {degree}.")
        self.degree = int(degree)
        self.dim = 1 + self.degree * self.obs_dim

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        x = self.scale(obs)
        powers = torch.stack([x**k for k in range(1, self.degree + 1)], dim=-2).flatten(-2)
        return torch.cat([torch.ones_like(x[..., :1]), powers], dim=-1)


class RadialBasisFeatures(_ScaledFeatures):
    """Gaussian radial basis functions on a regular grid over the scaled state box.

    ``centers_per_dim`` centres per coordinate on ``[-1, 1]`` form a full grid
    (``dim = centers_per_dim ** D``, plus one constant feature when ``bias``);
    ``phi_j(s) = exp(-||x - c_j||^2 / (2 width^2))`` with width defaulting to the grid spacing.

    Args:
        centers_per_dim: centres per coordinate (>= 2), or a list, one count per coordinate.
        low, high: ``[D]`` scaling bounds.
        width: kernel width in scaled units (default: the grid spacing).
        bias: append a constant 1 feature.
    """

    def __init__(self, centers_per_dim: int | Sequence[int], *, low, high, width: float | None = None,
                 bias: bool = True, **keys) -> None:
        super().__init__(low, high, **keys)
        counts = [centers_per_dim] * self.obs_dim if isinstance(centers_per_dim, int) else list(centers_per_dim)
        if len(counts) != self.obs_dim or min(counts) < 2:
            raise ValueError(f"need one count >= 2 per observation dimension ({self.obs_dim}); got {counts}.")
        axes = [torch.linspace(-1, 1, c) for c in counts]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, self.obs_dim)
        self.register_buffer("centers", grid)
        self.width = float(width) if width is not None else 2.0 / (min(counts) - 1)
        self.bias = bias
        self.dim = grid.shape[0] + int(bias)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        x = self.scale(obs)
        d2 = ((x.unsqueeze(-2) - self.centers) ** 2).sum(-1)
        out = torch.exp(-d2 / (2 * self.width**2))
        if self.bias:
            out = torch.cat([out, torch.ones_like(out[..., :1])], dim=-1)
        return out


def state_action_features(state_features: torch.Tensor, num_actions: int) -> torch.Tensor:
    """Block-per-action features psi(s, a) = onehot(a) (x) f(s).

    Args:
        state_features: ``[..., F]``.
        num_actions: A.

    Returns:
        ``[..., A, A * F]``: row ``a`` is f(s) placed in block ``a``, zeros elsewhere.

    Examples:
        >>> state_action_features(torch.tensor([1.0, 2.0]), 2)
        tensor([[1., 2., 0., 0.],
                [0., 0., 1., 2.]])
    """
    eye = torch.eye(num_actions, dtype=state_features.dtype, device=state_features.device)
    return (eye.unsqueeze(-1) * state_features.unsqueeze(-2).unsqueeze(-2)).flatten(-2)


class SelectedFeatures(StateFeatures):
    """A feature map applied to some coordinates of the observation: ``phi(s) = base(s[dims])``.

    Args:
        base: a feature map over ``len(dims)`` coordinates.
        dims: the observation coordinates it reads.

    Examples:
        >>> f = SelectedFeatures(ChebyshevFeatures(2, low=[-1.0], high=[1.0]), dims=[1])
        >>> f(torch.tensor([[5.0, 0.5]]))
        tensor([[ 1.0000,  0.5000, -0.5000]])
    """

    def __init__(self, base: StateFeatures, dims: Sequence[int], **keys) -> None:
        super().__init__(**keys)
        self.base = base
        self.register_buffer("dims", torch.as_tensor(list(dims), dtype=torch.long))
        self.dim = base.dim

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.base.features(obs.index_select(-1, self.dims.to(obs.device)))

