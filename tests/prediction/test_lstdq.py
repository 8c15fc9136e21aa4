"""LSTDQEvaluator and the lstdq kernel against independent truth: the count-based model solved
directly, a hand-computed two-state case, the closed-form fixed point with linear features."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from safe_cce.data.dataset import DatasetError
from safe_cce.modules.features import OneHotFeatures, PolynomialFeatures, StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import LSTDQEvaluator, TabularEvaluator
from safe_cce.prediction.functional.lstdq import lstdq, trajectory_draws, trajectory_ids

F64 = torch.float64


def transitions(obs, action, next_obs, reward, cost, terminated, is_init, truncated=None, prob=None):
    """A transitions TensorDict [T] in the library's layout from plain lists."""
    T = len(action)
    terminated = torch.as_tensor(terminated).reshape(T, 1)
    truncated = torch.zeros_like(terminated) if truncated is None else torch.as_tensor(truncated).reshape(T, 1)
    data = {
        "observation": torch.as_tensor(obs), "action": torch.as_tensor(action),
        "is_init": torch.as_tensor(is_init), "behaviour_prob": torch.full((T,), 0.5) if prob is None else prob,
        "next": {"observation": torch.as_tensor(next_obs), "reward": torch.as_tensor(reward, dtype=torch.float32).reshape(T, 1),
                 "cost": torch.as_tensor(cost, dtype=torch.float32).reshape(T, -1), "terminated": terminated,
                 "truncated": truncated, "done": terminated | truncated},
    }
    return TensorDict(data, batch_size=[T])


def random_cmdp_data(S=4, A=2, episodes=300, seed=0, p_end=0.15, horizon=30):
    """Uniform-behaviour episodes of a random CMDP (noisy signals; terminal with prob p_end; truncated at horizon)."""
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(S, A, S, generator=g) ** 3
    P = P / P.sum(-1, keepdim=True)
    r_mean, c_mean = torch.rand(S, A, generator=g), torch.rand(S, A, generator=g)
    rows = {k: [] for k in ("obs", "action", "next_obs", "reward", "cost", "terminated", "truncated", "is_init")}
    for _ in range(episodes):
        s = int(torch.randint(S, (1,), generator=g))
        for t in range(horizon):
            a = int(torch.randint(A, (1,), generator=g))
            s2 = int(torch.multinomial(P[s, a], 1, generator=g))
            end = bool(torch.rand(1, generator=g) < p_end)
            rows["obs"].append(s), rows["action"].append(a), rows["next_obs"].append(s2)
            rows["reward"].append(float(r_mean[s, a] + 0.3 * torch.randn(1, generator=g)))
            rows["cost"].append([float(c_mean[s, a] + 0.3 * torch.randn(1, generator=g)), float(s2 == 0)])
            rows["terminated"].append(end), rows["truncated"].append(t == horizon - 1 and not end)
            rows["is_init"].append(t == 0)
            if end:
                break
            s = s2
    td = transitions(rows["obs"], rows["action"], rows["next_obs"], rows["reward"], rows["cost"], rows["terminated"],
                     rows["is_init"], rows["truncated"], prob=torch.full((len(rows["action"]),), 1.0 / A))
    return td


def empirical_model_values(td, pi, S, A, gamma):
    """V and G of policy tables pi [N, S, A] in the count-based model, by a direct linear solve."""
    s, a, s2 = td["observation"], td["action"], td[("next", "observation")]
    alive = ~td[("next", "terminated")].reshape(-1)
    sig = torch.cat([td[("next", "reward")], td[("next", "cost")]], -1).double()
    n = torch.zeros(S, A, dtype=F64).index_put_((s, a), torch.ones(len(s), dtype=F64), accumulate=True)
    P = torch.zeros(S, A, S, dtype=F64).index_put_((s[alive], a[alive], s2[alive]), torch.ones(int(alive.sum()), dtype=F64),
                                                   accumulate=True) / n[..., None]
    R = torch.zeros(S, A, sig.shape[1], dtype=F64).index_put_((s, a), sig, accumulate=True) / n[..., None]
    P_pi = torch.einsum("nsa,sat->nst", pi, P)
    r_pi = torch.einsum("nsa,sac->nsc", pi, R)
    V = torch.linalg.solve(torch.eye(S, dtype=F64) - gamma * P_pi, r_pi)
    start = torch.bincount(s[td["is_init"]], minlength=S).double()
    return torch.einsum("s,nsc->nc", start / start.sum(), V)


