"""A data-scarce tabular CMDP benchmark in the style of COptiDICE's tabular experiment.

Lee et al. (COptiDICE, ICLR 2022) follow the random-MDP benchmark of Laroche et al. (SPIBB,
ICML 2019): random CMDPs with 50 states and 4 actions, sparse random transitions, one goal,
one cost, gamma 0.95, and a feasible behaviour policy close to the optimum that is nearly
deterministic, so that a small dataset says little about the actions it rarely takes. This
module draws such CMDPs from a seed (:func:`scarce_cmdp_model`), a threshold at which the
constraint binds (:func:`scarce_threshold`), the behaviour policy (:func:`scarce_behaviour`),
the benchmark env (:class:`ScarceCMDP`); its datasets come from
:func:`safe_cce.figures.scarce_cmdp.collect_scarce_dataset` (the data layer sits above ``envs``).
"""
from __future__ import annotations

import math
from functools import cached_property
from typing import Sequence

import torch

from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.model import CMDPModel
from safe_cce.utils.seeding import make_generator
from safe_cce.cmdp.solvers import solve_cmdp_lp, value_iteration

__all__ = ["ScarceCMDP", "scarce_cmdp_model", "scarce_goal", "scarce_threshold", "scarce_behaviour",
           "BINDING", "FLOOR", "TARGET_SHARE", "SLACK", "MAIN_SHARE"]

# The benchmark's design numbers (defaults of the functions below).
BINDING = 0.9  # the LP optimum at alpha is this share of the unconstrained optimum
# Every action keeps at least FLOOR in the behaviour policy. Not more, because on these sparse-goal
# CMDPs a wrong action delays the next goal visit: a floor of 0.02 per action (8% of each row spread
# uniformly) alone costs about 11% of V* even without a constraint, so V_b / V* = 0.88 is out of
# reach; with 0.01 the construction fails for 11 of seeds 0-99; with 0.005 it holds for all 100.
FLOOR = 0.005
TARGET_SHARE = 0.88  # V_b / V* of the behaviour policy
SLACK = 0.05  # the behaviour's G is at most (1 - SLACK) * alpha
MAIN_SHARE = 0.82  # every behaviour row puts at least this much on one action


def _reach_probability(P: torch.Tensor, gamma: float, tol: float = 1e-12) -> torch.Tensor:
    """``[S]``: for every candidate goal g, ``max_pi E[gamma^T_g]`` from state 0 (T_g: first visit to g).

    One value iteration for all goals at once: ``V_g(s) = max_a sum_s' P(s'|s,a) (1[s'=g] +
    gamma 1[s'!=g] V_g(s'))``, shape ``[g, s]``.
    """
    S = P.shape[0]
    eye = torch.eye(S, dtype=P.dtype)
    V = torch.zeros(S, S, dtype=P.dtype)
    for _ in range(10_000):  # converges geometrically at rate gamma: ~600 backups for 1e-12
        new = torch.einsum("sat,gt->gsa", P, eye + gamma * V * (1 - eye)).amax(-1)
        done = (new - V).abs().max().item() <= tol
        V = new
        if done:
            break
    return V[:, 0]


