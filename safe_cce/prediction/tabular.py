"""Tabular off-policy evaluation from sufficient statistics: certainty equivalence and TD(0).

:class:`TabularEvaluator` has the :class:`~safe_cce.prediction.OffPolicyEvaluator` contract
(``theta [N, d]`` in; ``value [N]``, ``constraint [N, K]`` and diagnostics out) but reads only
the :class:`~safe_cce.prediction.statistics.TabularStatistics` of the data, so a call costs the
same for 10^3 or 10^7 transitions: it builds ``P_pi``, ``r_pi`` and ``c_pi`` for all N policies
and does one batched solve for the reward and every cost.

Two estimators:

* ``"certainty-equivalence"`` (default): evaluate each policy exactly on the empirical model
  ``P^(s'|s,a) = N(s,a,s') / N(s,a)``, with the signals' empirical means. It also returns the
  first-order (delta-method) standard error of every estimate,
  ``Var V^ ~ sum_{s,a} rho(s,a)^2 Var[r + gamma U(s') | s,a] / N(s,a)``, with ``rho`` the
  policy's discounted occupancy in the empirical model: the uncertainty a confidence bound on
  the constraints needs, batched over the population at the cost of one more (transposed) solve.
  Pairs ``(s, a)`` the data never visit are pessimistic: their action value is the worst
  observed one-step signal forever, ``worst / (1 - gamma)`` (the smallest reward, or the largest
  cost-to-go, and the largest cost), so missing data never make a constraint look cheaper.
* ``"td0"``: the importance-weighted TD(0) fixed point with the recorded behaviour
  probabilities, ``sum_t eta_t phi_t (phi_t - gamma phi_{t+1})^T x = sum_t eta_t phi_t r_t``;
  with one-hot features it equals the per-transition closed form exactly
  (``OffPolicyEvaluator(method="ptd-lstd", pt=0)``). It has no standard error and needs
  coverage: a policy that puts more than ``coverage_tol`` on an action the data never take in a
  visited state is an error; states never left are valued pessimistically as above.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase

from safe_cce.data.keys import DatasetKeys
from safe_cce.modules.policies import PolicyPopulation
from safe_cce.prediction.functional._policy_solve import Solver, choose_solver, solve_dense, solve_policy_systems
from safe_cce.prediction.statistics import TabularStatistics
from safe_cce.prediction.functional.bounds import (BOUNDS, BoundInputs, attainable, bernstein_bound, certificate_bound,
                                                   delta_bound,
                                                   certificate_radius, pessimistic_direction, robust_bound,
                                                   robust_radii, value_range)
from safe_cce.prediction.keys import KeyedEvaluator

__all__ = ["TabularEvaluator", "ESTIMATORS"]

ESTIMATORS = ("certainty-equivalence", "td0")


class TabularEvaluator(KeyedEvaluator):
    """Batched tabular off-policy evaluation of a policy population from sufficient statistics.

    Args:
        data: :class:`~safe_cce.prediction.statistics.TabularStatistics`, or any dataset form
            (then ``num_states`` is needed).
        population: the policy family, evaluated on the state indices ``0..S-1``; None for an
            evaluator of policy tables only (:meth:`evaluate_tables`).

    Keyword Args:
        gamma: discount factor.
        num_states: S (only when ``data`` is a dataset).
        initial: ``[S]`` start distribution beta; None uses the data's trajectory starts
            (whose sampling error then enters the standard error).
        estimator: ``"certainty-equivalence"`` or ``"td0"``.
        maximize: whether the objective is maximised (sets which reward is the pessimistic one).
        solver: ``"auto"``, ``"dense"`` or ``"sparse"`` (see ``solve_policy_systems``).
        coverage_tol: ``"td0"`` only: the largest target probability allowed on an action never
            taken in a visited state.
        dataset_keys: where a dataset with other key names keeps each entry
            (:class:`~safe_cce.data.keys.DatasetKeys`; default: the library's names).
        bound: None, or a confidence bound written beside the estimates (certainty
            equivalence only; :mod:`safe_cce.prediction.functional.bounds`): ``"delta"`` (``z std``, a
            large-sample approximation), ``"certificate"`` (for one policy chosen without this
            data, the held-out check: per pair the smaller of a Hoeffding bound, valid at every
            count, and the delta method's quadrature with a variance floor), ``"bernstein"`` (the same
            held-out check with an empirical Bernstein bound in place of the floored quadrature: it
            charges a successor the data never show, valid at every count, wider) or ``"robust"``
            (valid for every policy at once: a search may select on it).
        confidence: the bound's level ``1 - delta`` (for all signals together), in ``[0.5, 1)``.
        bound_scale: the bound's width is multiplied by this (>= 1): a search whose winner is then
            tested on held-out data predicts that test with ``1 + sqrt(T_search / T_holdout)``
            (the candidate selection of Thomas et al.'s Seldonian algorithms), so what it selects
            is likely to pass.
        signal_range: ``([C], [C])`` known smallest and largest one-step signals (reward, then
            costs); default: the observed ones. Sets the pessimistic value of unvisited pairs,
            the bounds' ranges and the attainable range.

    Output keys (rename with :meth:`set_keys`): ``value`` [N], ``constraint`` [N, K],
    ``value_std`` [N] and ``constraint_std`` [N, K] (certainty equivalence; NaN for td0),
    ``coverage`` [N], the share of the policy's normalised discounted occupancy that never enters a
    pair the data do not visit (``1 - sum_{unvisited} rho(s, a)``; episodes that terminate count as
    covered: termination is no missing data),
    ``attainable`` [N] (every estimate within ``[min signal, max signal] / (1 - gamma)``: always
    so for certainty equivalence, not for td0's importance weights), and with
    ``bound``: ``value_bound`` [N] (the pessimistic end: a lower bound when maximising) and
    ``constraint_bound`` [N, K] (upper bounds).

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data.dataset import UniformBehaviour, collect
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> env = envs.ThresholdMDP(batch_size=[200], horizon=20)
        >>> data = collect(env, UniformBehaviour(4), 20, seed=0)
        >>> pop = SoftmaxPopulation(OneHotFeatures(400), 4)
        >>> ev = TabularEvaluator(data, pop, gamma=0.9, num_states=400, initial=env.model.initial)
        >>> out = ev(torch.zeros(3, pop.param_dim))
        >>> out["value"].shape, out["constraint_std"].shape
        (torch.Size([3]), torch.Size([3, 1]))
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        theta: str = "theta"
        value: str = "value"
        constraint: str = "constraint"
        value_std: str = "value_std"
        constraint_std: str = "constraint_std"
        coverage: str = "coverage"
        attainable: str = "attainable"
        value_bound: str = "value_bound"
        constraint_bound: str = "constraint_bound"

    def __init__(
        self,
        data,
        population: PolicyPopulation | None,
        *,
        gamma: float,
        num_states: int | None = None,
        initial: torch.Tensor | None = None,
        estimator: Literal["certainty-equivalence", "td0"] = "certainty-equivalence",
        maximize: bool = True,
        solver: Solver = "auto",
        coverage_tol: float = 1e-6,
        dataset_keys: DatasetKeys | None = None,
        bound: str | None = None,
        confidence: float = 0.99,
        bound_scale: float = 1.0,
        signal_range: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}.")
        if bound is not None and bound not in BOUNDS:
            raise ValueError(f"bound must be None or one of {BOUNDS}, got {bound!r}.")
        if bound is not None and estimator != "certainty-equivalence":
            raise ValueError("a confidence bound needs the certainty-equivalence estimator (td0 has no error model).")
        if not 0.5 <= float(confidence) < 1.0:
            raise ValueError(f"confidence must lie in [0.5, 1), got {confidence}.")
        if not float(bound_scale) >= 1.0:
            raise ValueError(f"bound_scale must be >= 1 (a smaller one would narrow the bound), got {bound_scale}.")
        self.bound, self.confidence, self.bound_scale = bound, float(confidence), float(bound_scale)
        if not 0.0 <= float(gamma) < 1.0:
            raise ValueError(f"gamma must lie in [0, 1), got {gamma}.")
        if not isinstance(data, TabularStatistics):
            if num_states is None or population is None:
                raise ValueError("num_states and a population are needed to build tabular statistics from a dataset.")
            data = TabularStatistics.from_dataset(data, num_states, population.num_actions, dataset_keys)
        if num_states is not None and int(num_states) != data.num_states:
            raise ValueError(f"num_states={num_states} but the statistics have {data.num_states} states.")
        if population is not None and data.num_actions != population.num_actions:
            raise ValueError(f"the statistics have {data.num_actions} actions, the population {population.num_actions}.")
        if signal_range is not None:
            lo, hi = (torch.as_tensor(x, dtype=torch.float64).reshape(-1) for x in signal_range)
            if lo.shape != (data.num_signals,) or hi.shape != lo.shape or (lo > data.signal_min.double()).any() \
                    or (hi < data.signal_max.double()).any():
                raise ValueError(
                    f"signal_range must be two [C] = [{data.num_signals}] tensors (reward, then costs) that contain "
                    f"the observed signals [{data.signal_min.tolist()}, {data.signal_max.tolist()}].")
            data = dataclasses.replace(data, signal_min=lo.to(data.signal_min), signal_max=hi.to(data.signal_max))
        self.statistics, self.population = data, population
        self.gamma, self.estimator, self.maximize, self.solver = float(gamma), estimator, bool(maximize), solver
        self.coverage_tol = float(coverage_tol)
        self.num_constraints = data.num_signals - 1
        S = data.num_states
        self.initial_from_data = initial is None
        if initial is None:
            if data.start_count.sum() == 0:
                raise ValueError("the data record no trajectory start (is_init); pass initial=[S] explicitly.")
            initial = data.start_count / data.start_count.sum()
        initial = torch.as_tensor(initial, dtype=torch.float64).reshape(-1)
        if initial.shape != (S,):
            raise ValueError(f"initial must be a probability vector [S] = [{S}]; got shape {tuple(initial.shape)}.")
        if (initial < 0).any() or abs(float(initial.sum()) - 1) > 1e-6:
            raise ValueError(f"initial must be a probability vector: non-negative and summing to 1; it sums to "
                             f"{float(initial.sum()):.6g} (min {float(initial.min()):.3g}); normalise it "
                             "(initial / initial.sum()).")
        self.initial = initial
        self._prepare()
        self._init_keys()

    # ------------------------------------------------------------------ helpers
    def worst_signal(self) -> torch.Tensor:
        """``[C]`` the pessimistic one-step signal: the worst observed reward, then the largest costs."""
        return self.statistics.worst_signal(self.maximize)

    def policy_tables(self, theta: torch.Tensor) -> torch.Tensor:
        """``[N, S, A]`` float64 probabilities of each policy on the state indices."""
        states = torch.arange(self.statistics.num_states)
        pi = self.population.log_probs(theta.double(), states).exp().double()
        return pi / pi.sum(-1, keepdim=True)  # exact row sums, so V is the policy's to float64 accuracy

    # ------------------------------------------------------------------ evaluation
    def _prepare(self) -> None:
        """Everything that depends on the data but not on the policies, computed once."""
        st, S, A = self.statistics, self.statistics.num_states, self.statistics.num_actions
        n_pair = st.pair_count().reshape(-1)
        self._n_pair, self._visited = n_pair, n_pair > 0
        worst = self.worst_signal() / (1 - self.gamma)
        live = st.successor < S
        if self.estimator == "certainty-equivalence":
            weight = st.count / n_pair[st.pair]  # P^(s'|s,a)
            self._r_pair = torch.where(self._visited[:, None], st.pair_sum(st.signal_sum) / n_pair.clamp_min(1)[:, None],
                                       worst)
        else:
            weight = st.inv_mu
            self._r_pair = st.pair_sum(st.signal_inv_mu)
            self._inv_mu_pair = st.pair_sum(st.inv_mu)
        self._worst = worst
        self._terminal = bool((st.successor == S).any())  # 0 is a value only when paths can end
        self._range = value_range(st.signal_min, st.signal_max, self.gamma, terminal=self._terminal)
        self._bonus_rhs = None
        if self.bound in ("certificate", "bernstein"):
            self._radius = certificate_radius(n_pair, st.num_signals, 1 - self.confidence)
            self._bonus_rhs = self._radius[:, None]
        elif self.bound == "robust":
            self._bonus_rhs = torch.stack(robust_radii(n_pair, S, st.num_signals, 1 - self.confidence), -1)
        self._pair_live, self._weight_live = st.pair[live], weight[live]
        self._rows, self._cols = st.state[live], st.successor[live]
        self._kind = choose_solver(S, self._rows, self._cols, "cpu", self.solver)
        if self._kind == "dense":  # one [S, A, S] table: P_pi is then one einsum per call
            self._table = torch.zeros(S * A, S, dtype=torch.float64).index_put_(
                (self._pair_live, self._cols), self._weight_live, accumulate=True).reshape(S, A, S)
        if self.estimator == "certainty-equivalence":  # the std's data-only sums, and sparse [S A, S + 1] sums
            self._signal_pair, self._signal_sq_pair = st.pair_sum(st.signal_sum), st.pair_sum(st.signal_sq)
            idx = torch.stack([st.pair, st.successor])
            size = (S * A, S + 1)
            self._count_mat = torch.sparse_coo_tensor(idx, st.count, size, check_invariants=False).coalesce()
            self._signal_mats = [torch.sparse_coo_tensor(idx, st.signal_sum[:, c], size, check_invariants=False).coalesce()
                                 for c in range(st.num_signals)]

    def evaluate_tables(self, policy: torch.Tensor) -> TensorDict:
        """Estimate V and G of policy tables ``[N, S, A]`` (e.g. an LP's policy).

        Returns:
            TensorDict ``[N]`` with ``value``, ``constraint`` [N, K], ``value_std``,
            ``constraint_std`` [N, K], ``coverage`` and the state values ``state_values``
            [N, S, 1 + K] (under the module's key names except ``state_values``).
        """
        st, g = self.statistics, self.gamma
        S, A = st.num_states, st.num_actions
        pi = policy.double().reshape(-1, S * A)
        N = pi.shape[0]
        pi3 = pi.reshape(N, S, A)
        if self.estimator == "certainty-equivalence":
            diag = torch.ones(N, S, dtype=torch.float64)
        else:
            self._check_td0_coverage(pi, self._visited)
            diag = (pi3 * self._inv_mu_pair.reshape(S, A)).sum(-1)
        rhs = torch.einsum("nsa,sac->nsc", pi3, self._r_pair.reshape(S, A, -1))
        C = rhs.shape[-1]
        if self._bonus_rhs is not None:  # the bounds' extra right-hand sides ride along in the same solve
            rhs = torch.cat([rhs, torch.einsum("nsa,sab->nsb", pi3, self._bonus_rhs.reshape(S, A, -1))], -1)
        if self.estimator == "td0":  # states the data never leave: pessimistic, as unvisited pairs
            never = diag <= 0
            diag = torch.where(never, torch.ones_like(diag), diag)
            rhs = torch.where(never[..., None], self._worst.expand_as(rhs), rhs)
        start = self.initial.expand(N, S)
        if self._kind == "dense":
            M = torch.einsum("nsa,sat->nst", pi3, self._table).mul_(-g)
            M.diagonal(dim1=-2, dim2=-1).add_(diag)  # in place: no second [N, S, S] tensor
            U, d = solve_dense(M, rhs, start)
        else:
            U, d = solve_policy_systems(diag, self._rows, self._cols, pi[:, self._pair_live] * self._weight_live, g,
                                        rhs, start, solver=self._kind)
        U, W = U[..., :C], U[..., C:]
        totals = torch.einsum("s,nsc->nc", self.initial, U)
        rho = (d.reshape(N, S, 1) * pi3).reshape(N, S * A)  # discounted occupancy
        if self._terminal:  # a terminated episode is no missing data: only mass entering unvisited pairs is
            coverage = (1 - (rho * ~self._visited).sum(-1)).clamp(0, 1)
        else:  # the same quantity (the mass that never enters an unvisited pair), as first written
            coverage = (1 - g) * (rho * self._visited).sum(-1)
        if self.estimator == "certainty-equivalence":
            std, var_pair = self._delta_std(U, rho, self._n_pair)
        else:
            std = torch.full_like(totals, math.nan)
        out = {"value": totals[:, 0], "constraint": totals[:, 1:], "value_std": std[:, 0],
               "constraint_std": std[:, 1:], "coverage": coverage,
               "attainable": attainable(totals, torch.stack(self._range))}
        if self.bound is not None:
            bound = self._bound(U, W, totals, std, rho, var_pair)
            if self.bound_scale != 1.0:
                bound = totals + self.bound_scale * (bound - totals)
            out.update(value_bound=bound[:, 0], constraint_bound=bound[:, 1:])
        td = TensorDict({getattr(self._tensor_keys, k): v for k, v in out.items()}, batch_size=[N])
        td.set("state_values", U)
        return td

    def _bound(self, U, W, totals, std, rho, var_pair) -> torch.Tensor:
        """``[N, C]`` the pessimistic end of each estimate (``self.bound``, :mod:`~safe_cce.prediction.functional.bounds`)."""
        st, delta = self.statistics, 1 - self.confidence
        sign = pessimistic_direction(st.num_signals, self.maximize)
        if self.bound == "delta":
            return delta_bound(totals, std, self.confidence, self.maximize)
        lo, hi = self._range
        inputs = BoundInputs(U, totals, rho, self._n_pair, (st.signal_max - st.signal_min).double(), lo, hi,
                             self.gamma, float(st.start_count.sum()) if self.initial_from_data else None,
                             self.initial, self._terminal)
        if self.bound in ("certificate", "bernstein"):
            fixed_policy_bound = certificate_bound if self.bound == "certificate" else bernstein_bound
            return fixed_policy_bound(inputs, W[..., 0], self._radius, var_pair, delta, sign)
        return robust_bound(inputs, W[..., 0], W[..., 1], st.num_states, delta, sign)

    def _delta_std(self, U: torch.Tensor, rho: torch.Tensor, n_pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """First-order standard error ``[N, C]`` of the certainty-equivalent estimates, and the
        per-pair sample variance ``[S A, N, C]`` of ``r + gamma U(s')`` it sums."""
        st, g = self.statistics, self.gamma
        N, S, C = U.shape
        # sums over successors as sparse [S A, S + 1] @ dense [S + 1, N C]: cheap for sparse and dense models
        U_t = torch.cat([U, U.new_zeros(N, 1, C)], 1).transpose(0, 1).reshape(S + 1, N * C)  # terminal = 0
        s_u = (self._count_mat @ U_t).reshape(-1, N, C)
        s_uu = (self._count_mat @ U_t ** 2).reshape(-1, N, C)
        U_c = U_t.reshape(S + 1, N, C)
        s_ru = torch.stack([self._signal_mats[c] @ U_c[:, :, c].contiguous() for c in range(C)], -1)
        sum_y = self._signal_pair[:, None] + g * s_u
        sum_y2 = self._signal_sq_pair[:, None] + 2 * g * s_ru + g * g * s_uu
        n = n_pair[:, None, None]
        var = sample_var = ((sum_y2 - sum_y ** 2 / n.clamp_min(1)) / (n - 1).clamp_min(1)).clamp_min(0)
        # one visit: no sample variance; Popoviciu's bound (range^2 / 4) keeps the error honest
        span = (st.signal_max - st.signal_min)[None] + g * (U.amax(1) - U.amin(1))  # [N, C]
        var = torch.where(n == 1, span[None] ** 2 / 4, var) * (n > 0)
        total = torch.einsum("pn,pnc->nc", rho.T ** 2, var / n.clamp_min(1))  # [N, C]
        if self.initial_from_data:  # the start distribution was estimated too
            starts = st.start_count.sum()
            mean = torch.einsum("s,nsc->nc", self.initial, U)
            total = total + torch.einsum("s,nsc->nc", self.initial, (U - mean[:, None]) ** 2) / starts
        return total.sqrt(), sample_var

    def _check_td0_coverage(self, pi: torch.Tensor, visited: torch.Tensor) -> None:
        S, A = self.statistics.num_states, self.statistics.num_actions
        state_seen = visited.reshape(S, A).any(-1)
        gap = (~visited) & state_seen.repeat_interleave(A)
        if gap.any():
            mass = (pi * gap).amax(0)
            if (mass > self.coverage_tol).any():
                p = int(mass.argmax())
                raise ValueError(
                    f"the td0 estimator needs coverage: a target policy puts probability {float(mass[p]):.3g} on "
                    f"action {p % A} in state {p // A}, which the data never take there. Use the "
                    "certainty-equivalence estimator (pessimistic on unvisited pairs) or collect covering data."
                )

    def forward(self, tensordict: TensorDictBase | torch.Tensor) -> TensorDictBase:
        """Evaluate ``theta [N, d]`` (a tensor, or a TensorDict with the ``theta`` key).

        Returns:
            the TensorDict ``[N]`` with every output key written.
        """
        if self.population is None:
            raise TypeError("this TabularEvaluator has no population: evaluate policy tables with evaluate_tables().")
        tensordict, theta = self._read_theta(tensordict)
        home = theta.device
        with torch.no_grad():
            out = self.evaluate_tables(self.policy_tables(theta.cpu()))
        for key in self.out_keys:
            tensordict.set(key, out.get(key).to(home))
        return tensordict
