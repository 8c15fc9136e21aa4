"""Off-policy evaluators: TensorDict modules from policy parameters theta [N, d] to V and G.

:class:`OffPolicyEvaluator` holds one behaviour dataset (with its features computed once),
a policy population and a linear value feature map phi. Called on ``theta [N, d]`` it
computes the importance ratios of all N target policies on all T transitions in one call,
runs ETD or PTD for the reward and every cost in one pass, and returns
``V^beta ~ E_beta[phi(s)]^T x`` and ``G_k^beta ~ E_beta[phi(s)]^T y_k``.
"""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
import dataclasses

from safe_cce.data.dataset import BehaviourDataset, DatasetError, validate_transitions
from safe_cce.data.layout import segment_starts
from safe_cce.data.keys import DatasetKeys
from safe_cce.utils.seeding import make_generator
from safe_cce.modules.features import StateFeatures
from safe_cce.modules.policies import PolicyPopulation
from safe_cce.prediction.functional.emphatic import emphatic_lstd, emphatic_td
from safe_cce.prediction.functional.lstdq import trajectory_draws
from safe_cce.prediction.statistics import as_transitions, states_for
from safe_cce.prediction.functional.bounds import attainable, value_range
from safe_cce.prediction.keys import KeyedEvaluator
from safe_cce.utils.registry import OFF_POLICY_METHODS
from safe_cce.prediction.functional.perturbed import perturbed_lstd, perturbed_td

__all__ = ["OffPolicyEvaluator", "METHODS"]

METHODS = OFF_POLICY_METHODS  # the registry's names (safe_cce.utils.registry)