def _draw(seed: int, num_states: int, num_actions: int, num_successors: int, gamma: float):
    """The model's tensors (float64) and its goal state; see :func:`scarce_cmdp_model`."""
    S, A, k = int(num_states), int(num_actions), int(num_successors)
    if S < 2 or A < 1 or not 1 <= k <= S:
        raise ValueError(f"need num_states >= 2, num_actions >= 1 and 1 <= num_successors <= num_states; "
                         f"got {S}, {A}, {k}.")
    if not 0.0 < float(gamma) < 1.0:
        raise ValueError(f"gamma must lie in (0, 1), got {gamma}.")
    g = make_generator(int(seed))
    f64 = torch.float64
    # k distinct successors per (s, a): the first k of a random permutation of the states
    succ = torch.rand(S, A, S, generator=g, dtype=f64).argsort(-1)[..., :k]
    # Dirichlet(1, ..., 1) = normalised Exp(1) draws (torch's Dirichlet takes no generator)
    w = torch.empty(S, A, k, dtype=f64).exponential_(generator=g)
    P = torch.zeros(S, A, S, dtype=f64).scatter_(-1, succ, w / w.sum(-1, keepdim=True))
    cost = torch.rand(S, A, generator=g, dtype=f64)
    # The goal is the state hardest to reach from the start (SPIBB picks a hard goal too), so the
    # reward-greedy route is long and every decision along it matters.
    reach = _reach_probability(P, float(gamma))
    reach[0] = math.inf
    goal = int(reach.argmin())
    # A resetting goal: its actions move as the start state's do, so a trajectory of 50 steps
    # keeps collecting informative transitions instead of sitting in an absorbing state.
    P[goal] = P[0]
    reward = P[:, :, goal].clone()  # 1 on reaching the goal, as an expectation over s'
    initial = torch.zeros(S, dtype=f64)
    initial[0] = 1.0
    return P, reward, cost, initial, goal


def scarce_cmdp_model(
    seed: int = 0,
    num_states: int = 50,
    num_actions: int = 4,
    num_successors: int = 4,
    gamma: float = 0.95,
    dtype: torch.dtype = torch.float64,
) -> CMDPModel:
    """Draw the random CMDP of the data-scarce benchmark (reward maximised, one cost).

    From one local ``torch.Generator(seed)``, in this order: each ``(s, a)`` moves to
    ``num_successors`` distinct states (a random permutation's first entries, self-loops
    allowed) with Dirichlet(1) probabilities; one cost per ``(s, a)``, uniform on ``[0, 1]``.
    The goal is the state ``g != 0`` with the lowest optimal discounted reach probability
    ``max_pi E[gamma^T_g]`` from state 0 (the hardest to reach). The reward is 1 on reaching the
    goal, held as its expectation ``R(s, a) = P(g | s, a)`` (in ``[0, 1]``), and the goal resets:
    its actions move like the start state's (``P(. | g, a) = P(. | 0, a)``), so a return counts
    the discounted visits to the goal and ``V`` lies in ``[0, 1 / (1 - gamma)]``. Start state 0.

    Args:
        seed: seed of the generator that draws the model.
        num_states: ``S`` (COptiDICE / SPIBB: 50).
        num_actions: ``A`` (4).
        num_successors: nonzeros per transition row (4).
        gamma: discount factor (0.95).
        dtype: floating dtype of the returned tensors (drawn in float64).

    Returns:
        A :class:`~safe_cce.model.CMDPModel` with ``K = 1`` and ``maximize=True``.

    Examples:
        >>> m = scarce_cmdp_model(seed=1, num_states=12, num_actions=3)
        >>> m.transition.shape, int((m.transition[5, 2] > 0).sum()), m.maximize
        (torch.Size([12, 3, 12]), 4, True)
    """
    P, reward, cost, initial, _ = _draw(seed, num_states, num_actions, num_successors, gamma)
    return CMDPModel(P, reward, cost.unsqueeze(-1), initial, gamma, maximize=True).to(dtype=dtype)


def scarce_goal(seed: int = 0, num_states: int = 50, num_actions: int = 4, num_successors: int = 4,
                gamma: float = 0.95) -> int:
    """The goal state of :func:`scarce_cmdp_model` with the same arguments.

    Examples:
        >>> g = scarce_goal(seed=1, num_states=12, num_actions=3)
        >>> m = scarce_cmdp_model(seed=1, num_states=12, num_actions=3)
        >>> bool((m.reward == m.transition[:, :, g]).all())
        True
    """
    return _draw(seed, num_states, num_actions, num_successors, gamma)[4]