def test_tabular_features_give_the_empirical_model_exactly():
    S, A, gamma = 4, 2, 0.9
    td = random_cmdp_data(S, A)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = torch.randn(5, pop.param_dim, generator=torch.Generator().manual_seed(1), dtype=F64)
    ev = LSTDQEvaluator(td, pop, OneHotFeatures(S), gamma=gamma, ridge=0.0)
    out = ev(theta)
    truth = empirical_model_values(td, pop.probs_table(theta, S).double(), S, A, gamma)
    torch.testing.assert_close(out["value"], truth[:, 0], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out["constraint"], truth[:, 1:], rtol=1e-9, atol=1e-9)
    tab = TabularEvaluator(td, pop, gamma=gamma, num_states=S)(theta)
    torch.testing.assert_close(out["value"], tab["value"], rtol=1e-9, atol=1e-9)
    assert out["attainable"].all()
    # the default ridge (by construction) moves it by far less than its own standard error
    dflt = LSTDQEvaluator(td, pop, OneHotFeatures(S), gamma=gamma)(theta)
    assert ((dflt["value"] - truth[:, 0]).abs() < 0.1 * dflt["value_std"]).all()
    # and the trajectory-bootstrap std agrees with the tabular delta method to the bootstrap's accuracy
    assert ((out["value_std"] / tab["value_std"] - 1).abs() < 0.25).all()


