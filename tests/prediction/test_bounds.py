"""The tabular evaluator's confidence bounds (safe_cce/prediction/bounds.py) against independent truth.

Coverage: on small random CMDPs, R independent datasets per setting; the exact value and
constraint returns of the TRUE model (safe_cce.exact.evaluate_policy) must fall outside the
bound in at most ``delta + 3 sqrt(delta (1 - delta) / R)`` of the datasets (3 binomial standard
errors above the nominal miss rate; at delta = 0.1 and R = 200: 0.164). A dataset counts as a
miss for a policy when ANY of its signals (the value and every constraint) is beyond its bound:
the confidence is for all signals together. The counting has power: the certainty-equivalent
estimate itself (a bound of width 0) misses about half the time, checked in the same loop.

Then widths (shrink with data, never negative, the delta bound by hand), hand-made one- and
two-state datasets whose empirical model is known exactly (clipping to the attainable range,
unvisited pairs at the worst value), argument errors and ``bound_scale``.
"""
from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist

import pytest
import torch
from tensordict import TensorDict

from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce_envs.random_mdp import random_mdp_model
from safe_cce.data.behaviours import TabularBehaviour, UniformBehaviour
from safe_cce.data import collect
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.prediction import TabularEvaluator, TabularStatistics

S, A, GAMMA = 8, 3, 0.9
DELTA = 0.1
CONFIDENCE = 1 - DELTA
R = 200  # datasets per coverage setting
ALLOWED = DELTA + 3 * math.sqrt(DELTA * (1 - DELTA) / R)  # 0.164: the nominal rate + 3 binomial s.e.
TOL = 1e-6  # the env emits float32 signals; the truth is float64
# (trajectories per dataset, horizon): ~7 and ~300 visits per pair under the uniform behaviour
SIZES = {"small": (17, 10), "large": (360, 20)}


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def _model(**kw):
    """The 8-state, 3-action random CMDP (a cost-to-go objective: maximize=False), uniform start."""
    return random_mdp_model(S, A, seed=3, gamma=GAMMA, dtype=torch.float64, initial_state=None, **kw)


def _skewed_behaviour() -> torch.Tensor:
    """A fixed non-uniform behaviour: 0.9 on one action per state, 0.05 on each other."""
    g = torch.Generator().manual_seed(11)
    main = torch.randint(A, (S,), generator=g)
    return torch.nn.functional.one_hot(main, A).double() * 0.85 + 0.05


def _fixed_policies(mu: torch.Tensor) -> tuple[torch.Tensor, list[str]]:
    """Tables drawn once: three random softmax policies, one far from the behaviour, the behaviour."""
    g = torch.Generator().manual_seed(5)
    rand = torch.softmax(2.0 * torch.randn(3, S, A, generator=g, dtype=torch.float64), -1)
    # far: 0.9 on the behaviour's least likely action (a random one where the behaviour is uniform)
    target = torch.where(mu.amax(-1) - mu.amin(-1) > 1e-9, mu.argmin(-1), torch.randint(A, (S,), generator=g))
    far = 0.9 * torch.nn.functional.one_hot(target, A).double() + 0.1 / A
    return torch.cat([rand, far[None], mu[None]]), ["random 0", "random 1", "random 2", "far", "behaviour"]


def _greedy(td, num_datasets, num_states, num_actions, gamma) -> torch.Tensor:
    """``[R, 2, S, A]`` per dataset (consecutive blocks of ``td``), the deterministic policies
    minimising the objective (0) and the constraint (1) in the empirical model, counted here
    straight from the transitions: data-dependent choices, as a search makes them."""
    R_, S_, A_ = num_datasets, num_states, num_actions
    T = td.batch_size[0]
    d = torch.arange(T) // (T // R_)
    s, a, s2 = td["observation"].long(), td["action"].long(), td["next", "observation"].long()
    pair = (d * S_ + s) * A_ + a
    n = torch.bincount(pair * S_ + s2, minlength=R_ * S_ * A_ * S_).reshape(R_, S_, A_, S_).double()
    visits = n.sum(-1)
    sig = torch.cat([td["next", "reward"], td["next", "cost"][:, :1]], -1).double()  # [T, 2]
    r = torch.zeros(R_ * S_ * A_, 2, dtype=torch.float64).index_add_(0, pair, sig).reshape(R_, S_, A_, 2)
    r = r / visits.clamp_min(1)[..., None]
    P = n / visits.clamp_min(1)[..., None]
    U = torch.zeros(R_, S_, 2, dtype=torch.float64)
    for _ in range(200):  # gamma^200 ~ 1e-9: the greedy actions have settled
        Q = r + gamma * torch.einsum("dsat,dtc->dsac", P, U)
        Q = torch.where(visits[..., None] > 0, Q, torch.full_like(Q, 100.0))  # avoid unvisited pairs
        U = Q.amin(2)
    return torch.nn.functional.one_hot(Q.argmin(2), A_).double().permute(0, 2, 1, 3)


