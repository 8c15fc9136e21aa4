"""The behaviour as the default fallback: found only where the data show it in the family.

Truth here is the collecting policy itself, computed by hand (a float64 softmax of the
parameters written out, the table that drew the actions), never the code under test."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

import safe_cce_envs as envs
from safe_cce.certification import behaviour_parameters, reproduces_behaviour
from safe_cce.certification.behaviour import LINEAR_BEHAVIOUR
from safe_cce.data import TabularBehaviour, collect
from safe_cce.modules import OneHotFeatures, PolynomialFeatures, SoftmaxPopulation
from safe_cce.pipelines.offline_cce import OfflineCCEConfig, run_offline_cce

pytestmark = pytest.mark.usefixtures("one_thread")


def _transitions(obs, action, prob):
    T = len(action)
    z = torch.zeros(T, 1, dtype=torch.bool)
    return TensorDict({"observation": obs, "action": action, "behaviour_prob": prob.float(),
                       "is_init": torch.tensor([True] + [False] * (T - 1)),
                       "next": TensorDict({"observation": obs, "reward": torch.zeros(T, 1), "cost": torch.zeros(T, 1),
                                           "terminated": z, "done": z.clone(), "truncated": z.clone()}, [T])}, [T])


def _linear_softmax_data(theta, T=400, seed=0):
    """Observations in [-1, 1]^2, actions drawn from the softmax of theta [3, 3] . (1, x1, x2), by hand."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(T, 2, generator=g) * 2 - 1
    f = torch.cat([torch.ones(T, 1), obs], 1).double()
    probs = torch.softmax(f @ theta.double().reshape(3, 3).T, -1)
    action = torch.multinomial(probs, 1, generator=g)[:, 0]
    return _transitions(obs, action, probs[torch.arange(T), action])


def test_the_parameters_that_collected_the_data_are_found_and_others_are_not():
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=[-1.0, -1.0], high=[1.0, 1.0]), 3)
    theta_b = torch.tensor([0.5, -1.0, 2.0, 0.0, 1.5, -0.5, -0.3, 0.2, 1.0])
    td = _linear_softmax_data(theta_b)
    assert reproduces_behaviour(pop, td, theta_b)
    theta, how = behaviour_parameters(pop, td, theta_b)
    assert torch.equal(theta, theta_b) and how.startswith("theta0")
    # a change of 1e-3 in one parameter moves a log-probability by more than float32's rounding
    nudged = theta_b.clone()
    nudged[4] += 1e-3
    assert not reproduces_behaviour(pop, td, nudged)
    assert behaviour_parameters(pop, td.exclude("behaviour_prob"), theta_b) == (None, None)
    # with a wrong theta0 the recorded probabilities are solved for: the collecting softmax, on fresh states too
    theta, how = behaviour_parameters(pop, td, nudged)
    assert how == LINEAR_BEHAVIOUR
    fresh = torch.cat([torch.ones(50, 1), torch.rand(50, 2, generator=torch.Generator().manual_seed(9)) * 2 - 1], 1)
    truth = torch.softmax(fresh.double() @ theta_b.double().reshape(3, 3).T, -1)
    torch.testing.assert_close(torch.softmax(fresh.double() @ theta.double().reshape(3, 3).T, -1), truth,
                               rtol=0, atol=1e-5)


