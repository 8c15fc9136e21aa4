"""Configurable input/output keys for the evaluators, in the style of TorchRL's losses.

TorchRL losses declare their keys in an ``_AcceptedKeys`` dataclass and let a user rename them
once with ``set_keys``; ``in_keys`` / ``out_keys`` follow. :class:`KeyedEvaluator` gives the
evaluators the same contract (``theta`` in; ``value``, ``constraint`` and diagnostics out).
"""
from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["KeyedEvaluator", "EstimateKeys"]


@dataclasses.dataclass
class EstimateKeys:
    """The keys of an evaluator with a standard error and an optional bound (``_AcceptedKeys``)."""

    theta: str = "theta"
    value: str = "value"
    constraint: str = "constraint"
    value_std: str = "value_std"
    constraint_std: str = "constraint_std"
    attainable: str = "attainable"
    value_bound: str = "value_bound"
    constraint_bound: str = "constraint_bound"


class KeyedEvaluator(TensorDictModuleBase):
    """Base of the evaluators: keys from ``_AcceptedKeys``, renamed with :meth:`set_keys`.

    Subclasses define ``_AcceptedKeys`` (a dataclass whose ``theta`` field is the input key and
    whose other fields are the output keys) and call ``self._init_keys()`` in ``__init__``.
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        theta: str = "theta"
        value: str = "value"
        constraint: str = "constraint"

    def _init_keys(self) -> None:
        self._tensor_keys = self._AcceptedKeys()
        self._refresh_keys()

    @property
    def tensor_keys(self):
        """The current keys (a ``_AcceptedKeys`` instance)."""
        return self._tensor_keys

    def set_keys(self, **kwargs) -> "KeyedEvaluator":
        """Rename keys, e.g. ``set_keys(theta="params", constraint="cost_return")``; returns self.

        Raises:
            ValueError: a name that is not one of this evaluator's keys.
        """
        names = [f.name for f in dataclasses.fields(self._AcceptedKeys)]
        for name, key in kwargs.items():
            if name not in names:
                raise ValueError(f"{type(self).__name__} has no key {name!r}; its keys are {names}.")
            setattr(self._tensor_keys, name, key)
        self._refresh_keys()
        return self

    def _refresh_keys(self) -> None:
        keys = dataclasses.asdict(self._tensor_keys)
        self.in_keys = [keys.pop("theta")]
        if getattr(self, "bound", "") is None:  # an evaluator with bounds writes them only when asked for one
            keys.pop("value_bound", None), keys.pop("constraint_bound", None)
        self.out_keys = list(keys.values())

    def _read_theta(self, tensordict: TensorDictBase | torch.Tensor) -> tuple[TensorDictBase, torch.Tensor]:
        """The input TensorDict (built from a bare tensor if needed) and its validated theta."""
        key = self._tensor_keys.theta
        if isinstance(tensordict, torch.Tensor):
            theta = tensordict.unsqueeze(0) if tensordict.dim() == 1 else tensordict  # one [d] vector: N = 1
            tensordict = TensorDict({key: theta}, batch_size=theta.shape[:1])
        if key not in tensordict.keys(include_nested=True):
            raise KeyError(f"{type(self).__name__} reads {key!r}; the input has {sorted(map(str, tensordict.keys()))}.")
        return tensordict, self.population.check_theta(tensordict.get(key))
