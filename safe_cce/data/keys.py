"""The names of a behaviour dataset's entries, so data with other key names can be used as is.

This library's datasets use TorchRL's TED layout (:mod:`safe_cce.data.dataset`): ``observation``,
``action``, ``behaviour_prob``, ``is_init`` and ``next/{observation, reward, cost, terminated}``.
A :class:`DatasetKeys` names where each of these lives in a user's TensorDict or replay buffer;
every evaluator (``dataset_keys=``) and :class:`~safe_cce.prediction.TabularStatistics` reads
through it.
"""
from __future__ import annotations

import dataclasses
from typing import Union

from tensordict import TensorDict, TensorDictBase

__all__ = ["DatasetKeys", "NestedKey"]

NestedKey = Union[str, tuple]
_OPTIONAL = ("behaviour_probs", "is_init", "done", "truncated", "trajectory_ids")


@dataclasses.dataclass(frozen=True)
class DatasetKeys:
    """Where each entry of the layout lives (defaults: the layout itself).

    Examples:
        >>> import torch
        >>> theirs = TensorDict({"s": torch.tensor([0, 1]), "a": torch.tensor([1, 0]), "mu": torch.tensor([.5, .5]),
        ...                      "first": torch.tensor([True, False]), "s2": torch.tensor([1, 0]),
        ...                      "r": torch.zeros(2, 1), "c": torch.ones(2, 1), "end": torch.zeros(2, 1, dtype=torch.bool)},
        ...                     batch_size=[2])
        >>> keys = DatasetKeys(observation="s", action="a", behaviour_prob="mu", is_init="first",
        ...                    next_observation="s2", reward="r", cost="c", terminated="end")
        >>> sorted(map(str, keys.rename(theirs).keys(True, True)))[:4]
        ["('next', 'cost')", "('next', 'observation')", "('next', 'reward')", "('next', 'terminated')"]
    """

    observation: NestedKey = "observation"
    action: NestedKey = "action"
    behaviour_prob: NestedKey = "behaviour_prob"
    is_init: NestedKey = "is_init"
    next_observation: NestedKey = ("next", "observation")
    reward: NestedKey = ("next", "reward")
    cost: NestedKey = ("next", "cost")
    terminated: NestedKey = ("next", "terminated")
    behaviour_probs: NestedKey = "behaviour_probs"  # optional: mu(.|s) [A], checked when present
    # optional: what torchrl pipelines add (a missing is_init is derived from done; ids group trajectories)
    done: NestedKey = ("next", "done")
    truncated: NestedKey = ("next", "truncated")
    trajectory_ids: NestedKey = ("collector", "traj_ids")
    behaviour_prob_is_log: bool = False  # behaviour_prob names log mu(a_t|s_t) (torchrl's "action_log_prob")

    def is_default(self) -> bool:
        return self == DatasetKeys()

    def rename(self, td: TensorDictBase) -> TensorDictBase:
        """A TensorDict ``[T]`` with this layout's entries under the library's names (no copy of data).

        Raises:
            KeyError: naming each missing entry and the key it was looked up under.
        """
        if self.is_default():
            return td
        present = set(td.keys(include_nested=True, leaves_only=True))
        default = DatasetKeys()
        out = TensorDict({}, batch_size=td.batch_size, device=td.device)
        missing = []
        for field in dataclasses.fields(self):
            if field.name == "behaviour_prob_is_log":
                continue
            theirs, ours = getattr(self, field.name), getattr(default, field.name)
            if theirs in present:
                out.set(ours, td.get(theirs))
            elif field.name not in _OPTIONAL:
                missing.append(f"{field.name} (looked up as {theirs!r})")
        if "segment_start" in present:  # a batch cut marked by safe_cce.data.layout: keep it
            out.set("segment_start", td.get("segment_start"))
        if missing:
            raise KeyError(f"the dataset lacks {', '.join(missing)}; its keys are "
                           f"{sorted(map(str, present))}. Name them with DatasetKeys(...).")
        return out