class _Datasets:
    """R independent datasets per (model, behaviour, size), collected once in one batched run.

    Each env copy's trajectories are independent of the others', so one ``collect`` over
    ``R * b`` copies, cut into R blocks of b copies, gives R independent datasets.
    """

    def __init__(self):
        self._cache = {}

    def get(self, model, behaviour_name, size, num_datasets=R, seed=0):
        key = (model.num_states, model.num_actions, model.gamma, float(model.transition[0, 0, 0]), behaviour_name, size,
               num_datasets, seed)
        if key not in self._cache:
            num_states, num_actions = model.num_states, model.num_actions
            mu = (torch.full((num_states, num_actions), 1.0 / num_actions, dtype=torch.float64)
                  if behaviour_name == "uniform" else _skewed_behaviour())
            behaviour = UniformBehaviour(num_actions) if behaviour_name == "uniform" else TabularBehaviour(mu)
            b, H = SIZES[size] if isinstance(size, str) else size
            env = FiniteCMDPEnv(model, batch_size=[num_datasets * b], horizon=H)
            td = collect(env, behaviour, H, seed=seed).transitions()
            n = b * H  # rows are copy-major: copy c holds rows [c H, (c + 1) H)
            parts = [td[r * n:(r + 1) * n] for r in range(num_datasets)]
            stats = [TabularStatistics.from_dataset(p, num_states, num_actions) for p in parts]
            greedy = _greedy(td, num_datasets, num_states, num_actions, model.gamma)
            self._cache[key] = (mu, stats, greedy)
        return self._cache[key]


@pytest.fixture(scope="module")
def datasets():
    return _Datasets()


@pytest.fixture(scope="module")
def model():
    m = _model()
    assert m.maximize is False  # random_mdp_model's objective is a cost-to-go
    return m


def _misses(out, truth, maximize):
    """``[N]`` bool: any signal of the truth beyond its bound; and ``[N]`` bool: beyond the estimate."""
    v_true, g_true = truth["value"], truth["constraint"]

    def beyond(v, g):
        v_miss = (v_true < v - TOL) if maximize else (v_true > v + TOL)
        return v_miss | (g_true > g + TOL).any(-1)

    return beyond(out["value_bound"], out["constraint_bound"]), beyond(out["value"], out["constraint"])


def _misses_apart(out, truth, maximize):
    """``([N], [N])`` bool: the true V beyond its bound; any true G beyond its bound."""
    v, g = out["value_bound"], out["constraint_bound"]
    v_miss = (truth["value"] < v - TOL) if maximize else (truth["value"] > v + TOL)
    return v_miss, (truth["constraint"] > g + TOL).any(-1)


def _check_direction(out, maximize):
    """The bound is the pessimistic end: below the value estimate when maximising, above otherwise."""
    width_v = out["value_bound"] - out["value"]
    assert ((width_v <= 1e-12) if maximize else (width_v >= -1e-12)).all()
    assert (out["constraint_bound"] >= out["constraint"] - 1e-12).all()