def _f64(model: CMDPModel) -> CMDPModel:
    if model.num_constraints != 1 or not model.maximize:
        raise ValueError("the scarce benchmark's helpers need a maximised objective and one cost (K = 1).")
    return model.to(device="cpu", dtype=torch.float64)


def _lp_value(model: CMDPModel, alpha: float) -> float:
    return solve_cmdp_lp(model, [alpha]).value


def scarce_threshold(model: CMDPModel, *, binding: float = BINDING, iterations: int = 30) -> float:
    """The threshold ``alpha`` at which the LP optimum is ``binding`` times the unconstrained one.

    ``V*(alpha)`` (the LP optimum) is continuous, concave and non-decreasing in ``alpha``, from
    ``V*(G_min)`` at the least attainable cost ``G_min`` to the unconstrained optimum ``V_u`` at
    the cost ``G_u`` of the unconstrained optimal policy, so bisection on ``[G_min, G_u]`` finds the
    least ``alpha`` with ``V*(alpha) >= binding * V_u``. The constraint binds by construction
    (``V*`` is ``1 - binding`` below ``V_u``) and ``alpha > G_min`` leaves feasible policies with
    margin. The result is rounded to float32, the precision of ``env.thresholds``, so that an env
    rebuilt from its config uses the very same number.

    Args:
        model: a CMDP with a maximised objective and one cost (e.g. :func:`scarce_cmdp_model`).
        binding: target ``V*(alpha) / V_u``, in ``(V*(G_min) / V_u, 1)``.
        iterations: bisection steps (30: the bracket shrinks below 1e-9 of its width).

    Returns:
        ``alpha`` as a Python float.

    Raises:
        ValueError: when even the least-cost policy reaches ``binding`` of the optimum (the
            constraint cannot bind that much), or ``binding`` is not in ``(0, 1)``.

    Examples:
        >>> m = scarce_cmdp_model(seed=1, num_states=12, num_actions=3)
        >>> a = scarce_threshold(m)
        >>> round(solve_cmdp_lp(m, [a]).value / solve_cmdp_lp(m, None).value, 3)
        0.9
    """
    if not 0.0 < binding < 1.0:
        raise ValueError(f"binding must lie in (0, 1), got {binding}.")
    m = _f64(model)
    free = solve_cmdp_lp(m, None)
    target = binding * free.value
    lo = float(value_iteration(m, m.cost[..., 0], maximize=False).value)  # G_min
    hi = float(free.constraint[0])  # G_u
    if _lp_value(m, lo) >= target:
        raise ValueError(f"the least-cost policy already reaches {binding} of the unconstrained optimum: "
                         "no threshold makes the constraint bind that much; lower binding.")
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if _lp_value(m, mid) >= target:
            hi = mid
        else:
            lo = mid
    # round up to the next float32, so the rounded threshold still reaches the target
    up = torch.tensor(hi, dtype=torch.float32)
    if float(up) < hi:
        up = torch.nextafter(up, torch.tensor(math.inf, dtype=torch.float32))
    return float(up)


def _soft(model: CMDPModel, eps: float) -> CMDPModel:
    """The CMDP whose action ``a`` means "play ``(1 - eps) 1[a] + eps / A``" in ``model``.

    Its deterministic policies are exactly the eps-soft policies of ``model``, with the same
    values and costs, so its LP optimum is the best policy that keeps every action at
    ``eps / A`` or more.
    """
    mix = lambda t: (1 - eps) * t + eps * t.mean(1, keepdim=True)  # noqa: E731
    return CMDPModel(mix(model.transition), mix(model.reward), mix(model.cost), model.initial, model.gamma)


def _cost_q(model: CMDPModel, policy: torch.Tensor) -> torch.Tensor:
    """``[S, A]`` cost action-values ``Q_c^pi`` of ``policy`` in ``model``."""
    U = evaluate_policy(model, policy)["state_constraint"][..., 0]
    return model.cost[..., 0] + model.gamma * model.transition @ U