class OffPolicyEvaluator(KeyedEvaluator):
    """Batched off-policy evaluation of a population of target policies from one dataset.

    The paper's PREDICT step (Algorithm 1, line 6): ETD(lambda) or perturbed TD with linear
    features, for the reward and all K constraint costs at once, for all N parameter
    vectors at once. ``"etd"`` and ``"ptd"`` are the incremental recursions; ``"etd-lstd"``
    and ``"ptd-lstd"`` their closed-form fixed points (much faster, the default).

    Args:
        dataset: a :class:`~safe_cce.data.dataset.BehaviourDataset`, the TorchRL dataset class
            (``torchrl.data.datasets.load_dataset("safe_cce:...")``), any TorchRL replay buffer
            holding the transitions in time order, or a transitions TensorDict ``[T]``.
        population: the target policy family (``theta [N, population.param_dim]``).
        features: the value feature map phi(s) of dimension m.
        gamma: discount factor.
        initial_features: ``[m]`` = E_beta[phi(s_0)], the start distribution's mean feature.
            Default: the mean of phi over the dataset's trajectory starts (``is_init``).
        method: one of ``"etd"``, ``"etd-lstd"``, ``"ptd"``, ``"ptd-lstd"``.
        lam: ETD's lambda (paper: 0.1).
        pt: PTD's perturbation in (0, 1).
        step_size: step size (float or schedule ``t -> float``) of the incremental methods.
        ridge: Tikhonov term added to the closed-form systems.
        chunk_size: time chunk of closed-form ETD (bounds memory).
        dtype: computation dtype (float64 default: the linear solves are ill-conditioned).
        coverage_tol: the largest target probability allowed on an action the behaviour
            policy never takes in a visited state.
        dataset_keys: where a dataset with other key names keeps each entry
            (:class:`~safe_cce.data.keys.DatasetKeys`; default: the library's names).

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data.dataset import collect
        >>> from safe_cce.data.torchrl_dataset import make_behaviour
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> env = envs.make("chain_walk")
        >>> ds = collect(envs.make("chain_walk", batch_size=[4]), make_behaviour("uniform", env), 100, seed=0)
        >>> pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
        >>> ev = OffPolicyEvaluator(ds, pop, OneHotFeatures(env.num_states), gamma=env.gamma)
        >>> out = ev(torch.zeros(64, pop.param_dim))  # 64 (here equal) policies at once
        >>> out.batch_size, out["value"].shape, out["constraint"].shape
        (torch.Size([64]), torch.Size([64]), torch.Size([64, 1]))
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        theta: str = "theta"
        value: str = "value"
        constraint: str = "constraint"
        ess: str = "ess"
        max_ratio: str = "max_ratio"
        weights: str = "weights"
        attainable: str = "attainable"

    def __init__(
        self,
        dataset: BehaviourDataset | TensorDictBase,
        population: PolicyPopulation,
        features: StateFeatures,
        *,
        gamma: float,
        initial_features: torch.Tensor | None = None,
        method: Literal["etd", "etd-lstd", "ptd", "ptd-lstd"] = "etd-lstd",
        lam: float = 0.1,
        pt: float = 0.1,
        step_size=0.01,
        ridge: float = 0.0,
        chunk_size: int | None = None,
        dtype: torch.dtype = torch.float64,
        coverage_tol: float = 1e-6,
        dataset_keys: DatasetKeys | None = None,
    ) -> None:
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0 <= gamma < 1:
            raise ValueError(f"gamma must be a discount in [0, 1), got {gamma!r}.")
        td = as_transitions(dataset, dataset_keys)
        validate_transitions(td, num_actions=population.num_actions)
        self.population, self.method, self.gamma = population, method, float(gamma)
        self.lam, self.pt, self.step_size, self.ridge, self.chunk_size = lam, pt, step_size, ridge, chunk_size
        self.dtype, self.coverage_tol = dtype, coverage_tol
        self._init_keys()

        obs, next_obs = td.get("observation"), td.get(("next", "observation"))
        phi = features.features(states_for(features, obs)).to(dtype)  # one-hot rows, for index features: indices
        if phi.dim() != 2:
            raise ValueError(f"features must map T observations to [T, m]; got {tuple(phi.shape)}.")
        # a terminal next state has value 0, whatever its features say
        alive = (~td.get(("next", "terminated")).reshape(-1, 1)).to(dtype)
        next_phi = features.features(states_for(features, next_obs)).to(dtype) * alive
        if initial_features is None:  # true starts only: a batch cut is no sample of the start distribution
            starts = td.get("is_init").reshape(-1)
            if not starts.any():
                raise DatasetError("the data mark no trajectory start (is_init): pass initial_features=[m], "
                                   "E_beta[phi(s_0)] of the start distribution, or record starts (InitTracker).")
            initial_features = phi[starts].mean(0)
        initial_features = torch.as_tensor(initial_features, dtype=dtype)
        if initial_features.shape != (phi.shape[1],):
            raise ValueError(
                f"initial_features must be [m] = [{phi.shape[1]}] (E_beta[phi(s)] of the value features); "
                f"got {tuple(initial_features.shape)}."
            )
        # Features that are zero on every transition carry no data: their weights are left at 0
        # (the minimum-norm solution) and the systems shrink to the visited part, which for
        # one-hot features on a sparsely visited env is far smaller and well posed.
        active = (phi != 0).any(0) | (next_phi != 0).any(0)
        self.num_features = phi.shape[1]
        self.register_buffer("active", active.nonzero().squeeze(-1))
        phi, next_phi = phi[:, self.active], next_phi[:, self.active]
        signals = torch.cat([td.get(("next", "reward")), td.get(("next", "cost"))], dim=-1).to(dtype)
        self.num_constraints = signals.shape[1] - 1
        self.register_buffer("phi", phi)
        self.register_buffer("next_phi", next_phi)
        self.register_buffer("signals", signals)
        # the totals the data allow: a linear-TD fixed point outside them is an artefact of the
        # features or the importance weights, never a policy's value (Issue 20: CartPole V = 126.7 > 20)
        lo, hi = value_range(signals.amin(0), signals.amax(0), self.gamma,
                             terminal=bool(td.get(("next", "terminated")).any()))
        self.register_buffer("attainable_range", torch.stack([lo, hi]).to(dtype))
        self.register_buffer("initial_features", initial_features)
        # the traces restart at every segment: a trajectory start or a cut (data that resume mid-trajectory)
        self.register_buffer("starts", segment_starts(td))
        self.register_buffer("actions", td.get("action").long())
        self.register_buffer("log_mu", td.get("behaviour_prob").to(dtype).log())
        self.register_buffer("policy_inputs", population.preprocess(states_for(population, obs)))
        if "behaviour_probs" in td.keys():
            uncovered = td.get("behaviour_probs") <= 0
            self.register_buffer("uncovered", uncovered if uncovered.any() else None)
        else:
            self.uncovered = None

    @property
    def num_trajectories(self) -> int:
        return int(self.starts.sum())

    @property
    def num_transitions(self) -> int:
        return self.phi.shape[0]

    def importance_ratios(self, theta: torch.Tensor) -> torch.Tensor:
        """eta ``[N, T]`` = pi_theta_n(a_t|s_t) / mu(a_t|s_t); checks behaviour coverage."""
        if self.uncovered is None:  # every action covered: only the taken ones' probabilities are needed
            log_pi_a = self.population.log_probs_of_actions(theta, self.policy_inputs, self.actions)
            return (log_pi_a.to(self.dtype) - self.log_mu).exp()
        log_pi = self.population.log_probs_from(theta, self.policy_inputs)  # [N, T, A], population dtype
        mass = (log_pi.exp() * self.uncovered).amax(dim=(0, 2))
        if (mass > self.coverage_tol).any():
            t = int((mass > self.coverage_tol).nonzero()[0])
            a = int(self.uncovered[t].nonzero()[0])
            raise ValueError(
                f"a target policy puts probability {mass[t].item():.3g} on action {a} at transition {t}, "
                "where the behaviour policy never takes it (mu = 0): its value cannot be estimated from "
                "this data. Collect with a behaviour policy that covers every action."
            )
        # gather before casting: the full [N, T, A] table in float64 can be hundreds of MB
        log_pi_a = log_pi.gather(-1, self.actions.expand(log_pi.shape[0], -1).unsqueeze(-1)).squeeze(-1)
        return (log_pi_a.to(self.dtype) - self.log_mu).exp()

    def solve_weights(self, eta: torch.Tensor) -> torch.Tensor:
        """The linear weights ``[N, m, 1 + K]`` (reward, then each cost) for importance ratios ``eta``."""
        return self._solve(self.phi, self.next_phi, self.signals, eta, self.starts)

    def _solve(self, phi, next_phi, signals, eta, starts) -> torch.Tensor:
        args = (phi, next_phi, signals, eta, self.gamma)
        if self.method == "etd-lstd":
            kw = {} if self.chunk_size is None else {"chunk_size": self.chunk_size}
            return emphatic_lstd(*args, lam=self.lam, ridge=self.ridge, starts=starts, **kw)
        if self.method == "etd":
            return emphatic_td(*args, lam=self.lam, step_size=self.step_size, starts=starts)
        if self.method == "ptd-lstd":
            return perturbed_lstd(*args, pt=self.pt, ridge=self.ridge)
        return perturbed_td(*args, pt=self.pt, step_size=self.step_size, starts=starts)

    def bootstrap(
        self, theta: torch.Tensor, *, replicates: int = 20, seed: int | torch.Generator = 0
    ) -> TensorDict:
        """Trajectory bootstrap of the estimates: how much they would move on another dataset.

        Each replicate redraws the dataset's trajectories with replacement (same count, each
        kept whole and in order) and re-estimates every policy; the spread of the replicates
        (e.g. their std) is the estimate's sampling error, which a safety margin on the
        constraints must exceed to make exact feasibility likely.

        Args:
            theta: ``[N, d]`` policies.
            replicates: number of resampled datasets B.
            seed: an int seed or a ``torch.Generator`` for the redraws.

        Returns:
            TensorDict ``[B, N]`` with ``"value"`` and ``"constraint"`` ``[B, N, K]``.

        Examples:
            >>> import safe_cce_envs as envs
            >>> from safe_cce.data.dataset import collect
            >>> from safe_cce.data.torchrl_dataset import make_behaviour
            >>> from safe_cce.modules.features import OneHotFeatures
            >>> from safe_cce.modules.policies import SoftmaxPopulation
            >>> env = envs.make("chain_walk")
            >>> ds = collect(envs.make("chain_walk", batch_size=[4]), make_behaviour("uniform", env), 100, seed=0)
            >>> pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
            >>> ev = OffPolicyEvaluator(ds, pop, OneHotFeatures(env.num_states), gamma=env.gamma)
            >>> boot = ev.bootstrap(torch.zeros(3, pop.param_dim), replicates=20)
            >>> boot["constraint"].shape, boot["constraint"].std(0).shape  # [B, N, K]; the std [N, K]
            (torch.Size([20, 3, 1]), torch.Size([3, 1]))
        """
        g = make_generator(seed)
        theta = self.population.check_theta(theta).to(self.phi.device)
        first = self.starts.nonzero().squeeze(-1)
        draws = trajectory_draws(len(first), replicates, g)  # the draws LSTDQEvaluator.bootstrap makes too
        lengths = torch.diff(first, append=torch.tensor([self.num_transitions], device=first.device))
        values, constraints = [], []
        with torch.no_grad():
            eta = self.importance_ratios(theta)
            for pick in draws.to(first.device):  # one dataset per replicate; all N policies at once inside
                n = lengths[pick]
                # positions first[pick] + 0..len-1, trajectory after trajectory
                offsets = torch.repeat_interleave(first[pick] - (torch.cumsum(n, 0) - n), n)
                idx = torch.arange(int(n.sum()), device=first.device) + offsets
                w = self._solve(self.phi[idx], self.next_phi[idx], self.signals[idx], eta[:, idx], self.starts[idx])
                est = torch.einsum("m,nmc->nc", self.initial_features[self.active], w)
                values.append(est[:, 0])
                constraints.append(est[:, 1:])
        return TensorDict(value=torch.stack(values), constraint=torch.stack(constraints),
                          batch_size=[int(replicates), theta.shape[0]])

    def forward(self, tensordict: TensorDictBase | torch.Tensor) -> TensorDictBase:
        """Evaluate ``theta [N, d]`` (a tensor, or a TensorDict with the ``theta`` key; see :meth:`set_keys`).

        Returns:
            TensorDict ``[N]`` with ``"value"`` [N], ``"constraint"`` [N, K], ``"ess"`` [N]
            (importance-weight effective sample size as a fraction of T, in (0, 1]),
            ``"max_ratio"`` [N], ``"weights"`` [N, m, 1 + K] and ``"attainable"`` [N] (bool:
            every estimate within the range the data's signals allow, ``[min, max] / (1 - gamma)``;
            a candidate outside it is never feasible nor elite in CEM); with a TensorDict input
            the entries are written into it.
        """
        tensordict, theta = self._read_theta(tensordict)
        home = theta.device
        theta = theta.to(self.phi.device)
        with torch.no_grad():
            eta = self.importance_ratios(theta)
            active_weights = self.solve_weights(eta)
            estimate = torch.einsum("m,nmc->nc", self.initial_features[self.active], active_weights)
            weights = active_weights.new_zeros(active_weights.shape[0], self.num_features, active_weights.shape[2])
            weights[:, self.active] = active_weights
            ess = eta.sum(-1) ** 2 / (eta.pow(2).sum(-1) * eta.shape[-1])
        keys = self._tensor_keys
        tensordict.set(keys.value, estimate[:, 0].to(home))
        tensordict.set(keys.constraint, estimate[:, 1:].to(home))
        tensordict.set(keys.ess, ess.to(home))
        tensordict.set(keys.max_ratio, eta.amax(-1).to(home))
        tensordict.set(keys.weights, weights.to(home))
        tensordict.set(keys.attainable, attainable(estimate, self.attainable_range).to(home))
        return tensordict