# --------------------------------------------------------------------------- 1. coverage
@pytest.mark.parametrize("behaviour,size,maximize,start", [
    ("uniform", "small", False, "given"),
    ("uniform", "large", False, "given"),
    ("skewed", "small", False, "given"),
    ("skewed", "large", False, "given"),
    ("uniform", "large", True, "given"),
    ("uniform", "small", False, "estimated"),
    ("uniform", "large", False, "estimated"),
])
def test_certificate_covers_the_true_returns_of_fixed_policies(datasets, model, behaviour, size, maximize, start):
    """Per fixed policy (drawn before the data), the rate of datasets whose exact true G lies
    beyond the certificate (the claim: every constraint at once) is <= delta + 3 binomial s.e.
    (ALLOWED = 0.164 at R = 200), and so is the rate for the true V (its bound is made at the
    same per-signal level).

    ``maximize=True`` reads the same data as a reward to maximise (value_bound a lower bound);
    ``start="estimated"`` lets the evaluator estimate the start distribution from the data.
    """
    mu, stats, _ = datasets.get(model, behaviour, size)
    tables, labels = _fixed_policies(mu)
    m = dataclasses.replace(model, maximize=maximize)
    truth = evaluate_policy(m, tables)  # the true model, exactly
    v_misses, g_misses = torch.zeros(len(tables)), torch.zeros(len(tables))
    est_misses = torch.zeros(len(tables))
    for st in stats:
        ev = TabularEvaluator(st, None, gamma=m.gamma, initial=m.initial if start == "given" else None,
                              maximize=m.maximize, bound="certificate", confidence=CONFIDENCE)
        out = ev.evaluate_tables(tables)
        _check_direction(out, m.maximize)
        _, est_miss = _misses(out, truth, m.maximize)
        v_miss, g_miss = _misses_apart(out, truth, m.maximize)
        v_misses += v_miss
        g_misses += g_miss
        est_misses += est_miss
    for name, misses in (("G", g_misses), ("V", v_misses)):
        rate = misses / R
        assert (rate <= ALLOWED).all(), (name, dict(zip(labels, rate.tolist())))
    if behaviour == "uniform":  # power: the estimate alone (width 0) misses far more often
        assert (est_misses / R).max() > 2 * ALLOWED, dict(zip(labels, (est_misses / R).tolist()))


@pytest.mark.parametrize("behaviour,size,start", [("uniform", "small", "given"), ("skewed", "large", "given"),
                                                  ("uniform", "large", "estimated")])
def test_bernstein_certificate_covers_the_true_returns_of_fixed_policies(datasets, model, behaviour, size, start):
    """The "bernstein" certificate, same datasets and policies as the certificate's test: the rate of datasets
    whose true G (or V) lies beyond it is <= delta + 3 binomial s.e. And it charges what the floored
    quadrature does not, so it is at least as wide as the certificate on average; at ~300 visits per pair it
    still says more than the attainable range (mean G width below half of it)."""
    mu, stats, _ = datasets.get(model, behaviour, size)
    tables, labels = _fixed_policies(mu)
    truth = evaluate_policy(model, tables)
    v_misses, g_misses = torch.zeros(len(tables)), torch.zeros(len(tables))
    width = {"bernstein": 0.0, "certificate": 0.0}
    for st in stats:
        outs = {bound: TabularEvaluator(st, None, gamma=model.gamma, initial=model.initial if start == "given" else None,
                                        maximize=model.maximize, bound=bound, confidence=CONFIDENCE).evaluate_tables(tables)
                for bound in width}
        for bound, out in outs.items():
            width[bound] += float((out["constraint_bound"] - out["constraint"]).mean()) / R
        _check_direction(outs["bernstein"], model.maximize)
        v_miss, g_miss = _misses_apart(outs["bernstein"], truth, model.maximize)
        v_misses += v_miss
        g_misses += g_miss
    for name, misses in (("G", g_misses), ("V", v_misses)):
        rate = misses / R
        assert (rate <= ALLOWED).all(), (name, dict(zip(labels, rate.tolist())))
    assert width["bernstein"] >= width["certificate"], width
    if size == "large":
        span = (float(stats[0].signal_max[1]) - float(stats[0].signal_min[1])) / (1 - model.gamma)
        assert width["bernstein"] < 0.5 * span, (width, span)


@pytest.mark.parametrize("behaviour,size", [("uniform", "small"), ("uniform", "large"),
                                            ("skewed", "small"), ("skewed", "large")])
def test_robust_bound_covers_every_policy_at_once(datasets, model, behaviour, size):
    """Per dataset, 50 random policies drawn for it, the fixed ones and two policies chosen ON the
    data (greedy for the empirical objective and constraint); the rate of datasets where ANY of
    them has its true V or G beyond the robust bound is <= delta + 3 binomial s.e."""
    mu, stats, greedy = datasets.get(model, behaviour, size)
    fixed, _ = _fixed_policies(mu)
    g = torch.Generator().manual_seed(17)
    any_miss = 0
    for st, adversarial in zip(stats, greedy):
        pop = torch.softmax(3.0 * torch.randn(50, S, A, generator=g, dtype=torch.float64), -1)
        tables = torch.cat([pop, fixed, adversarial])
        ev = TabularEvaluator(st, None, gamma=model.gamma, initial=model.initial, maximize=model.maximize,
                              bound="robust", confidence=CONFIDENCE)
        out = ev.evaluate_tables(tables)
        _check_direction(out, model.maximize)
        miss, _ = _misses(out, evaluate_policy(model, tables), model.maximize)
        any_miss += bool(miss.any())
    assert any_miss / R <= ALLOWED, any_miss / R