def test_one_hot_state_rows_are_read_as_the_indices_they_encode():
    """GymEnv writes a Discrete state one-hot ([T, S] rows): an evaluator over OneHotFeatures(S) (and a tabular
    softmax) reads them as the indices they encode, giving the index data's estimates exactly (before, the
    features made [T, S, S] and the call failed); a network written for the rows keeps getting the rows."""
    from safe_cce.modules.policies import NeuralPopulation
    from safe_cce.prediction import OffPolicyEvaluator

    S, A, gamma = 4, 2, 0.9
    td = random_cmdp_data(S, A)
    rows = td.clone()
    rows["observation"] = torch.nn.functional.one_hot(td["observation"], S)
    rows["next", "observation"] = torch.nn.functional.one_hot(td["next", "observation"], S)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(2))
    for make in (lambda d: LSTDQEvaluator(d, pop, OneHotFeatures(S), gamma=gamma),
                 lambda d: LSTDQEvaluator(d, pop, OneHotFeatures(S), gamma=gamma, correction="doubly_robust"),
                 lambda d: OffPolicyEvaluator(d, pop, OneHotFeatures(S), gamma=gamma, method="etd-lstd")):
        a, b = make(td)(theta), make(rows)(theta)
        torch.testing.assert_close(b["value"], a["value"], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(b["constraint"], a["constraint"], rtol=1e-12, atol=1e-12)
    # a network that reads the one-hot rows, with index value features: each gets what it reads
    net = NeuralPopulation(torch.nn.Linear(S, A), A)
    out = LSTDQEvaluator(rows, net, OneHotFeatures(S), gamma=gamma)(torch.zeros(1, net.param_dim))
    uniform = LSTDQEvaluator(td, pop, OneHotFeatures(S), gamma=gamma)(torch.zeros(1, pop.param_dim))
    torch.testing.assert_close(out["value"], uniform["value"], rtol=1e-9, atol=1e-9)  # zero weights: uniform too
    bad = rows.clone()
    bad["observation"][5] = 1
    with pytest.raises(DatasetError, match="'observation' of shape .* row 5 is \\[1, 1, 1, 1\\]"):
        LSTDQEvaluator(bad, pop, OneHotFeatures(S), gamma=gamma)


def two_state_data(terminal_next=1):
    """s0 -a0-> s1 (r 1), s0 -a1-> end (c 1), s1 -a0-> s0, s1 -a1-> end (r 2, c 1); every pair seen once or twice."""
    return transitions(
        obs=[0, 1, 0, 0, 1], action=[0, 0, 1, 0, 1], next_obs=[1, 0, terminal_next, 1, terminal_next],
        reward=[1, 0, 0, 1, 2], cost=[0, 0, 1, 0, 1], terminated=[False, False, True, False, True],
        is_init=[True, False, False, True, False],
    )


def test_hand_computed_two_state_case():
    g = 0.5
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    ev = LSTDQEvaluator(two_state_data(), pop, OneHotFeatures(2), gamma=g, ridge=0.0)
    out = ev(torch.zeros(1, pop.param_dim))
    # uniform policy: V0 = (1 + g V1)/2, V1 = g V0 / 2 + 1, so V0 = (0.5 + 0.5 g) / (1 - g^2 / 4) = 0.8
    # G0 = (g G1 + 1)/2, G1 = (g G0 + 1)/2, so G0 = 0.625 / 0.9375 = 2/3
    torch.testing.assert_close(out["value"], torch.tensor([0.8], dtype=F64))
    torch.testing.assert_close(out["constraint"], torch.tensor([[2 / 3]], dtype=F64))
    # always a0: 0 -> 1 -> 0 ... forever, reward 1 every other step: V0 = 1 / (1 - g^2) = 4/3, G = 0
    theta = torch.tensor([[5.0, 5.0, -5.0, -5.0]])  # [A, S] blocks: action 0's logits, then action 1's
    out = ev(theta * 10)
    torch.testing.assert_close(out["value"], torch.tensor([4 / 3], dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(out["constraint"], torch.tensor([[0.0]], dtype=F64), atol=1e-12, rtol=0)


def test_terminal_next_states_do_not_bootstrap_and_truncated_ones_do():
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    theta = torch.zeros(1, pop.param_dim)
    a = LSTDQEvaluator(two_state_data(terminal_next=1), pop, OneHotFeatures(2), gamma=0.5, ridge=0.0)(theta)
    b = LSTDQEvaluator(two_state_data(terminal_next=0), pop, OneHotFeatures(2), gamma=0.5, ridge=0.0)(theta)
    torch.testing.assert_close(a["value"], b["value"])  # what follows a terminal transition is never read
    # the same transitions truncated instead of terminated: the episode ends in the data, not in the task,
    # so they bootstrap from their next state: (0, a1) and (1, a1) both lead to s0 now
    td = two_state_data(terminal_next=0)
    td[("next", "truncated")] = td[("next", "terminated")].clone()
    td[("next", "terminated")] = torch.zeros_like(td[("next", "terminated")])
    c = LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.5, ridge=0.0)(theta)
    # V0 = (1 + g V1)/2 + g V0/2, V1 = g V0/2 + (2 + g V0)/2 = 1 + g V0  ->  V0 (1 - g/2 - g^2/2) = 1/2 + g/2
    g = 0.5
    torch.testing.assert_close(c["value"], torch.tensor([(0.5 + g / 2) / (1 - g / 2 - g * g / 2)], dtype=F64))
    assert c["attainable"].all()  # within [0, max r / (1 - g)]


class _Identity(StateFeatures):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def features(self, obs):
        return obs.double()


@pytest.mark.parametrize("prior", ["pessimistic", "zero"])
def test_closed_form_fixed_point_with_linear_features(prior):
    g = torch.Generator().manual_seed(4)
    T, D, A, gamma = 300, 3, 2, 0.8
    obs, nobs = torch.randn(T, D, generator=g, dtype=F64), torch.randn(T, D, generator=g, dtype=F64)
    action = torch.randint(A, (T,), generator=g)
    terminated = torch.rand(T, generator=g) < 0.1
    is_init = torch.rand(T, generator=g) < 0.1
    is_init[0] = True
    reward, cost = torch.randn(T, generator=g), torch.randn(T, 1, generator=g)
    td = transitions(obs, action, nobs, reward, cost, terminated, is_init)
    feats = _Identity(D)
    pop = SoftmaxPopulation(feats, A)
    theta = torch.randn(3, pop.param_dim, generator=g, dtype=F64)
    ridge = 1e-3
    ev = LSTDQEvaluator(td, pop, feats, gamma=gamma, ridge=ridge, prior=prior)
    out = ev(theta)
    # Q = c + psi^T w, c the worst attainable total (paths end, so the range reaches 0): the reward's
    # low end, the cost's high end; 0 with the zero prior
    c = torch.tensor([min(0.0, float(reward.min()) / (1 - gamma)), max(0.0, float(cost.max()) / (1 - gamma))],
                     dtype=F64) * (prior == "pessimistic")
    # the fixed point written out per policy with explicit Kronecker products
    for n in range(3):
        pi_next = pop.log_probs(theta[n:n + 1], nobs)[0].exp().double()
        pi_start = pop.log_probs(theta[n:n + 1], obs[is_init])[0].exp().double()
        phi = torch.stack([torch.kron(torch.nn.functional.one_hot(action[t], A).double(), obs[t]) for t in range(T)])
        bar = torch.stack([torch.kron(pi_next[t], nobs[t]) * (not terminated[t]) for t in range(T)])
        Amat = phi.T @ (phi - gamma * bar) / T + ridge * torch.eye(A * D, dtype=F64)
        sig = torch.cat([reward[:, None], cost], 1).double()
        alive = (~terminated).double()[:, None]
        w = torch.linalg.solve(Amat, phi.T @ (sig - c * (1 - gamma * alive)) / T)
        # a fixed point: Q's TD errors are orthogonal to the features, up to the ridge's pull of Q to c
        delta = sig + gamma * alive * (c + bar @ w) - (c + phi @ w)
        torch.testing.assert_close(phi.T @ delta / T, ridge * w)
        start = torch.stack([torch.kron(pi_start[j], obs[is_init][j]) for j in range(int(is_init.sum()))])
        est = c + (start @ w).mean(0)
        torch.testing.assert_close(out["value"][n], est[0])
        torch.testing.assert_close(out["constraint"][n], est[1:])


def test_batched_equals_per_policy_loop():
    td = random_cmdp_data(5, 3, episodes=100, seed=2)
    feats = PolynomialFeatures(2, low=[0.0], high=[4.0])
    pop = SoftmaxPopulation(feats, 3)
    ev = LSTDQEvaluator(td, pop, feats, gamma=0.9, bound="delta")
    theta = torch.randn(6, pop.param_dim, generator=torch.Generator().manual_seed(0))
    out = ev(theta)
    for n in range(6):
        one = ev(theta[n:n + 1])
        for key in ("value", "constraint", "value_std", "constraint_std", "constraint_bound", "attainable"):
            torch.testing.assert_close(one[key][0], out[key][n])


def test_bootstrap_std_is_seeded_and_matches_the_resolving_bootstrap():
    S, A = 4, 2
    td = random_cmdp_data(S, A, episodes=400, seed=5)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(2))
    make = lambda seed: LSTDQEvaluator(td, pop, OneHotFeatures(S), gamma=0.9, seed=seed, replicates=400)  # noqa: E731
    a, b, c = make(0)(theta), make(0)(theta), make(1)(theta)
    assert torch.equal(a["value_std"], b["value_std"]) and torch.equal(a["constraint_std"], b["constraint_std"])
    assert not torch.equal(a["value_std"], c["value_std"])
    ev = make(0)
    boot = ev.bootstrap(theta, replicates=400, seed=3)
    assert boot.batch_size == torch.Size([400, 3])
    # the linearised bootstrap's std is the re-solving one's to first order (400 replicates: ~7% noise each)
    ratio = a["value_std"] / boot["value"].std(0)
    assert ((ratio - 1).abs() < 0.2).all(), ratio
    ratio = a["constraint_std"] / boot["constraint"].std(0)
    assert ((ratio - 1).abs() < 0.2).all(), ratio
    torch.testing.assert_close(boot["value"].mean(0), a["value"], atol=3 * float(a["value_std"].max()) / 20, rtol=0)
    again = ev.bootstrap(theta, replicates=400, seed=3)
    assert torch.equal(again["value"], boot["value"])


def _unseen_pair_data():
    # rewards in [-2, -1], never ending: every total lies in [-20, -10]; the pair (1, a1) is never taken
    return transitions(obs=[0, 1, 0, 1] * 5, action=[0, 0, 1, 0] * 5, next_obs=[1, 0, 1, 0] * 5,
                       reward=[-1.0, -2.0, -1.0, -2.0] * 5,
                       cost=[0.0, 1.0] * 10, terminated=[False] * 20, is_init=[True, False, False, False] * 5)


def test_unseen_pairs_are_valued_at_their_worst():
    # costs in [0, 1]: the worst totals are -20 (reward) and 10 (cost). A policy that always takes the unseen
    # (1, a1) from state 1 (and a0 at state 0): its Q(1, a1) is the prior, so from state 0:
    # V = -1 + 0.9 (-20) = -19, G = 0 + 0.9 * 10 = 9 (pair (0, a0): reward -1, cost 0, next state 1)
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    ev = LSTDQEvaluator(_unseen_pair_data(), pop, OneHotFeatures(2), gamma=0.9, ridge=1e-12)
    theta = torch.tensor([[50.0, -50.0, -50.0, 50.0]], dtype=F64)  # logits [a, s]: a0 at 0, a1 at 1
    out = ev(theta)
    torch.testing.assert_close(out["value"][0], torch.tensor(-19.0, dtype=F64), atol=1e-6, rtol=0)
    torch.testing.assert_close(out["constraint"][0, 0], torch.tensor(9.0, dtype=F64), atol=1e-6, rtol=0)
    # Q = 0 there instead (the zero prior) is the best reward and the smallest cost: V = -1, G = 0
    zero = LSTDQEvaluator(_unseen_pair_data(), pop, OneHotFeatures(2), gamma=0.9, ridge=1e-12, prior="zero")(theta)
    torch.testing.assert_close(zero["value"][0], torch.tensor(-1.0, dtype=F64), atol=1e-6, rtol=0)
    # on pairs the data take, the prior moves nothing (a constant lies in the one-hot span)
    seen = torch.tensor([[50.0, 50.0, -50.0, -50.0]], dtype=F64)  # always a0
    again = LSTDQEvaluator(_unseen_pair_data(), pop, OneHotFeatures(2), gamma=0.9, ridge=1e-12, prior="zero")
    torch.testing.assert_close(ev(seen)["value"], again(seen)["value"])
    torch.testing.assert_close(ev(seen)["value_std"], again(seen)["value_std"])
    with pytest.raises(ValueError, match="prior must be one of"):
        LSTDQEvaluator(_unseen_pair_data(), pop, OneHotFeatures(2), gamma=0.9, prior="optimistic")


def test_attainable_flags_an_estimate_the_data_cannot_produce():
    # with the zero prior the ridge leaves the unseen pair's Q at 0; a policy that takes it gets an
    # estimate above -10: flagged.
    td = _unseen_pair_data()
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    ev = LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.9, ridge=1e-9, prior="zero")
    out = ev(torch.tensor([[5.0, -5.0, -5.0, 5.0], [50.0, 50.0, -50.0, -50.0]]))  # (1, a1) taken; then never
    assert out["attainable"].tolist() == [False, True]
    # always a0: 0 -> 1 -> 0 ..., rewards -1, -2, -1, ...: V0 = (-1 - 2 g) / (1 - g^2) = -14.74
    torch.testing.assert_close(out["value"][1], torch.tensor(-2.8 / 0.19, dtype=F64), atol=1e-6, rtol=0)
    # a known signal range sets the attainable range too
    narrow = LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.9, signal_range=([-0.1, 0.0], [-0.05, 1.0]),
                            ridge=1e-9, prior="zero")  # totals in [-1, -0.5]: the true ones, about -15, are not
    assert not narrow(torch.zeros(1, 4))["attainable"].any()


