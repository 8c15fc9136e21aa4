"""The exact (model-based) evaluator: an oracle that replaces PREDICT in ablations.

:class:`ExactEvaluator` has the contract of :class:`~safe_cce.prediction.OffPolicyEvaluator`
(``theta [N, d]`` in, ``"value"`` [N] and ``"constraint"`` [N, K] out) but evaluates every
policy exactly on a known finite CMDP, by batched linear solves. It uses no data, so it is not
an offline method: it separates the search error of constrained CEM from the estimation error
of ETD/PTD (run the same trainer once with each and compare).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from safe_cce.prediction.keys import KeyedEvaluator

from safe_cce.cmdp.model import CMDPModel
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.policies import SoftmaxPopulation

__all__ = ["ExactEvaluator"]


class ExactEvaluator(KeyedEvaluator):
    """Exact V and G of a population of tabular-state policies on a finite CMDP.

    Args:
        model: the CMDP (its start distribution defines ``V^beta`` and ``G^beta``).
        population: a policy family over the model's state indices (e.g. a
            :class:`~safe_cce.modules.policies.SoftmaxPopulation`); ``theta [N, population.param_dim]``.
        chunk: policies per batched solve (bounds the ``[chunk, S, S]`` memory).

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> env = envs.make("threshold_mdp")
        >>> pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
        >>> out = ExactEvaluator(env.model, pop)(torch.zeros(3, pop.param_dim))
        >>> out["value"].shape, out["constraint"].shape
        (torch.Size([3]), torch.Size([3, 1]))
    """

    def __init__(self, model: CMDPModel, population: SoftmaxPopulation, *, chunk: int = 256) -> None:
        super().__init__()
        if not hasattr(population, "probs_table"):
            raise TypeError(
                f"{type(population).__name__} has no probs_table(theta, num_states): the exact evaluator needs "
                "a policy over a finite env's state indices (e.g. SoftmaxPopulation)."
            )
        if int(chunk) < 1:
            raise ValueError(f"chunk must be a positive int, got {chunk}.")
        self.model = model.to(dtype=torch.float64)
        self.population = population
        self.chunk = int(chunk)
        self._init_keys()

    def forward(self, tensordict: TensorDictBase | torch.Tensor) -> TensorDictBase:
        """Evaluate ``theta [N, d]`` (a tensor, or a TensorDict with key ``"theta"``).

        Returns:
            TensorDict ``[N]`` with ``"value"`` [N] and ``"constraint"`` [N, K] (float64).
        """
        tensordict, theta = self._read_theta(tensordict)
        S = self.model.num_states
        values, constraints = [], []
        with torch.no_grad():
            for part in theta.split(self.chunk):
                ex = evaluate_policy(self.model, self.population.probs_table(part, S).double())
                values.append(ex["value"])
                constraints.append(ex["constraint"])
        tensordict.set(self._tensor_keys.value, torch.cat(values).to(theta.device))
        tensordict.set(self._tensor_keys.constraint, torch.cat(constraints).to(theta.device))
        return tensordict