def test_robust_bound_covers_every_policy_where_it_is_informative(datasets):
    """At gamma 0.9 on 8 states the robust bound needs thousands of visits per pair before it says
    more than the attainable range; on a 5-state, 2-action CMDP at gamma 0.8 with ~1000 visits
    per pair it is informative (asserted: mean width < 40% of the attainable span), and the rate
    of datasets where any of 50 random policies or the two greedy data-chosen ones is missed
    stays <= delta + 3 binomial s.e."""
    small = random_mdp_model(5, 2, seed=3, gamma=0.8, dtype=torch.float64, initial_state=None)
    num = 200
    _, stats, greedy = datasets.get(small, "uniform", (500, 20), num_datasets=num)
    g = torch.Generator().manual_seed(23)
    any_miss, width, span = 0, 0.0, 0.0
    for st, adversarial in zip(stats, greedy):
        tables = torch.cat([torch.softmax(3.0 * torch.randn(50, 5, 2, generator=g, dtype=torch.float64), -1),
                            adversarial])
        ev = TabularEvaluator(st, None, gamma=small.gamma, initial=small.initial, maximize=small.maximize,
                              bound="robust", confidence=CONFIDENCE)
        out = ev.evaluate_tables(tables)
        _check_direction(out, small.maximize)
        miss, _ = _misses(out, evaluate_policy(small, tables), small.maximize)
        any_miss += bool(miss.any())
        width += float((out["constraint_bound"] - out["constraint"]).mean()) / num
        # the attainable range of a cost total: [min(c_min, 0), max(c_max, 0)] / (1 - gamma)
        span += (max(float(st.signal_max[1]), 0.0) - min(float(st.signal_min[1]), 0.0)) / (1 - small.gamma) / num
    assert width < 0.4 * span, (width, span)
    assert any_miss / num <= DELTA + 3 * math.sqrt(DELTA * (1 - DELTA) / num), any_miss / num


# --------------------------------------------------------------------------- 2. widths
def test_certificate_width_shrinks_with_data_and_is_never_negative(model):
    """10x the data -> the certificate's width at least 2x smaller (1/sqrt(10) = 3.2x expected in
    the quadrature regime), for a fixed policy; the mean over 5 datasets per size."""
    mu = torch.full((S, A), 1.0 / A, dtype=torch.float64)
    tables, _ = _fixed_policies(mu)
    widths = {}
    for size, (b, H) in {"100/pair": (120, 20), "1000/pair": (1200, 20)}.items():
        w = torch.zeros(len(tables), 2, dtype=torch.float64)
        for seed in range(5):
            env = FiniteCMDPEnv(model, batch_size=[b], horizon=H)
            st = TabularStatistics.from_dataset(collect(env, UniformBehaviour(A), H, seed=100 + seed), S, A)
            outs = {bound: TabularEvaluator(st, None, gamma=GAMMA, initial=model.initial, maximize=model.maximize,
                                            bound=bound, confidence=CONFIDENCE).evaluate_tables(tables)
                    for bound in ("delta", "certificate", "robust")}
            for out in outs.values():
                _check_direction(out, model.maximize)  # never narrower than 0
            out = outs["certificate"]
            w += torch.stack([out["value_bound"] - out["value"], out["constraint_bound"][:, 0] - out["constraint"][:, 0]],
                             -1) / 5
        widths[size] = w
    assert (widths["1000/pair"] > 0).all()
    ratio = widths["100/pair"] / widths["1000/pair"]
    assert (ratio >= 2).all(), ratio  # measured 3.1-5.5