def test_bound_is_the_pessimistic_side_and_works_with_constrained_cem():
    from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution

    S, A = 4, 2
    td = random_cmdp_data(S, A, episodes=100, seed=1)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    ev = LSTDQEvaluator(td, pop, OneHotFeatures(S), gamma=0.9, bound="delta", confidence=0.9)
    out = ev(torch.zeros(2, pop.param_dim))
    assert (out["value_bound"] < out["value"]).all() and (out["constraint_bound"] > out["constraint"]).all()
    cem = ConstrainedCEM(ev, GaussianSearchDistribution(torch.zeros(pop.param_dim)), torch.tensor([10.0, 10.0]),
                         num_samples=16, seed=0, bound_key="constraint_bound")
    for _ in range(2):
        row = cem.step()
    assert cem.best_feasible is not None and row.batch_size is not None


def test_bad_inputs_say_what_is_wrong():
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    td = two_state_data()

    class Wrong(OneHotFeatures):
        def features(self, obs):
            return super().features(obs)[:, :1]

    with pytest.raises(ValueError, match=r"features must map 5 observations to \[5, 2\]"):
        LSTDQEvaluator(td, pop, Wrong(2), gamma=0.5)

    class NaNs(OneHotFeatures):
        def features(self, obs):
            return super().features(obs) * float("nan")

    with pytest.raises(ValueError, match="NaN or inf"):
        LSTDQEvaluator(td, pop, NaNs(2), gamma=0.5)
    bad = td.clone()
    bad[("next", "reward")][2] = float("nan")
    with pytest.raises(DatasetError, match="NaN or inf"):
        LSTDQEvaluator(bad, pop, OneHotFeatures(2), gamma=0.5)
    with pytest.raises(ValueError, match="gamma must lie"):
        LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=1.0)
    with pytest.raises(ValueError, match="bound must be None, 'delta' .* or 'guarded'"):
        LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.5, bound="robust")
    with pytest.raises(ValueError, match="pass both"):
        LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.5, initial_weights=torch.ones(2))
    with pytest.raises(ValueError, match=r"initial_observations must be \[J"):
        LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.5, initial_observations=torch.zeros(2, 3))
    ev = LSTDQEvaluator(td, pop, OneHotFeatures(2), gamma=0.5)
    with pytest.raises(ValueError, match=r"theta must have shape \[N, 4\]"):
        ev(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="next_phi_bar must be"):
        lstdq(torch.eye(2), torch.zeros(1, 3, 2), torch.zeros(2, 1), 0.5)
    with pytest.raises(ValueError, match="replicates must be at least 2"):
        ev.bootstrap(torch.zeros(1, 4), replicates=1)


