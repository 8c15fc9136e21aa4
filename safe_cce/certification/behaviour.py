"""The behaviour policy as the data record it, and a policy family anchored to it where data are thin.

:func:`behaviour_table` reads the tabular behaviour policy back from the recorded
``behaviour_prob`` of each taken action; :class:`BehaviourAnchoredPopulation` is the search
space of safe policy improvement with baseline bootstrapping (SPIBB, Laroche, Trichelair and
Tachet des Combes, ICML 2019, their Pi_b-SPIBB): in each state, the actions taken fewer than
``min_count`` times keep exactly the behaviour's probability, and only the well-visited ones
share the rest by a softmax of the parameters. With little data the family is (nearly) the
behaviour policy alone; with plenty it is the whole softmax family.

``rare="drop"`` takes the corner of their Pi_<=b-SPIBB family (a rare pair's probability at most
the behaviour's) where every rare pair gets 0 in a state with a well-visited action. A pair the
evaluating data never visit is valued at the worst signal forever, so the behaviour's own small
probabilities on rare actions cost a certificate more than anything else does: on the data-scarce
benchmark at 1000 trajectories they put the behaviour's held-out estimate of G 0.15-0.31 above its
truth, and dropping them brings the estimate to within 0.04 of it (the bound still covers).
"""
from __future__ import annotations

import math

import torch

from safe_cce.modules.policies import PolicyPopulation
from safe_cce.utils.registry import ANCHOR_RARE

__all__ = ["behaviour_table", "behaviour_start", "behaviour_parameters", "reproduces_behaviour",
           "BehaviourAnchoredPopulation", "default_anchor_count", "RARE_PAIRS", "THETA0_IS_BEHAVIOUR",
           "OWN_START_IS_BEHAVIOUR", "LINEAR_BEHAVIOUR", "solve_linear_behaviour"]

# the largest |log pi(a_t|s_t) - log mu_t| at which parameters count as the behaviour: float32 rounding of the
# same probabilities computed twice (by the collector's actor and again here), far below any real difference
REPRODUCE_TOLERANCE = 1e-5
# how behaviour_parameters found the behaviour when theta0 is it
THETA0_IS_BEHAVIOUR = "theta0, which reproduces the data's behaviour probabilities"
# found by solving the linear softmax for the recorded probabilities (no theta0 needed)
LINEAR_BEHAVIOUR = "the linear softmax the data's behaviour probabilities solve for"
# the same, when no theta0 was given and the family's own start (a ProbabilisticActor's parameters) was tried
OWN_START_IS_BEHAVIOUR = "the policy's own parameters (no theta0 given), which reproduce the data's behaviour probabilities"

# what the anchored family does with a rare pair: the behaviour's probability, 0, or searched below it
RARE_PAIRS = ANCHOR_RARE


def default_anchor_count(num_pairs: int, num_signals: int, confidence: float) -> int:
    """The visits from which a pair is free: the fewest whose certificate Hoeffding radius is below 1.

    Below it the radius (:func:`~safe_cce.prediction.functional.bounds.certificate_radius`) covers the
    signal's whole range: at that level the data say nothing of the pair, so the search keeps
    the behaviour there.

    Examples:
        >>> default_anchor_count(200, 2, 0.99)  # log(2 * 200 * 1 / (0.25 * 0.01)) / 2 = 5.99
        6
    """
    from safe_cce.prediction.functional.bounds import HOEFFDING_SHARE

    log_term = math.log(2 * num_pairs * max(num_signals - 1, 1) / (HOEFFDING_SHARE * (1 - confidence)))
    return int(math.floor(log_term / 2)) + 1


