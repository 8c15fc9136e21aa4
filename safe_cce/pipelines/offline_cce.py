"""Off-Pol-CCE on any TorchRL problem with a cost: your env, your data, your policy family, one call.

:func:`run_offline_cce` takes what a TorchRL user has (an env or its specs, a dataset of
transitions, a policy family, value features, an evaluator name or factory and the CEM
settings of :class:`OfflineCCEConfig`) and writes a run folder::

    metrics.csv       per iteration: estimated V and G of the search mean, feasible samples, ESS, ...
                      (and the columns of any ``row_hooks``, e.g. an exact or Monte Carlo check)
    summary.json      config, problem, data parts, final estimate (with whether it is attainable),
                      the held-out certificate and the one-line claim
    final_policy.pt   the returned policy's parameters (``kind="parameters"``, or the caller's kind)
    checkpoint.pt     trainer state + rows (``resume=True`` continues exactly)

It drives the trainer through the one checkpointed loop
(:func:`~safe_cce.trainers.runloop.run_checkpointed`, with its hooks); the vehicle pipeline
(:func:`safe_cce.vehicle.pipeline.run_vehicle_cce`) is an instance of it.

Safety: with ``certify`` (default 0.95) whole trajectories are held out (``holdout_fraction``);
the search sees the rest; the search's policy, its interpolations toward the ``fallback``
parameters and the fallback itself are then estimated on the held-out part with a standard
error (the evaluator's own ``constraint_std``, else its trajectory bootstrap) and a candidate is
*certified* when its estimate is attainable (inside ``[min signal, max signal] / (1 - gamma)``)
and its bound meets ``alpha`` for every cost, each candidate tested at ``1 - delta / M`` for ``M``
candidates first, then (Holm's step-down, ``certify_parameters(procedure="holm")``) the rest at
``1 - delta / (M - R)`` once ``R`` have passed. When the observations are state indices (``holdout_bound="auto"``, the default) the
bound is the tabular certificate of :mod:`safe_cce.certification` (per visited pair the smaller of a
Hoeffding bound and a floored delta-method quadrature), whatever evaluator the search used; otherwise it is
``G + z SE``, a normal approximation (around a built-in evaluator's own estimate, ``"normal"``, it
rests on that estimate being unbiased and certifies nothing), built from the estimate
projected onto the attainable range, its quantile corrected for the estimate's skewness, and (for
the doubly robust check) refused where the candidate's importance mass is not consistent with its
known mean 1; the improvement on the fallback is then tested on the paired difference. With
behaviour probabilities and value features (``"guarded"``, what ``"auto"`` picks then) a candidate
whose ratios are not all 1 must also pass the importance-weighted guard
(:meth:`~safe_cce.prediction.LSTDQEvaluator.guard_estimates`), whose per-trajectory terms cannot pass
the worst attainable total, so that a held-out sample that missed the heavy paths of a target far from
the behaviour widens its bound instead of narrowing it. (With LSTDQ's
``Q = 0`` on pairs the data never take and the normal approximation, CliffWalking with 2,000
transitions had 2 of 5 seeds certified feasible and infeasible in truth.) A candidate replaces the fallback only when
it is certified and its pessimistic value beats the fallback's estimate; otherwise the fallback
comes back, certified only if its own bounds hold (else the search's policy, when there is no
fallback), and an uncertified policy is labelled NOT certified, never feasible. With no fallback
given, the behaviour is the fallback wherever the data show it in the family (``theta0`` that
reproduces every recorded probability, or the tabular softmax's recorded table).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any, Callable, Iterable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import OneHot, ReplayBuffer

from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.certification.behaviour import OWN_START_IS_BEHAVIOUR, THETA0_IS_BEHAVIOUR, behaviour_parameters
from safe_cce.certification.certificate import (PROCEDURES, bernstein_check, candidate_level,
                                                describe_bernstein_check, holm_step_down)
from safe_cce.certification.signal_range import checked_signal_range, flat_cost_reason, range_caveat, range_record
from safe_cce.certification.split import split_trajectories, trajectory_ids
from safe_cce.data.dataset import DatasetError, validate_transitions
from safe_cce.data.layout import TrajectoryOrderError
from safe_cce.modules.action_specs import discrete_actions
from safe_cce.modules.features import OneHotFeatures, StateFeatures
from safe_cce.modules.policies import NeuralPopulation, PolicyPopulation
from safe_cce.pipelines.checks import check_cce_config
from safe_cce.modules.rollouts import mean_and_standard_error, rollout_returns
from safe_cce.prediction.estimators import make_estimator
from safe_cce.prediction.functional.bounds import (Z_ATTAINABLE, attainable, project_to_range, skew_corrected_z,
                                                  value_range)
from safe_cce.prediction.functional.doubly_robust import mass_consistent, ratios_all_one
from safe_cce.prediction.statistics import as_transitions
from safe_cce.prediction.tabular import TabularEvaluator
from safe_cce.trainers.contract import estimate_row
from safe_cce.trainers.policy_file import save_policy_file
from safe_cce.trainers.runloop import open_run, restore_trainer, run_checkpointed
from safe_cce.prediction.q_evaluation import LSTDQEvaluator
from safe_cce.utils.attributes import optional_attribute
from safe_cce.utils.registry import CERTIFICATE_BOUNDS, HOLDOUT_BOUNDS, OFF_POLICY_METHODS, Q_EVALUATORS, TABULAR

# the held-out bounds the tabular evaluator computes on state indices (the finite certificate's choices)
TABULAR_HOLDOUT_BOUNDS = CERTIFICATE_BOUNDS
# what each of them is, for the certificate's record
_TABULAR_BOUND_TEXT = {
    "certificate": "(per visited pair the smaller of a Hoeffding bound and the delta method's quadrature with a "
                   "variance floor: a large-sample approximation, README 'a known limit')",
    "bernstein": "(the smaller of a Hoeffding bound per visited pair and an empirical Bernstein bound of the "
                 "weighted sum: valid at every count for this policy)",
    "robust": "(an L1 ball of models per visited pair and Hoeffding intervals of the signals: valid at every count)"}

__all__ = ["OfflineCCEConfig", "OfflineProblem", "run_offline_cce", "as_population", "offline_transitions",
           "make_offline_evaluator", "make_cce_trainer", "certify_parameters", "episode_returns", "OFFLINE_EVALUATORS",
           "resolve_evaluator"]

# the evaluator names run_offline_cce builds itself (a callable factory is the extension point)
OFFLINE_EVALUATORS = (*TABULAR, *Q_EVALUATORS, *OFF_POLICY_METHODS)
# the search policy's share in the candidates tried between it and the fallback
INTERPOLATIONS = (1.0, 0.5, 0.25)
# an LSTDQ system size d = A x F past which a run is warned it will be slow (Acrobot-v1 with an RBF 3^6 grid:
# d = 2190, not one CE iteration of 40 policies in 6 minutes)
LARGE_Q_SYSTEM = 1000


@dataclass
class OfflineCCEConfig:
    """Settings of :func:`run_offline_cce` (all JSON-serialisable).

    Attributes:
        seed: seeds the split, CEM and the bootstrap.
        iterations, samples, elite_fraction: M, n_j, rho of the CE search.
        init_std, min_std, smoothing, std_smoothing, covariance: the search distribution.
        weighting, infeasible_rank, strict: elite selection (``strict``: feasible is ``G < alpha``).
        margin: CEM selects against ``alpha - margin``.
        evaluator: a name of :data:`OFFLINE_EVALUATORS` or ``"auto"`` (a factory passed to
            :func:`run_offline_cce` replaces it); ``"lstdq"``, the action-value
            evaluator without importance products (:class:`~safe_cce.prediction.LSTDQEvaluator`);
            ``"lstdq-dr"``, its fit as the control variate of the doubly robust estimate
            (``correction="doubly_robust"``: unbiased whatever the features, at the ratios' variance);
            ``"auto"`` (default, :func:`resolve_evaluator`): ``"lstdq-dr"`` when the observations
            are not state indices and the data record behaviour probabilities, else ``"lstdq"``;
            evaluator_settings: its own settings (e.g. ``{"lam": 0.1, "ridge": 1e-3}`` for ETD).
        certify: the level of the held-out check (None: no hold-out, nothing certified).
        holdout_fraction: the share of trajectories held out, in ``(0, 1)``.
        bootstrap: trajectory-bootstrap replicates of the held-out standard error when the
            evaluator gives none (>= 2).
        search_bound: with ``certify`` and an evaluator with a standard error of its own
            (``"tabular"``, ``"lstdq"``, ``"lstdq-dr"``), the search tests feasibility on its ``G + z std`` bound
            at the level each candidate is tested at, so that what it selects is likely to pass
            the held-out check (otherwise it selects on the estimate and the check rejects
            policies the search put just under alpha).
        holdout_bound: how a held-out candidate is bounded (:data:`~safe_cce.utils.registry.HOLDOUT_BOUNDS`):
            ``"certificate"``, the tabular certificate of :mod:`safe_cce.certification` (per
            visited pair the smaller of a Hoeffding bound and a floored delta-method quadrature,
            unvisited pairs at their worst; needs state-index observations: a large-sample approximation that a rare
            transition the held-out part never shows can break, README "a known limit"); ``"bernstein"``, the same
            check with an empirical Bernstein bound in place of the floored quadrature (valid at every count, wider;
            state indices); ``"robust"``, the tabular
            evaluator's L1-ball bound (valid at every count, far wider; state indices); ``"guarded"``, the doubly robust check below
            and, for every candidate whose ratios are not all 1, the importance-weighted guard's G
            bound as well (the larger of the two: see :func:`certify_parameters`);
            ``"doubly_robust"``, ``G + z SE`` with the
            held-out doubly robust estimate (:class:`~safe_cce.prediction.LSTDQEvaluator` with
            ``correction="doubly_robust"`` over the value features, its control variate LSTDQ's fit
            on the search part: unbiased whatever the features, given the behaviour probabilities the
            data record and a fit the held-out actions did not shape, so only the normal
            approximation of a mean over held-out trajectories remains); ``"normal"``, ``G + z SE`` with the held-out
            evaluator's own estimate and standard error, which rests on the evaluator's consistency
            (LSTDQ's CartPole G is 131-143% off; on Acrobot-v1 it passed a policy of true G 1.40 at
            a bound of 0.86 against alpha 1), so with a built-in evaluator it certifies nothing: the
            check is recorded (``estimated_feasible``) and the fallback comes back NOT certified (a
            factory's evaluator is trusted as its own: its claims are certified); ``"auto"``
            (default), the certificate when the observations are state indices (a ``Categorical``
            observation spec), else the guarded check when the data record behaviour probabilities
            and there are value features, else the normal approximation.
    """

    seed: int = 0
    iterations: int = 20
    samples: int = 100
    elite_fraction: float = 0.1
    init_std: float = 0.5
    min_std: float = 0.02
    smoothing: float = 0.7
    std_smoothing: float = 0.5
    covariance: str = "diagonal"
    weighting: str = "uniform"
    infeasible_rank: str = "objective"
    strict: bool = True
    margin: float = 0.0
    evaluator: str = "auto"
    evaluator_settings: dict = field(default_factory=dict)
    certify: float | None = 0.95
    holdout_fraction: float = 0.5
    bootstrap: int = 100
    search_bound: bool = True
    holdout_bound: str = "auto"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class OfflineProblem:
    """What the pipeline needs to know of the env: actions, discount, thresholds, direction.

    Attributes:
        num_actions: A (discrete actions).
        gamma: the discount.
        thresholds: ``[K]`` alpha.
        maximize: whether the objective is maximised.
        num_states: S when observations are states (a ``Categorical`` or ``OneHot`` spec), else None.
        one_hot_states: whether the env writes its states one-hot (``GymEnv``'s default for a
            ``Discrete`` space); the data's are then read as indices (the data digest covers that).
    """

    num_actions: int
    gamma: float
    thresholds: torch.Tensor
    maximize: bool = True
    num_states: int | None = None
    one_hot_states: bool = False

    @classmethod
    def from_env(cls, env, *, gamma: float | None = None, thresholds=None, maximize: bool | None = None):
        """Read the problem off a TorchRL env (or anything with its ``action_spec``).

        ``gamma`` and ``thresholds`` default to the env's own attributes (the benchmarks of
        ``envs/`` have them; a gymnasium env has neither: pass them).

        Examples:
            >>> import safe_cce_envs as envs
            >>> p = OfflineProblem.from_env(envs.make("chain_walk"))
            >>> p.num_actions, p.num_states, p.gamma
            (2, 450, 0.95)
        """
        spec = optional_attribute(env, "action_spec")
        if spec is None:
            raise TypeError(f"expected a TorchRL env (or an object with its action_spec); got {type(env).__name__}.")
        num_actions = discrete_actions(spec).num_actions
        given = gamma is not None
        gamma = optional_attribute(env, "gamma") if gamma is None else gamma
        if gamma is None:
            raise ValueError("no discount: pass gamma= in (0, 1) (the env has none of its own).")
        try:
            gamma_ok = 0.0 < float(gamma) < 1.0
        except (TypeError, ValueError):
            gamma_ok = False
        if not gamma_ok:
            whose = "you passed" if given else "the env's own gamma is"
            raise ValueError(f"gamma must be a number in (0, 1); {whose} {gamma!r}.")
        thresholds = optional_attribute(env, "thresholds") if thresholds is None else thresholds
        if thresholds is None:
            raise ValueError("no constraint thresholds: pass thresholds=[alpha_1, ...] (one per cost).")
        try:  # float64: a threshold of 0.2 is compared as 0.2, not as float32's 0.20000000298
            alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"thresholds must be numbers, one per cost (e.g. thresholds=[2.5]); got {thresholds!r}.") \
                from None
        if alpha.numel() == 0 or not torch.isfinite(alpha).all():
            raise ValueError(f"thresholds must be finite numbers, one per cost; got {thresholds!r}.")
        if maximize is None:
            model = optional_attribute(env, "model")
            maximize = bool(getattr(model, "maximize", True))
        num_states, one_hot = None, False
        obs_spec = optional_attribute(env, "observation_spec")
        if obs_spec is not None and "observation" in obs_spec.keys():
            try:
                n = getattr(getattr(obs_spec["observation"], "space", None), "n", None)
            except NotImplementedError:  # torchrl's spec of a gymnasium Tuple space (Blackjack-v1) has no space
                raise ValueError(
                    f"the env's observation spec is a {type(obs_spec['observation']).__name__}, which neither this "
                    "library nor torchrl's rollouts read (a gymnasium Tuple or Dict space). Give the env one tensor "
                    "observation: a state index with gymnasium's TransformObservation(env, f, Discrete(n)) (the "
                    "tabular path and its certificate), or a vector with gymnasium's FlattenObservation (value "
                    "features).") from None
            num_states = None if n is None else int(n)
            one_hot = num_states is not None and isinstance(obs_spec["observation"], OneHot)
        return cls(num_actions, float(gamma), alpha, bool(maximize), num_states, one_hot)

    def to_dict(self) -> dict:
        return {"num_actions": self.num_actions, "gamma": self.gamma, "thresholds": self.thresholds.tolist(),
                "maximize": self.maximize, "num_states": self.num_states}


def as_population(policy, num_actions: int, one_hot_states: int | None = None) -> PolicyPopulation:
    """The searchable family of ``policy``: a :class:`~safe_cce.modules.policies.PolicyPopulation`
    as is; an ``nn.Module`` producing logits, or a TorchRL ``ProbabilisticActor`` whose first
    module writes ``"logits"`` from ``"observation"`` (``population.actor(theta)``, your own
    actor), as a :class:`~safe_cce.modules.policies.NeuralPopulation` over its parameters.

    ``one_hot_states``: S when the env writes its states one-hot (``GymEnv``'s ``Discrete`` spaces),
    which the library reads as state indices: a network, written for the env's one-hot rows, then
    gets them back (``NeuralPopulation(num_states=S)``); a population must read the indices
    (checked on every state, with a message that says so).

    Examples:
        >>> pop = as_population(nn.Linear(4, 2), 2)
        >>> type(pop).__name__, pop.param_dim
        ('NeuralPopulation', 10)
    """
    if isinstance(policy, PolicyPopulation):
        population = policy
    else:
        network = _logits_network(policy)
        population = NeuralPopulation(network, num_actions, num_states=one_hot_states)
    if population.num_actions != num_actions:
        raise ValueError(f"the policy family has {population.num_actions} actions, the env {num_actions}.")
    if one_hot_states is not None and isinstance(policy, PolicyPopulation):
        _check_reads_indices(type(population).__name__, one_hot_states,
                             lambda x: population.log_probs(torch.zeros(1, population.param_dim), x)[0], num_actions,
                             "build it over OneHotFeatures({S}), or pass the network or ProbabilisticActor itself (it "
                             "gets the one-hot rows back)")
    return population


def _check_observation_shape(env, td: TensorDictBase, problem: "OfflineProblem") -> None:
    """Refuse data whose observations have another shape than the env's observation spec (data of another
    env, or an env transformed since the data were collected): the search would value policies the env
    cannot run. State indices (a ``Categorical`` / ``OneHot`` spec) are read either way."""
    obs_spec = optional_attribute(env, "observation_spec")
    if problem.num_states is not None or obs_spec is None or "observation" not in obs_spec.keys():
        return
    shape = tuple(obs_spec["observation"].shape)
    batch = tuple(optional_attribute(env, "batch_size") or ())
    if shape[:len(batch)] == batch:
        shape = shape[len(batch):]  # a batched env's spec leads with its copies
    data = tuple(td.get("observation").shape[1:])
    if data != shape:
        raise ValueError(
            f"the data's observations are {list(data)} per row but the env's observation spec is {list(shape)}: the "
            "data come from another env, or a transform changed the observation since they were collected. Collect "
            "the data with this env (the same transforms), or pass the env they were collected with.")


def _warn_index_actions_in_one_hot_env(env, dataset, num_actions: int) -> str | None:
    """Warn when the data's actions are indices but the env reads one-hot actions: an actor that wrote
    indices into it ran action 0 at every step, whatever the data record (torchrl reads a one-hot action
    by its argmax; FrozenLake-v1 collected so never left its first column). Returns the caveat a claim
    made on such data carries (None when there is nothing to warn of)."""
    spec = optional_attribute(env, "action_spec")
    if spec is None or discrete_actions(spec).encoding not in ("one_hot", "box_one_hot"):
        return None
    if isinstance(dataset, TensorDictBase):
        action = dataset.get("action", None)
    elif isinstance(dataset, ReplayBuffer) and len(dataset):
        action = dataset[:1].get("action", None)
    else:
        return None  # the library's own datasets hold what the env read
    if action is None or action.is_floating_point() or (action.dim() >= 2 and action.shape[-1] == num_actions):
        return None  # one-hot rows (or no integer actions to judge)
    warnings.warn(
        f"the env reads one-hot actions ({type(spec).__name__}, {num_actions} actions: torchrl's default for a "
        f"gymnasium Discrete space) but the data's actions are indices (shape {tuple(action.shape)}). An actor that "
        "writes indices into this env has every step run as action 0 whatever it records (torchrl reads a one-hot "
        "action by its argmax), and the data then describe another policy than the one that acted: collect with "
        "population.actor(theta, env=env) (it writes what the env reads) or GymEnv(..., "
        "categorical_action_encoding=True). If you made these indices from the env's one-hot actions, ignore this.",
        UserWarning, stacklevel=3)
    return ("it holds for the data as recorded, and the env reads one-hot actions while the data hold indices: if "
            "the actor wrote those indices into the env, every step ran action 0 and the data describe another "
            "policy than the one that acted (the warning above)")


def _check_reads_indices(name: str, num_states: int, read, width: int, fix: str) -> None:
    """Refuse, saying how to fix it, a map that cannot read the ``num_states`` state indices the library
    makes of an env's one-hot states (``read``: indices ``[S + 1]`` -> ``[S + 1, width]``)."""
    S = int(num_states)
    states = torch.arange(S + 1) % S  # S + 1 rows: a map reading a [S] vector as one observation cannot pass by length
    try:
        with torch.no_grad():
            out = read(states)
        problem = None if tuple(out.shape) == (S + 1, width) else f"{S + 1} states gave shape {tuple(out.shape)}"
    except (ValueError, RuntimeError, IndexError) as err:
        problem = str(err).rstrip(".")
    if problem is not None:
        raise ValueError(f"the env writes its {S} states one-hot, which this library reads as state indices [T] (as "
                         f"the tabular evaluators and certificate need), but {name} fails on them ({problem}): "
                         f"{fix.format(S=S)}.")


def _logits_network(policy) -> nn.Module:
    from tensordict.nn import TensorDictModule, TensorDictSequential

    if isinstance(policy, TensorDictSequential):  # a ProbabilisticActor: [logits module, distribution]
        first = policy.module[0]
        if isinstance(first, TensorDictModule) and list(first.out_keys) == ["logits"] \
                and list(first.in_keys) == ["observation"]:
            return first.module
        raise ValueError("the actor's first module must write 'logits' from 'observation' (in_keys=['observation'], "
                         "out_keys=['logits']); pass that network itself, or a PolicyPopulation.")
    if isinstance(policy, TensorDictModule):
        return _logits_network(TensorDictSequential(policy))
    if isinstance(policy, nn.Module):
        return policy
    raise TypeError(f"policy must be a PolicyPopulation (e.g. SoftmaxPopulation), an nn.Module producing logits or a "
                    f"ProbabilisticActor; got {type(policy).__name__}.")


def offline_transitions(data, keys=None, *, num_actions: int | None = None, num_states: int | None = None,
                        one_hot_states: bool = False) -> TensorDictBase:
    """The transitions ``[T]`` of any dataset form, in the library's layout, validated.

    Accepts what :func:`~safe_cce.prediction.statistics.as_transitions` reads; a collector's
    own layout (``action_log_prob`` or ``logits`` instead of ``behaviour_prob``, time last) goes
    through :func:`~safe_cce.data.torchrl_dataset.transitions_from_rollout` first. With
    ``one_hot_states`` (an env whose observation spec is ``OneHot``) one-hot observation rows
    ``[T, S]`` become state indices ``[T]``; with ``num_states`` the state indices are checked
    to lie in ``[0, S)``. The rows must hold whole trajectories in order: the pipeline splits
    them by trajectory, whatever the evaluator.
    """
    try:
        td = as_transitions(data, keys)
    except TrajectoryOrderError as err:
        # the counts-only escape the layout check offers does not apply here: the split needs whole trajectories
        raise DatasetError(err.where + " run_offline_cce splits the data into whole "
                           "trajectories (search and held-out parts), so it needs each trajectory's rows in sequence "
                           "whatever the evaluator: pass the replay buffer itself or rb[:] (not rb.sample()), keep "
                           "the Collector's ('collector', 'traj_ids'), pass [*B, T] data of several env copies "
                           "unflattened, and record starts with torchrl's InitTracker.") from None
    if "behaviour_prob" not in td.keys() and ("action_log_prob" in td.keys() or "logits" in td.keys()):
        from safe_cce.data.torchrl_dataset import transitions_from_rollout

        td = transitions_from_rollout(td)
    if one_hot_states and td.get("observation").dim() == 2:
        from safe_cce.data.layout import action_indices

        T = td.batch_size[0]
        td = td.clone()
        td.set("observation", action_indices(td.get("observation"), T, "'observation'"))
        td.set(("next", "observation"), action_indices(td.get(("next", "observation")), T, "('next', 'observation')"))
    validate_transitions(td, num_actions=num_actions)
    if num_states is not None:
        for key in ("observation", ("next", "observation")):
            obs = td.get(key)
            if obs.is_floating_point() or obs.dim() != 1:
                continue  # not state indices: the evaluator that needs them says so
            bad = (obs < 0) | (obs >= num_states)
            if bad.any():
                t = int(bad.nonzero()[0])
                raise DatasetError(f"{key!r}[{t}] = {int(obs[t])}: the env's observation spec has {num_states} "
                                   f"states, so state indices must lie in [0, {num_states}); the data were collected "
                                   "on another env, or their observations were transformed.")
    return td


def resolve_evaluator(name, problem: OfflineProblem, data: TensorDictBase):
    """What ``evaluator="auto"`` means for this problem and data (any other name or a factory as it is).

    ``"lstdq-dr"`` when the observations are not state indices and the data record behaviour
    probabilities: unbiased whatever the value features, where LSTDQ alone rests on them (CartPole's
    G 131-143% high; the CartPole recipe, searching on it, returned Monte Carlo V 15.09 / 18.23 / 17.27 /
    17.71 / 19.12 in seeds 0-4 against LSTDQ's 16.84 / 16.57 / 14.97 / 15.26 / 16.36, all feasible).
    Else ``"lstdq"``: with state indices (one-hot features) LSTDQ is the certainty-equivalent estimate,
    with no bias for the correction to remove, only the ratios' variance to add.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data import UniformBehaviour, collect
        >>> env = envs.make("chain_walk", batch_size=[2])
        >>> td = collect(env, UniformBehaviour(2), 10, seed=0).transitions()
        >>> resolve_evaluator("auto", OfflineProblem.from_env(env), td), resolve_evaluator("etd", None, td)
        ('lstdq', 'etd')
    """
    if not (isinstance(name, str) and name == "auto"):
        return name
    return "lstdq-dr" if problem.num_states is None and "behaviour_prob" in data.keys() else "lstdq"


def make_offline_evaluator(evaluator, data, population: PolicyPopulation, features: StateFeatures | None,
                           problem: OfflineProblem, *, initial_features: torch.Tensor | None = None,
                           settings: dict | None = None, seed: int = 0):
    """The batched evaluator of ``population`` on ``data``.

    Args:
        evaluator: a name of :data:`OFFLINE_EVALUATORS` (a TabularEvaluator for the tabular names,
            needing state indices; LSTDQ for ``"lstdq"``, doubly robust for ``"lstdq-dr"``; the paper's ETD /
            PTD for the others), ``"auto"`` (:func:`resolve_evaluator`), or a factory
            ``(data, population, features, *, gamma, initial_features) -> evaluator`` (the
            extension point: any callable ``theta [N, d] -> TensorDict`` with ``value`` and
            ``constraint``, e.g. a :class:`~safe_cce.prediction.reliable.ReliableEvaluator`).
        settings: the named evaluator's own settings.
        seed: the seed of an evaluator that draws (LSTDQ's bootstrap).
    """
    settings = dict(settings or {})
    if isinstance(evaluator, str) and evaluator == "auto":
        evaluator = resolve_evaluator(evaluator, problem, data if isinstance(data, TensorDictBase)
                                      else as_transitions(data))
    if callable(evaluator) and not isinstance(evaluator, str):
        return evaluator(data, population, features, gamma=problem.gamma, initial_features=initial_features)
    if evaluator in TABULAR:
        if problem.num_states is None:
            raise ValueError(f"the {evaluator!r} evaluator counts state indices; this env's observations are not "
                             "(no Categorical observation spec): choose one of "
                             f"{[*Q_EVALUATORS, *OFF_POLICY_METHODS]} with value features (\"lstdq\", the default, "
                             "needs no importance products).")
        initial = None if initial_features is None else torch.as_tensor(initial_features, dtype=torch.float64)
        return TabularEvaluator(data, population, gamma=problem.gamma, num_states=problem.num_states,
                                initial=initial, estimator=TABULAR[evaluator], maximize=problem.maximize, **settings)
    if evaluator in Q_EVALUATORS:
        if features is None:
            hint = (f"OneHotFeatures({problem.num_states}) for this env's {problem.num_states} states"
                    if problem.num_states is not None else
                    "RadialBasisFeatures(k, low=, high=) or PolynomialFeatures(degree, low=, high=) over the "
                    "observation box")
            raise ValueError(f"the {evaluator!r} evaluator needs value features f(s) (a StateFeatures; it uses "
                             f"onehot(a) x f(s)): pass features=, e.g. {hint} (safe_cce.modules).")
        if initial_features is not None:
            raise ValueError("LSTDQ averages over start states, not their mean features: drop initial_features "
                             "(the data's trajectory starts are used), or pass evaluator_settings / a factory "
                             "with LSTDQEvaluator's initial_observations and initial_weights.")
        d = problem.num_actions * int(features.dim)
        if d > LARGE_Q_SYSTEM and not isinstance(features, OneHotFeatures):  # one-hot solves S x S systems instead
            warnings.warn(f"LSTDQ solves a d x d system per policy, d = {problem.num_actions} actions x {features.dim} "
                          f"value features = {d}: about {d ** 3 / 3e9:.1f} GFLOP and {8 * d * d / 1e6:.0f} MB for each "
                          "policy evaluated, so a CE iteration may take minutes. Use fewer value features (an RBF "
                          "grid of k per dimension over D dimensions has k^D + 1: RadialBasisFeatures(2) over 6 has "
                          "65).", UserWarning, stacklevel=3)
        return LSTDQEvaluator(data, population, features, gamma=problem.gamma, maximize=problem.maximize,
                              **{"seed": seed, "correction": Q_EVALUATORS[evaluator], **settings})
    if evaluator in OFF_POLICY_METHODS:
        if features is None:
            raise ValueError(f"the {evaluator!r} evaluator needs value features phi(s) (a StateFeatures).")
        return make_estimator(evaluator, data, population, features, gamma=problem.gamma,
                              initial_features=initial_features, **settings)
    raise ValueError(f"evaluator must be one of {['auto', *OFFLINE_EVALUATORS]} or a factory "
                     f"(data, population, features, *, gamma, initial_features) -> evaluator; got {evaluator!r}.")


def _search_row(metrics, samples: int) -> dict:
    row = {**estimate_row(metrics), "samples_used": samples}
    for key in ("num_feasible", "elite_value_mean", "value_q50", "std_mean", "ess_mean", "mean_ess",
                "mean_attainable"):
        if key in metrics.keys():
            row[key] = float(metrics[key])
    return row


def _step_range(td: TensorDictBase, given=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``([C], [C])`` the one-step signals' range (reward, then costs) of ALL the data, not one part's
    (:mod:`~safe_cce.certification.signal_range`), or ``given``, checked to hold it."""
    signals = torch.cat([td.get(("next", "reward")).double(), td.get(("next", "cost")).double()], -1)
    return checked_signal_range(signals.amin(0), signals.amax(0), given)


def _signal_range(td: TensorDictBase, gamma: float, step_range=None) -> torch.Tensor:
    lo, hi = _step_range(td) if step_range is None else step_range
    lo, hi = value_range(lo, hi, gamma, terminal=bool(td.get(("next", "terminated")).any()))
    return torch.stack([lo, hi])


def _uncertifiable(step_range: tuple[torch.Tensor, torch.Tensor], holdout_bound: str, spec, how_bounded) -> str | None:
    """Why the held-out check of this run can certify nothing, or None (``step_range``: :func:`_step_range`)."""
    flat = flat_cost_reason(*step_range)
    if flat is not None:  # every bound takes this range as the signal's
        return flat
    if holdout_bound == "normal" and isinstance(spec, str):
        return (f"its check, a normal approximation around the held-out {type(how_bounded).__name__}'s own estimate, "
                "is no certificate: it rests on that estimate being unbiased (LSTDQ's: on its value features)")
    return None


def _standard_errors(evaluator, out, theta: torch.Tensor, replicates: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, str]:
    """``([M], [M, K], how)``: the estimates' standard errors, the evaluator's own or bootstrapped."""
    if "constraint_std" in out.keys() and torch.isfinite(out.get("constraint_std")).all():
        how = ("the doubly robust estimate's standard error" if getattr(evaluator, "correction", None) == "doubly_robust"
               else "the evaluator's standard error")
        return out.get("value_std").double(), out.get("constraint_std").double(), how
    if hasattr(evaluator, "bootstrap"):
        boot = evaluator.bootstrap(theta, replicates=replicates, seed=seed)
        return (boot.get("value").double().std(0), boot.get("constraint").double().std(0),
                f"trajectory bootstrap ({replicates} replicates)")
    raise ValueError(f"{type(evaluator).__name__} gives no standard error and has no bootstrap(): the held-out check "
                     "cannot be made. Use an evaluator with one, or certify=None (then nothing is certified).")


def _rounded(table: torch.Tensor) -> list:
    """A range table's rows as lists of floats rounded to 4 places (float64 sums print as -99.99999999999991)."""
    return [[round(float(x), 4) for x in row] for row in table.tolist()]


# the effective trajectories carrying a cost that a normal-approximation bound of its G needs (certify_parameters)
MIN_COST_EVENTS = 10


def certify_parameters(candidates: dict[str, torch.Tensor], evaluator, thresholds: torch.Tensor, *,
                       confidence: float, signal_range: torch.Tensor, maximize: bool = True, strict: bool = True,
                       fallback: str | None = None, replicates: int = 100, seed: int = 0,
                       own_bounds: bool = False, procedure: str = "holm",
                       evaluator_at: Callable[[float], Any] | None = None, guard: bool = True,
                       uncertifiable: str | None = None) -> dict:
    """Test candidate parameters on held-out data; return the one to use and what may be claimed.

    Each candidate ``theta [d]`` is estimated by ``evaluator`` (built on data the search never
    saw) with a standard error; it is certified when every estimate lies in the attainable range
    and ``G_k + z SE_k`` meets ``alpha_k`` (``<`` when ``strict``) for every cost, ``z`` the normal
    quantile at ``1 - (1 - confidence) / M`` (Bonferroni over the ``M`` candidates); with
    ``procedure="holm"`` (Holm's step-down, the default, as :func:`~safe_cce.certification.certify_tables`)
    the ones not yet certified are then tested again at ``1 - (1 - confidence) / (M - R)`` once
    ``R`` have passed, until no more pass: every claim still holds together at ``confidence``, and
    it certifies every candidate Bonferroni does. Constraint bounds are recorded at the last level
    a candidate was tested at; value bounds at the first. An evaluator that weighs paths by
    importance ratios (LSTDQ's doubly robust corrections) also reports each candidate's importance
    mass, whose expectation is exactly 1: a candidate whose mean mass lies more than ``z`` of its
    standard errors from 1 is not certified (its sample missed the paths it takes: the ratios are
    heavy-tailed there and the estimate's standard error understates its error). Among the
    certified, the best pessimistic value ``V - z SE`` wins; but a ``fallback`` (the behaviour,
    say) is kept unless a certified candidate's pessimistic value beats the fallback's estimate,
    so what comes back is, as far as the data can tell, no worse than the fallback (safe policy
    improvement), also when the held-out data do not certify the fallback (then NOT certified, and
    the claim names the certified candidates it kept it over). When the evaluator offers ``paired_value_difference(theta, reference)`` (LSTDQ's
    doubly robust corrections: the standard error and skewness of the value difference paired over
    the same held-out trajectories) that test is made on the difference instead, ``V - V_fallback -
    z' SE_diff > 0``, and the largest such bound wins: what both estimates share (the start states)
    cancels; where trajectories are cut (``cut_value_difference``) it must also pass with each cut valued at
    the candidate's worst total and the fallback's best, so that no improvement rests on the fit's value
    where the data stop. Every normal-approximation bound is built from the estimate projected onto the
    attainable range (:func:`~safe_cce.prediction.functional.bounds.project_to_range`: never less
    valid), and where the evaluator reports its estimates' skewness (``constraint_skewness``,
    ``value_skewness``: means of per-trajectory terms) its quantile is Hall's Edgeworth-corrected one
    (:func:`~safe_cce.prediction.functional.bounds.skew_corrected_z`), wider on the side a skewed
    mean undercovers: importance-weighted costs are right-skewed, and a held-out sample that missed
    the heavy paths has both its G and its standard error low. That correction is second order: where
    the evaluator offers ``cost_events(theta)`` (LSTDQ's corrections:
    :meth:`~safe_cce.prediction.LSTDQEvaluator.cost_events`, the effective number of held-out
    trajectories carrying each cost) a candidate whose G rests on fewer than :data:`MIN_COST_EVENTS`
    is not certified (a rare cost the behaviour can loop in: its 95% bound had missed in 16% of 200
    datasets, the rule keeps the misses under 5%). With ``guard`` and an evaluator that
    offers ``guard_estimates(theta)`` (LSTDQ's corrections: estimates, standard errors and skewnesses
    from terms that cannot pass the worst attainable total,
    :meth:`~safe_cce.prediction.LSTDQEvaluator.guard_estimates`), every candidate whose ratios are not
    all 1 (its importance masses not all 1) is bounded by the larger of the two G bounds (what is
    claimed feasible; the improvement on the fallback stays the doubly robust test's, a guard on V
    being too wide to certify any improvement where rewards are negative: the worst total of Taxi-v4's
    is -200): the doubly robust normal approximation undercovers where the ratios are
    heavy-tailed (200 datasets of 30 episodes of a 5-state CMDP, targets far from the behaviour: its 95%
    bound on G missed in 10-15% of them, the guard's in at most 0.5%), and the guard's one unbounded tail
    lies on the side a sample that misses it makes wider. Where the evaluator offers ``cut_estimates(theta)``
    (LSTDQ's corrections, :meth:`~safe_cce.prediction.LSTDQEvaluator.cut_estimates`: each trajectory cut before
    it terminates, by a time limit or the data's end, valued at the worst total from its cut instead of the
    fit's value there) every candidate's G is also bounded by those terms: the fit's error at the cuts is
    shared by every cut trajectory and in no standard error (MountainCar-v0, gamma 0.99, 200-step episodes:
    the behaviour certified at G <= 7.65 against a true 12.65). The fallback is labelled certified only when
    its own bounds hold. Without a fallback and with none certified the first candidate comes back, not certified.

    Args:
        candidates: label -> ``[d]`` parameters (in order; the first is the search's).
        evaluator: the held-out evaluator.
        thresholds: ``[K]`` alpha.
        confidence: the overall level ``1 - delta``.
        signal_range: ``[2, 1 + K]`` attainable totals (lows, highs) of reward and costs.
        fallback: the label of the fallback candidate (or None).
        uncertifiable: why nothing can be certified here, or None: the check is still made and
            recorded per candidate (``estimated_feasible``), but no candidate is certified, so the
            fallback (where there is one) comes back, NOT certified, with this reason (e.g.
            ``holdout_bound="normal"`` around a built-in evaluator's own, possibly biased, estimate:
            LSTDQ's CartPole G is 131-143% off; or a cost the data never show varying).
        own_bounds: use the evaluator's own ``value_bound`` / ``constraint_bound`` instead of
            ``estimate -+ z SE``; the evaluator must bound at the candidate level
            ``1 - (1 - confidence) / M`` (its ``confidence``), e.g. a
            :class:`~safe_cce.prediction.TabularEvaluator` with ``bound="certificate"``.
        procedure: ``"holm"`` or ``"bonferroni"`` (:data:`~safe_cce.certification.PROCEDURES`).
        guard: use the evaluator's ``guard_estimates`` where it has one (default True).
        evaluator_at: with ``own_bounds`` and Holm, ``level -> evaluator`` building the same
            held-out evaluator at another candidate level (its bounds are built at construction);
            without it ``own_bounds`` stays at Bonferroni's level (``procedure`` is recorded so).

    Returns:
        a JSON-like dict: ``certified``, ``choice``, ``theta`` (a tensor), ``confidence``,
        ``procedure`` (the one applied), ``z`` (the first step's), ``standard_error``, the chosen candidate's ``value_estimate``, ``value_bound``,
        ``constraint_estimate``, ``constraint_bound``, ``attainable``, ``candidates`` (one record
        each: its ``theta`` (a list, so that a claim on a candidate not returned can be checked too),
        estimates, standard errors, bounds, ``attainable``, ``certified``, and where the
        evaluator gives them ``importance_mass`` / ``importance_mass_se`` / ``importance_mass_ok``,
        ``guard_constraint_estimate`` / ``guard_constraint_bound`` (at the first step's level;
        candidates whose ratios are all 1 have none),
        ``value_skewness`` / ``constraint_skewness``, ``improvement_bound`` / ``improvement_se``) and
        ``message``.
    """
    if procedure not in PROCEDURES:
        raise ValueError(f"procedure must be one of {list(PROCEDURES)}, got {procedure!r}.")
    labels = list(candidates)
    M = len(labels)
    theta = torch.stack([candidates[k].reshape(-1) for k in labels]).float()
    with torch.no_grad():
        out = evaluator(theta)
    value, constraint = out.get("value").double().reshape(-1), out.get("constraint").double().reshape(M, -1)
    alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    level = candidate_level(confidence, M)
    z = NormalDist().inv_cdf(level)
    totals = torch.cat([value[:, None], constraint], -1)

    def own_constraint_bound(ev, out_ev, lvl: float) -> torch.Tensor:
        if "constraint_bound" not in out_ev.keys() or "value_bound" not in out_ev.keys():
            raise ValueError(f"own_bounds=True needs an evaluator that writes value_bound and constraint_bound; "
                             f"{type(ev).__name__} wrote {sorted(map(str, out_ev.keys()))}.")
        own = getattr(ev, "confidence", None)
        if own is None or abs(float(own) - lvl) > 1e-9:
            raise ValueError(f"the held-out evaluator bounds at level {own}; {M} candidates at overall "
                             f"confidence {confidence} need {lvl:.6g} each at this step: build it with that level.")
        return out_ev.get("constraint_bound").double().reshape(constraint.shape)

    # a mean of skewed per-trajectory terms (importance-weighted costs) needs a wider quantile on its short side
    skewed = "constraint_skewness" in out.keys() and "value_skewness" in out.keys() and not own_bounds
    if skewed:
        g_skew = out.get("constraint_skewness").double().reshape(constraint.shape)
        v_skew = out.get("value_skewness").double().reshape(-1)

    def g_z(zz: float):
        return skew_corrected_z(zz, g_skew, 1) if skewed else zz

    def v_z(zz: float):
        return skew_corrected_z(zz, v_skew, -1 if maximize else 1) if skewed else zz

    if own_bounds:
        g_bound = own_constraint_bound(evaluator, out, level)
        v_bound = out.get("value_bound").double().reshape(-1)
        v_se = (value - v_bound).abs() / z  # the widths, as standard errors at z, for the records
        g_se = (g_bound - constraint) / z
        kind = getattr(evaluator, "bound", "own")
        how = f"{type(evaluator).__name__}'s {kind} bound {_TABULAR_BOUND_TEXT.get(kind, '')}".rstrip()
        if evaluator_at is None:
            procedure = "bonferroni"  # its bounds were built at one level: no step-down without a rebuild
    else:
        v_se, g_se, how = _standard_errors(evaluator, out, theta, replicates, seed)
        g_se = g_se.reshape(constraint.shape)
        # bounds from the estimates projected onto the attainable range: never less valid, never beyond it
        projected = project_to_range(totals, signal_range)
        p_value, p_constraint = projected[:, 0], projected[:, 1:]
        g_bound = p_constraint + g_z(z) * g_se
        v_bound = p_value - v_z(z) * v_se.reshape(-1) if maximize else p_value + v_z(z) * v_se.reshape(-1)
    # a weighted estimate's sample must hold the paths the candidate takes: its importance mass (known mean 1)
    # within z of its standard errors of 1, else estimate and standard error are both off (heavy-tailed ratios)
    mass = mass_se = None
    ok_mass = torch.ones(M, dtype=torch.bool)
    if "importance_mass" in out.keys() and not own_bounds:
        mass = out.get("importance_mass").double().reshape(-1)
        mass_se = out.get("importance_mass_std").double().reshape(-1)
        ok_mass = mass_consistent(mass, mass_se, z)
    # a normal approximation of G needs its mean carried by enough trajectories (the count of events a Wald
    # interval of a rate needs, n p >= 10): with fewer, a sample that missed the heavy ones has G and its
    # standard error low together (FrozenLake-v1, a cost the behaviour can loop in, 130 held-out trajectories
    # carrying it 3 times over: the behaviour's doubly robust 95% bound missed its truth in 16% of 200 datasets)
    events = None
    ok_events = torch.ones(M, dtype=torch.bool)
    if not own_bounds and callable(getattr(evaluator, "cost_events", None)):
        with torch.no_grad():
            events = evaluator.cost_events(theta)
        if events is not None:
            events = events.double().reshape(constraint.shape)
            ok_events = (events >= MIN_COST_EVENTS).all(-1)
    guarded = None
    if guard and not own_bounds and callable(getattr(evaluator, "guard_estimates", None)):
        with torch.no_grad():
            guarded = evaluator.guard_estimates(theta)
    if guarded is not None:  # terms bounded on the side that matters: a sample missing heavy paths errs wide
        u_est, u_se, u_skew = (x.double().reshape(M, -1)[:, 1:] for x in guarded)  # the costs'
        u_est = project_to_range(u_est, signal_range[:, 1:])
        # every ratio 1 (the behaviour): the doubly robust terms are bounded, and what the guard adds beside
        # them, each cut trajectory valued at the worst total, the cut bound below adds for every candidate
        weighed = torch.ones(M, dtype=torch.bool) if mass is None else ~ratios_all_one(mass, mass_se)

        def guard_g(zz: float) -> torch.Tensor:
            return torch.where(weighed[:, None], u_est + skew_corrected_z(zz, u_skew, 1) * u_se,
                               torch.full_like(u_se, -math.inf))

        u_bound = guard_g(z)
        g_bound = torch.maximum(g_bound, u_bound)
    # a trajectory cut before it terminates carries the fit's value from its cut, an error in no standard
    # error (MountainCar-v0 at gamma 0.99: gamma^200 = 0.13): G is also bounded with each cut at the worst total
    cut = None
    if not own_bounds and callable(getattr(evaluator, "cut_estimates", None)):
        with torch.no_grad():
            cut = evaluator.cut_estimates(theta)
    if cut is not None:
        k_est, k_se, k_skew = (x.double().reshape(M, -1)[:, 1:] for x in cut)
        k_est = project_to_range(k_est, signal_range[:, 1:])

        def cut_g(zz: float) -> torch.Tensor:
            return k_est + skew_corrected_z(zz, k_skew, 1) * k_se

        k_bound = cut_g(z)
        g_bound = torch.maximum(g_bound, k_bound)

    # a normal approximation's estimate may lie outside the attainable range by its noise (an edge truth)
    slack = None if own_bounds else Z_ATTAINABLE * torch.cat([v_se.reshape(-1, 1), g_se], -1)
    in_range = attainable(totals, signal_range, slack=slack)
    # the evaluator's own flag: its range, and for a weighted estimate its importance mass within Z_ATTAINABLE of 1
    flagged = out.get("attainable").reshape(-1).bool() if "attainable" in out.keys() else torch.ones_like(in_range)
    ok_range = in_range & flagged

    def bounds_at(lvl: float) -> torch.Tensor:
        if not own_bounds:
            zz = NormalDist().inv_cdf(lvl)
            b = p_constraint + g_z(zz) * g_se
            if guarded is not None:
                b = torch.maximum(b, guard_g(zz))
            return b if cut is None else torch.maximum(b, cut_g(zz))
        ev = evaluator_at(lvl)
        with torch.no_grad():
            return own_constraint_bound(ev, ev(theta), lvl)

    finite_est = torch.isfinite(totals).all(-1) & torch.isfinite(v_bound) & ok_range & ok_mass & ok_events

    def passes(bound: torch.Tensor) -> torch.Tensor:
        meets = (bound < alpha) if strict else (bound <= alpha)
        return meets.all(-1) & torch.isfinite(bound).all(-1) & finite_est

    certified = passes(g_bound)
    if procedure == "holm":
        certified, g_bound = holm_step_down(certified, g_bound, passes, bounds_at, M, confidence)
    estimated = certified.clone()
    if uncertifiable is not None:
        certified = torch.zeros_like(certified)
    records = [{"label": k, "theta": theta[i].tolist(),
                "value_estimate": float(value[i]), "value_bound": float(v_bound[i]),
                "value_se": float(v_se.reshape(-1)[i]), "constraint_estimate": constraint[i].tolist(),
                "constraint_bound": g_bound[i].tolist(), "constraint_se": g_se[i].tolist(),
                "attainable": bool(ok_range[i]), "certified": bool(certified[i]),
                **({} if uncertifiable is None else {"estimated_feasible": bool(estimated[i])}),
                **({} if mass is None else {"importance_mass": float(mass[i]), "importance_mass_se": float(mass_se[i]),
                                            "importance_mass_ok": bool(ok_mass[i])}),
                **({} if events is None else {"cost_events": events[i].tolist()}),
                **({} if not skewed else {"value_skewness": float(v_skew[i]), "constraint_skewness": g_skew[i].tolist()}),
                **({} if cut is None else {"cut_constraint_estimate": k_est[i].tolist(),
                                           "cut_constraint_bound": k_bound[i].tolist()}),
                **({} if guarded is None or not bool(weighed[i]) else {
                    "guard_constraint_estimate": u_est[i].tolist(), "guard_constraint_bound": u_bound[i].tolist()})}
               for i, k in enumerate(labels)]
    sign = 1.0 if maximize else -1.0
    score = torch.where(certified, sign * v_bound, torch.full_like(v_bound, -math.inf))
    fb = labels.index(fallback) if fallback in labels else None
    paired = getattr(evaluator, "paired_value_difference", None)
    diff = None
    if fb is not None and callable(paired) and not own_bounds:
        with torch.no_grad():
            diff = paired(theta, theta[fb])
    gain_bound = None
    if diff is not None:  # the improvement tested on the paired difference: shared errors cancel
        diff_se, diff_skew = (x.double().reshape(-1) for x in diff)
        gain_bound = sign * (p_value - value[fb]) - skew_corrected_z(z, sign * diff_skew, -1) * diff_se
        cut_diff, by_cuts = None, getattr(evaluator, "cut_value_difference", None)
        if callable(by_cuts):
            with torch.no_grad():
                cut_diff = by_cuts(theta, theta[fb])
        if cut_diff is not None:
            # ... and where trajectories are cut, not resting on the fit's value at the cuts (the candidate's
            # worst, the fallback's best from each cut)
            c_mean, c_se, c_skew = (x.double().reshape(-1) for x in cut_diff)
            gain_bound = torch.minimum(gain_bound, sign * c_mean - skew_corrected_z(z, sign * c_skew, -1) * c_se)
        for i, r in enumerate(records):  # the fallback's own: no improvement on itself to bound
            r["improvement_bound"] = None if i == fb else float(gain_bound[i])
            r["improvement_se"] = None if i == fb else float(diff_se[i])
        score = torch.where(certified, gain_bound, torch.full_like(gain_bound, -math.inf))
    if fb is not None:  # the fallback stays unless a certified candidate surely improves on it
        # (also when the data do not certify the fallback: a certified candidate not shown better may be worse in V;
        # on MountainCar-v0 one certified at G 0.49 < 0.5 had a true V of -19.962 against the behaviour's -19.932)
        better = certified & ((gain_bound > 0) if gain_bound is not None else (sign * v_bound > sign * value[fb]))
        better[fb] = False
        pick = int(torch.where(better, score, torch.full_like(score, -math.inf)).argmax()) if bool(better.any()) else fb
    elif bool(certified.any()):
        pick = int(score.argmax())
    else:
        pick = 0
    ok = bool(certified[pick])
    others = [records[i]["label"] for i in range(M) if bool(certified[i]) and i != pick]  # certified, not returned
    overall = f"{100 * confidence:g}%"
    alphas = [round(a, 6) for a in alpha.tolist()]  # float32 thresholds print as 0.20000000298023224
    if ok:
        basis = how if own_bounds else f"a normal approximation with {how}"
        if guarded is not None and bool(weighed[pick]):
            basis += " and the importance-weighted guard's"
        basis += " on the held-out part"
        if cut is not None:
            basis += ", each trajectory cut before its end valued at the worst total from its cut"
        message = (f"certified feasible at {overall} ({records[pick]['label']}; {basis}): G bound {[round(g, 4) for g in g_bound[pick].tolist()]} vs alpha {alphas}")
        if pick == fb and others:
            message += (f"; {', '.join(others)} also certified feasible, but not shown to improve on the fallback's "
                        "value, so the fallback stays")
    else:
        if not bool(in_range[pick]):
            why = f"its estimate lies outside the attainable range {_rounded(signal_range)} (lows, highs)"
        elif mass is not None and not bool((ok_mass & mass_consistent(mass, mass_se, Z_ATTAINABLE))[pick]):
            why = (f"its held-out importance weights average {float(mass[pick]):.3g} +- {float(mass_se[pick]):.2g}, "
                   "not 1: the data do not hold the paths it takes, so no estimate of it is trusted")
        elif not bool(flagged[pick]):
            own = getattr(evaluator, "attainable_range", signal_range)
            est = [round(float(x), 4) for x in totals[pick].tolist()]
            why = (f"its held-out estimate (V, then each G) {est} is flagged unattainable by the held-out evaluator: "
                   f"outside the range its part of the data allows, {_rounded(own)} (lows, highs), by more than "
                   f"{Z_ATTAINABLE:.3g} standard errors, or importance weights whose mean is not 1")
        elif not bool(ok_events[pick]):
            few = [round(e, 1) for e in events[pick].tolist()]
            why = (f"its held-out G rests on {few} effective trajectories carrying each cost, fewer than the "
                   f"{MIN_COST_EVENTS} a normal approximation of it needs: collect more data in which the cost occurs")
        elif uncertifiable is not None:
            passed = [r["label"] for r in records if r["estimated_feasible"]]
            why = f"{uncertifiable}, so nothing is certified (candidates whose bounds met alpha: {passed or 'none'})"
        else:
            why = f"G bound {[round(g, 4) for g in g_bound[pick].tolist()]} vs alpha {alphas}"
        head = ("no candidate is certified to improve on the fallback, which comes back"
                if labels[pick] == fallback else f"returned {records[pick]['label']}")
        if others:
            head += f" ({', '.join(others)} certified feasible, but not shown to improve on the fallback's value)"
        message = f"NOT certified: {head}; its {why}" if not why.startswith("its") else f"NOT certified: {head}; {why}"
    return {"certified": ok, "choice": labels[pick], "theta": theta[pick].clone(), "confidence": float(confidence),
            "procedure": procedure, "z": z, "standard_error": how, "value_estimate": float(value[pick]), "value_bound": float(v_bound[pick]),
            "constraint_estimate": constraint[pick].tolist(), "constraint_bound": g_bound[pick].tolist(),
            "attainable": bool(ok_range[pick]), "thresholds": alpha.tolist(), "candidates": records,
            "message": message}


def _holdout_bound(choice: str, problem: OfflineProblem, td: TensorDictBase, features) -> str:
    """``"certificate"``, ``"bernstein"``, ``"robust"``, ``"guarded"``, ``"doubly_robust"`` or ``"normal"``: what ``OfflineCCEConfig.holdout_bound``
    means for this problem and data."""
    if choice not in HOLDOUT_BOUNDS:
        raise ValueError(f"holdout_bound must be one of {list(HOLDOUT_BOUNDS)}, got {choice!r}.")
    if choice in TABULAR_HOLDOUT_BOUNDS and problem.num_states is None:
        raise ValueError(f"holdout_bound={choice!r} is a tabular bound: it needs observations that are state indices (a "
                         "Categorical observation spec); use 'doubly_robust', 'normal' or 'auto' for this env.")
    has_probs = "behaviour_prob" in td.keys()
    if choice in ("guarded", "doubly_robust") and (not has_probs or features is None):
        raise ValueError(f"holdout_bound={choice!r} weighs the held-out paths by pi / mu: it needs the data's "
                         "behaviour probabilities (behaviour_prob, or the actor's action_log_prob) and value features; "
                         "record them ('normal' checks the evaluator's own estimate, which certifies nothing).")
    if choice == "auto":
        if problem.num_states is not None:
            return "certificate"
        return "guarded" if has_probs and features is not None else "normal"
    return choice


def make_cce_trainer(evaluator, theta0: torch.Tensor, problem: OfflineProblem, config: OfflineCCEConfig,
                     bound_key: str | None = None) -> ConstrainedCEM:
    """The constrained-CEM trainer of ``config`` around ``theta0`` ``[d]``, selecting against
    ``alpha - margin`` (the search of :func:`run_offline_cce` and :func:`~safe_cce.vehicle.pipeline.build_vehicle_cce`);
    ``bound_key``: test feasibility on that evaluator output instead of the estimate."""
    distribution = GaussianSearchDistribution(
        theta0.clone(), std=config.init_std, covariance=config.covariance, smoothing=config.smoothing,
        std_smoothing=config.std_smoothing, min_std=config.min_std)
    return ConstrainedCEM(
        evaluator, distribution, problem.thresholds - config.margin, num_samples=config.samples,
        elite_fraction=config.elite_fraction, maximize=problem.maximize, infeasible_rank=config.infeasible_rank,
        weighting=config.weighting, strict=config.strict, seed=config.seed, bound_key=bound_key)


def run_offline_cce(
    env,
    dataset,
    policy,
    features: StateFeatures | None,
    out: str | Path,
    *,
    config: OfflineCCEConfig | None = None,
    evaluator: str | Callable | None = None,
    gamma: float | None = None,
    thresholds=None,
    maximize: bool | None = None,
    initial_features: torch.Tensor | None = None,
    theta0: torch.Tensor | None = None,
    fallback: torch.Tensor | None = None,
    signal_range=None,
    dataset_keys=None,
    resume: bool = False,
    progress: bool = False,
    on_iteration: Callable[[dict], None] | None = None,
    row_hooks: Sequence[Callable[[Any, Any], dict | None]] = (),
    make_row: Callable[[Any], dict] | None = None,
    checkpoint_config: dict | None = None,
    may_differ: Iterable[str] = ("iterations", "bootstrap"),
    policy_file: dict | None = None,
    desc: str = "offline CCE",
) -> dict[str, Any]:
    """Run (or resume) Off-Pol-CCE from one dataset on any TorchRL env with a cost.

    Args:
        env: the TorchRL env (or an object with its ``action_spec``, ``observation_spec``);
            read by :meth:`OfflineProblem.from_env`, never stepped.
        dataset: the behaviour data: a :class:`~safe_cce.data.dataset.BehaviourDataset`, a
            TorchRL replay buffer, a transitions TensorDict, or a collector batch
            (:func:`offline_transitions`).
        policy: the family searched (:func:`as_population`): a ``SoftmaxPopulation``, a network,
            or your ``ProbabilisticActor``.
        features: the value features phi(s) (None for the tabular evaluators).
        out: the run folder.

    Keyword Args:
        config: :class:`OfflineCCEConfig` (default settings when None).
        evaluator: overrides ``config.evaluator``: a name or a factory (:func:`make_offline_evaluator`).
        gamma, thresholds, maximize: the problem where the env does not say (a gymnasium env).
        initial_features: ``E_beta[phi(s_0)]`` (default: the mean over the data's trajectory starts).
        theta0: the search's initial mean (default: the behaviour where the data show it in the
            family, as for ``fallback``; else the family's own start: the network's parameters, or
            zeros); the summary's ``"theta0"`` says which.
        fallback: parameters returned when nothing is certified (e.g. the behaviour's, when the
            family holds it); also a candidate, with interpolations toward it. Default (with
            ``certify``): the behaviour, where the data show it in the family: ``theta0`` if it gives
            every taken action its recorded probability (the actor a collector ran), or the tabular
            softmax's table the data record (:func:`~safe_cce.certification.behaviour.behaviour_parameters`);
            the summary's ``"fallback"`` says which (``"given"``, how it was found, or None).
        signal_range: ``(low, high)``, each ``[1 + K]`` (reward, then costs): the smallest and largest
            one-step signals the env can give, when known (a cost indicator: 0 and 1). The held-out
            check bounds what the data did not see with it. Default: the range the data show, which a
            rare signal can fall short of (and a cost the data never show varying then certifies nothing).
        dataset_keys: a :class:`~safe_cce.data.keys.DatasetKeys` for data with other names.
        resume: continue the run in ``out`` (same settings; ``iterations`` may grow).
        progress: a tqdm bar.
        on_iteration: called with each row.
        row_hooks: ``hook(trainer, metrics) -> dict`` each, columns added to every row
            (:func:`~safe_cce.trainers.runloop.run_checkpointed`).
        make_row, checkpoint_config, may_differ, policy_file, desc: for pipelines built on this
            one (the vehicle's): the row builder, the config stored and compared on resume, the
            settings a resume may change, the ``save_policy_file`` arguments (``kind``,
            ``benchmark``, ``config``, extras; replacing the default ones), the bar's label.

    Returns:
        the summary (also written to ``out/summary.json``) plus, not written, ``"theta"`` (the
        returned parameters), ``"search_theta"``, ``"population"``, ``"history"`` and
        ``"trainer"``.

    Examples:
        >>> import tempfile, envs
        >>> from safe_cce.data import UniformBehaviour, collect
        >>> from safe_cce.modules import SoftmaxPopulation
        >>> env = envs.make("chain_walk")
        >>> data = collect(envs.make("chain_walk", batch_size=[20]), UniformBehaviour(2), 100, seed=0)
        >>> pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
        >>> cfg = OfflineCCEConfig(iterations=3, samples=30, evaluator="tabular")
        >>> s = run_offline_cce(env, data, pop, None, tempfile.mkdtemp(), config=cfg)
        >>> s["iterations"], s["returned"], s["certified"]  # 20 uniform paths certify nothing better
        (3, 'fallback', False)
        >>> s["fallback"]  # the start theta = 0 is the uniform behaviour the data record: it comes back, said uncertified
        "the policy's own parameters (no theta0 given), which reproduce the data's behaviour probabilities"
    """
    config = OfflineCCEConfig() if config is None else config
    check_cce_config(config)
    if config.bootstrap < 2:
        raise ValueError(f"bootstrap must be at least 2 replicates, got {config.bootstrap}.")
    problem = OfflineProblem.from_env(env, gamma=gamma, thresholds=thresholds, maximize=maximize)
    population = as_population(policy, problem.num_actions, problem.num_states if problem.one_hot_states else None)
    action_caveat = _warn_index_actions_in_one_hot_env(env, dataset, problem.num_actions)
    if problem.one_hot_states and features is not None:
        _check_reads_indices(f"the value features {type(features).__name__}", problem.num_states, features.features,
                             features.dim,
                             "pass OneHotFeatures({S}) (or features of the state index)")
    spec = config.evaluator if evaluator is None else evaluator
    td = offline_transitions(dataset, dataset_keys, num_actions=problem.num_actions, num_states=problem.num_states,
                             one_hot_states=problem.one_hot_states)
    _check_observation_shape(env, td, problem)
    spec = resolve_evaluator(spec, problem, td)
    num_costs = td.get(("next", "cost")).shape[-1]
    if problem.thresholds.numel() != num_costs:
        raise ValueError(f"{problem.thresholds.numel()} threshold(s) {problem.thresholds.tolist()} for data with "
                         f"{num_costs} cost(s) (('next', 'cost') is [T, {num_costs}]): pass one alpha per cost.")
    holdout_bound = _holdout_bound(config.holdout_bound, problem, td, features)
    step_range = _step_range(td, signal_range)
    attainable_totals = _signal_range(td, problem.gamma, step_range)  # [2, 1 + K]: what any policy can total
    lowest = attainable_totals[0, 1:]
    if bool((problem.thresholds.double() < lowest).any()):
        warnings.warn(f"thresholds {problem.thresholds.tolist()} lie below the lowest discounted cost the signals' "
                      f"range allows, {lowest.tolist()} (each cost's smallest step over 1 - gamma, or 0 where episodes "
                      "terminate): no policy can meet them, so nothing will be certified. Check each alpha's sign and "
                      "scale against the costs.", UserWarning, stacklevel=2)
    theta0_source, behaviour = "given", None
    if theta0 is None:
        own = population.initial_theta() if hasattr(population, "initial_theta") else torch.zeros(population.param_dim)
        # the search starts from the behaviour where the data show it in the family (safe improvement starts
        # there: on the data-scarce CMDP at 1000 trajectories a start from the uniform policy certified nothing
        # better than the behaviour, one from the behaviour 0.92-0.97 of the optimum)
        behaviour, how = behaviour_parameters(population, td, own, problem.num_states)
        how = OWN_START_IS_BEHAVIOUR if how == THETA0_IS_BEHAVIOUR else how
        theta0, theta0_source = (behaviour, how) if behaviour is not None else (own, "the family's own start")
    theta0 = population.check_theta(torch.as_tensor(theta0).float())[0]
    fallback_source = None
    if fallback is not None:
        fallback, fallback_source = population.check_theta(torch.as_tensor(fallback).float())[0], "given"
    elif config.certify is not None:
        # nothing given: the behaviour itself, when the family holds it and the data show it (the fallback
        # an uncertified run returns must be a policy the data vouch for, not the search's); a default theta0
        # has been looked for already, and is the behaviour exactly when it was found
        if theta0_source != "given":
            fallback, fallback_source = (theta0.clone(), theta0_source) if behaviour is not None else (None, None)
        else:
            fallback, fallback_source = behaviour_parameters(population, td, theta0, problem.num_states)

    out = Path(out)
    from safe_cce.data.dataset import _digest  # the dataset's content hash: a resume on other data is refused

    run_config = checkpoint_config if checkpoint_config is not None else {
        **config.to_dict(), "evaluator": spec if isinstance(spec, str) else getattr(spec, "__qualname__", repr(spec)),
        "problem": problem.to_dict(), "param_dim": population.param_dim, "data_digest": _digest(td),
        "theta0": theta0.tolist(), "fallback": None if fallback is None else fallback.tolist(),
        **({} if signal_range is None else {"signal_range": [x.tolist() for x in step_range]})}
    run_config = json.loads(json.dumps(run_config))
    state = open_run(out, run_config, algorithm="cce", resume=resume, may_differ=may_differ)

    search_td, holdout_td = td, None
    if config.certify is not None:
        search_td, holdout_td = split_trajectories(td, config.holdout_fraction, seed=config.seed)
        # a standard error over trajectories (LSTDQ's bootstrap, the held-out normal approximation) needs two
        needs_two = {"search": spec in Q_EVALUATORS, "held-out": holdout_bound not in TABULAR_HOLDOUT_BOUNDS}
        for part, part_td in (("search", search_td), ("held-out", holdout_td)):
            count = int(trajectory_ids(part_td)[-1]) + 1
            if needs_two[part] and count < 2:
                raise ValueError(
                    f"the {part} part holds {count} trajectory of the data's {int(trajectory_ids(td)[-1]) + 1} "
                    f"(holdout_fraction {config.holdout_fraction}): its standard error is taken over trajectories "
                    "and needs two or more. Collect more trajectories (more frames, more env copies, or a step limit "
                    "such as torchrl's StepCounter), or run without certification (certify=None).")
    settings = config.evaluator_settings
    search_settings, bound_key = settings, None
    if config.certify is not None and config.search_bound and spec in ("tabular", *Q_EVALUATORS):
        # the level the search's policy is first tested at on the held-out part (Bonferroni, Holm's first step)
        level = candidate_level(config.certify, len(INTERPOLATIONS) + 1 if fallback is not None else 1)
        search_settings, bound_key = {**settings, "bound": "delta", "confidence": level}, "constraint_bound"
    search_eval = make_offline_evaluator(spec, search_td, population, features, problem,
                                         initial_features=initial_features, settings=search_settings, seed=config.seed)
    trainer = make_cce_trainer(search_eval, theta0, problem, config, bound_key=bound_key)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    elapsed = 0.0
    if state is not None:
        restore_trainer(trainer, state, out / "checkpoint.pt")
        rows, elapsed = state["rows"], state["elapsed"]
    samples = int(search_td.batch_size[0])
    elapsed = run_checkpointed(
        trainer, config.iterations, out / "checkpoint.pt", config=run_config,
        make_row=make_row or (lambda m: _search_row(m, samples)), rows=rows, elapsed=elapsed,
        metrics_csv=out / "metrics.csv", progress=progress, desc=desc,
        postfix=("estimated_value", "estimated_constraint_0"), on_iteration=on_iteration, algorithm="cce",
        row_hooks=row_hooks)

    search_theta = trainer.mean.clone()
    with torch.no_grad():
        final = search_eval(search_theta[None].to(trainer.mean.dtype))
    fvalue, fconstraint = float(final.get("value").reshape(-1)[0]), final.get("constraint").reshape(-1).tolist()
    frange = _signal_range(search_td, problem.gamma)
    fattainable = bool(attainable(torch.tensor([[fvalue, *fconstraint]], dtype=torch.float64), frange)[0])
    if "attainable" in final.keys():
        fattainable &= bool(final.get("attainable").reshape(-1)[0])
    summary: dict[str, Any] = {
        "config": config.to_dict(), "problem": problem.to_dict(),
        "evaluator": run_config.get("evaluator", str(spec)), "param_dim": population.param_dim,
        "iterations": trainer.iteration, "wall_seconds": elapsed,
        "dataset_transitions": int(td.batch_size[0]), "dataset_trajectories": int(td.get("is_init").sum()),
        "search_transitions": samples, "theta0": theta0_source, "fallback": fallback_source,
        "final_estimate": {"value": fvalue, "constraint": fconstraint, "attainable": fattainable,
                           "attainable_range": frange.tolist(), "data": "search part"},
    }
    theta = search_theta
    if holdout_td is not None:
        candidates = {"search": search_theta}
        if fallback is not None:
            for w in INTERPOLATIONS[1:]:
                candidates[f"interpolation {w:g}"] = fallback + w * (search_theta.to(fallback) - fallback)
            candidates["fallback"] = fallback
        own_bounds = holdout_bound in TABULAR_HOLDOUT_BOUNDS
        certificate_at = None
        if own_bounds:  # the tabular bound at each candidate's level, whatever the search's evaluator
            def certificate_at(level: float, bound: str = holdout_bound) -> TabularEvaluator:
                return TabularEvaluator(
                    holdout_td, population, gamma=problem.gamma, num_states=problem.num_states,
                    initial=None if initial_features is None or spec not in TABULAR
                    else torch.as_tensor(initial_features, dtype=torch.float64),
                    maximize=problem.maximize, bound=bound, confidence=level, signal_range=step_range)

            holdout_eval = certificate_at(candidate_level(config.certify, len(candidates)))
        elif holdout_bound in ("guarded", "doubly_robust"):
            # unbiased for any features, given the control variate: LSTDQ's fit made on the search part, which
            # the held-out actions cannot have shaped (a fit on the held-out part values exactly the pairs its
            # paths did not take at the prior, and the residuals no longer average to 0: on Taxi-v4 the
            # behaviour's held-out V came out -31 against its true -10.3). Its ridge shrinks to 0, not to the
            # worst total: a control variate only sets the variance, and untaken pairs valued at the worst
            # made it 9x the standard error of the zero prior's (Taxi-v4: V -8.0 +- 1.18 against -10.5 +- 0.14)
            # the guard's worst totals from the signals' range of all the data, as the tabular certificate's
            fit = LSTDQEvaluator(search_td, population, features, gamma=problem.gamma, maximize=problem.maximize,
                                 seed=config.seed, prior="zero", signal_range=step_range)
            holdout_eval = LSTDQEvaluator(holdout_td, population, features, gamma=problem.gamma,
                                          maximize=problem.maximize, seed=config.seed, correction="doubly_robust",
                                          control_variate=fit, prior="zero", signal_range=step_range)
        else:
            holdout_eval = make_offline_evaluator(spec, holdout_td, population, features, problem,
                                                  initial_features=initial_features, settings=settings,
                                                  seed=config.seed)
        cert = certify_parameters(candidates, holdout_eval, problem.thresholds, confidence=config.certify,
                                  signal_range=attainable_totals, maximize=problem.maximize,
                                  strict=config.strict, fallback="fallback" if fallback is not None else None,
                                  replicates=config.bootstrap, seed=config.seed, own_bounds=own_bounds,
                                  evaluator_at=certificate_at, guard=holdout_bound == "guarded",
                                  uncertifiable=_uncertifiable(step_range, holdout_bound, spec, holdout_eval))
        theta = cert.pop("theta")
        cert["data"] = {"holdout_transitions": int(holdout_td.batch_size[0]),
                        "holdout_trajectories": int(holdout_td.get("is_init").sum()),
                        "search_transitions": int(search_td.batch_size[0]),
                        "search_trajectories": int(search_td.get("is_init").sum()),
                        "holdout_fraction": config.holdout_fraction, "split_seed": config.seed,
                        "signal_range": range_record(*step_range, signal_range is not None)}
        if cert["certified"] and holdout_bound == "certificate":  # does the bound valid at every count agree?
            level = candidate_level(config.certify, len(candidates))
            check = bernstein_check(certificate_at(level, "bernstein")(theta[None].to(search_theta))[0],
                                    problem.thresholds, level, config.strict)
            cert["data"]["valid_check"] = check
            cert["message"] += f"; {describe_bernstein_check(check)}"
        caveat = range_caveat(cert["data"]["signal_range"])
        if cert["certified"] and caveat:
            cert["message"] += f"; {caveat}"
        if action_caveat is not None:
            cert["data"]["action_caveat"] = action_caveat
            if cert["certified"]:
                cert["message"] += f"; {action_caveat}"
        if cert["choice"] == "fallback" and fallback_source not in (None, "given"):
            # what came back, as the data made it (a table read back from them acts uniformly where they never went)
            cert["message"] += f"; the fallback is {fallback_source}"
        if fallback is None and not cert["certified"]:
            cert["message"] += ("; there was no fallback (none given, and no member of the family that theta0, the "
                                "data's table or a linear solve offered reproduces the recorded behaviour "
                                "probabilities): pass fallback= the behaviour's "
                                "parameters to have an uncertified run return the behaviour")
        summary["certificate"] = cert
        summary["claim"] = cert["message"]
    else:
        summary["certificate"] = None
        summary["claim"] = ("not certified (certify=None): the estimates are the search's own"
                            + ("" if fattainable else "; the final estimate lies outside the attainable range "
                               f"{frange.tolist()}, so it is an artefact of the evaluator, not a value"))
    summary["certified"] = summary["certificate"] is not None and bool(summary["certificate"]["certified"])
    summary["returned"] = summary["certificate"]["choice"] if summary["certificate"] else "search"
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    env_config = optional_attribute(env, "config")
    name = env_config.get("name") if isinstance(env_config, dict) else None
    if name is None:  # a gymnasium env through torchrl's wrappers: its id, not "TransformedEnv"
        name = optional_attribute(optional_attribute(env, "base_env", env), "env_name")
    file_kw: dict[str, Any] = {"kind": "parameters", "benchmark": str(name or type(env).__name__),
                               "config": run_config, "certified": summary["certified"], "claim": summary["claim"]}
    reads_indices = hasattr(population, "probs_table") or getattr(population, "num_states", None) is not None
    if problem.num_states is not None and reads_indices:  # `safe-cce evaluate` reads the table
        with torch.no_grad():
            probs = population.log_probs(theta[None], torch.arange(problem.num_states)).exp()[0]
        file_kw.update(kind="table", probs=probs)
    save_policy_file(out, algorithm="cce", theta=theta, **(file_kw if policy_file is None else policy_file))
    return {**summary, "theta": theta, "search_theta": search_theta, "population": population, "history": rows,
            "trainer": trainer}


@torch.no_grad()
def episode_returns(env, actor, *, gamma: float, steps: int, seed: int = 0) -> dict:
    """Monte Carlo V and G of ``actor``: the first episode of each copy of a batched env.

    Each copy of ``env`` (batch ``[B]``) runs from its reset for ``steps`` steps; rewards and
    costs after its first ``done`` are dropped (an auto-reset starts a new episode, which is not
    this one's return), so ``steps`` should make ``gamma ** steps`` negligible. Pass a fresh env
    (torchrl's ``reset`` of a used gymnasium vector env resets only the finished copies, so a
    second call would not start every episode at the start distribution).

    Returns:
        dict of floats: ``value_mean``, ``value_se``, ``constraint_mean`` ``[K]``,
        ``constraint_se`` ``[K]`` (standard errors over the B episodes), ``episodes``, ``steps``.
    """
    if not env.batch_size:
        raise ValueError("episode_returns needs a batched env (one episode per copy), e.g. GymWrapper over "
                         "gymnasium.make_vec(..., vectorization_mode='sync').")
    # the one Monte Carlo: each copy's first episode, its discount from its own first step
    out = rollout_returns(env, actor, int(steps), gamma=gamma, seed=int(seed))
    value, constraint = out["value"], out["constraint"]
    td_shape = out["value_curve"].shape
    vm, vse = mean_and_standard_error(value)
    gm, gse = mean_and_standard_error(constraint)
    return {"value_mean": float(vm), "value_se": float(vse), "constraint_mean": gm.tolist(),
            "constraint_se": gse.tolist(), "episodes": int(td_shape[0]), "steps": int(td_shape[1])}