def test_a_behaviour_outside_the_linear_family_is_not_solved_for():
    """Actions drawn from a softmax of (1, x1, x2, x1^2): no linear member of (1, x1, x2) gives every
    taken action its probability, so nothing is claimed to be the behaviour."""
    g = torch.Generator().manual_seed(2)
    obs = torch.rand(400, 2, generator=g) * 2 - 1
    f = torch.cat([torch.ones(400, 1), obs, obs[:, :1] ** 2], 1).double()
    w = torch.tensor([[0.0, 1.0, 0.0, 3.0], [0.5, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    probs = torch.softmax(f @ w.T, -1)
    action = torch.multinomial(probs, 1, generator=g)[:, 0]
    td = _transitions(obs, action, probs[torch.arange(400), action])
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=[-1.0, -1.0], high=[1.0, 1.0]), 3)
    assert behaviour_parameters(pop, td, torch.zeros(pop.param_dim)) == (None, None)


def test_a_linear_behaviour_solved_where_the_features_do_not_span_says_it_is_a_guess_elsewhere():
    """One-hot float observations of 4 states, data in states 0 and 1 only: the solve reproduces the two
    visited rows (by hand) and says that along the 2 directions the data never take it is a guess at 0."""
    from safe_cce.modules.features import StateFeatures

    class Raw(StateFeatures):
        dim = 4

        def features(self, obs):
            return obs.float()

    pop = SoftmaxPopulation(Raw(), 2)
    theta_b = torch.tensor([1.0, -0.5, 2.0, 0.3, 0.0, 0.5, -1.0, 0.7])
    g = torch.Generator().manual_seed(0)
    states = torch.randint(0, 2, (200,), generator=g)
    obs = torch.eye(4)[states]
    probs = torch.softmax(obs.double() @ theta_b.double().reshape(2, 4).T, -1)
    action = torch.multinomial(probs, 1, generator=g)[:, 0]
    td = _transitions(obs, action, probs[torch.arange(200), action])
    theta, how = behaviour_parameters(pop, td, torch.zeros(8))
    assert how.startswith(LINEAR_BEHAVIOUR) and "span 2 of their 4 directions" in how and "theta0=" in how
    solved = torch.softmax(torch.eye(4).double() @ theta.double().reshape(2, 4).T, -1)
    truth = torch.softmax(torch.eye(4).double() @ theta_b.double().reshape(2, 4).T, -1)
    torch.testing.assert_close(solved[:2], truth[:2], rtol=0, atol=1e-5)
    torch.testing.assert_close(solved[2:], torch.full((2, 2), 0.5, dtype=torch.float64), rtol=0, atol=1e-6)


def test_the_tabular_behaviour_is_read_back_from_the_data():
    """A table with a zero (action 2 in state 1) drew the actions: the parameters found give every visited
    pair its probability; theta0 = 0 (uniform) is not the behaviour, so the table is what comes back."""
    S, A = 4, 3
    table = torch.tensor([[0.6, 0.3, 0.1], [0.8, 0.2, 0.0], [0.25, 0.25, 0.5], [0.1, 0.1, 0.8]])
    g = torch.Generator().manual_seed(1)
    obs = torch.randint(S, (600,), generator=g)
    action = torch.multinomial(table[obs], 1, generator=g)[:, 0]
    td = _transitions(obs, action, table[obs, action])
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta, how = behaviour_parameters(pop, td, torch.zeros(pop.param_dim), num_states=S)
    assert how == "the behaviour table the data record"
    got = pop.probs_table(theta[None], S)[0]
    torch.testing.assert_close(got, table, rtol=0, atol=1e-6)  # every pair visited but (1, 2), which has mu = 0
    # without the state count (or for a family other than the tabular softmax) there is no table to try
    assert behaviour_parameters(pop, td, torch.zeros(pop.param_dim)) == (None, None)
    # a state the data never visit: the table there is a guess (uniform), and the description says so
    seen = obs != 3
    theta, how = behaviour_parameters(pop, td[seen], torch.zeros(pop.param_dim), num_states=S)
    assert how.startswith("the behaviour table the data record (uniform in the 1 of 4 states the data never visit")
    torch.testing.assert_close(pop.probs_table(theta[None], S)[0][3], torch.full((A,), 1 / A), rtol=0, atol=1e-6)
    # state 2 seen with one action missing: what is left is exactly that action's, no guess; with two missing
    # (state 0 taking only action 0) the 0.4 left is split evenly, a guess, and the description says so too
    exact_rest = ~((obs == 2) & (action == 2))
    assert behaviour_parameters(pop, td[exact_rest], torch.zeros(pop.param_dim), num_states=S)[1] == (
        "the behaviour table the data record")
    partial = seen & ~((obs == 0) & (action != 0))
    theta, how = behaviour_parameters(pop, td[partial], torch.zeros(pop.param_dim), num_states=S)
    assert how.startswith("the behaviour table the data record (uniform in the 1 of 4 states the data never visit; "
                          "in 1 visited state spread evenly over the actions never taken: pass theta0=")
    torch.testing.assert_close(pop.probs_table(theta[None], S)[0][0], torch.tensor([0.6, 0.2, 0.2]), rtol=0, atol=1e-6)


def test_a_behaviour_no_member_reproduces_gives_no_fallback():
    """The same pair recorded with two probabilities (a non-stationary behaviour): no table is it."""
    td = _transitions(torch.tensor([0, 0, 1]), torch.tensor([0, 0, 1]), torch.tensor([0.9, 0.5, 0.5]))
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    assert behaviour_parameters(pop, td, torch.zeros(4), num_states=2) == (None, None)


@pytest.fixture(scope="module")
def thin_scarce():
    """The data-scarce CMDP (seed 3) with 10 trajectories of its benchmark behaviour: too few to certify."""
    env = envs.make("scarce_cmdp", seed=3)
    data = collect(envs.make("scarce_cmdp", seed=3, batch_size=[10], horizon=50),
                   TabularBehaviour(env.behaviour_table), 50, seed=0)
    return env, data, SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)