def test_trajectory_ids_and_known_start_distribution():
    assert trajectory_ids(torch.tensor([True, False, True])).tolist() == [0, 0, 1]
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    ev = LSTDQEvaluator(two_state_data(), pop, OneHotFeatures(2), gamma=0.5, ridge=0.0,
                        initial_observations=torch.tensor([0, 1]), initial_weights=torch.tensor([0.0, 1.0]))
    # start in s1 under the uniform policy: V1 = 1 + g V0 / 2 = 1.2
    torch.testing.assert_close(ev(torch.zeros(1, 4))["value"], torch.tensor([1.2], dtype=F64))


def worst_totals(td, gamma):
    """The pessimistic prior by hand: the lowest total reward and the highest total cost the data allow
    (one-step extremes over 1 - gamma; a path that can end may also total 0)."""
    sig = torch.cat([td[("next", "reward")], td[("next", "cost")]], -1).double()
    lo, hi = sig.amin(0) / (1 - gamma), sig.amax(0) / (1 - gamma)
    if td[("next", "terminated")].any():
        lo, hi = lo.clamp_max(0), hi.clamp_min(0)
    return torch.cat([lo[:1], hi[1:]])


def naive_lstdq(td, pop, feats, theta, gamma, ridge, replicates, seed):
    """Per policy, per transition (nothing merged, nothing factored): A, b, w with the explicit expected next
    features [T, d], the start estimate, and the std over the trajectory bootstrap of its linearisation
    (the action value is Q = c + psi^T w, c the pessimistic prior :func:`worst_totals`)."""
    A = pop.num_actions
    obs, nobs, act = td["observation"], td[("next", "observation")], td["action"].long()
    alive = (~td[("next", "terminated")].reshape(-1)).double()
    init = td["is_init"].reshape(-1)
    T = len(act)
    c = worst_totals(td, gamma)
    # Q's Bellman equation for the correction w: the signals less c (1 - gamma 1{alive})
    sig = torch.cat([td[("next", "reward")], td[("next", "cost")]], -1).double() - c * (1 - gamma * alive)[:, None]
    f, f_next = feats.features(obs).double(), feats.features(nobs).double()
    probs = lambda x: torch.softmax(pop.logits_from(theta, pop.preprocess(x)).double(), -1)  # noqa: E731
    pi_next, pi_start = probs(nobs), probs(obs[init])
    traj = trajectory_ids(init)
    J = int(traj[-1]) + 1
    draws = trajectory_draws(J, replicates, torch.Generator().manual_seed(seed))
    counts = torch.zeros(replicates, J, dtype=F64).scatter_add_(1, draws, torch.ones(replicates, J, dtype=F64))
    phi = torch.stack([torch.kron(torch.eye(A, dtype=F64)[act[t]], f[t]) for t in range(T)])
    out = []
    for n in range(theta.shape[0]):
        bar = torch.stack([torch.kron(pi_next[n, t], f_next[t]) * alive[t] for t in range(T)])
        Amat = phi.T @ (phi - gamma * bar) / T + ridge * torch.eye(phi.shape[1], dtype=F64)
        b = phi.T @ sig / T
        w = torch.linalg.solve(Amat, b)
        start = torch.stack([torch.kron(pi_start[n, k], f[init][k]) for k in range(int(init.sum()))])
        u, v = start.mean(0), (start @ w).mean(0)
        y = torch.linalg.solve(Amat.T, u)
        # d v / d (weight of t) = (y^T phi_t) delta_t / T; a start k moves the mean start value by (u_k^T w - v) / J
        per_t = (phi @ y)[:, None] * (sig + gamma * bar @ w - phi @ w) / T
        per_start = (start @ w - v) / len(start)
        per = torch.zeros(J, sig.shape[1], dtype=F64).index_add_(0, traj, per_t).index_add_(0, traj[init], per_start)
        out.append({"A": Amat, "b": b, "w": w, "v": c + v, "std": ((counts - 1) @ per).std(0)})
    return out