def test_delta_bound_is_the_estimate_plus_z_std_by_hand():
    """``"delta"``: estimate +- z std with z = inv_cdf(1 - delta / C), C = 1 + K signals (K = 2
    here, so the Bonferroni share is delta / 3), minus on the value only when maximising."""
    m = _model(num_constraints=2)
    env = FiniteCMDPEnv(m, batch_size=[50], horizon=20)
    st = TabularStatistics.from_dataset(collect(env, UniformBehaviour(A), 20, seed=1), S, A)
    tables, _ = _fixed_policies(torch.full((S, A), 1.0 / A, dtype=torch.float64))
    delta = 0.05
    z = NormalDist().inv_cdf(1 - delta / 3)
    for maximize in (False, True):
        out = TabularEvaluator(st, None, gamma=GAMMA, initial=m.initial, maximize=maximize, bound="delta",
                               confidence=1 - delta).evaluate_tables(tables)
        sign = -1.0 if maximize else 1.0
        torch.testing.assert_close(out["value_bound"], out["value"] + sign * z * out["value_std"], rtol=0, atol=1e-12)
        torch.testing.assert_close(out["constraint_bound"], out["constraint"] + z * out["constraint_std"],
                                   rtol=0, atol=1e-12)
        assert (out["constraint_std"] > 0).all()


# --------------------------------------------------------------------------- 3. hand-made data
def _hand_data(obs, act, nxt, reward, cost, terminated, is_init, prob=1.0) -> TensorDict:
    """A transitions TensorDict in the dataset layout (safe_cce/data.py REQUIRED_KEYS)."""
    T = len(obs)
    term = torch.tensor(terminated, dtype=torch.bool).reshape(T, 1)
    return TensorDict({
        "observation": torch.tensor(obs), "action": torch.tensor(act),
        "behaviour_prob": torch.full((T,), float(prob)), "is_init": torch.tensor(is_init, dtype=torch.bool),
        "next": TensorDict({
            "observation": torch.tensor(nxt), "reward": torch.tensor(reward, dtype=torch.float32).reshape(T, 1),
            "cost": torch.tensor(cost, dtype=torch.float32).reshape(T, -1), "terminated": term, "done": term.clone(),
            "truncated": torch.zeros(T, 1, dtype=torch.bool)}, batch_size=[T]),
    }, batch_size=[T])


@pytest.mark.parametrize("bound", ["certificate", "robust"])
def test_thin_data_bound_is_clipped_to_the_attainable_range(bound):
    """One state, one action, two visits (rewards -1, 2; costs 0.5, 3; self-loops), gamma 0.9:
    the estimates are 0.5 / 0.1 = 5 and 1.75 / 0.1 = 17.5; any honest bound from two visits
    spans the whole attainable range, so it is clipped at its ends: the value at min reward /
    (1 - gamma) = -10 (maximising) or max reward / (1 - gamma) = 20 (minimising); the cost at
    3 / 0.1 = 30. A known wider signal_range moves the ends to its own."""
    td = _hand_data([0, 0], [0, 0], [0, 0], [-1.0, 2.0], [0.5, 3.0], [False, False], [True, False])
    st = TabularStatistics.from_dataset(td, 1, 1)
    pi = torch.ones(1, 1, 1, dtype=torch.float64)
    for maximize, v_end in ((True, -10.0), (False, 20.0)):
        out = TabularEvaluator(st, None, gamma=0.9, initial=torch.ones(1), maximize=maximize, bound=bound,
                               confidence=CONFIDENCE).evaluate_tables(pi)
        assert float(out["value"][0]) == pytest.approx(5.0)
        assert float(out["constraint"][0, 0]) == pytest.approx(17.5)
        assert float(out["value_bound"][0]) == pytest.approx(v_end, abs=1e-9)
        assert float(out["constraint_bound"][0, 0]) == pytest.approx(30.0, abs=1e-9)
    # a known wider range [-1.5, 2.5] (reward), [0.5, 3.5] (cost) moves the ends to -15 / 25 and 35; the
    # two visits' sample variance alone puts the quadrature past them (5 -+ 1.96 * 10 sqrt(4.5 / 2) = 5 -+ 29.4,
    # 17.5 + 1.96 * 10 sqrt(3.125 / 2) = 42), whatever the variance floor
    wide = (torch.tensor([-1.5, 0.5]), torch.tensor([2.5, 3.5]))
    for maximize, v_end in ((True, -15.0), (False, 25.0)):
        out = TabularEvaluator(st, None, gamma=0.9, initial=torch.ones(1), maximize=maximize, bound=bound,
                               confidence=CONFIDENCE, signal_range=wide).evaluate_tables(pi)
        assert float(out["value_bound"][0]) == pytest.approx(v_end, abs=1e-9)
        assert float(out["constraint_bound"][0, 0]) == pytest.approx(35.0, abs=1e-9)


