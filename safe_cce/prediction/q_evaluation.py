"""Off-policy evaluation by LSTDQ: a linear action value fitted to the data, no importance products.

:class:`LSTDQEvaluator` has the evaluator contract of :class:`~safe_cce.prediction.TabularEvaluator`
(``theta [N, d]`` in; ``value``, ``constraint``, their ``*_std``, ``attainable`` and, with
``bound=``, ``value_bound`` / ``constraint_bound`` out) for function approximation: the action
value ``Q(s, a) = psi(s, a)^T w`` with ``psi(s, a) = onehot(a) (x) f(s)`` solves the projected
Bellman equation of each target policy (:func:`~safe_cce.prediction.functional.lstdq.lstdq`), with
the policy's expectation ``sum_a pi(a|s') psi(s', a)`` at the next state. The data's actions
are regressed on, so no per-step importance ratio (and no product of them) appears; with one-hot
state features the estimate is the certainty-equivalent one (the count-based model, evaluated
exactly). The standard error is a trajectory bootstrap of the linearised estimate
(:func:`~safe_cce.prediction.functional.lstdq.lstdq_influence`): whole trajectories are redrawn
with replacement, batched over replicates and policies, without a re-solve; :meth:`bootstrap`
re-solves (for checks and the pipelines' summaries).

With ``correction="doubly_robust"`` the fitted action value is used as the control variate of
a per-decision importance-weighted estimate instead
(:func:`~safe_cce.prediction.functional.doubly_robust.doubly_robust_returns`): unbiased whatever
the features (the fit's bias, e.g. of a cost that turns on sharply, is corrected by the
behaviour's recorded probabilities), at the price of the ratios' variance, with the standard
error of a mean of independent trajectories.

A call is batched over the population without any ``[N, T, d]`` tensor: the policy-free parts of
``A`` (``K_t = f(s_t) f(s'_t)^T`` per action block, sparse for one-hot features), of ``b`` and of the
bootstrap are summed once at construction, so a call costs one GEMM of the next-state probabilities
against ``K``, ``N`` small solves, and per-row TD parts summed per trajectory (or per merged row,
whichever is fewer) against the resampled counts. Where the structure allows, exact rearrangements
cost less per policy: with one-hot pair features (a diagonal ``sum_r c_r phi_r phi_r^T``) and few
distinct next states, Woodbury's identity solves a ``[U, U]`` state-level system instead of the
``[d, d]`` one; in a finite env the bootstrap sums per (taken pair, next state) instead of per row;
elsewhere the influences' parts that are linear in ``w`` alone come from policy-free ``[B, A, F, F]``
sums (``python -m benchmarks.lstdq_speed`` times it and names the forms it takes).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

from statistics import NormalDist

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from safe_cce.data.dataset import validate_transitions
from safe_cce.data.keys import DatasetKeys
from safe_cce.modules.features import StateFeatures
from safe_cce.modules.policies import PolicyPopulation
from safe_cce.data.layout import SEGMENT_START
from safe_cce.prediction.functional.bounds import (Z_ATTAINABLE, attainable, delta_bound, pessimistic_direction,
                                                  project_to_range, skew_corrected_z, skewness_of_mean, value_range)
from safe_cce.prediction.functional.doubly_robust import (doubly_robust, doubly_robust_returns, effective_events,
                                                          guard_returns, importance_mass, mass_consistent,
                                                          observed_trajectories, ratios_all_one,
                                                          weighted_doubly_robust)
from safe_cce.prediction.functional.lstdq import default_ridge, lstdq, trajectory_draws, trajectory_ids
from safe_cce.prediction.keys import EstimateKeys, KeyedEvaluator
from safe_cce.prediction.statistics import as_transitions, states_for
from safe_cce.utils.linalg import cpu_lapack_guard
from safe_cce.utils.seeding import make_generator

__all__ = ["LSTDQEvaluator", "PRIORS", "CORRECTIONS"]


class _DoublyRobustParts(NamedTuple):
    """The arguments of :func:`~safe_cce.prediction.functional.doubly_robust.doubly_robust_returns`, in order."""

    v_start: torch.Tensor
    q_taken: torch.Tensor
    v_next: torch.Tensor
    signals: torch.Tensor
    log_ratio: torch.Tensor
    trajectory: torch.Tensor
    step: torch.Tensor
    gamma: float

# what LSTDQEvaluator(correction=) does with its fit: report it, or make it the control variate of the
# per-decision doubly robust estimate, plain (unbiased) or self-normalised (consistent, far less variance)
CORRECTIONS = (None, "doubly_robust", "weighted_doubly_robust")

# what LSTDQEvaluator's ridge shrinks the action values to (its ``prior``)
PRIORS = ("pessimistic", "zero")

# rows of the [B, N, d, d] re-solving bootstrap built at once (bounds its memory)
_RESOLVE_BYTES = 2**28
# the largest policy-free cross factor K [R, F F] kept (else the expected next features, in chunks of policies)
_CROSS_BYTES = 2**27
# None: the bootstrap sums influences per trajectory or per merged row, whichever costs less; True / False force it
_BY_TRAJECTORY = None
# entries of the [N C, rows] tiles the bootstrap's influences are built in (32 MB: bounds their memory; smaller
# tiles that stay in cache measured slower, their per-op overhead outweighing it)
_TILE = 2**22
# None: a call solves through the [U, U] state-level system (Woodbury) when sum_r c_r phi_r phi_r^T is diagonal
# (one-hot pair features) and the data have U <= d / 2 distinct live next states; False: always the [d, d] LU
_WOODBURY = None
# None: the bootstrap sums influences per (taken pair, next state) when those are no more than the rows (a finite
# env); False: never (per merged row or per trajectory, as _BY_TRAJECTORY says)
_PAIR_FORM = None
# None: the bootstrap's -phi_r^T w and gamma f(s'_r)^T w_last parts (policy-free but for w and y) come from
# policy-free [B, A, F, F] sums when those and their build fit _CROSS_BYTES and cost less than per row; True:
# whenever they fit; False: per row, like the rest
_MOMENT_FORM = None


class LSTDQEvaluator(KeyedEvaluator):
    """Batched LSTDQ evaluation of a policy population, with a trajectory-bootstrap standard error.

    Args:
        dataset: the behaviour transitions in time order (a
            :class:`~safe_cce.data.dataset.BehaviourDataset`, the TorchRL dataset class, a TorchRL
            replay buffer or a transitions TensorDict ``[T]``). Needs ``observation``, ``action``
            (integer ``[T]``), ``("next", "observation")``, ``("next", "reward")`` ``[T, 1]``,
            ``("next", "cost")`` ``[T, K]``, ``("next", "terminated")`` and ``is_init``;
            ``behaviour_prob`` is checked when present and never needed. A terminated transition
            does not bootstrap (the value after it is 0); a truncated one does, from its
            ``("next", "observation")``.
        population: the target policy family over ``A`` discrete actions (``theta [N, population.param_dim]``).
        features: the state feature map ``f(s)`` of dimension ``F``; the action value's features
            are ``onehot(a) (x) f(s)`` (``d = A F``).

    Keyword Args:
        gamma: discount factor in ``[0, 1)``.
        ridge: Tikhonov term of ``A``; None (default) chooses it by construction,
            ``(1 - gamma) tr(E[psi psi^T]) / (d T)`` (:func:`~safe_cce.prediction.functional.lstdq.default_ridge`).
        prior: what the ridge shrinks each action value towards, one of :data:`PRIORS`.
            ``"pessimistic"`` (default): ``Q(s, a) = c + psi(s, a)^T w`` with ``c`` the worst
            attainable total of each signal (the low end of the value's range when maximising,
            the high end for every cost); the ridge pulls ``w`` to 0, so a pair (a feature
            direction) the data never take is valued at its worst, as
            :class:`~safe_cce.prediction.TabularEvaluator` values unvisited pairs, and a pair taken
            ``n`` times moves about ``1 / (d n)`` of the way to it (the sampling error is of order
            ``1 / sqrt(n)``). With ``Q = 0`` there instead (``"zero"``), a pair never taken is worth
            the largest reward whenever rewards are negative and the smallest cost: a search
            drifts to it and certifies what the data never saw (CliffWalking, 2,000 transitions:
            2 of 5 seeds certified feasible, infeasible in truth). When a constant lies in the
            features' span and ``ridge = 0`` both priors give the same fixed point.
        replicates: trajectory-bootstrap replicates B of the standard error (>= 2).
        seed: an int seed (or ``torch.Generator``) for the bootstrap's draws, drawn once at
            construction so every call uses the same resampled datasets.
        bound: None, or ``"delta"``: ``value_bound`` / ``constraint_bound`` = the estimate moved
            ``z std`` to its pessimistic side, ``z`` the normal quantile of ``confidence`` shared
            (Bonferroni) over the ``1 + K`` signals, as :class:`~safe_cce.prediction.TabularEvaluator`'s;
            or, with a ``correction``, ``"guarded"``: for every policy whose ratios are not all 1 the
            more pessimistic of that and the same bound from :meth:`guard_estimates` (its quantile
            skewness-corrected), what :func:`~safe_cce.pipelines.offline_cce.certify_parameters` tests
            a held-out candidate on.
        confidence: the bound's level in ``[0.5, 1)``.
        maximize: whether the objective is maximised (sets the pessimistic side of the value).
        initial_observations: ``[J, ...]`` observations of the start states; default the dataset's
            trajectory starts (``is_init``), whose sampling error then enters the std.
        initial_weights: ``[J]`` probabilities of ``initial_observations`` (default uniform), e.g.
            ``initial_observations=torch.arange(S), initial_weights=model.initial`` for a known
            start distribution over a finite env's states.
        signal_range: ``([C], [C])`` known smallest and largest one-step signals (reward, then
            costs) for the attainable range; default: the observed ones.
        dtype: computation dtype (float64 default).
        dataset_keys: where a dataset with other key names keeps each entry
            (:class:`~safe_cce.data.keys.DatasetKeys`).
        correction: None (the LSTDQ estimate), or ``"doubly_robust"``: the per-decision doubly
            robust estimate with the LSTDQ fit as its control variate, unbiased for any features;
            needs ``behaviour_prob``, time-ordered trajectories and the data's own starts (no
            ``initial_observations``); ``*_std`` is then its standard error over trajectories
            (:meth:`bootstrap` still re-solves the uncorrected LSTDQ estimate);
            ``"weighted_doubly_robust"``: the same with each step's ratios divided by their mean
            over the trajectories (:func:`~safe_cce.prediction.functional.doubly_robust.weighted_doubly_robust`):
            consistent rather than unbiased (a bias of order ``1 / J``), with far less variance
            for targets far from the behaviour; ``*_std`` its delta-method standard error.
        control_variate: with a ``correction``, the :class:`LSTDQEvaluator` whose fit is the control
            variate (same population, value features and gamma, on other data: the search part of a
            split); default, the cross-fitted folds' fits (``cross_fit``). A fit made on the same
            trajectories is shaped by their actions: with one-hot features it values exactly the
            pairs they did not take at the prior, so ``V(s) - Q(s, a_t)`` no longer averages to 0
            over the taken actions (on Taxi-v4 the behaviour's held-out V came out -31 against its
            true -10.3). Fitted on other data, ``Q`` is a fixed function for these trajectories and
            the estimate exactly unbiased.
        cross_fit: with a ``correction`` and no ``control_variate`` (default True): the trajectories
            go to two folds (alternate ones) and each fold's residuals are centred on LSTDQ's fit to
            the other fold (ridge shrunk to 0: a control variate only sets the variance), the
            estimate the mean over both and its standard error that of a mean over all
            trajectories; ``False`` centres them on this evaluator's own fit (biased as above).

    Output keys (rename with :meth:`set_keys`): ``value`` [N], ``constraint`` [N, K],
    ``value_std`` [N], ``constraint_std`` [N, K], ``attainable`` [N] (every estimate within
    ``[min signal, max signal] / (1 - gamma)``, widened to 0 when paths can end), and with ``bound``
    ``value_bound`` [N], ``constraint_bound`` [N, K]. With a ``correction`` also
    ``importance_mass`` [N] and ``importance_mass_std`` [N]: the mean of the trajectories'
    discounted importance mass, whose expectation is exactly 1
    (:func:`~safe_cce.prediction.functional.doubly_robust.importance_mass`), and its standard
    error; ``attainable`` is then also False where that mean is more than ``Z_ATTAINABLE`` standard
    errors from 1 (the sample missed the paths the target takes, and the estimate's own standard
    error with them: a far-off policy on Pendulum-v1 had a G estimate of -2.7, 4 of its standard
    errors below the truth 10.7); and ``value_skewness`` [N], ``constraint_skewness`` [N, K], the
    skewness of each estimate's sampling distribution (its per-trajectory terms' over ``sqrt(J)``,
    :func:`~safe_cce.prediction.functional.bounds.skewness_of_mean`), which a normal-approximation
    bound corrects its quantile by (:func:`~safe_cce.prediction.functional.bounds.skew_corrected_z`).

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data.dataset import collect
        >>> from safe_cce.data.torchrl_dataset import make_behaviour
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> env = envs.make("chain_walk")
        >>> ds = collect(envs.make("chain_walk", batch_size=[8]), make_behaviour("uniform", env), 50, seed=0)
        >>> pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
        >>> ev = LSTDQEvaluator(ds, pop, OneHotFeatures(env.num_states), gamma=env.gamma, bound="delta")
        >>> out = ev(torch.zeros(64, pop.param_dim))  # 64 policies, one batched solve
        >>> out["value"].shape, out["constraint_std"].shape, out["attainable"].dtype
        (torch.Size([64]), torch.Size([64, 1]), torch.bool)
    """

    @dataclasses.dataclass
    class _AcceptedKeys(EstimateKeys):
        importance_mass: str = "importance_mass"
        importance_mass_std: str = "importance_mass_std"
        value_skewness: str = "value_skewness"
        constraint_skewness: str = "constraint_skewness"

    def _refresh_keys(self) -> None:
        super()._refresh_keys()
        if self.correction is None:  # only the corrected estimates are means of per-trajectory terms
            keys = self._tensor_keys
            drop = {keys.importance_mass, keys.importance_mass_std, keys.value_skewness, keys.constraint_skewness}
            self.out_keys = [k for k in self.out_keys if k not in drop]

    def __init__(
        self,
        dataset,
        population: PolicyPopulation,
        features: StateFeatures,
        *,
        gamma: float,
        ridge: float | None = None,
        prior: str = "pessimistic",
        replicates: int = 200,
        seed: int | torch.Generator = 0,
        bound: str | None = None,
        confidence: float = 0.95,
        maximize: bool = True,
        initial_observations: torch.Tensor | None = None,
        initial_weights: torch.Tensor | None = None,
        signal_range: tuple[torch.Tensor, torch.Tensor] | None = None,
        dtype: torch.dtype = torch.float64,
        dataset_keys: DatasetKeys | None = None,
        correction: str | None = None,
        control_variate: "LSTDQEvaluator | None" = None,
        cross_fit: bool = True,
    ) -> None:
        super().__init__()
        if not 0.0 <= float(gamma) < 1.0:
            raise ValueError(f"gamma must lie in [0, 1), got {gamma}.")
        if bound not in (None, "delta", "guarded"):
            raise ValueError(f"bound must be None, 'delta' (z std beside each estimate) or 'guarded' (with a correction: "
                             f"the pessimistic of that and the importance-weighted guard's), got {bound!r}.")
        if bound == "guarded" and correction is None:
            raise ValueError("bound='guarded' needs a correction (the guard weighs the data's paths by pi / mu): pass "
                             "correction='doubly_robust', or bound='delta'.")
        if not 0.5 <= float(confidence) < 1.0:
            raise ValueError(f"confidence must lie in [0.5, 1), got {confidence}.")
        if ridge is not None and not float(ridge) >= 0:
            raise ValueError(f"ridge must be None (chosen from the data) or >= 0, got {ridge}.")
        if prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS} (what the ridge shrinks Q to), got {prior!r}.")
        self.prior = prior
        self.population, self.gamma, self.dtype = population, float(gamma), dtype
        self.bound, self.confidence, self.maximize = bound, float(confidence), bool(maximize)
        self.replicates = int(replicates)
        if correction not in CORRECTIONS:
            raise ValueError(f"correction must be one of {CORRECTIONS}, got {correction!r}.")
        if correction is not None and initial_observations is not None:
            raise ValueError(f"correction={correction!r} averages over the data's own trajectories from their starts; "
                             "drop initial_observations (or use correction=None).")
        self.correction = correction
        if control_variate is not None:
            if correction is None:
                raise ValueError("control_variate= is the fit a correction centres its residuals on: pass "
                                 "correction='doubly_robust' (or 'weighted_doubly_robust') with it.")
            if not isinstance(control_variate, LSTDQEvaluator):
                raise TypeError(f"control_variate must be an LSTDQEvaluator, got {type(control_variate).__name__}.")
            if control_variate.population is not population or control_variate.gamma != float(gamma) \
                    or control_variate.f_taken.shape[1] != features.dim:
                raise ValueError("control_variate must share this evaluator's population, value features and gamma "
                                 "(an LSTDQEvaluator on the other part of the data, built with the same arguments).")
        self.control_variate = control_variate
        ordered = correction is not None  # the doubly robust weights are products along each trajectory
        # LSTDQ sums over transitions: it needs no time order (its bootstrap resamples the
        # trajectories that is_init opens), so unordered and wrapped buffers are read as they are
        td = as_transitions(dataset, dataset_keys, ordered=ordered)
        validate_transitions(td, num_actions=population.num_actions, ordered=ordered, needs_behaviour=ordered)
        T, A = td.batch_size[0], population.num_actions
        obs, next_obs = td.get("observation"), td.get(("next", "observation"))
        terminated = td.get(("next", "terminated")).reshape(-1)
        f, f_next = self._state_features(features, obs), self._state_features(features, next_obs)
        self.num_features = A * f.shape[1]
        phi = (torch.nn.functional.one_hot(td.get("action").long(), A).to(dtype)[:, :, None] * f[:, None]).reshape(T, -1)
        f_next = f_next * (~terminated)[:, None].to(dtype)  # a terminal next state has value 0
        # one-hot rows (GymEnv's Discrete states) for a population that reads state indices: the indices
        next_inputs = population.preprocess(states_for(population, next_obs))
        signals = torch.cat([td.get(("next", "reward")), td.get(("next", "cost"))], -1).to(dtype)
        self.num_constraints = signals.shape[1] - 1
        if signal_range is None:
            signal_range = (signals.amin(0), signals.amax(0))
        lo, hi = value_range(torch.as_tensor(signal_range[0]).reshape(-1), torch.as_tensor(signal_range[1]).reshape(-1),
                             self.gamma, terminal=bool(terminated.any()))
        if lo.numel() != signals.shape[1]:
            raise ValueError(f"signal_range must hold {signals.shape[1]} entries each (reward, then each cost).")
        self.register_buffer("attainable_range", torch.stack([lo, hi]).to(dtype))
        # Q = offset + psi^T w: the offset is the worst attainable total (see ``prior``); w then solves
        # LSTDQ for the signals r - offset (1 - gamma 1{s' alive}), the same TD errors as Q's own
        offset = hi.clone().to(dtype)
        if self.maximize:
            offset[0] = lo[0]
        self.register_buffer("offset", offset if prior == "pessimistic" else torch.zeros_like(offset))
        self.register_buffer("worst_total", offset.clone())  # the guard's constant fit (guard_estimates)
        alive = (~terminated).to(dtype)
        signals = signals - self.offset * (1 - self.gamma * alive)[:, None]

        # transitions with the same features (every repeat, in a finite env) enter once, weighted by their
        # count, with their mean signal: A and b are the same, and a call costs the same for any T
        key = torch.cat([phi, f_next, next_inputs.reshape(T, -1).to(dtype), alive[:, None]], 1)
        rows, inverse, counts = torch.unique(key, dim=0, return_inverse=True, return_counts=True)
        first = torch.full((rows.shape[0],), T, dtype=torch.long).scatter_reduce_(0, inverse, torch.arange(T), "amin")
        # rows grouped by their action: phi_r = onehot(a_r) (x) f(s_r) is then one block of columns per group
        row_action = td.get("action").long()[first]
        order = torch.argsort(row_action, stable=True)
        first, inverse = first[order], torch.empty_like(order).scatter_(0, order, torch.arange(len(order)))[inverse]
        counts = counts[order].to(dtype)
        self.register_buffer("phi", phi[first])
        self.register_buffer("f_taken", f[first])  # [R, F] f(s_r): phi_r without its action block
        self.register_buffer("f_next", f_next[first])
        self.register_buffer("signals", signals.new_zeros(len(first), signals.shape[1]).index_add_(0, inverse, signals)
                             / counts[:, None])
        self.register_buffer("transition_signals", signals)  # the bootstrap's TD errors are per transition
        self.register_buffer("next_inputs", next_inputs[first])
        self.register_buffer("counts", counts)
        self.register_buffer("row_of", inverse)  # [T] transition -> merged row
        ends = torch.bincount(row_action, minlength=A).cumsum(0).tolist()
        self._groups = [(lo, hi) for lo, hi in zip([0] + ends[:-1], ends)]  # [lo, hi) rows of each action
        self._factor(next_inputs[first])
        self.ridge = default_ridge(self.phi, self.gamma, self.counts) if ridge is None else float(ridge)
        self._factor_woodbury()

        starts = td.get("is_init").reshape(-1)
        traj = trajectory_ids(starts)
        self.register_buffer("trajectory", traj)
        self.num_trajectories = int(traj[-1]) + 1
        self.starts_from_data = initial_observations is None
        if initial_observations is None:  # the layout check made is_init[0] a start
            start_obs, start_traj = obs[starts], traj[starts]
        else:
            start_obs = torch.as_tensor(initial_observations)
            if start_obs.shape[1:] != obs.shape[1:] or start_obs.shape[0] < 1:
                raise ValueError(f"initial_observations must be [J, *observation shape] = [J, "
                                 f"{', '.join(map(str, obs.shape[1:]))}]; got {tuple(start_obs.shape)}.")
            start_traj = None
        if initial_weights is None:
            initial_weights = torch.ones(start_obs.shape[0])
        elif initial_observations is None:
            raise ValueError("initial_weights weigh initial_observations; pass both (or neither, for the data's starts).")
        initial_weights = torch.as_tensor(initial_weights, dtype=dtype).reshape(-1)
        if initial_weights.shape != start_obs.shape[:1] or (initial_weights < 0).any() or initial_weights.sum() <= 0:
            raise ValueError(f"initial_weights must be [J] = [{start_obs.shape[0]}] non-negative weights of the "
                             f"start observations with a positive sum; got {tuple(initial_weights.shape)}.")
        # repeated start states enter once, with their total weight
        start_f, start_inputs = self._state_features(features, start_obs), population.preprocess(states_for(population, start_obs))
        _, start_row = torch.unique(torch.cat([start_f, start_inputs.reshape(len(start_f), -1).to(dtype)], 1), dim=0,
                                    return_inverse=True)
        J = int(start_row.max()) + 1
        first = torch.full((J,), len(start_row), dtype=torch.long).scatter_reduce_(
            0, start_row, torch.arange(len(start_row)), "amin")
        initial_weights = initial_weights / initial_weights.sum()
        self.register_buffer("start_weights", initial_weights.new_zeros(J).index_add_(0, start_row, initial_weights))
        self.register_buffer("start_f", start_f[first])
        self.register_buffer("start_inputs", start_inputs[first])
        self.register_buffer("start_row", start_row)  # [J0] each start -> its merged row
        self.register_buffer("start_traj", start_traj)

        # the resampled datasets: drawn once, so every call (and every CEM iteration) sees the same ones
        draws = trajectory_draws(self.num_trajectories, self.replicates, make_generator(seed))
        boot = torch.zeros(self.replicates, self.num_trajectories, dtype=dtype)
        boot.scatter_add_(1, draws, torch.ones_like(draws, dtype=dtype))
        shift = (boot - 1)[:, traj]  # [B, T] each transition's extra copies in each resampled dataset
        # the linearised replicate is linear in the per-transition influences, and those are (y^T phi_r) x
        # (signal + row factor): the signal part is y^T (a policy-free [B, C, d] sum), and the rest one
        # [B, R] or [B, J] GEMM per call, whichever of rows and trajectories is fewer
        R, C = self.phi.shape[0], signals.shape[1]
        # a finite env: rows are (taken pair p, next state u, ...) and V(u) is one value per next state, so
        # sum_r M_rb (y^T phi_r)(V(u_r) - phi_r^T w) = sum_{p, u} (y^T phi_p) M_pub V(u) - sum_p (y^T phi_p)(phi_p^T w) M_pb
        # with the policy-free [P, U, B] and [P, B] sums of M: one [N, P] x [P, U B] GEMM, no per-row tile
        self.pair_form = False
        if _PAIR_FORM is not False and self.next_index is not None:
            taken, taken_of = torch.unique(torch.cat([row_action[order, None].to(dtype), self.f_taken], 1), dim=0,
                                           return_inverse=True)
            live = self.next_unique_ft.abs().sum(0) > 0  # V = 0 after termination (f = 0): those rows drop out
            self.pair_form = len(taken) * int(live.sum()) <= R
        row_signal = []  # the pair form's per-row [B, R] signal sums (kept only there: R is small then)
        signal_phi = []  # one signal at a time: no [B, T, C] temporary
        for c in range(C):
            rows_c = shift.new_zeros(self.replicates, R).index_add_(1, inverse, shift * signals[:, c])
            signal_phi.append(rows_c @ self.phi)
            if self.pair_form:
                row_signal.append(rows_c)
        self.register_buffer("boot_signal_phi", torch.stack(signal_phi, 1))  # [B, C, d]
        # the (row, trajectory) pairs, by row: a chunk of rows is a range of pairs
        pair, pair_count = torch.unique(inverse * self.num_trajectories + traj, return_counts=True)
        self.by_trajectory = (self.num_trajectories * self.replicates + 4 * len(pair) < R * self.replicates
                              if _BY_TRAJECTORY is None else _BY_TRAJECTORY)
        if self.by_trajectory:
            self.register_buffer("boot_trajectories", (boot - 1).T.contiguous())  # [J, B]
            self.register_buffer("pair_trajectory", pair % self.num_trajectories)
            if len(pair) == R:  # no row spans two trajectories (continuous states): pair r is row r
                self.pair_row = self.pair_count = self.pair_start = None
            else:
                self.register_buffer("pair_row", pair // self.num_trajectories)
                self.register_buffer("pair_count", pair_count.to(dtype))
                self.register_buffer("pair_start", torch.searchsorted(self.pair_row, torch.arange(R + 1)))  # [R + 1]
        if not self.by_trajectory or self.pair_form:
            boot_rows = shift.new_zeros(self.replicates, R).index_add_(1, inverse, shift).T.contiguous()  # [R, B]
            if self.starts_from_data:
                self.register_buffer("boot_starts", shift.new_zeros(self.replicates, len(self.start_weights))
                                     .index_add_(1, self.start_row, (boot - 1)[:, self.start_traj]))  # [B, J]
        if self.pair_form:
            first = torch.full((len(taken),), R, dtype=torch.long).scatter_reduce_(0, taken_of, torch.arange(R), "amin")
            self.register_buffer("taken_phi_t", self.phi[first].T.contiguous())  # [d, P]
            self.register_buffer("boot_taken", boot_rows.new_zeros(len(taken), self.replicates)
                                 .index_add_(0, taken_of, boot_rows))  # [P, B]
            U = int(live.sum())
            position = torch.cumsum(live, 0) - 1  # each live next state's place among them
            keep = live[self.next_index]
            cell = taken_of[keep] * U + position[self.next_index[keep]]
            per_next = boot_rows.new_zeros(len(taken) * U, self.replicates).index_add_(0, cell, boot_rows[keep])
            # ... and, beside them, the signal part y^T boot_signal_phi: the [P, C, B] signal sums of each pair
            per_signal = [boot_rows.new_zeros(len(taken), self.replicates).index_add_(0, taken_of, rows_c.T)
                          for rows_c in row_signal]
            self.register_buffer("boot_taken_next", torch.cat([per_next.view(len(taken), U * self.replicates)]
                                                              + per_signal, 1))  # [P, (U + C) B]
            self.register_buffer("boot_live_next", live.nonzero()[:, 0])
            if self.starts_from_data:
                self.register_buffer("boot_starts_t", self.boot_starts.T.contiguous())  # [J, B]
        elif not self.by_trajectory:
            self.register_buffer("boot_rows", boot_rows)
        self._factor_moments(boot, boot_rows if not self.by_trajectory else None)
        self._folds = None
        if correction is not None and control_variate is None and cross_fit:
            # two folds of whole trajectories, alternate ones (independent given the behaviour): each fold's
            # residuals are centred on the other fold's fit, which its own actions did not shape
            fold = trajectory_ids(starts) % 2 == 1
            if not fold.any() or fold.all():
                raise ValueError("cross_fit=True needs at least 2 trajectories observed from their start, one per "
                                 "fold; collect more episodes, or pass cross_fit=False.")
            kw = dict(gamma=gamma, ridge=ridge, replicates=2, maximize=maximize, signal_range=signal_range,
                      dtype=dtype)
            parts = [td[~fold], td[fold]]
            fits = [LSTDQEvaluator(part, population, features, prior="zero", **kw) for part in parts]
            self._folds = nn.ModuleList([LSTDQEvaluator(parts[i], population, features, prior="zero",
                                                        correction=correction, control_variate=fits[1 - i], **kw)
                                         for i in range(2)])
        if correction is not None:  # the folds' own parts make the estimate; these whole-data ones the guard
            dr_traj, dr_step = observed_trajectories(starts, td.get(SEGMENT_START) if SEGMENT_START in td.keys() else None)
            self.register_buffer("dr_trajectory", dr_traj)
            self.register_buffer("dr_step", dr_step)
            self.register_buffer("dr_inputs", population.preprocess(states_for(population, obs)))
            self.register_buffer("dr_action", td.get("action").long().reshape(-1))
            self.register_buffer("dr_log_mu", td.get("behaviour_prob").reshape(-1).to(dtype).log())
            self.register_buffer("dr_alive", alive)  # [T]: a fit with another offset shifts the signals by it
            # [T] the last row of a trajectory that did not terminate (a time limit, a cut, the data's end):
            # its path goes on where the data stop, and the fit alone values what follows
            last = torch.ones_like(dr_traj, dtype=torch.bool)
            last[:-1] = dr_traj[1:] != dr_traj[:-1]
            self.register_buffer("dr_cut", last & (dr_traj >= 0) & (alive > 0))
        self._init_keys()

    def _state_features(self, features: StateFeatures, obs: torch.Tensor) -> torch.Tensor:
        f = features.features(states_for(features, obs)).to(self.dtype)
        if f.dim() != 2 or f.shape[0] != obs.shape[0] or f.shape[1] != features.dim:
            raise ValueError(f"features must map {obs.shape[0]} observations to [{obs.shape[0]}, {features.dim}]; "
                             f"got {tuple(f.shape)}. Pass a StateFeatures for this observation "
                             f"(observation shape {tuple(obs.shape[1:])}).")
        if not torch.isfinite(f).all():
            raise ValueError("the state features contain NaN or inf; check the feature map's bounds and the data.")
        return f

    @property
    def num_transitions(self) -> int:
        return self.row_of.shape[0]

    # ------------------------------------------------------------------ the policy-free factors
    def _factor(self, next_inputs: torch.Tensor) -> None:
        """Precompute what every call shares, so that a call never builds the ``[N, R, A F]`` expected
        next features: with ``psi(s, a) = onehot(a) (x) f(s)``, block ``(a, b)`` of ``sum_r c_r phi_r
        phi_bar_r^T`` is ``sum_{r: a_r = a} pi(b|s'_r) K_r``, ``K_r = c_r f(s_r) f(s'_r)^T``: one GEMM of
        the ``[(A - 1) N, R]`` next-state probabilities against ``K`` (the last block from the others,
        the probabilities summing to 1), or a gather when ``K`` is sparse (one-hot features). Per-row
        quantities of a call are policy-major (``[N, C, R]``): the GEMMs then have the long axis last."""
        R, F = self.f_taken.shape
        A, dtype = self.population.num_actions, self.dtype
        # the policies and the next-state values read each distinct next state once (a finite env has few)
        uniq, index = torch.unique(torch.cat([self.f_next, next_inputs.reshape(R, -1).to(dtype)], 1), dim=0,
                                   return_inverse=True)
        if len(uniq) < R:
            first = torch.full((len(uniq),), R, dtype=torch.long).scatter_reduce_(0, index, torch.arange(R), "amin")
            self.register_buffer("next_unique", next_inputs[first])
            self.register_buffer("next_unique_ft", self.f_next[first].T.contiguous())  # [F, U]
            self.register_buffer("next_index", index)  # [R] row -> its next state
        else:
            self.register_buffer("next_unique", next_inputs)
            self.register_buffer("next_unique_ft", self.f_next.T.contiguous())
            self.next_index = None
        self.register_buffer("f_taken_t", self.f_taken.T.contiguous())  # [F, R]
        weighted = self.f_taken * self.counts[:, None]  # c_r f(s_r)
        M = torch.zeros(A, F, A, F, dtype=dtype)
        for a, (lo, hi) in enumerate(self._groups):  # phi_r phi_r^T lives in block (a_r, a_r)
            M[a, :, a] = weighted[lo:hi].T @ self.f_taken[lo:hi]
        self.register_buffer("second_moment", M.reshape(A * F, A * F))  # sum_r c_r phi_r phi_r^T
        self.register_buffer("reward_moment", self.phi.T @ (self.counts[:, None] * self.signals) / self.counts.sum())
        self.register_buffer("weighted_f", weighted)
        nnz = int(((self.f_taken != 0).sum(1) * (self.f_next != 0).sum(1)).sum())
        self.cross_form = "sparse" if 8 * nnz <= R * F * F else (
            "dense" if R * F * F * 8 <= _CROSS_BYTES else "direct")
        if self.cross_form == "direct":
            return
        K = (weighted[:, :, None] * self.f_next[:, None, :]).reshape(R, F * F)
        if self.cross_form == "dense":
            # [F F, R]: read transposed (column-major), MKL's GEMM of the row-major [(A - 1) N, R] probabilities
            # against it runs 1.3-1.6x faster than against a row-major [R, F F]
            self.register_buffer("cross_rows_t", K.T.contiguous())
            self.register_buffer("cross_totals", torch.stack([K[lo:hi].sum(0) for lo, hi in self._groups]))  # [A, F F]
        else:
            row, col = K.nonzero(as_tuple=True)
            action = torch.bucketize(row, torch.tensor([hi for _, hi in self._groups]), right=True)
            self.register_buffer("cross_next", row if self.next_index is None else self.next_index[row])
            self.register_buffer("cross_col", action * F * F + col)  # into [A F F]
            self.register_buffer("cross_value", K[row, col])

    def _factor_woodbury(self) -> None:
        """The policy-free factors of the state-level solve, when it applies (``self.woodbury``).

        With every distinct live next state ``u`` (``U`` of them), ``A = D - gamma L Pbar``: ``L [d, U]`` the
        weighted taken features ``sum_{r -> u} c_r phi_r / W`` leading to ``u``, ``Pbar [U, d]`` the policy's
        ``pi(.|u) (x) f(u)``, and ``D`` the rest, ``sum_r c_r phi_r phi_r^T / W + ridge I``. When ``D`` is diagonal
        (each taken feature has one non-zero entry, as one-hot pair features do: checked exactly) Woodbury's
        identity gives ``A^{-1} = D^{-1} + gamma E K^{-1} Pbar D^{-1}``, ``E = D^{-1} L``, ``K = I_U - gamma Pbar E``:
        a ``[U, U]`` LU per policy instead of a ``[d, d]`` one, and no ``[N, d, d]`` system at all. A diagonal
        ``D`` is inverted entry by entry, so nothing is lost to its conditioning; with one-hot features ``Pbar E``
        is the empirical model's next-state kernel under the policy, shrunk by the ridge (rows summing to at
        most 1), so ``K``'s condition number (infinity norm) is at most ``(1 + gamma) / (1 - gamma)``."""
        self.woodbury = False
        if _WOODBURY is False or self.next_index is None:
            return
        d = self.phi.shape[1]
        live = self.next_unique_ft.abs().sum(0) > 0  # terminal next states have f = 0: no bootstrap from them
        U = int(live.sum())
        M = self.second_moment
        D = M.diagonal() / self.counts.sum() + self.ridge
        if not (1 <= U and 2 * U <= d and torch.count_nonzero(M - torch.diag(M.diagonal())) == 0 and (D > 0).all()):
            return
        self.woodbury = True
        self.register_buffer("live_next", live.nonzero()[:, 0])  # [U] into the distinct next states
        self.register_buffer("live_f", self.next_unique_ft[:, live].T.contiguous())  # [U, F]
        L = self.phi.new_zeros(d, live.numel()).index_add_(1, self.next_index, (self.phi * self.counts[:, None]).T)
        self.register_buffer("woodbury_D", D)
        self.register_buffer("woodbury_E", L[:, live] / self.counts.sum() / D[:, None])  # [d, U]
        self.register_buffer("woodbury_z", self.reward_moment / D[:, None])  # [d, C] D^{-1} b

    def _woodbury_solve(self, pi: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``w = A^{-1} b`` ``[N, d, C]`` and ``y = A^{-T} u`` ``[N, d]`` through the ``[N, U, U]`` system
        (:meth:`_factor_woodbury`), ``pi [A, N, U']`` the probabilities at the distinct next states."""
        A, N, _ = pi.shape
        U, F = self.live_f.shape
        d = A * F
        pbar = (pi[:, :, self.live_next].permute(1, 2, 0)[..., None] * self.live_f[:, None, :]).reshape(N, U, d)
        K = (pbar.reshape(N * U, d) @ self.woodbury_E).view(N, U, U).mul_(-self.gamma)
        K.diagonal(dim1=-2, dim2=-1).add_(1.0)
        with cpu_lapack_guard(K):  # batched CPU LU from several threads fails (pytorch/pytorch#142815)
            lu, pivots = torch.linalg.lu_factor(K)
            x = torch.linalg.lu_solve(lu, pivots, pbar @ self.woodbury_z)  # [N, U, C]
            v = torch.linalg.lu_solve(lu, pivots, (u @ self.woodbury_E)[..., None], adjoint=True)  # [N, U, 1]
        w = torch.baddbmm(self.woodbury_z.expand(N, d, -1), self.woodbury_E.expand(N, d, U), x, alpha=self.gamma)
        y = torch.baddbmm(u[..., None], pbar.transpose(1, 2), v, alpha=self.gamma)[..., 0].div_(self.woodbury_D)
        return w, y

    def _probs(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """``[A, N, U]`` action probabilities in ``dtype`` (the layout the GEMMs read without a copy)."""
        logits = self.population.logits_from(theta, inputs)  # [N, U, A]
        x = torch.empty(logits.shape[2], logits.shape[0], logits.shape[1], dtype=self.dtype, device=logits.device)
        if x.shape[0] == 2:  # two actions: a sigmoid of the logit difference, 3 passes instead of 10
            diff = torch.sub(logits[..., 0], logits[..., 1], out=x[1])
            torch.sigmoid(diff, out=x[0])
            # 1 - pi(0|s) rather than a second sigmoid (the costliest pass): the same to an absolute rounding
            # error, and the factored solve and bootstrap read pi(1|s) only beside pi(0|s) (as its complement)
            torch.sub(x.new_ones(()), x[0], out=x[1])
            return x
        x.copy_(logits.permute(2, 0, 1))
        # a softmax over the leading (action) axis, elementwise over [N, U] slices (torch's over a last
        # axis of size 2 to 4 is several times slower)
        x.sub_(x.amax(0)).exp_()
        return x.div_(x.sum(0))

    def _cross(self, pi: torch.Tensor) -> torch.Tensor:
        """``[N, A, F, A, F]`` ``sum_r c_r phi_r phi_bar_r^T`` of each policy (a view; the caller's
        subtraction makes it contiguous), ``pi [A, N, U]`` its probabilities at the distinct next states."""
        A, N, _ = pi.shape
        R, F = self.f_taken.shape
        if self.cross_form == "sparse":
            rows = pi.permute(2, 0, 1).contiguous()[self.cross_next] * self.cross_value[:, None, None]  # [nnz, A, N]
            out = pi.new_zeros(A * F * F, A, N).index_add_(0, self.cross_col, rows)  # (a i j, b, n)
            return out.view(A, F, F, A, N).permute(4, 0, 1, 3, 2)
        if self.next_index is not None:
            pi = pi[:, :, self.next_index]  # [A, N, R]
        if self.cross_form == "dense" and (A - 1) * N >= F:
            out = pi.new_empty(A, A, N, F * F)  # (a, b, n, i j)
            for a, (lo, hi) in enumerate(self._groups):
                torch.mm(pi[:A - 1, :, lo:hi].reshape((A - 1) * N, hi - lo), self.cross_rows_t[:, lo:hi].T,
                         out=out[a, :A - 1].view((A - 1) * N, F * F))
                torch.sub(self.cross_totals[a], out[a, :A - 1].sum(0), out=out[a, A - 1])
            return out.view(A, A, N, F, F).permute(2, 0, 3, 1, 4)
        # few policies (or no room for K): the expected next features of a chunk of policies at a time
        step = max(1, _CROSS_BYTES // (R * A * F * 8))
        out = pi.new_empty(A, A, N, F, F)  # (a, b, n, j, i)
        for lo_n in range(0, N, step):
            chunk = pi[:, lo_n:lo_n + step]
            n = chunk.shape[1]
            for a, (lo, hi) in enumerate(self._groups):
                nbar = (chunk[:, :, None, lo:hi] * self.f_next[lo:hi].T).reshape(A * n * F, hi - lo)
                out[a, :, lo_n:lo_n + n] = (nbar @ self.weighted_f[lo:hi]).view(A, n, F, F)
        return out.permute(2, 0, 4, 1, 3)

    def _fast_solve(self, theta: torch.Tensor, return_system: bool = True) -> dict:
        """The estimates of ``theta [N, d]`` on the data from the policy-free factors (:meth:`_factor`):
        the same ``A``, ``w`` as :meth:`solve`, with no ``[N, R, A F]`` tensor.

        Args:
            theta: ``[N, d]`` policies.
            return_system: also build the ``[N, d, d]`` systems ``A`` (for checks); without it the state-level
                solve (:meth:`_factor_woodbury`, when it applies) never forms them.

        Returns:
            dict with ``A`` ``[N, d, d]`` (None when not built), ``w`` ``[N, d, C]`` (and ``w_t``, its
            ``[A, N C, F]`` blocks), ``y = A^{-T} u`` ``[N, d]``, ``u`` (the mean start feature), ``q_start``
            ``[J, N, C]``, ``totals`` ``[N, C]`` and ``pi`` ``[A, N, U]`` (at the distinct next states).
        """
        theta = theta.to(self.f_taken.device)
        N = theta.shape[0]
        R, F = self.f_taken.shape
        A, C = self.population.num_actions, self.signals.shape[1]
        d = A * F
        pi = self._probs(theta, self.next_unique)  # [A, N, U]
        start_pi = self._probs(theta, self.start_inputs)  # [A, N, J]
        J = start_pi.shape[-1]
        u = (start_pi.reshape(A * N, J) @ (self.start_f * self.start_weights[:, None])).view(A, N, F)
        u = u.transpose(0, 1).reshape(N, d)
        system = None
        if return_system or not self.woodbury:
            total = self.counts.sum()
            system = (self.second_moment / total).expand(N, d, d).clone()
            system.view(N, A, F, A, F).sub_(self._cross(pi), alpha=self.gamma / float(total))
            system.diagonal(dim1=-2, dim2=-1).add_(self.ridge)
        if self.woodbury:
            w, y = self._woodbury_solve(pi, u)
        else:
            with cpu_lapack_guard(system):  # batched CPU LU from several threads fails (pytorch/pytorch#142815)
                lu, pivots = torch.linalg.lu_factor(system)
                w = torch.linalg.lu_solve(lu, pivots, self.reward_moment.expand(N, d, C))
                y = torch.linalg.lu_solve(lu, pivots, u[..., None], adjoint=True)[..., 0]
        # [A, N C, F] column-major (MKL's GEMM against a row-major [F, R] is then several times faster for a
        # fresh output): w_t[a] @ f(s) = f(s)^T w_a
        w_t = w.reshape(N, A, F, C).permute(1, 2, 0, 3).reshape(A, F, N * C).transpose(1, 2)
        q_start = ((w_t @ self.start_f.T).view(A, N, C, J) * start_pi[:, :, None]).sum(0)
        q_start = q_start.permute(2, 0, 1) + self.offset  # [J, N, C]; Q = offset + psi^T w (``prior``)
        totals = torch.einsum("j,jnc->nc", self.start_weights, q_start)
        return {"A": system, "w": w, "w_t": w_t, "y": y, "u": u, "q_start": q_start, "totals": totals, "pi": pi}

    # ------------------------------------------------------------------ the solve
    def _expected(self, theta: torch.Tensor, inputs: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """``[N, R, A F]``: ``sum_a pi(a|s) onehot(a) (x) f(s)`` for each policy and row."""
        pi = self._probs(theta, inputs).permute(1, 2, 0)  # [N, R, A]
        return (pi[..., :, None] * f[None, :, None, :]).flatten(-2)

    def solve(self, theta: torch.Tensor, weights: torch.Tensor | None = None,
              signals: torch.Tensor | None = None) -> dict:
        """The LSTDQ weights and start-state estimates of ``theta [N, d]``.

        Args:
            theta: ``[N, d]`` policies.
            weights: None (the data), or ``[B, R]`` weights of the merged rows (a resampled dataset each).
            signals: with ``weights``, the ``[B, R, C]`` mean signals of the rows in each resampled dataset.

        Returns:
            dict with ``w`` ``[(B,) N, A F, 1 + K]``, ``A`` (the systems), ``next_phi_bar`` ``[N, R, A F]``,
            ``u`` ``[N, A F]`` (the mean start feature) and ``totals`` ``[(B,) N, 1 + K]``.
        """
        theta = self.population.check_theta(theta).to(self.phi.device)
        nbar = self._expected(theta, self.next_inputs, self.f_next)
        w, A = lstdq(self.phi, nbar, self.signals if signals is None else signals, self.gamma,
                     weights=self.counts if weights is None else weights, ridge=self.ridge, return_system=True,
                     check=False)  # data and features were checked at construction, theta by check_theta
        start = self._expected(theta, self.start_inputs, self.start_f)  # [N, J, A F]
        q_start = torch.einsum("njd,...ndc->...njc", start, w) + self.offset
        return {"w": w, "A": A, "next_phi_bar": nbar, "u": torch.einsum("j,njd->nd", self.start_weights, start),
                "q_start": q_start, "totals": torch.einsum("j,...njc->...nc", self.start_weights, q_start)}

    def forward(self, tensordict: TensorDictBase | torch.Tensor) -> TensorDictBase:
        """Evaluate ``theta [N, d]`` (a tensor, or a TensorDict with the ``theta`` key).

        Returns:
            the TensorDict ``[N]`` with every output key written.
        """
        tensordict, theta = self._read_theta(tensordict)
        home = theta.device
        with torch.no_grad():
            if self.correction is None:
                sol = self._fast_solve(theta, return_system=False)
                totals, std = sol["totals"], self._bootstrap_std(sol)
            else:
                parts = self._corrected_parts(theta)
                totals, terms = self._trajectory_terms(parts)
                std, skew = terms.std(1) / terms.shape[1] ** 0.5, skewness_of_mean(terms, 1)  # [N, C]
                mass = importance_mass(parts.log_ratio, parts.trajectory, parts.step, self.gamma,
                                       parts.v_start.shape[1])
        out = {"value": totals[:, 0], "constraint": totals[:, 1:], "value_std": std[:, 0],
               "constraint_std": std[:, 1:],
               # a corrected estimate is unbiased but noisy: outside the range by its noise is no artefact
               "attainable": attainable(totals, self.attainable_range,
                                        slack=None if self.correction is None else Z_ATTAINABLE * std)}
        if self.correction is not None:
            # ... unless its sample missed the paths the target takes: then estimate and std are both off
            mass_mean, mass_se = mass.mean(-1), mass.std(-1) / mass.shape[-1] ** 0.5
            out["attainable"] = out["attainable"] & mass_consistent(mass_mean, mass_se, Z_ATTAINABLE)
            out.update(importance_mass=mass_mean, importance_mass_std=mass_se,
                       value_skewness=skew[:, 0], constraint_skewness=skew[:, 1:])
        if self.bound is not None:  # from the estimate projected onto the attainable range: never less valid
            bound = delta_bound(project_to_range(totals, self.attainable_range), std, self.confidence, self.maximize)
            if self.bound == "guarded":
                bound = self._guarded_bound(theta, bound, ratios_all_one(mass_mean, mass_se))
            out.update(value_bound=bound[:, 0], constraint_bound=bound[:, 1:])
        for name, value in out.items():
            tensordict.set(getattr(self._tensor_keys, name), value.to(home))
        return tensordict

    def paired_value_difference(self, theta: torch.Tensor, reference: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The standard error ``[N]`` and the skewness ``[N]`` (of the mean, as ``value_skewness``) of each value
        estimate's difference from ``reference``'s, paired over the same trajectories; None without a
        ``correction`` (LSTDQ alone gives no per-trajectory terms).

        Both estimates are means over the same trajectories, so their difference's error is that of the
        mean of per-trajectory differences: what they share (the start states, the common paths)
        cancels. On Pendulum-v1 a policy near the behaviour had value standard error 4.4 and 0.5 for
        its difference from the behaviour.

        Args:
            theta: ``[N, d]`` parameters.
            reference: ``[d]`` the parameters compared against (the fallback, say).

        Returns:
            ``([N], [N])`` or None.
        """
        if self.correction is None:
            return None
        diff = self._value_differences(theta, reference)
        return diff.std(1) / diff.shape[1] ** 0.5, skewness_of_mean(diff, 1)

    def _value_differences(self, theta: torch.Tensor, reference: torch.Tensor, cut_pessimism: bool = False
                           ) -> torch.Tensor:
        """``[N, J]`` each trajectory's value term of ``theta`` less ``reference``'s; with ``cut_pessimism``
        each cut valued at the worst total for ``theta`` and at the best for ``reference``."""
        theta = self.population.check_theta(torch.as_tensor(theta)).to(self.phi.device)
        both = torch.cat([theta, self.population.check_theta(torch.as_tensor(reference)).to(theta)], 0)
        cuts = None
        if cut_pessimism:
            lo, hi = self.attainable_range
            cuts = self.worst_total.expand(both.shape[0], -1).clone()
            cuts[-1, 0] = hi[0] if self.maximize else lo[0]  # the reference's best value from its cuts
        with torch.no_grad():
            terms = self._trajectory_terms(self._corrected_parts(both, cuts))[1][..., 0]
        return terms[:-1] - terms[-1:]

    def guard_estimates(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The guard: each policy's estimates ``[N, C]`` (value, then each cost), their standard errors and
        skewnesses (of the mean, as ``value_skewness``), from per-trajectory terms that cannot exceed the
        worst attainable total on the side a bound is built; None without a ``correction``.

        The guard is :func:`~safe_cce.prediction.functional.doubly_robust.guard_returns` with the worst
        attainable total ``kappa`` (``worst_total``: the costs' highest, the value's lowest when
        maximising) as a constant fit: unbiased, and its terms never pass ``kappa`` on the side a bound
        is built, so the importance mass a sample misses (the heavy paths of a target far from the
        behaviour) counts at the worst total. A normal-approximation bound from these terms errs on the
        safe side where the fitted control variate's (:meth:`forward`) understates its error (Pendulum-v1,
        40 fresh held-out samples of 104 trajectories for a target whose mean mass ranged 0.65 to 4.7: the
        doubly robust 98.75% bound on G missed the truth in 2, the guard's in none; its price is a
        standard error about ``kappa`` times the mass's). For the behaviour (every ratio 1) it is the
        on-policy Monte Carlo mean, each cut valued at ``kappa``.

        Args:
            theta: ``[N, d]`` parameters.

        Returns:
            ``([N, C], [N, C], [N, C])`` or None.
        """
        if self.correction is None:
            return None
        theta = self.population.check_theta(torch.as_tensor(theta)).to(self.phi.device)
        J = int(self.dr_trajectory.max()) + 1
        with torch.no_grad():
            terms = guard_returns(self.worst_total, self._observed_signals(), self.dr_alive, self._log_ratio(theta),
                                  self.dr_trajectory, self.dr_step, self.gamma, J)
        return terms.mean(1), terms.std(1) / J**0.5, skewness_of_mean(terms, 1)

    def cost_events(self, theta: torch.Tensor) -> torch.Tensor | None:
        """``[N, K]`` each policy's effective number of trajectories carrying each cost
        (:func:`~safe_cce.prediction.functional.doubly_robust.effective_events`); None without a ``correction``.

        What a normal-approximation bound of its G rests on: on FrozenLake-v1 with a cost on entering cell 3
        (a state the behaviour can loop in) and 130 held-out trajectories, the behaviour's G was carried
        by 3 effective trajectories (median of 200 datasets) and its doubly robust 95% bound missed the
        truth in 16% of them.
        """
        if self.correction is None:
            return None
        theta = self.population.check_theta(torch.as_tensor(theta)).to(self.phi.device)
        with torch.no_grad():
            return effective_events(self._observed_signals()[:, 1:], self._log_ratio(theta), self.dr_trajectory,
                                    self.dr_step, self.gamma, int(self.dr_trajectory.max()) + 1)

    def _observed_signals(self) -> torch.Tensor:
        """``[T, C]`` the signals as observed: the fit's shifted ones plus its offset's share."""
        return self.transition_signals + self.offset * (1 - self.gamma * self.dr_alive)[:, None]

    def _guarded_bound(self, theta: torch.Tensor, bound: torch.Tensor, on_policy: torch.Tensor) -> torch.Tensor:
        """``bound [N, C]`` (the ``"delta"`` one) made the more pessimistic of it and the guard's, for every policy
        but those whose ratios are all 1 (``on_policy [N]``)."""
        est, se, skew = self.guard_estimates(theta)
        C = est.shape[-1]
        z = NormalDist().inv_cdf(1 - (1 - self.confidence) / C)
        side = pessimistic_direction(C, self.maximize).to(est)  # -1 for a maximised value, +1 for costs
        guard = project_to_range(est, self.attainable_range) + side * skew_corrected_z(z, skew, side) * se
        worse = torch.where(side > 0, torch.maximum(bound, guard), torch.minimum(bound, guard))
        return torch.where(on_policy[:, None], bound, worse)

    def _trajectory_terms(self, parts: "_DoublyRobustParts") -> tuple[torch.Tensor, torch.Tensor]:
        """The corrected estimate ``[N, C]`` and its per-trajectory terms ``[N, J, C]``, whose std over
        ``sqrt(J)`` is its standard error: the doubly robust returns, or the weighted estimate's influences."""
        if self.correction == "doubly_robust":
            terms = doubly_robust_returns(*parts)
            return doubly_robust(terms)[0], terms
        return weighted_doubly_robust(*parts, influence=True)

    def cut_estimates(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The corrected estimates ``[N, C]`` with every cut trajectory valued at the worst attainable total
        from its cut, their standard errors and skewnesses (as :meth:`guard_estimates`); None without a
        ``correction`` or where no trajectory is cut.

        A trajectory that stops before it terminates (an env's time limit, the data's end) carries
        ``gamma^H rho V(s_H)`` from the fit at its cut ``s_H``: a bias of ``gamma^H rho`` times the fit's
        error there, shared by every cut trajectory and in no standard error. Valued at the worst total
        (``worst_total``: a cost's highest, a maximised value's lowest) the estimate can only err on the
        pessimistic side, whatever the fit: MountainCar-v0 at gamma 0.99, 200-step episodes (``gamma^200 =
        0.13``), the behaviour's doubly robust G over 25 held-out episodes was -2.5 +- 2.2 against a true
        12.65 (its 95% bound 7.65); from these terms it is 27.0 (bound 40.6). Where
        ``gamma^H`` is small (CartPole-v1's 500 steps at 0.95) the two agree.

        Args:
            theta: ``[N, d]`` parameters.

        Returns:
            ``([N, C], [N, C], [N, C])`` or None.
        """
        if self.correction is None or not bool(self.dr_cut.any()):
            return None
        theta = self.population.check_theta(torch.as_tensor(theta)).to(self.phi.device)
        with torch.no_grad():
            totals, terms = self._trajectory_terms(self._corrected_parts(theta, self.worst_total))
        return totals, terms.std(1) / terms.shape[1] ** 0.5, skewness_of_mean(terms, 1)

    def cut_value_difference(self, theta: torch.Tensor, reference: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """Each policy's value difference from ``reference`` paired over the same trajectories (as
        :meth:`paired_value_difference`), with every cut trajectory valued from its cut at the worst total
        for the policy and at the best for ``reference``: ``([N], [N], [N])`` mean, standard error and
        skewness of the mean difference; None without a ``correction`` or where no trajectory is cut.

        An improvement shown by these terms does not rest on the fit where the data stop (the fit's
        value at a cut errs by ``gamma^H`` times its error there, for both policies): its price is
        ``gamma^H`` times the value range per cut trajectory, nothing where ``gamma^H`` is small.

        Args:
            theta: ``[N, d]`` parameters.
            reference: ``[d]`` the parameters compared against (the fallback, say).

        Returns:
            ``([N], [N], [N])`` or None.
        """
        if self.correction is None or not bool(self.dr_cut.any()):
            return None
        diff = self._value_differences(theta, reference, cut_pessimism=True)
        return diff.mean(1), diff.std(1) / diff.shape[1] ** 0.5, skewness_of_mean(diff, 1)

    def _corrected_parts(self, theta: torch.Tensor, cuts: torch.Tensor | None = None) -> "_DoublyRobustParts":
        """:meth:`_doubly_robust_parts` of the whole data: this evaluator's, or its two folds' side by side
        (cross-fitted: each fold's trajectories centred on the other fold's fit)."""
        if self._folds is None:
            return self._doubly_robust_parts(theta, cuts)
        a, b = (fold._doubly_robust_parts(theta, cuts) for fold in self._folds)
        trajectory_b = torch.where(b.trajectory >= 0, b.trajectory + a.v_start.shape[1], b.trajectory)
        return _DoublyRobustParts(
            torch.cat([a.v_start, b.v_start], 1), torch.cat([a.q_taken, b.q_taken], 1),
            torch.cat([a.v_next, b.v_next], 1), torch.cat([a.signals, b.signals], 0),
            torch.cat([a.log_ratio, b.log_ratio], 1), torch.cat([a.trajectory, trajectory_b]),
            torch.cat([a.step, b.step]), self.gamma)

    def _doubly_robust_parts(self, theta: torch.Tensor, cuts: torch.Tensor | None = None) -> "_DoublyRobustParts":
        """The arguments of :func:`~safe_cce.prediction.functional.doubly_robust.doubly_robust_returns` with an
        LSTDQ fit as control variate (its start values, ``Q`` of each taken pair, ``V`` of each next state):
        this evaluator's own fit, or ``control_variate``'s (made on other data) read at this data's rows.

        With the prior's offset ``c`` (``Q = c + psi^T w``) the TD residual ``r + gamma V(s') - Q(s, a)``
        equals ``(r - c (1 - gamma 1{s' alive})) + gamma phi_bar^T w - phi^T w``: the shifted signals the
        fit was solved for, without the offset; only the start value ``q_start`` carries it. A fit with
        another offset ``c'`` shifts this data's signals by ``(c - c') (1 - gamma 1{s' alive})``.
        With ``cuts`` (``[C]`` or ``[N, C]`` totals) the value after each cut row (``dr_cut``) is that instead of
        the fit's.
        """
        cv = self if self.control_variate is None else self.control_variate
        fit = cv.solve(theta)  # the reference solve: its [N, R, A F] expected next features give the fit's V(s')
        w = fit["w"]
        if cv is self:
            nbar, q_start, signals = fit["next_phi_bar"], fit["q_start"], self.transition_signals
        else:
            nbar = self._expected(theta, self.next_inputs, self.f_next)
            start = self._expected(theta, self.start_inputs, self.start_f)  # [N, J, A F]
            q_start = torch.einsum("njd,ndc->njc", start, w) + cv.offset
            signals = self.transition_signals + (self.offset - cv.offset) * (1 - self.gamma * self.dr_alive)[:, None]
        q_taken = torch.einsum("rd,ndc->nrc", self.phi, w)[:, self.row_of]
        v_next = torch.einsum("nrd,ndc->nrc", nbar, w)[:, self.row_of]  # 0 after termination
        if cuts is not None:  # V = the fit's offset + psi^T w: the given total after a cut
            value = (cuts.to(v_next) - cv.offset.to(v_next)).expand(v_next.shape[0], -1)
            v_next[:, self.dr_cut] = value[:, None, :]
        return _DoublyRobustParts(q_start[:, self.start_row], q_taken, v_next, signals, self._log_ratio(theta),
                                  self.dr_trajectory, self.dr_step, self.gamma)

    def _log_ratio(self, theta: torch.Tensor) -> torch.Tensor:
        """``[N, T]`` ``log pi(a_t|s_t) - log mu(a_t|s_t)`` of every row."""
        log_pi = self.population.log_probs_from(theta, self.dr_inputs).to(self.dtype)  # [N, T, A]
        return log_pi.gather(-1, self.dr_action.expand(theta.shape[0], -1)[..., None])[..., 0] - self.dr_log_mu

    def _bootstrap_std(self, sol: dict) -> torch.Tensor:
        """``[N, C]`` std over the bootstrap datasets of the linearised estimate
        (:func:`~safe_cce.prediction.functional.lstdq.lstdq_influence` summed over each dataset's transitions).

        Row ``r``'s influence per unit weight is ``(y^T phi_r / W) (signal_r + gamma phi_bar_r^T w - phi_r^T
        w)``; its signal part is ``y^T`` of a policy-free sum, the rest is built in tiles of rows (that bound
        its memory) and summed per trajectory, or per resampled dataset, at once.
        """
        w_t, y, pi = sol["w_t"], sol["y"] / self.counts.sum(), sol["pi"]
        A, NC, F = w_t.shape
        N = y.shape[0]
        C = NC // N
        # gamma phi_bar^T w = gamma f(s')^T (w_last + sum_{b < last} pi(b|s') (w_b - w_last)), the
        # probabilities summing to 1
        g_last = self.gamma * w_t[A - 1]
        g_diff = [(self.gamma * (w_t[b] - w_t[A - 1])).T.contiguous().T for b in range(A - 1)]

        def next_value(cols):  # [N C, len] at the distinct next states cols
            out = g_last @ self.next_unique_ft[:, cols]
            for b in range(A - 1):
                out.view(N, C, -1).addcmul_((g_diff[b] @ self.next_unique_ft[:, cols]).view(N, C, -1),
                                            pi[b, :, None, cols])
            return out

        moments = self.boot_moments is not None

        def diff_value(cols, scale=None):  # [N C, len] gamma sum_{b < last} pi(b|s') f(s')^T (w_b - w_last)
            if A == 1:  # times scale [N, len] (its product with the probabilities first, two actions)
                return y.new_zeros(NC, self.next_unique_ft[:, cols].shape[1])
            out = g_diff[0] @ self.next_unique_ft[:, cols]
            first = pi[0, :, cols] if scale is None or A > 2 else pi[0, :, cols] * scale
            out.view(N, C, -1).mul_(first[:, None])
            for b in range(1, A - 1):
                out.view(N, C, -1).addcmul_((g_diff[b] @ self.next_unique_ft[:, cols]).view(N, C, -1),
                                            pi[b, :, None, cols])
            if scale is not None and A > 2:
                out.view(N, C, -1).mul_(scale[:, None])
            return out

        if self.next_index is not None:  # few distinct next states: their values once, gathered per chunk
            values = (diff_value if moments and not self.pair_form else next_value)(slice(None))
        if self.pair_form:
            return self._pair_form_std(sol, values, y)
        if self.by_trajectory:
            acc = y.new_zeros(NC, self.num_trajectories)
        else:
            acc = y.new_zeros(NC, self.replicates)
        step = max(8, _TILE // NC)  # a [N C, step] tile
        for a, (lo, hi) in enumerate(self._groups):
            for c0 in range(lo, hi, step):
                c1 = min(c0 + step, hi)
                y_phi = y[:, a * F:(a + 1) * F] @ self.f_taken_t[:, c0:c1]  # [N, len] y^T phi_r
                if moments and self.next_index is None:
                    part = diff_value(slice(c0, c1), y_phi)
                else:
                    part = values[:, self.next_index[c0:c1]] if self.next_index is not None else next_value(
                        slice(c0, c1))
                    if not moments:
                        part.addmm_(w_t[a], self.f_taken_t[:, c0:c1], alpha=-1.0)  # - phi_r^T w = - f(s_r)^T w_{a_r}
                    part.view(N, C, -1).mul_(y_phi[:, None])
                if not self.by_trajectory:
                    acc.addmm_(part, self.boot_rows[c0:c1])
                elif self.pair_row is None:
                    acc.index_add_(1, self.pair_trajectory[c0:c1], part)
                else:
                    p0, p1 = int(self.pair_start[c0]), int(self.pair_start[c1])
                    acc.index_add_(1, self.pair_trajectory[p0:p1],
                                   part[:, self.pair_row[p0:p1] - c0] * self.pair_count[p0:p1])
        start = self._start_shift(sol)
        if self.by_trajectory:
            if start is not None:  # ... and weighs as much as its trajectory
                acc.index_add_(1, self.start_traj, start[:, self.start_row])
            shift = (acc @ self.boot_trajectories).T
        else:
            shift = acc.T
            if start is not None:
                shift = shift + self.boot_starts @ start.T
        shift = shift.reshape(-1, N, C) + torch.einsum("bcd,nd->bnc", self.boot_signal_phi, y)
        if moments:
            shift = shift + self._moment_shift(sol["w"], y)
        return shift.std(0)

    def _factor_moments(self, boot: torch.Tensor, boot_rows: torch.Tensor | None) -> None:
        """``boot_moments [A F, B (A + 1) F]``: per action block ``a`` and replicate ``b``, ``G_b = sum_{r: a_r = a}
        M_rb f(s_r) f(s_r)^T`` and ``H_b = sum_{r: a_r = a} M_rb f(s_r) f(s'_r)^T`` (``M_rb`` row ``r``'s extra
        copies in replicate ``b``); None where the pair form applies, they do not fit ``_CROSS_BYTES`` or cost
        more than the per-row parts they replace.

        Row ``r``'s influence ``(y^T phi_r)(gamma phi_bar_r^T w - phi_r^T w)`` is, the probabilities summing to
        1, ``(y^T phi_r)(gamma f(s'_r)^T w_last - f(s_r)^T w_{a_r}) + (y^T phi_r) gamma sum_{b < last}
        pi(b|s'_r) f(s'_r)^T (w_b - w_last)``: the first part summed with ``M`` is ``y_a^T (gamma H_b w_last - G_b
        w_a)``, so only the second (``A - 1`` GEMMs against the rows instead of ``A + 1``) is built per row."""
        self.register_buffer("boot_moments", None)
        if self.pair_form or _MOMENT_FORM is False:
            return
        R, F = self.f_taken.shape
        A, B = self.population.num_actions, self.replicates
        J = self.num_trajectories
        build = A * 2 * F * F * (B + (J if self.by_trajectory else 0))  # entries while summing them
        # the [A F, B (A + 1) F] factor (block-diagonal: A + 1 times the entries it needs) must fit, and its GEMM
        # with y cost no more than the two per-row GEMMs [N C, F] x [F, R] it replaces
        if 8 * max(build, A * (A + 1) * F * F * B) > _CROSS_BYTES or (
                _MOMENT_FORM is None and A * (A + 1) * F * B > 2 * self.signals.shape[1] * R):
            return
        moments = self.f_taken.new_zeros(A, B, 2 * F * F)
        step = max(1, _CROSS_BYTES // (2 * F * F * 8 * 4))  # rows of the [rows, 2 F F] products at a time
        for a, (lo, hi) in enumerate(self._groups):
            per_traj = self.f_taken.new_zeros(J, 2 * F * F) if self.by_trajectory else None
            for c0 in range(lo, hi, step):
                c1 = min(c0 + step, hi)
                f, f_next = self.f_taken[c0:c1], self.f_next[c0:c1]
                x = torch.cat([(f[:, :, None] * f[:, None, :]).reshape(c1 - c0, F * F),
                               (f[:, :, None] * f_next[:, None, :]).reshape(c1 - c0, F * F)], 1)
                if not self.by_trajectory:
                    moments[a].addmm_(boot_rows[c0:c1].T, x)
                elif self.pair_row is None:
                    per_traj.index_add_(0, self.pair_trajectory[c0:c1], x)
                else:
                    p0, p1 = int(self.pair_start[c0]), int(self.pair_start[c1])
                    per_traj.index_add_(0, self.pair_trajectory[p0:p1],
                                        x[self.pair_row[p0:p1] - c0] * self.pair_count[p0:p1, None])
            if self.by_trajectory:
                moments[a] = (boot - 1) @ per_traj
        # [d (y's index), B, (A + 1) F (w's)]: the G_b blocks on the diagonal, then H_b against w_last, so that one
        # GEMM with y and one batched product with [-w, gamma w_last] give every replicate
        moments = moments.view(A, B, 2, F, F)
        big = moments.new_zeros(A, F, B, A + 1, F)
        for a in range(A):
            big[a, :, :, a] = moments[a, :, 0].transpose(0, 1)
            big[a, :, :, A] = moments[a, :, 1].transpose(0, 1)
        self.boot_moments = big.view(A * F, B * (A + 1) * F)

    def _moment_shift(self, w: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``[B, N, C]`` ``sum_a y_a^T (gamma H_b w_last - G_b w_a)`` (:meth:`_factor_moments`), ``y`` scaled by
        ``1 / W``."""
        N, d, C = w.shape
        F = d // self.population.num_actions
        z = (y @ self.boot_moments).view(N, self.replicates, -1)  # [N, B, (A + 1) F]
        return torch.bmm(z, torch.cat([-w, self.gamma * w[:, d - F:]], 1)).transpose(0, 1)

    def _start_shift(self, sol: dict) -> torch.Tensor | None:
        """``[N C, J]``: a start moves the mean start value by ``(q_start - v) / J0`` (None: known starts); built
        from ``q_start``'s own ``[N, C, J]`` memory, so that the per-trajectory sums read whole rows."""
        if not self.starts_from_data:
            return None
        q = sol["q_start"].permute(1, 2, 0)  # [N, C, J], contiguous as _fast_solve builds it
        return ((q - sol["totals"][..., None]) / len(self.start_row)).reshape(-1, q.shape[-1])

    def _pair_form_std(self, sol: dict, values: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """:meth:`_bootstrap_std` summed per (taken pair, live next state) (a finite env, ``self.pair_form``):
        ``values [N C, U']`` the ``gamma phi_bar^T w`` of each distinct next state, ``y [N, d]`` scaled by ``1 / W``.
        Every replicate is built ``[N, C, B]`` (the std over the last axis): the signal part rides in the same
        GEMM as the next-state part, as ``C`` more "next states" of value 1."""
        w = sol["w"]
        N, d, C = w.shape
        B = self.replicates
        P = self.taken_phi_t.shape[1]
        taken_y = y @ self.taken_phi_t  # [N, P] y^T phi_p
        taken_w = w.transpose(1, 2) @ self.taken_phi_t  # [N, C, P] phi_p^T w
        acc = (taken_y[:, None] * taken_w).view(N * C, P) @ self.boot_taken  # [N C, B]
        start = self._start_shift(sol)
        if start is not None:
            acc.sub_(start @ self.boot_starts_t)
        per_next = (taken_y @ self.boot_taken_next).view(N, -1, B)  # [N, U + C, B]
        U = self.boot_live_next.numel()
        coef = values.new_empty(N, C, U + C)
        coef[:, :, :U] = values[:, self.boot_live_next].view(N, C, U)
        coef[:, :, U:] = torch.eye(C, dtype=values.dtype, device=values.device)
        return torch.baddbmm(acc.view(N, C, B), coef, per_next, beta=-1.0).std(-1)

    def bootstrap(self, theta: torch.Tensor, *, replicates: int = 20, seed: int | torch.Generator = 0) -> TensorDict:
        """Re-solving trajectory bootstrap: each replicate redraws whole trajectories and solves again.

        The same draws as :meth:`~safe_cce.prediction.OffPolicyEvaluator.bootstrap` for a seed,
        batched over replicates and policies (in chunks that bound memory); its std checks the
        linearised one :meth:`forward` writes.

        Args:
            theta: ``[N, d]`` policies.
            replicates: number of resampled datasets B.
            seed: an int seed or a ``torch.Generator``.

        Returns:
            TensorDict ``[B, N]`` with ``"value"`` and ``"constraint"`` ``[B, N, K]``.
        """
        theta = self.population.check_theta(theta).to(self.phi.device)
        draws = trajectory_draws(self.num_trajectories, replicates, make_generator(seed))
        counts = torch.zeros(int(replicates), self.num_trajectories, dtype=self.dtype)
        counts.scatter_add_(1, draws, torch.ones_like(draws, dtype=self.dtype))
        per_transition = counts[:, self.trajectory]  # [B, T] copies of each transition
        rows = counts.new_zeros(int(replicates), self.phi.shape[0])
        rows.index_add_(1, self.row_of, per_transition)  # [B, R] weight of each merged row
        sums = counts.new_zeros(int(replicates), self.phi.shape[0], self.signals.shape[1])
        sums.index_add_(1, self.row_of, per_transition[..., None] * self.transition_signals)
        signals = torch.where(rows[..., None] > 0, sums / rows.clamp_min(1)[..., None], 0.0)  # each row's mean signal
        if self.starts_from_data:
            # a start counts as often as its trajectory: [B, J] copies of each merged start row
            start_w = counts.new_zeros(int(replicates), len(self.start_weights)).index_add_(
                1, self.start_row, counts[:, self.start_traj])
        d = self.phi.shape[1]
        step = max(1, _RESOLVE_BYTES // (theta.shape[0] * d * d * 8))
        totals = []
        with torch.no_grad():
            for chunk in range(0, int(replicates), step):  # chunks bound memory; all policies at once inside
                sol = self.solve(theta, rows[chunk:chunk + step], signals[chunk:chunk + step])
                q = sol["q_start"]  # [b, N, J, C]
                if self.starts_from_data:
                    sw = start_w[chunk:chunk + step, None, :, None]
                    totals.append((q * sw).sum(-2) / sw.sum(-2))
                else:
                    totals.append(sol["totals"])
        est = torch.cat(totals)
        return TensorDict(value=est[..., 0], constraint=est[..., 1:], batch_size=[int(replicates), theta.shape[0]])