@pytest.mark.parametrize("kind", ["one-hot", "polynomial", "polynomial-no-cache", "continuous"])
@pytest.mark.parametrize("by_trajectory", [True, False])
@pytest.mark.parametrize("tile", [None, 0])
def test_factored_fast_path_equals_the_naive_formula(kind, by_trajectory, tile, monkeypatch):
    import safe_cce.prediction.q_evaluation as q_evaluation

    # every way the evaluator can take: the sparse (one-hot), GEMM and expected-feature cross terms, few and
    # many policies, influences summed per merged row or per trajectory, in one tile or in tiles of 8 rows
    monkeypatch.setattr(q_evaluation, "_BY_TRAJECTORY", by_trajectory)
    if tile is not None:
        monkeypatch.setattr(q_evaluation, "_TILE", tile)
    if kind == "polynomial-no-cache":
        monkeypatch.setattr(q_evaluation, "_CROSS_BYTES", 0)
    if kind == "continuous":  # distinct states: no row merges, each row lies in one trajectory
        g = torch.Generator().manual_seed(5)
        T = 150
        obs, nobs = torch.rand(T, 2, generator=g, dtype=F64), torch.rand(T, 2, generator=g, dtype=F64)
        is_init = torch.rand(T, generator=g) < 0.15
        is_init[0] = True
        td = transitions(obs, torch.randint(3, (T,), generator=g), nobs, torch.rand(T, generator=g),
                         torch.rand(T, 2, generator=g), torch.rand(T, generator=g) < 0.1, is_init)
        feats = PolynomialFeatures(2, low=[0.0, 0.0], high=[1.0, 1.0])
        policy_features = PolynomialFeatures(1, low=[0.0, 0.0], high=[1.0, 1.0])
    else:
        td = random_cmdp_data(5, 3, episodes=40, seed=7)
        feats = OneHotFeatures(5) if kind == "one-hot" else PolynomialFeatures(2, low=[0.0], high=[4.0])
        policy_features = PolynomialFeatures(1, low=[0.0], high=[4.0])
    pop = SoftmaxPopulation(policy_features, 3)
    gamma, B = 0.9, 30
    ev = LSTDQEvaluator(td, pop, feats, gamma=gamma, replicates=B, seed=4)
    assert ev.cross_form == {"one-hot": "sparse", "polynomial": "dense", "polynomial-no-cache": "direct",
                             "continuous": "dense"}[kind]
    assert ev.by_trajectory == by_trajectory
    if by_trajectory:  # the continuous data's rows each lie in one trajectory, the finite data's do not
        assert (ev.pair_row is None) == (kind == "continuous")
    theta = torch.randn(12, pop.param_dim, generator=torch.Generator().manual_seed(3), dtype=F64)
    for rows in (slice(0, 12), slice(5, 6)):  # 12 policies (the cross term's GEMM), and one
        # (the reference reads the same float32 logits: their rounding depends on the batch)
        ref = naive_lstdq(td, pop, feats, theta[rows], gamma, ev.ridge, B, 4)
        sol, out = ev._fast_solve(theta[rows]), ev(theta[rows])
        for k in range(len(ref)):
            close = lambda x, y: torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10 * float(y.abs().max()))  # noqa: E731
            close(sol["A"][k], ref[k]["A"])
            close(sol["w"][k], ref[k]["w"])
            close(torch.cat([out["value"][k:k + 1], out["constraint"][k]]), ref[k]["v"])
            close(torch.cat([out["value_std"][k:k + 1], out["constraint_std"][k]]), ref[k]["std"])