def _near_deterministic(model: CMDPModel, threshold: float, top: float) -> torch.Tensor | None:
    """The best policy of ``model`` with ``G <= threshold`` whose rows put ``top`` or more on one action.

    An LP optimum with one constraint randomises in at most one state. Each visited state whose
    row is spread thinner than ``top`` gets a linear constraint ``rho(s, a*) >= top sum_a rho(s, a)``
    on the occupation measure, written as one more cost column (``top 1[s] - 1[s, a*]``, threshold
    0) so that :func:`~safe_cce.solvers.solve_cmdp_lp` solves it; ``a*`` is the row's most probable
    action, or its next one when that makes the LP infeasible. The LP is re-solved until no
    visited row is spread (each round fixes one more state; a few rounds in practice). States the
    policy never visits get their first action (they change no value).

    Returns:
        ``[S, A]`` float64 policy, or None when the threshold cannot be met.
    """
    S, A = model.num_states, model.num_actions
    extra: list[torch.Tensor] = []
    fixed = torch.zeros(S, dtype=torch.bool)
    for _ in range(S + 1):
        cost = torch.cat([model.cost, *extra], dim=-1) if extra else model.cost
        lp = solve_cmdp_lp(CMDPModel(model.transition, model.reward, cost, model.initial, model.gamma),
                           [threshold] + [0.0] * len(extra))
        if not lp.feasible:
            return None
        policy, visited = lp.policy, lp.occupation.sum(-1) > 1e-12
        # a constrained row meets top only to the LP's tolerance: it is lifted below, not constrained again
        spread = visited & ~fixed & (policy.amax(-1) < top - 1e-9)
        if not spread.any():
            break
        s = int(spread.nonzero()[0])
        for a in policy[s].argsort(descending=True)[:2].tolist():
            col = torch.zeros(S, A, 1, dtype=torch.float64)
            col[s] = top
            col[s, a] -= 1.0
            trial = torch.cat([model.cost, *extra, col], dim=-1)
            if solve_cmdp_lp(CMDPModel(model.transition, model.reward, trial, model.initial, model.gamma),
                             [threshold] + [0.0] * (len(extra) + 1)).feasible:
                extra.append(col)
                fixed[s] = True
                break
        else:
            return None
    # Lift rows short of top by solver tolerance to exactly top on their main action (others scaled
    # down); the caller re-evaluates G exactly, so this cannot hide a violation.
    main = policy.argmax(-1)
    peak = policy.amax(-1)
    scale = ((1 - top) / (1 - peak).clamp_min(1e-12)).clamp(max=1.0)
    lifted = policy * scale[:, None]
    lifted = lifted.scatter(-1, main[:, None], torch.maximum(peak, torch.full_like(peak, top))[:, None])
    policy = torch.where((peak < top)[:, None], lifted, policy)
    first = torch.nn.functional.one_hot(torch.zeros(S, dtype=torch.long), A).to(policy)
    return torch.where(visited[:, None], policy, first)