def behaviour_table(statistics) -> torch.Tensor:
    """``[S, A]`` float64 the behaviour policy the data record.

    Pairs the data visit carry their recorded probability ``mu(a|s)`` (the mean over visits,
    identical for a stationary behaviour); in a visited state the mass the behaviour put on
    actions never taken is spread evenly over them; states never visited get the uniform policy.

    Args:
        statistics: :class:`~safe_cce.prediction.statistics.TabularStatistics` of the data.
    """
    st = statistics
    S, A = st.num_states, st.num_actions
    n = st.pair_count().reshape(-1)
    # inv_mu sums 1/mu over visits: n / sum(1/mu) is mu itself when every visit records the same value
    inv = st.pair_sum(st.inv_mu)
    mu = torch.where(n > 0, n / inv.clamp_min(1e-300), torch.zeros_like(n)).reshape(S, A)
    seen = n.reshape(S, A) > 0
    rest = (1 - mu.sum(-1, keepdim=True)).clamp_min(0)
    unseen = (~seen).sum(-1, keepdim=True)
    table = torch.where(seen, mu, rest / unseen.clamp_min(1))
    table = torch.where(seen.any(-1, keepdim=True), table, torch.full_like(table, 1.0 / A))
    return table / table.sum(-1, keepdim=True)