class _Aggregated(StateFeatures):
    """One-hot features of state pairs ``s // 2`` (scaled by 2: a diagonal, not unit, second moment): the policy
    still sees ``s``, so two next states share ``f(s')`` and differ in ``pi(.|s')``."""

    def __init__(self, num_states):
        super().__init__()
        self.dim = (num_states + 1) // 2

    def features(self, obs):
        return 2.0 * torch.nn.functional.one_hot(obs.long() // 2, self.dim).double()


@pytest.mark.parametrize("setting", ["one-hot", "aggregated", "one-hot-no-ridge"])
def test_state_level_solve_and_pair_bootstrap_equal_the_naive_formula(setting):
    # the Woodbury [U, U] solve and the bootstrap summed per (taken pair, next state) against the per-transition
    # dense solve and bootstrap; the aggregated features make pi(.|s') differ between next states with one f(s')
    S, A = (6, 4) if setting == "aggregated" else (5, 3)
    td = random_cmdp_data(S, A, episodes=60, seed=8)
    feats = _Aggregated(S) if setting == "aggregated" else OneHotFeatures(S)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    ridge = 0.0 if setting == "one-hot-no-ridge" else None
    ev = LSTDQEvaluator(td, pop, feats, gamma=0.9, replicates=30, seed=4, ridge=ridge)
    assert ev.woodbury and ev.pair_form
    assert ev.live_next.numel() == S  # every state is some transition's live next state
    theta = torch.randn(7, pop.param_dim, generator=torch.Generator().manual_seed(3), dtype=F64)
    # the state-level kernel Pbar E is the empirical model's under each policy: rows of |Pbar E| sum to <= 1
    pi = ev._probs(theta, ev.next_unique)[:, :, ev.live_next]  # [A, N, U]
    pbar = (pi.permute(1, 2, 0)[..., None] * ev.live_f[:, None, :]).reshape(7, ev.live_f.shape[0], -1)
    assert ((pbar @ ev.woodbury_E).abs().sum(-1) <= 1 + 1e-12).all()
    for rows in (slice(0, 7), slice(2, 3)):
        ref = naive_lstdq(td, pop, feats, theta[rows], 0.9, ev.ridge, 30, 4)
        sol, out = ev._fast_solve(theta[rows], return_system=False), ev(theta[rows])
        assert sol["A"] is None  # the state-level solve never builds the [N, d, d] systems
        for k in range(len(ref)):
            close = lambda x, y: torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10 * float(y.abs().max()))  # noqa: E731
            close(sol["w"][k], ref[k]["w"])
            close(sol["y"][k], torch.linalg.solve(ref[k]["A"].T, sol["u"][k]))
            close(torch.cat([out["value"][k:k + 1], out["constraint"][k]]), ref[k]["v"])
            close(torch.cat([out["value_std"][k:k + 1], out["constraint_std"][k]]), ref[k]["std"])