def scarce_behaviour(
    model: CMDPModel,
    alpha: float,
    *,
    target_share: float = TARGET_SHARE,
    floor: float = FLOOR,
    slack: float = SLACK,
    main_share: float = MAIN_SHARE,
    iterations: int = 40,
) -> torch.Tensor:
    """A feasible, nearly deterministic behaviour policy worth ``target_share`` of the LP optimum.

    Every row keeps ``floor`` on each action and ``main_share`` or more on one action; the exact
    ``G_b <= (1 - slack) alpha`` and ``V_b / V* = target_share`` (to bisection accuracy), where
    ``V*`` is the LP optimum at ``alpha``. Built in three steps, all exact and deterministic:

    1. **Base.** Let ``eps = A * floor``. For thresholds ``t = (1 - slack) alpha``, then 1% of
       ``alpha`` lower each time, take the best policy of the eps-soft CMDP (action ``a`` plays
       ``(1 - eps) 1[a] + eps / A``, so its policies are exactly those that keep the floor) with
       ``G <= t`` whose rows put ``top`` or more on one action (``top`` leaves ``main_share`` after
       the floor): Altman's LP, plus one linear occupation constraint for each state the LP would
       otherwise randomise in (see :func:`_near_deterministic`). ``pi_0 = (1 - eps) base + eps / A``
       is kept if its exact ``G <= (1 - slack) alpha`` and ``V / V* >= target_share`` and its
       degraded end (step 2 at ``w = w_max``) is below the target.
    2. **Degrade.** ``pi_w = (1 - eps - w) base + w C + eps / A``, where ``C`` is greedy for the
       cost action-values ``Q_c^{pi_0}`` in the states whose base row is one-hot (elsewhere
       ``C = base``). Moving mass to ``argmin_a Q_c^{pi_0}`` never raises ``G`` (again the
       performance difference lemma), and it costs value; ``w <= w_max`` keeps ``main_share``.
    3. **Bisection** on ``w in [0, w_max]`` for ``V(pi_w) / V* = target_share`` (``V`` is
       continuous in ``w``).

    Args:
        model: a CMDP with a maximised objective, non-negative rewards and one cost.
        alpha: the constraint threshold.
        target_share: ``V_b / V*`` to reach (default 0.88).
        floor: the least probability of every action (default 0.005, see :data:`FLOOR`).
        slack: ``G_b <= (1 - slack) * alpha`` (default 0.05).
        main_share: least probability of each row's main action (default 0.82).
        iterations: bisection steps on ``w``.

    Returns:
        ``[S, A]`` float64 policy table.

    Raises:
        ValueError: no base in the scan reaches ``target_share`` under these settings.

    Examples:
        >>> m = scarce_cmdp_model(seed=1)
        >>> a = scarce_threshold(m)
        >>> mu = scarce_behaviour(m, a)
        >>> ev = evaluate_policy(m, mu)
        >>> round(ev["value"].item() / solve_cmdp_lp(m, [a]).value, 4), ev["constraint"].item() <= 0.95 * a
        (0.88, True)
        >>> bool(mu.min() >= 0.005 - 1e-12), bool(mu.amax(-1).min() >= 0.82 - 1e-9)
        (True, True)
    """
    m = _f64(model)
    S, A = m.num_states, m.num_actions
    if (m.reward < 0).any():
        raise ValueError("the share V_b / V* needs non-negative rewards.")
    eps = A * float(floor)
    top = (main_share - floor) / (1 - eps)  # a base row with this much on one action keeps main_share
    if not 0 <= eps < 1 or not 1 / A <= top <= 1:
        raise ValueError(f"floor {floor} and main_share {main_share} are incompatible with {A} actions.")
    w_max = (1 - eps) * (1 - top)  # one-hot base rows keep main_share at w = w_max
    v_star = _lp_value(m, float(alpha))
    if not math.isfinite(v_star) or v_star <= 0:
        raise ValueError(f"the LP at alpha = {alpha} is infeasible or worth nothing (V* = {v_star}).")
    limit = (1 - slack) * float(alpha)
    soft = _soft(m, eps)
    uniform = torch.full((S, A), 1.0 / A, dtype=torch.float64)
    share = lambda pi: evaluate_policy(m, pi)["value"].item() / v_star  # noqa: E731
    best = -math.inf
    for step in range(int(100 * (1 - slack)) + 1):
        base = _near_deterministic(soft, limit - 0.01 * step * float(alpha), top)
        if base is None:
            break  # tighter thresholds are infeasible too
        pi0 = (1 - eps) * base + eps * uniform
        ev0 = evaluate_policy(m, pi0)
        if ev0["constraint"].item() > limit:
            continue
        best = max(best, ev0["value"].item() / v_star)
        if ev0["value"].item() / v_star < target_share:
            continue
        one_hot = base.amax(-1) > 1 - 1e-9
        greedy = torch.nn.functional.one_hot(_cost_q(m, pi0).argmin(-1), A).double()
        cheap = torch.where(one_hot[:, None], greedy, base)

        def mix(w: float, base=base, cheap=cheap) -> torch.Tensor:
            return (1 - eps - w) * base + w * cheap + eps * uniform

        if share(mix(w_max)) > target_share:
            continue  # this base cannot be degraded enough: try a tighter threshold
        lo, hi = 0.0, w_max
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            if share(mix(mid)) > target_share:
                lo = mid
            else:
                hi = mid
        return mix(0.5 * (lo + hi))
    raise ValueError(f"no behaviour policy found: the best feasible base reaches {best:.3f} of V* "
                     f"(target {target_share}) with floor {floor} and slack {slack}.")