def behaviour_start(behaviour: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``[A S]`` the tabular softmax parameters of a behaviour table ``[S, A]`` (theta reads as ``[A, S]``),
    in ``dtype`` (the search's float32 by default)."""
    return behaviour.clamp_min(1e-12).log().T.reshape(-1).to(dtype)


def reproduces_behaviour(population: PolicyPopulation, data, theta: torch.Tensor,
                         tolerance: float = REPRODUCE_TOLERANCE) -> bool:
    """Whether ``theta`` gives every taken action the probability the data record for it.

    Args:
        population: the policy family.
        data: transitions ``[T]`` with ``observation``, ``action`` and ``behaviour_prob``.
        theta: ``[d]`` one member's parameters.
        tolerance: the largest ``|log pi_theta(a_t|s_t) - log behaviour_prob_t|`` allowed.

    Examples:
        >>> from tensordict import TensorDict
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> pop = SoftmaxPopulation(OneHotFeatures(2), 2)
        >>> td = TensorDict({"observation": torch.tensor([0, 1]), "action": torch.tensor([1, 0]),
        ...                  "behaviour_prob": torch.tensor([0.5, 0.5])}, [2])
        >>> reproduces_behaviour(pop, td, torch.zeros(4)), reproduces_behaviour(pop, td, torch.arange(4.0))
        (True, False)
    """
    if "behaviour_prob" not in data.keys() or data.batch_size[0] == 0:
        return False
    theta = population.check_theta(torch.as_tensor(theta, dtype=torch.float32))
    with torch.no_grad():
        log_pi = population.log_probs_of_actions(theta, population.preprocess(data.get("observation")),
                                                 data.get("action").reshape(-1))[0].double()
    log_mu = data.get("behaviour_prob").reshape(-1).double().log()
    return bool(((log_pi - log_mu).abs() <= tolerance).all())


def behaviour_parameters(population: PolicyPopulation, data, theta0: torch.Tensor | None = None,
                         num_states: int | None = None) -> tuple[torch.Tensor | None, str | None]:
    """Parameters of ``population`` that are the behaviour policy the data record, where the data show it.

    ``theta0`` when it gives every taken action its recorded probability (the data were collected
    with it: the network a collector ran, or the parameters a user started the search from); else,
    for the tabular softmax (one-hot state features over ``num_states`` indices), the table the data
    record (:func:`behaviour_table`) as logits, when it reproduces every recorded probability (a
    stationary behaviour); else, for a linear softmax over other features, the parameters the
    recorded probabilities solve for (:func:`solve_linear_behaviour`). Each is checked on every
    transition (:func:`reproduces_behaviour`): a
    fallback is only what the data vouch for.

    Args:
        population: the policy family.
        data: transitions ``[T]`` in the library's layout.
        theta0: ``[d]`` parameters to try first.
        num_states: the env's state count, for the tabular softmax.

    Returns:
        ``(theta [d], how)`` (``how`` says which), or ``(None, None)`` when neither is the behaviour
        (or the data record no probabilities).

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data import TabularBehaviour, collect
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> pop = SoftmaxPopulation(OneHotFeatures(2), 2)
        >>> table = torch.tensor([[0.8, 0.2], [0.5, 0.5]])
        >>> env = envs.make("random_mdp", num_states=2, num_actions=2, batch_size=[8])
        >>> data = collect(env, TabularBehaviour(table), 20, seed=0).transitions()
        >>> theta, how = behaviour_parameters(pop, data, torch.zeros(4), num_states=2)
        >>> how, pop.probs_table(theta[None], 2)[0].round(decimals=4)
        ('the behaviour table the data record', tensor([[0.8000, 0.2000],
                [0.5000, 0.5000]]))
    """
    from safe_cce.modules.features import OneHotFeatures
    from safe_cce.modules.policies import SoftmaxPopulation
    from safe_cce.prediction.statistics import TabularStatistics

    if "behaviour_prob" not in data.keys():
        return None, None
    if theta0 is not None and reproduces_behaviour(population, data, theta0):
        return torch.as_tensor(theta0, dtype=torch.float32).reshape(-1).clone(), THETA0_IS_BEHAVIOUR
    if (num_states is not None and type(population) is SoftmaxPopulation
            and isinstance(population.features, OneHotFeatures) and population.feature_dim == num_states):
        stats = TabularStatistics.from_dataset(data, num_states, population.num_actions)
        # logits tau log mu; an action the behaviour never takes gets a finite, negligible logit
        table = behaviour_table(stats)
        theta = population.temperature * behaviour_start(table)
        if reproduces_behaviour(population, data, theta):
            counts = stats.pair_count()
            unseen = int((counts.sum(-1) == 0).sum())
            # a visited state with two or more actions never taken: the mass the behaviour left there is spread
            # evenly over them, a guess as much as the uniform rows (one such action gets exactly what is left)
            # (FrozenLake8x8-v1, 40,000 frames: 2 such states)
            untaken = counts == 0
            left = (table * untaken).sum(-1)
            guessed = (counts.sum(-1) > 0) & (untaken.sum(-1) >= 2) & (left > 1e-9)
            partly = int(guessed.sum())
            if unseen == 0 and partly == 0:
                return theta, "the behaviour table the data record"
            # where the data never went the table can only guess (uniform): on Taxi-v4 with 1,000 frames that
            # guess was worth V -24 to -30 against the behaviour's -10.3
            where = [f"uniform in the {unseen} of {num_states} states the data never visit"] if unseen else []
            if partly:
                where.append(f"in {partly} visited state{'s' * (partly > 1)} spread evenly over the actions never taken")
            return theta, (f"the behaviour table the data record ({'; '.join(where)}: pass theta0= or fallback= your "
                           "behaviour's parameters to keep it there)")
    if type(population) is SoftmaxPopulation and not isinstance(population.features, OneHotFeatures):
        theta, F = _solve_linear(population, data)
        if theta is not None and reproduces_behaviour(population, data, theta):
            rank, dim = int(torch.linalg.matrix_rank(F)), int(F.shape[1])  # the span of the rows it was solved on
            if rank == dim:
                return theta, LINEAR_BEHAVIOUR
            # the minimum-norm solve puts 0 along the directions the data's features never take: on FrozenLake-v1
            # with one-hot float observations and 2,000 frames in 3 of 16 states, that guess (uniform elsewhere) was
            # worth V 0.022 against the behaviour's 0.070
            return theta, (f"{LINEAR_BEHAVIOUR} (the data's features span {rank} of their {dim} directions: along "
                           "the others, where the data never went, it is a guess at 0: pass theta0= or fallback= your "
                           "behaviour's parameters to keep it there)")
    return None, None


def solve_linear_behaviour(population, data, *, max_rows: int = 20000, iterations: int = 50) -> torch.Tensor | None:
    """The linear softmax parameters whose probabilities of the taken actions are the recorded ones, or None.

    Solves ``log pi_theta(a_t|s_t) = log mu_t`` over (at most ``max_rows``, spread over) the transitions by
    Gauss-Newton with a halving step, in float64, from the uniform policy: when the behaviour is a member
    of the family the residual is zero there, and the minimum-norm steps (the softmax is invariant
    to a shift shared by every action) converge to it quadratically. Whether the result is the
    behaviour on every transition is for :func:`reproduces_behaviour` to say.

    Args:
        population: a :class:`~safe_cce.modules.policies.SoftmaxPopulation` over state features.
        data: transitions ``[T]`` with ``observation``, ``action`` and ``behaviour_prob``.

    Returns:
        ``[d]`` float32 parameters, or None when the fit does not reach a zero residual.

    Examples:
        >>> from tensordict import TensorDict
        >>> from safe_cce.modules.features import PolynomialFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> pop = SoftmaxPopulation(PolynomialFeatures(1, low=[-1.0], high=[1.0]), 2)
        >>> obs = torch.linspace(-1, 1, 50)[:, None]
        >>> true = torch.tensor([0.0, 2.0, 0.5, -1.0])
        >>> act = torch.arange(50) % 2
        >>> mu = pop.log_probs_of_actions(true[None], pop.preprocess(obs), act)[0].exp()
        >>> theta = solve_linear_behaviour(pop, TensorDict(observation=obs, action=act, behaviour_prob=mu, batch_size=[50]))
        >>> reproduces_behaviour(pop, TensorDict(observation=obs, action=act, behaviour_prob=mu, batch_size=[50]), theta)
        True
    """
    return _solve_linear(population, data, max_rows=max_rows, iterations=iterations)[0]


def _solve_linear(population, data, *, max_rows: int = 20000,
                  iterations: int = 50) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """:func:`solve_linear_behaviour`'s parameters and the ``[n, F]`` float64 state features of the rows it
    solved on (None, None when there are too few rows)."""
    d = population.param_dim
    n = min(int(data.batch_size[0]), int(max_rows), 20_000_000 // max(d, 1))  # the Jacobian [n, d] within ~160 MB
    if n < 2 * d:
        return None, None  # too few rows (or too many parameters) to pin the parameters down
    pick = torch.linspace(0, int(data.batch_size[0]) - 1, n).round().long()  # spread over the data, not its head
    with torch.no_grad():
        F = population.preprocess(data.get("observation")[pick]).double().reshape(n, -1)
        a = data.get("action").reshape(-1)[pick].long()
        y = data.get("behaviour_prob").reshape(-1)[pick].double().log()
        A, tau = population.num_actions, float(population.temperature)
        rows = torch.arange(n)

        def residual(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            log_pi = torch.log_softmax(F @ w.T / tau, -1)
            return log_pi[rows, a] - y, log_pi

        one_hot = torch.nn.functional.one_hot(a, A).double()
        w = torch.zeros(A, F.shape[1], dtype=torch.float64)
        r, log_pi = residual(w)
        for _ in range(iterations):
            if float(r.abs().max()) < 1e-10:
                break
            grad = (one_hot - log_pi.exp()) / tau  # [n, A]: d log pi(a_t) / d logits
            J = (grad[:, :, None] * F[:, None, :]).reshape(n, -1)
            step = torch.linalg.lstsq(J, -r[:, None], driver="gelsd").solution.reshape(A, -1)
            size = 1.0
            while size > 1e-4:  # halve until the squared residual falls (Gauss-Newton may overshoot far away)
                trial, trial_log_pi = residual(w + size * step)
                if float((trial ** 2).sum()) < float((r ** 2).sum()):
                    w, r, log_pi = w + size * step, trial, trial_log_pi
                    break
                size /= 2
            else:
                break  # no step helps: the float32 rounding of the recorded probabilities, or no member fits
        if not bool(torch.isfinite(w).all()) or float(r.abs().max()) > 1e-6:
            return None, F
    return w.reshape(-1).float(), F


class BehaviourAnchoredPopulation(PolicyPopulation):
    """A policy family that keeps the behaviour's probabilities where the data are thin (Pi_b-SPIBB).

    ``pi(a|s) = mu(a|s)`` for the anchored pairs (fewer than ``min_count`` visits), and
    ``pi(a|s) = (1 - sum_anchored mu(.|s)) softmax_free(theta)(a|s)`` over the free ones; a
    state without a free action follows the behaviour. With ``rare="drop"`` the anchored pairs
    of a state with a free action get 0 and the free ones share all the mass.

    Args:
        base: the family whose softmax the free actions use (its ``param_dim`` is this one's).
        behaviour: ``[S, A]`` the behaviour table (:func:`behaviour_table`).
        counts: ``[S, A]`` visits of each pair in the data the search uses.
        min_count: the visits a pair needs to be free (SPIBB's ``N_wedge``).
        rare: ``"keep"`` the behaviour's probability on anchored pairs (Pi_b-SPIBB) or ``"drop"``
            them where the state has a free action (the pessimistic corner of Pi_<=b-SPIBB).

    Examples:
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> base = SoftmaxPopulation(OneHotFeatures(2), 2)
        >>> mu = torch.tensor([[0.9, 0.1], [0.5, 0.5]], dtype=torch.float64)
        >>> pop = BehaviourAnchoredPopulation(base, mu, torch.tensor([[30., 1.], [30., 30.]]), min_count=10)
        >>> pop.log_probs(torch.zeros(1, 4), torch.arange(2)).exp()[0]
        tensor([[0.9000, 0.1000],
                [0.5000, 0.5000]], dtype=torch.float64)
        >>> drop = BehaviourAnchoredPopulation(base, mu, torch.tensor([[30., 1.], [30., 30.]]), 10, rare="drop")
        >>> drop.probs_table(torch.zeros(1, 4), 2)[0].round(decimals=4)
        tensor([[1.0000, 0.0000],
                [0.5000, 0.5000]], dtype=torch.float64)
    """

    def __init__(self, base: PolicyPopulation, behaviour: torch.Tensor, counts: torch.Tensor,
                 min_count: float, rare: str = "keep") -> None:
        super().__init__(base.num_actions, base.temperature)
        behaviour = torch.as_tensor(behaviour, dtype=torch.float64)
        counts = torch.as_tensor(counts, dtype=torch.float64)
        if behaviour.dim() != 2 or behaviour.shape[1] != base.num_actions or counts.shape != behaviour.shape:
            raise ValueError(f"behaviour and counts must both be [S, A = {base.num_actions}]; got "
                             f"{tuple(behaviour.shape)} and {tuple(counts.shape)}.")
        if not min_count >= 0:
            raise ValueError(f"min_count must be >= 0, got {min_count}.")
        if rare not in RARE_PAIRS:
            raise ValueError(f"rare must be one of {RARE_PAIRS}, got {rare!r}.")
        self.base, self.param_dim, self.min_count, self.rare = base, base.param_dim, float(min_count), rare
        self.register_buffer("behaviour", behaviour)
        self.register_buffer("free", counts >= self.min_count)

    @property
    def num_free(self) -> int:
        """How many pairs the parameters control."""
        return int(self.free.sum())

    def log_probs(self, theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """``[N, *B, A]`` log-probabilities on state indices ``obs`` ``[*B]``."""
        theta = self.check_theta(theta)
        s = obs.long()
        base = self.base.log_probs(theta, obs).double()  # [N, *B, A]
        free, mu = self.free[s], self.behaviour[s]  # [*B, A]
        if self.rare == "keep":
            rare = mu.expand_as(base)
        elif self.rare == "drop":
            rare = torch.zeros_like(base)
        else:  # at most mu: the parameter of a rare pair, read as a log-probability, caps it
            rare = torch.minimum(mu, self.base.logits_from(theta, self.base.preprocess(obs)).double().exp())
        free_mass = 1 - (rare * ~free).sum(-1, keepdim=True)
        soft = torch.softmax(base.masked_fill(~free, -torch.inf), -1).nan_to_num(0.0)
        pi = torch.where(free, free_mass * soft, rare)
        pi = torch.where(free.any(-1, keepdim=True), pi, mu)
        return pi.clamp_min(1e-300).log()

    def log_probs_from(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        return self.log_probs(theta, inputs)

    def probs_table(self, theta: torch.Tensor, num_states: int) -> torch.Tensor:
        """``[N, S, A]`` the members' probabilities on every state."""
        return self.log_probs(theta, torch.arange(num_states)).exp()