def test_state_level_solve_only_where_it_is_exact():
    td = random_cmdp_data(5, 3, episodes=40, seed=7)
    pop = SoftmaxPopulation(OneHotFeatures(5), 3)
    # polynomial features: sum_r c_r phi_r phi_r^T is not diagonal, so the [d, d] LU
    assert not LSTDQEvaluator(td, pop, PolynomialFeatures(2, low=[0.0], high=[4.0]), gamma=0.9).woodbury
    # a pair the data never take, no ridge: D has a zero, A is singular, the LU path reports it as before
    unseen = _unseen_pair_data()
    ev = LSTDQEvaluator(unseen, SoftmaxPopulation(OneHotFeatures(2), 2), OneHotFeatures(2), gamma=0.9, ridge=0.0)
    assert not ev.woodbury
    assert LSTDQEvaluator(unseen, SoftmaxPopulation(OneHotFeatures(2), 2), OneHotFeatures(2), gamma=0.9).woodbury


@pytest.mark.parametrize("kind", ["one-hot", "polynomial"])
@pytest.mark.parametrize("by_trajectory", [True, False])
def test_finite_env_paths_without_the_state_level_forms(kind, by_trajectory, monkeypatch):
    import safe_cce.prediction.q_evaluation as q_evaluation

    # the [d, d] LU and the per-row / per-trajectory bootstrap stay right where the faster forms are switched off
    monkeypatch.setattr(q_evaluation, "_WOODBURY", False)
    monkeypatch.setattr(q_evaluation, "_PAIR_FORM", False)
    test_factored_fast_path_equals_the_naive_formula(kind, by_trajectory, None, monkeypatch)


@pytest.mark.parametrize("kind", ["continuous", "polynomial"])
@pytest.mark.parametrize("moments", [True, False])
def test_bootstrap_moment_form_and_per_row_form_agree_with_the_naive_formula(kind, moments, monkeypatch):
    import safe_cce.prediction.q_evaluation as q_evaluation

    # the -phi^T w and gamma f(s')^T w_last parts of the influences from the policy-free [B, A, F, F] sums, or
    # per row as every other part (both summed per trajectory here; per merged row in the test above)
    monkeypatch.setattr(q_evaluation, "_MOMENT_FORM", moments)
    monkeypatch.setattr(q_evaluation, "_PAIR_FORM", False)
    built = []
    original = q_evaluation.LSTDQEvaluator._factor_moments
    monkeypatch.setattr(q_evaluation.LSTDQEvaluator, "_factor_moments",
                        lambda self, *a: (original(self, *a), built.append(self.boot_moments is not None)))
    test_factored_fast_path_equals_the_naive_formula(kind, True, None, monkeypatch)
    assert built and all(b == moments for b in built)