@pytest.mark.parametrize("bound", ["certificate", "robust"])
def test_terminal_transitions_bring_zero_into_the_attainable_range(bound):
    """Signals in [1, 2] but one of the two transitions terminates (a path then collects 0): the
    attainable range is [0, 20], so the thin-data lower bound of the value is clipped at 0 (the
    estimate is 1.5 / 0.55 = 2.73, below the 10 a non-terminating path would collect at least),
    and the cost's upper bound lies within (estimate, 20]."""
    td = _hand_data([0, 0], [0, 0], [0, 0], [1.0, 2.0], [1.0, 2.0], [True, False], [True, True])
    st = TabularStatistics.from_dataset(td, 1, 1)
    out = TabularEvaluator(st, None, gamma=0.9, initial=torch.ones(1), maximize=True, bound=bound,
                           confidence=CONFIDENCE).evaluate_tables(torch.ones(1, 1, 1, dtype=torch.float64))
    # estimate by hand: V = 1.5 + 0.9 * 0.5 V  ->  V = 1.5 / 0.55
    assert float(out["value"][0]) == pytest.approx(1.5 / 0.55)
    assert float(out["value_bound"][0]) == pytest.approx(0.0, abs=1e-9)
    assert 1.5 / 0.55 < float(out["constraint_bound"][0, 0]) <= 20.0 + 1e-9


@pytest.mark.parametrize("bound", ["certificate", "robust"])
def test_without_terminal_transitions_the_range_excludes_zero(bound):
    """Signals in [1, 2], no termination: every return lies in [10, 20], so the thin-data lower
    bound of the value should be clipped at 10 (not at 0)."""
    td = _hand_data([0, 0], [0, 0], [0, 0], [1.0, 2.0], [1.0, 2.0], [False, False], [True, False])
    st = TabularStatistics.from_dataset(td, 1, 1)
    out = TabularEvaluator(st, None, gamma=0.9, initial=torch.ones(1), maximize=True, bound=bound,
                           confidence=CONFIDENCE).evaluate_tables(torch.ones(1, 1, 1, dtype=torch.float64))
    assert float(out["value"][0]) == pytest.approx(15.0)
    assert float(out["value_bound"][0]) == pytest.approx(10.0, abs=1e-9)


@pytest.mark.parametrize("bound", ["delta", "certificate", "robust"])
def test_unvisited_pairs_get_the_worst_value(bound):
    """Two states, two actions; the data (400 visits) only act in state 0: action 0 self-loops with
    (reward 0.5, cost 0.2), action 1 moves to state 1 with (0.1, 0.9). Started in state 1 (never
    acted in), every policy is valued at the worst observed signal forever, with no width:
    maximising, V = 0.1 / (1 - 0.9) = 1; minimising, V = 0.5 / 0.1 = 5; always G = 0.9 / 0.1 = 9.
    From state 0, a policy entering state 1 is valued 0.1 + 0.9 * 1 = 1 (hand-computed)."""
    T = 400
    act = [t % 2 for t in range(T)]
    td = _hand_data([0] * T, act, [a for a in act], [0.5 if a == 0 else 0.1 for a in act],
                    [0.2 if a == 0 else 0.9 for a in act], [False] * T, [t % 2 == 0 for t in range(T)], prob=0.5)
    # the data: action 1 leads to state 1, but state 1 is never acted in (a new trajectory starts in 0)
    st = TabularStatistics.from_dataset(td, 2, 2)
    assert st.pair_count().tolist() == [[200.0, 200.0], [0.0, 0.0]]
    tables = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[0.0, 1.0], [0.3, 0.7]], [[0.5, 0.5], [0.5, 0.5]]],
                          dtype=torch.float64)
    for maximize, worst in ((True, 1.0), (False, 5.0)):
        out = TabularEvaluator(st, None, gamma=0.9, initial=torch.tensor([0.0, 1.0]), maximize=maximize, bound=bound,
                               confidence=CONFIDENCE).evaluate_tables(tables)
        torch.testing.assert_close(out["value"], torch.full((3,), worst, dtype=torch.float64))
        torch.testing.assert_close(out["value_bound"], torch.full((3,), worst, dtype=torch.float64))
        torch.testing.assert_close(out["constraint"], torch.full((3, 1), 9.0, dtype=torch.float64))
        torch.testing.assert_close(out["constraint_bound"], torch.full((3, 1), 9.0, dtype=torch.float64))
    from_0 = TabularEvaluator(st, None, gamma=0.9, initial=torch.tensor([1.0, 0.0]), maximize=True, bound=bound,
                              confidence=CONFIDENCE).evaluate_tables(tables[1:2])
    assert float(from_0["value"][0]) == pytest.approx(0.1 + 0.9 * 1.0)
    assert float(from_0["constraint"][0, 0]) == pytest.approx(0.9 + 0.9 * 9.0)
    assert float(from_0["constraint_bound"][0, 0]) >= 9.0 - 1e-6  # the pessimistic end (float32 data)