class ScarceCMDP(FiniteCMDPEnv):
    """The data-scarce benchmark as an env: :func:`scarce_cmdp_model` with its threshold and behaviour.

    ``seed`` draws the model (and, unless ``env_seed`` is given, seeds the env's sampling
    generator). The threshold defaults to :func:`scarce_threshold` of the model (the LP optimum
    90% of the unconstrained one); ``env.behaviour_table`` is :func:`scarce_behaviour` at the
    env's threshold, computed on first use (a few hundred milliseconds) and kept. Datasets of
    ``n`` trajectories of 50 steps: :func:`safe_cce.figures.scarce_cmdp.collect_scarce_dataset`.

    Args:
        num_states, num_actions, num_successors, gamma, seed: as in :func:`scarce_cmdp_model`
            (defaults 50, 4, 4, 0.95, 0).
        alpha: constraint threshold; None (default) takes :func:`scarce_threshold`. The config
            records the value used, so ``envs.make(env.config)`` rebuilds the same env without
            solving for it again.
        horizon: steps before ``truncated`` (default 50, the benchmark's trajectory length).
        batch_size, one_hot, device: as in :class:`~safe_cce_envs.finite.FiniteCMDPEnv`.
        env_seed: seed of the sampling generator; defaults to ``seed``.

    Examples:
        >>> env = ScarceCMDP(seed=1, batch_size=(2,))
        >>> env.rollout(3)["next", "cost"].shape, env.behaviour_table.shape
        (torch.Size([2, 3, 1]), torch.Size([50, 4]))
    """

    def __init__(
        self,
        num_states: int = 50,
        num_actions: int = 4,
        *,
        num_successors: int = 4,
        gamma: float = 0.95,
        seed: int = 0,
        alpha: float | Sequence[float] | None = None,
        horizon: int = 50,
        batch_size: Sequence[int] = (),
        one_hot: bool = False,
        device: torch.device | str | None = None,
        env_seed: int | None = None,
    ) -> None:
        model = scarce_cmdp_model(seed, num_states, num_actions, num_successors, gamma)
        if alpha is None:
            alpha = scarce_threshold(model)
        super().__init__(model, thresholds=alpha, horizon=horizon, batch_size=batch_size,
                         one_hot=one_hot, device=device, seed=seed if env_seed is None else env_seed)
        self.config = {
            "name": "scarce_cmdp", "num_states": num_states, "num_actions": num_actions,
            "num_successors": num_successors, "gamma": gamma, "seed": seed, "alpha": self.thresholds.tolist(),
            "horizon": horizon, "batch_size": list(batch_size), "one_hot": one_hot, "env_seed": env_seed,
        }

    @cached_property
    def behaviour_table(self) -> torch.Tensor:
        """``[S, A]`` float64: the benchmark's behaviour policy (:func:`scarce_behaviour` at ``env.thresholds``)."""
        # from the float32 threshold the env holds, so a rebuilt env gets the very same table
        return scarce_behaviour(self.model, float(self.thresholds[0]))

    @cached_property
    def goal(self) -> int:
        """The goal state (see :func:`scarce_cmdp_model`)."""
        c = self.config
        return scarce_goal(c["seed"], c["num_states"], c["num_actions"], c["num_successors"], c["gamma"])