def test_an_uncertified_run_without_a_fallback_returns_the_behaviour(thin_scarce, tmp_path):
    env, data, pop = thin_scarce
    cfg = OfflineCCEConfig(iterations=3, samples=30, evaluator="tabular", seed=0)
    res = run_offline_cce(env, data, pop, None, tmp_path / "run", config=cfg)
    # the search starts from the behaviour table the data record, and that start is the fallback
    assert res["theta0"].startswith("the behaviour table the data record")
    assert res["fallback"] == res["theta0"]
    assert res["returned"] == "fallback" and not res["certified"] and "NOT certified" in res["claim"]
    visited = torch.zeros(env.num_states, env.num_actions, dtype=torch.bool)
    td = data.transitions() if hasattr(data, "transitions") else data
    visited[td.get("observation").reshape(-1).long(), td.get("action").reshape(-1).long()] = True
    got = pop.probs_table(res["theta"][None], env.num_states)[0].double()
    torch.testing.assert_close(got[visited], env.behaviour_table.double()[visited], rtol=0, atol=1e-6)


def test_without_a_behaviour_in_the_family_the_claim_says_how_to_give_one(thin_scarce, tmp_path):
    env, data, pop = thin_scarce
    # each visit records its own probability (a behaviour that changed while it collected): no table is it
    td = (data.transitions() if hasattr(data, "transitions") else data).clone()
    g = torch.Generator().manual_seed(0)
    prob = td.get("behaviour_prob")
    td.set("behaviour_prob", prob * (0.9 + 0.1 * torch.rand(prob.shape, generator=g)))
    td = td.exclude("behaviour_probs")  # the full rows would contradict the record
    cfg = OfflineCCEConfig(iterations=3, samples=30, evaluator="tabular", seed=0)
    res = run_offline_cce(env, td, pop, None, tmp_path / "run", config=cfg)
    assert res["fallback"] is None and res["theta0"] == "the family's own start"
    assert res["returned"] == "search" and not res["certified"]
    assert "there was no fallback" in res["claim"] and "pass fallback=" in res["claim"]


def test_with_plenty_of_data_the_search_from_the_behaviour_certifies_an_improvement(tmp_path):
    """1,000 trajectories, no theta0 and no fallback: the search starts from the behaviour table the data
    record and the certified policy beats the behaviour in truth (exact evaluation), feasibly. (From the
    family's own start, the uniform policy, the same run certified nothing better than the behaviour.)"""
    from safe_cce.cmdp.exact import evaluate_policy

    env = envs.make("scarce_cmdp", seed=3)
    data = collect(envs.make("scarce_cmdp", seed=3, batch_size=[1000], horizon=50),
                   TabularBehaviour(env.behaviour_table), 50, seed=0)
    pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    res = run_offline_cce(env, data, pop, None, tmp_path / "run",
                          config=OfflineCCEConfig(iterations=20, samples=100, evaluator="tabular", seed=0))
    model = env.model.to(dtype=torch.float64)
    exact = evaluate_policy(model, pop.probs_table(res["theta"][None], env.num_states)[0].double())
    behaviour = evaluate_policy(model, env.behaviour_table.double())
    assert res["theta0"].startswith("the behaviour table the data record") and res["certified"]
    assert float(exact["constraint"][0]) <= float(env.thresholds[0])
    assert float(exact["value"]) > float(behaviour["value"]) + 0.01 * abs(float(behaviour["value"]))