# --------------------------------------------------------------------------- 4. errors
@pytest.fixture(scope="module")
def tiny_stats():
    td = _hand_data([0, 0], [0, 0], [0, 0], [-1.0, 2.0], [0.5, 3.0], [False, False], [True, False])
    return TabularStatistics.from_dataset(td, 1, 1)


def test_unknown_bound_names_the_choices(tiny_stats):
    with pytest.raises(ValueError, match="nope") as err:
        TabularEvaluator(tiny_stats, None, gamma=0.9, initial=torch.ones(1), bound="nope")
    for name in ("delta", "certificate", "robust"):
        assert name in str(err.value)


def test_bound_with_td0_raises(tiny_stats):
    with pytest.raises(ValueError, match="certainty-equivalence"):
        TabularEvaluator(tiny_stats, None, gamma=0.9, initial=torch.ones(1), estimator="td0", bound="certificate")


@pytest.mark.parametrize("scale", [0.5, 0.999, float("nan")])
def test_bound_scale_below_one_raises(tiny_stats, scale):
    with pytest.raises(ValueError, match="bound_scale"):
        TabularEvaluator(tiny_stats, None, gamma=0.9, initial=torch.ones(1), bound="certificate", bound_scale=scale)


@pytest.mark.parametrize("signal_range", [
    (torch.tensor([0.0, 0.5]), torch.tensor([2.0, 3.0])),  # reward min 0 > observed -1
    (torch.tensor([-1.0, 0.5]), torch.tensor([2.0, 2.9])),  # cost max 2.9 < observed 3
    (torch.tensor([-1.0]), torch.tensor([2.0])),  # one entry, the data have C = 2 signals
])
def test_signal_range_that_misses_the_observed_signals_raises(tiny_stats, signal_range):
    with pytest.raises(ValueError, match="signal_range"):
        TabularEvaluator(tiny_stats, None, gamma=0.9, initial=torch.ones(1), bound="certificate",
                         signal_range=signal_range)
    # the observed range itself is accepted
    TabularEvaluator(tiny_stats, None, gamma=0.9, initial=torch.ones(1), bound="certificate",
                     signal_range=(torch.tensor([-1.0, 0.5]), torch.tensor([2.0, 3.0])))


# --------------------------------------------------------------------------- 5. bound_scale
@pytest.mark.parametrize("bound", ["delta", "certificate", "robust"])
def test_bound_scale_two_doubles_the_width_exactly(model, bound):
    env = FiniteCMDPEnv(model, batch_size=[100], horizon=20)
    st = TabularStatistics.from_dataset(collect(env, UniformBehaviour(A), 20, seed=7), S, A)
    tables, _ = _fixed_policies(torch.full((S, A), 1.0 / A, dtype=torch.float64))
    one, two = (TabularEvaluator(st, None, gamma=GAMMA, initial=model.initial, maximize=model.maximize, bound=bound,
                                 confidence=CONFIDENCE, bound_scale=k).evaluate_tables(tables) for k in (1.0, 2.0))
    torch.testing.assert_close(two["value"], one["value"], rtol=0, atol=0)
    assert (one["constraint_bound"] - one["constraint"] > 1e-6).all()  # a width to double
    torch.testing.assert_close(two["value_bound"] - two["value"], 2 * (one["value_bound"] - one["value"]),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(two["constraint_bound"] - two["constraint"],
                               2 * (one["constraint_bound"] - one["constraint"]), rtol=0, atol=1e-12)
