"""The constrained cross-entropy trainer (Algorithm 1 of Off-Pol-CCE)."""
from __future__ import annotations

from collections.abc import Mapping
from statistics import NormalDist
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential

from .distribution import GaussianSearchDistribution
from safe_cce.utils.schedules import ScheduleLike, as_schedule, check_elite_fraction, check_num_samples
from .modules import ConfidenceBound, EliteSelector, EvaluatorCall, ParameterSampler, elite_indices, elites
from .selection import InfeasibleRank, WeightScheme, elite_count
from safe_cce.trainers.contract import run_trainer
from safe_cce.utils.seeding import make_generator

__all__ = ["ConstrainedCEM"]

Evaluator = Callable[[torch.Tensor], Any]


class ConstrainedCEM:
    """Off-policy constrained cross-entropy search over policy parameters.

    Each :meth:`step` is one iteration ``j`` of Algorithm 1: draw ``n_j`` parameter vectors
    from the search distribution, score them with the evaluator (the PREDICT subroutine,
    batched), keep the ``E = max(1, floor(rho_j n_j))`` elites of Algorithm 2
    (:func:`~safe_cce.cem.selection.select_elites`) and refit the distribution to them with
    :func:`~safe_cce.cem.selection.elite_weights`. Randomness comes only from the trainer's
    own ``torch.Generator``, whose state is part of :meth:`state_dict`, so a run resumed from
    a checkpoint reproduces the uninterrupted run bit for bit (given a deterministic evaluator).

    Reference:
        Padakandla, Prabuchandran, Ganguly, Bhatnagar, "Data Efficient Safe Reinforcement
        Learning", IEEE SMC 2022, Algorithms 1-2.

    The evaluator contract: ``evaluator(theta)`` with ``theta`` ``[N, d]`` returns a
    TensorDict (or mapping) with ``value_key`` ``[N]`` and ``constraint_key`` ``[N, K]``
    (``[N]`` allowed when ``K = 1``); any other floating ``[N]`` entry (e.g. ``"ess"``,
    ``"max_ratio"``) is a diagnostic whose sample mean is logged as ``"<key>_mean"``.
    A :class:`~tensordict.nn.TensorDictModuleBase` evaluator is instead called with
    ``TensorDict({theta_key: theta}, [N])``.

    Args:
        evaluator: the batched PREDICT callable described above.
        distribution: the search distribution (updated in place).
        thresholds: ``[K]`` constraint thresholds ``alpha`` (a float when ``K = 1``).

    Keyword Args:
        num_samples: ``n_j``, an int or a schedule ``j -> n`` (rounded; must be > 10).
        elite_fraction: ``rho_j`` in ``(0, 1]``, a float or a schedule.
        maximize: whether the objective is maximised; ``False`` for a cost-to-go. Metrics
            always report the objective as the evaluator returned it.
        infeasible_rank: ``"objective"`` (paper) or ``"violation"`` (Wen & Topcu 2018).
        weighting: ``"uniform"``, ``"value"`` or ``"rank"`` elite weights.
        strict: feasibility is ``G < alpha`` (paper) if True, else ``G <= alpha``.
        evaluate_mean: also evaluate the updated mean policy each step (one extra
            1-row evaluator call), which feeds ``"mean_*"`` metrics and ``best_feasible``.
        seed: an int seed or a ``torch.Generator`` (used, and checkpointed, as is).
        violation_scale: ``[K]`` scales for the ``"violation"`` ranking (default
            ``max(|alpha_k|, 1)``).
        confidence: test feasibility against the upper confidence bound
            ``G + z * std`` (``z`` the standard normal quantile of ``confidence``, in
            ``[0.5, 1)``) instead of the estimate ``G``; the evaluator must return
            ``constraint_std_key`` ``[N, K]`` (e.g. :class:`~safe_cce.prediction.TabularEvaluator`).
            None (default) uses ``G`` itself.
        bound_key: test feasibility on this evaluator output instead (e.g. ``"constraint_bound"``
            of a :class:`~safe_cce.prediction.TabularEvaluator` built with a ``bound``); not
            together with ``confidence``.
        value_key, constraint_key, theta_key, constraint_std_key: the evaluator's keys (also
            settable with :meth:`set_keys`).

    Examples:
        >>> c = torch.tensor([2.0, 2.0])
        >>> def evaluator(theta):
        ...     return TensorDict(
        ...         value=-((theta - c) ** 2).sum(-1), constraint=theta.sum(-1, keepdim=True),
        ...         batch_size=theta.shape[:1])
        >>> dist = GaussianSearchDistribution(torch.zeros(2), covariance="diagonal", min_std=1e-3)
        >>> cem = ConstrainedCEM(evaluator, dist, 1.0, num_samples=100, elite_fraction=0.1)
        >>> history = cem.run(60)
        >>> history["value_estimate"].shape, torch.allclose(cem.mean, torch.tensor([0.5, 0.5]), atol=0.1)
        (torch.Size([60]), True)
    """

    def __init__(
        self,
        evaluator: Evaluator,
        distribution: GaussianSearchDistribution,
        thresholds: torch.Tensor | Sequence[float] | float,
        *,
        num_samples: ScheduleLike = 100,
        elite_fraction: ScheduleLike = 0.1,
        maximize: bool = True,
        infeasible_rank: InfeasibleRank = "objective",
        weighting: WeightScheme = "uniform",
        strict: bool = True,
        evaluate_mean: bool = True,
        seed: int | torch.Generator | None = 0,
        violation_scale: torch.Tensor | Sequence[float] | None = None,
        confidence: float | None = None,
        value_key: str = "value",
        constraint_key: str = "constraint",
        theta_key: str = "theta",
        constraint_std_key: str = "constraint_std",
        bound_key: str | None = None,
    ) -> None:
        if not callable(evaluator):
            raise TypeError("evaluator must be callable: theta [N, d] -> TensorDict.")
        if infeasible_rank not in ("objective", "violation"):
            raise ValueError(f"infeasible_rank must be 'objective' or 'violation'; got {infeasible_rank!r}.")
        if weighting not in ("uniform", "value", "rank"):
            raise ValueError(f"weighting must be 'uniform', 'value' or 'rank'; got {weighting!r}.")
        self.evaluator = evaluator
        self.distribution = distribution
        device, dtype = distribution.mean.device, distribution.mean.dtype
        if isinstance(thresholds, str) or (isinstance(thresholds, (list, tuple))
                                           and any(isinstance(t, str) for t in thresholds)):
            raise TypeError(f"thresholds must be numbers (a float, or one per constraint), got {thresholds!r}: "
                            "pass e.g. 0.0 or [0.0], not a string.")
        alpha = torch.as_tensor(thresholds, dtype=dtype, device=device)
        alpha = alpha.reshape(1) if alpha.dim() == 0 else alpha
        if alpha.dim() != 1 or alpha.numel() == 0 or torch.isnan(alpha).any():
            raise ValueError(f"thresholds must be a non-empty [K] tensor without NaN; got shape {tuple(alpha.shape)}.")
        self.thresholds = alpha
        self.violation_scale = (
            None if violation_scale is None else torch.as_tensor(violation_scale, dtype=dtype, device=device)
        )
        self.num_samples = as_schedule(num_samples)
        self.elite_fraction = as_schedule(elite_fraction)
        # Fail at construction, not mid-run, on a bad first schedule value.
        check_num_samples(self.num_samples(0), 0)
        check_elite_fraction(self.elite_fraction(0), 0)
        self.maximize = bool(maximize)
        self.infeasible_rank = infeasible_rank
        self.weighting = weighting
        self.strict = bool(strict)
        self.evaluate_mean = bool(evaluate_mean)
        self.value_key, self.constraint_key, self.theta_key = value_key, constraint_key, theta_key
        self.constraint_std_key = constraint_std_key
        if confidence is not None and not 0.5 <= float(confidence) < 1.0:
            raise ValueError(
                f"confidence must lie in [0.5, 1) (a one-sided level; below 0.5 the bound would loosen the "
                f"constraint), got {confidence}."
            )
        self.confidence = None if confidence is None else float(confidence)
        if bound_key is not None and confidence is not None:
            raise ValueError("pass confidence (a z std bound built here) or bound_key (the evaluator's own bound), not both.")
        self.bound_key = bound_key
        self.z = 0.0 if confidence is None else NormalDist().inv_cdf(self.confidence)
        self.generator = make_generator(seed, device)
        self.iteration = 0
        self._best: dict[str, torch.Tensor] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def num_constraints(self) -> int:
        return self.thresholds.shape[0]

    @property
    def mean(self) -> torch.Tensor:
        """The current search-distribution mean ``v_j`` (the policy CEM returns)."""
        return self.distribution.mean

    @property
    def best_feasible(self) -> TensorDict | None:
        """Best feasible evaluated mean seen so far (``theta``, ``value``, ``constraint``,
        ``iteration``), or None if none was feasible or ``evaluate_mean`` is off."""
        return None if self._best is None else TensorDict(dict(self._best), batch_size=[])

    def set_keys(self, **kwargs: str) -> "ConstrainedCEM":
        """Rename the evaluator keys this trainer reads, as TorchRL losses do; returns self.

        Keys: ``theta``, ``value``, ``constraint``, ``constraint_std``.

        Examples:
            >>> cem = ConstrainedCEM(lambda t: None, GaussianSearchDistribution(torch.zeros(2)), 1.0)
            >>> cem.set_keys(constraint="cost_return").constraint_key
            'cost_return'
        """
        names = {"theta": "theta_key", "value": "value_key", "constraint": "constraint_key",
                 "constraint_std": "constraint_std_key"}
        for name, key in kwargs.items():
            if name not in names:
                raise ValueError(f"ConstrainedCEM has no key {name!r}; its keys are {sorted(names)}.")
            setattr(self, names[name], key)
        return self

    # ------------------------------------------------------------------ the composed iteration
    @property
    def policy_parameters(self) -> torch.Tensor:
        """The learned policy's parameters ``[d]``: the search mean (the trainer contract)."""
        return self.distribution.mean

    def scorer(self) -> TensorDictSequential:
        """Evaluator (checked) then, with ``confidence``, the upper bound: ``theta`` -> scores."""
        modules = [EvaluatorCall(self.evaluator, self.num_constraints, theta_key=self.theta_key,
                                 value_key=self.value_key, constraint_key=self.constraint_key)]
        if self.confidence is not None:
            modules.append(ConfidenceBound(self.z, constraint_key=self.constraint_key,
                                           std_key=self.constraint_std_key))
        return TensorDictSequential(*modules)

    def iteration_module(self, scorer: TensorDictSequential | None = None) -> TensorDictSequential:
        """One CE iteration as TensorDict modules: sample ``theta`` -> evaluate -> (bound) -> select.

        Called on ``TensorDict(batch_size=[n])`` with the non-tensor ``"num_elites"``; the caller
        then refits with ``distribution.update(*elites(td))`` (:mod:`safe_cce.cem.modules`).
        ``scorer``: the :meth:`scorer` to put in the middle (default: a new one).
        """
        select = EliteSelector(
            self.thresholds, maximize=self.maximize, infeasible_rank=self.infeasible_rank,
            weighting=self.weighting, strict=self.strict, violation_scale=self.violation_scale,
            value_key=self.value_key, feasibility_key=self._feasibility_key,
        )
        sample = ParameterSampler(self.distribution, self.generator, theta_key=self.theta_key)
        return TensorDictSequential(sample, *(scorer or self.scorer()).module, select)

    @property
    def _feasibility_key(self) -> str:
        """What feasibility is tested on: the estimate, or its upper confidence bound."""
        if self.bound_key is not None:
            return self.bound_key
        return "constraint_bound" if self.confidence is not None else self.constraint_key

    def _diagnostics(self, out: TensorDictBase, n: int) -> dict[str, torch.Tensor]:
        skip = {self.value_key, self.constraint_key, self.theta_key, "constraint_bound", "elite_weight", "attainable",
                self._feasibility_key}
        diag = {}
        for key in out.keys():
            if key in skip:
                continue
            t = out.get(key)
            if isinstance(t, torch.Tensor) and t.is_floating_point() and t.shape == (n,):
                diag[key] = t
        return diag

    # ------------------------------------------------------------------ loop
    @torch.no_grad()
    def step(self) -> TensorDict:
        """Run one CEM iteration and return its metrics.

        Returns:
            A TensorDict (batch_size ``[]``) with ``"iteration"`` (0-based index of this
            step), ``"num_samples"``, ``"num_elites"``, ``"num_feasible"``,
            ``"feasible_fraction"``, sample statistics ``"value_mean"``, ``"value_best"``,
            ``"value_q10"``, ``"value_q50"``, ``"value_q90"``, ``"constraint_mean"`` [K],
            elite statistics ``"elite_value_mean"``, ``"elite_constraint_mean"`` [K],
            ``"std_mean"`` of the updated distribution, ``"<diag>_mean"`` for each evaluator
            diagnostic and, with ``evaluate_mean``, the updated mean policy's
            ``"value_estimate"``, ``"constraint_estimate"`` [K] (the names the trainers share,
            :data:`~safe_cce.trainers.contract.TRAINER_METRICS`), ``"mean_feasible"``, ``"mean_<diag>"``
            and, with ``confidence``, ``"constraint_bound"`` [K].
        """
        j = self.iteration
        n = check_num_samples(self.num_samples(j), j)
        rho = check_elite_fraction(self.elite_fraction(j), j)
        num_elites = elite_count(n, rho)

        td = TensorDict(batch_size=[n])
        td.set_non_tensor("num_elites", num_elites)
        scorer = self.scorer()  # built once per step (keys may change between steps): samples and mean
        out = self.iteration_module(scorer)(td)
        value, constraint = out.get(self.value_key), out.get(self.constraint_key)
        feasible, indices = out.get("feasible"), elite_indices(out)
        elite_value = value[indices]
        if indices.numel():  # no elite when no estimate was attainable: the distribution stays
            self.distribution.update(*elites(out, self.theta_key, indices))

        fvalue = value.to(torch.promote_types(value.dtype, torch.float32))
        q = torch.quantile(fvalue, torch.tensor([0.1, 0.5, 0.9], dtype=fvalue.dtype, device=fvalue.device))
        metrics: dict[str, torch.Tensor] = {
            "iteration": torch.tensor(j),
            "num_samples": torch.tensor(n),
            "num_elites": torch.tensor(num_elites),
            "num_feasible": feasible.sum(),
            "feasible_fraction": feasible.to(fvalue.dtype).mean(),
            "value_mean": fvalue.mean(),
            "value_best": fvalue.max() if self.maximize else fvalue.min(),
            "value_q10": q[0],
            "value_q50": q[1],
            "value_q90": q[2],
            "constraint_mean": constraint.mean(0),
            "elite_value_mean": elite_value.to(fvalue.dtype).mean(),
            "elite_constraint_mean": constraint[indices].mean(0),
            "std_mean": self.distribution.std.mean(),
        }
        for key, t in self._diagnostics(out, n).items():
            metrics[f"{key}_mean"] = t.mean()

        if self.evaluate_mean:
            mean_theta = self.distribution.mean.clone()
            mout = scorer(TensorDict({self.theta_key: mean_theta[None]}, batch_size=[1]))
            m_value = mout.get(self.value_key)[0]
            m_constraint = mout.get(self.constraint_key)[0]
            m_bound = mout.get(self._feasibility_key)[0]
            alpha = self.thresholds.to(m_constraint)
            m_feasible = (m_bound < alpha).all() if self.strict else (m_bound <= alpha).all()
            if "attainable" in mout.keys():
                m_feasible = m_feasible & mout.get("attainable")[0].to(torch.bool)
            if self._feasibility_key != self.constraint_key:
                metrics["constraint_bound"] = m_bound
            metrics["value_estimate"] = m_value
            metrics["constraint_estimate"] = m_constraint
            metrics["mean_feasible"] = m_feasible
            for key, t in self._diagnostics(mout, 1).items():
                metrics[f"mean_{key}"] = t[0]
            if bool(m_feasible):
                better = self._best is None or (
                    bool(m_value > self._best["value"]) if self.maximize else bool(m_value < self._best["value"])
                )
                if better:
                    self._best = {
                        "theta": mean_theta,
                        "value": m_value.clone(),
                        "constraint": m_constraint.clone(),
                        "iteration": torch.tensor(j),
                    }

        self.iteration += 1
        return TensorDict(metrics, batch_size=[])

    def run(
        self, iterations: int, callback: Callable[[TensorDict], bool | None] | None = None
    ) -> TensorDict:
        """Run ``iterations`` steps; returns the stacked metrics (batch_size ``[steps]``).

        Args:
            iterations: number of steps to run from the current iteration counter.
            callback: called with each step's metrics (e.g. to update a progress bar);
                returning True stops early.
        """
        return run_trainer(self, iterations, callback)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Distribution, iteration counter, generator state and best-feasible record.

        Only tensors, ints, dicts and None, so ``torch.load(..., weights_only=True)`` works.
        """
        return {
            "distribution": self.distribution.state_dict(),
            "iteration": self.iteration,
            "generator": self.generator.get_state(),
            "best_feasible": None if self._best is None else {k: v.clone() for k, v in self._best.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict`; the trainer must be built with the same config."""
        self.distribution.load_state_dict(state["distribution"])
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])
        best = state.get("best_feasible")
        self._best = None if best is None else {k: v.clone() for k, v in best.items()}
