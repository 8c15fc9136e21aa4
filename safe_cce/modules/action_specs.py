"""Read a TorchRL action spec as the discrete action set a softmax population chooses from.

Offline CCE searches softmax policies over ``A`` discrete actions. TorchRL writes such actions in
four encodings, which :func:`discrete_actions` tells apart so that an actor can write what the
env reads:

- ``"index"``: ``Categorical`` (``GymEnv(..., categorical_action_encoding=True)``), an integer ``[]``;
- ``"one_hot"``: ``OneHot`` (``GymEnv``'s default for a ``Discrete`` space), a one-hot row ``[A]``;
- ``"box_index"``: a one-box ``MultiCategorical`` ``[1]`` (torchrl's ``ActionDiscretizer`` on a
  one-dimensional ``Box``, e.g. Pendulum's torque), an integer ``[1]``;
- ``"box_one_hot"``: a one-box ``MultiOneHot`` ``[A]`` (``ActionDiscretizer(..., categorical=False)``),
  a boolean one-hot row.

A continuous (``Bounded`` / ``Unbounded``) action spec is refused with the way to discretise it.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torchrl.data import Categorical, MultiCategorical, MultiOneHot, OneHot

__all__ = ["DiscreteActions", "discrete_actions"]

ENCODINGS = ("index", "one_hot", "box_index", "box_one_hot")


class DiscreteActions(NamedTuple):
    """``num_actions`` actions written in ``encoding`` (one of :data:`ENCODINGS`)."""

    num_actions: int
    encoding: str


def discrete_actions(spec) -> DiscreteActions:
    """The discrete action set of a TorchRL action spec (of any batch shape).

    Args:
        spec: an env's ``action_spec``.

    Returns:
        :class:`DiscreteActions`: the number of actions and their encoding.

    Raises:
        ValueError: for a continuous spec (with the fix: torchrl's ``ActionDiscretizer``), for a
            discretised action of several dimensions, or for a spec of no known discrete kind.

    Examples:
        >>> from torchrl.data import OneHot, MultiCategorical
        >>> discrete_actions(OneHot(4))
        DiscreteActions(num_actions=4, encoding='one_hot')
        >>> discrete_actions(MultiCategorical(nvec=torch.tensor([5]), shape=(1,), remove_singleton=False))
        DiscreteActions(num_actions=5, encoding='box_index')
    """
    if isinstance(spec, (MultiCategorical, MultiOneHot)):
        nvec = torch.as_tensor(spec.nvec).reshape(-1, torch.as_tensor(spec.nvec).shape[-1])[0]
        if nvec.numel() != 1:
            raise ValueError(
                f"the env's action spec is a {type(spec).__name__} over {nvec.numel()} action dimensions "
                f"({nvec.tolist()} choices each); offline CCE's softmax chooses one of A actions: discretise a "
                "one-dimensional action (ActionDiscretizer), or give the env one Categorical action that "
                "enumerates the combinations.")
        encoding = "box_index" if isinstance(spec, MultiCategorical) else "box_one_hot"
        return DiscreteActions(int(nvec[0]), encoding)
    if isinstance(spec, (Categorical, OneHot)):
        encoding = "one_hot" if isinstance(spec, OneHot) else "index"
        return DiscreteActions(int(spec.space.n), encoding)
    if getattr(spec, "domain", None) == "continuous":
        raise ValueError(
            f"the env's action spec is continuous ({type(spec).__name__}, shape {tuple(spec.shape)}); offline CCE "
            "searches softmax policies over discrete actions. Discretise it with torchrl's transform, e.g. "
            "TransformedEnv(env, ActionDiscretizer(num_intervals=5)), and collect the data through that env "
            "(the actions and their log-probabilities are then the discrete ones).")
    raise ValueError(f"the env's action spec is {type(spec).__name__}; offline CCE needs discrete actions: a "
                     "Categorical, OneHot, or a one-dimensional MultiCategorical / MultiOneHot (ActionDiscretizer).")
