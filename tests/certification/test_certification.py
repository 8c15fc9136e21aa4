"""Certified offline policy improvement (safe_cce/certification) against independent truth.

The split against trajectories known from construction; the recorded behaviour table against
the table that generated the data; the SPIBB-anchored family against the behaviour and the base
softmax written out here; the held-out certificate against exact evaluation of the true model
(solve_cmdp_lp and evaluate_policy), from a fallback on thin data to an end-to-end search whose
certified choices must be feasible in truth.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce_envs.random_mdp import random_mdp_model
from safe_cce.data.behaviours import TabularBehaviour, UniformBehaviour
from safe_cce.cem.distribution import GaussianSearchDistribution
from safe_cce.cem.trainer import ConstrainedCEM
from safe_cce.certification import (BehaviourAnchoredPopulation, behaviour_is_candidate, behaviour_table,
                                    certified_tabular_cce, certify_folds, certify_tables, mixture_candidates,
                                    split_trajectories, trajectory_ids)
from safe_cce.data import collect
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.features import OneHotFeatures
from safe_cce.cmdp.model import CMDPModel
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import TabularEvaluator, TabularStatistics
from safe_cce.cmdp.solvers import solve_cmdp_lp


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


# --------------------------------------------------------------------------- 1. split
def _trajectories(num: int, seed: int = 0, max_len: int = 7) -> tuple[TensorDict, torch.Tensor, torch.Tensor]:
    """Transitions of ``num`` trajectories of random lengths 1..max_len, in time order, with the
    true trajectory of each row (``traj``) and the lengths, both known from construction."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, max_len + 1, (num,), generator=g)
    traj = torch.repeat_interleave(torch.arange(num), lengths)
    T = traj.numel()
    is_init = torch.zeros(T, dtype=torch.bool)
    is_init[torch.cumsum(lengths, 0) - lengths] = True
    td = TensorDict({"is_init": is_init, "row": torch.arange(T), "traj": traj}, batch_size=[T])
    return td, traj, lengths


def test_trajectory_ids_match_the_construction():
    td, traj, _ = _trajectories(50)
    assert torch.equal(trajectory_ids(td), traj)
    # the first transition opens a trajectory even when the data do not mark it
    cut = td[3:].clone()
    cut["is_init"][0] = False
    ids = trajectory_ids(cut)
    assert int(ids[0]) == 0
    assert torch.equal(ids, traj[3:] - traj[3])


def test_trajectory_ids_of_collected_data():
    """collect with B copies, horizon H, 2H steps: row c 2H + t belongs to trajectory 2c + t // H."""
    B, H = 5, 4
    model = random_mdp_model(4, 2, seed=0, dtype=torch.float64)
    td = collect(FiniteCMDPEnv(model, batch_size=[B], horizon=H), UniformBehaviour(2), 2 * H, seed=0).transitions()
    rows = torch.arange(B * 2 * H)
    assert torch.equal(trajectory_ids(td), 2 * (rows // (2 * H)) + (rows % (2 * H)) // H)


def test_split_puts_every_row_in_one_part_and_keeps_trajectories_whole():
    td, traj, lengths = _trajectories(300, seed=1)
    search, held = split_trajectories(td, 0.3, seed=4)
    rows = torch.cat([search["row"], held["row"]])
    assert rows.numel() == td.batch_size[0]
    assert torch.equal(rows.sort().values, torch.arange(td.batch_size[0]))  # a partition of the rows
    seen = set()
    for part in (search, held):
        assert (part["row"].diff() > 0).all()  # time order kept
        # each segment between two is_init is exactly one original trajectory, whole
        seg = part["is_init"].long().cumsum(0) - 1
        assert bool(part["is_init"][0])
        for k in range(int(seg[-1]) + 1):
            members = part["traj"][seg == k]
            t = int(members[0])
            assert (members == t).all() and members.numel() == int(lengths[t]), (k, t)
            assert t not in seen  # no trajectory in both parts, nor twice in one
            seen.add(t)
    assert seen == set(range(300))


def test_split_is_reproducible_by_seed_and_changes_with_it():
    td, _, _ = _trajectories(200, seed=2)
    a = split_trajectories(td, 0.5, seed=7)[1]["row"]
    assert torch.equal(a, split_trajectories(td, 0.5, seed=7)[1]["row"])
    assert torch.equal(a, split_trajectories(td, 0.5, seed=torch.Generator().manual_seed(7))[1]["row"])
    for other in range(8, 13):  # 200 trajectories: two seeds agree with probability 2^-200
        b = split_trajectories(td, 0.5, seed=other)[1]["row"]
        assert b.numel() != a.numel() or not torch.equal(a, b), other


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.8])
def test_split_holds_out_about_the_fraction_of_trajectories(fraction):
    td, _, _ = _trajectories(1000, seed=3)
    for seed in range(3):
        search, held = split_trajectories(td, fraction, seed=seed)
        share = int(held["is_init"].sum()) / 1000
        assert abs(share - fraction) <= 0.05, (seed, share)
        assert int(search["is_init"].sum()) + int(held["is_init"].sum()) == 1000


def test_split_of_two_trajectories_leaves_one_in_each_part():
    td, _, _ = _trajectories(2, seed=4)
    for fraction in (0.01, 0.99):
        for seed in range(10):
            search, held = split_trajectories(td, fraction, seed=seed)
            assert int(search["is_init"].sum()) == 1 and int(held["is_init"].sum()) == 1


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1, 1.5])
def test_split_rejects_a_fraction_outside_the_open_interval(fraction):
    td, _, _ = _trajectories(10)
    with pytest.raises(ValueError, match="holdout_fraction"):
        split_trajectories(td, fraction)


def test_a_single_trajectory_is_cut_in_time():
    td = TensorDict({"is_init": torch.tensor([True, False, False, False]), "t": torch.arange(4)}, batch_size=[4])
    search, held = split_trajectories(td, 0.25)
    assert search["t"].tolist() == [0, 1, 2] and held["t"].tolist() == [3]
    assert held["is_init"].tolist() == [True] and td["is_init"].tolist() == [True, False, False, False]
    with pytest.raises(ValueError, match="one transition"):
        split_trajectories(td[:1], 0.5)


# --------------------------------------------------------------------------- 2. behaviour table
def _hand_transitions(obs, act, prob, nxt=None, S=2) -> TensorDict:
    T = len(obs)
    nxt = obs if nxt is None else nxt
    z = torch.zeros(T, 1, dtype=torch.bool)
    return TensorDict({
        "observation": torch.tensor(obs), "action": torch.tensor(act),
        "behaviour_prob": torch.tensor(prob, dtype=torch.float32), "is_init": torch.tensor([True] + [False] * (T - 1)),
        "next": TensorDict({"observation": torch.tensor(nxt), "reward": torch.zeros(T, 1), "cost": torch.zeros(T, 1),
                            "terminated": z, "done": z.clone(), "truncated": z.clone()}, batch_size=[T]),
    }, batch_size=[T])


def test_behaviour_table_recovers_the_collecting_table():
    """Data collected with a known table on a CMDP whose last state is unreachable: visited pairs
    carry the table's probability exactly (float32 recording), a zero-probability action gets 0,
    the unreachable state is uniform, and every row sums to 1."""
    S, A = 6, 3
    base = random_mdp_model(S, A, seed=2, dtype=torch.float64)
    P = base.transition.clone()
    P[..., S - 1] = 0  # nothing enters state S - 1
    P[..., 0] += 0.05  # no row left empty
    P = P / P.sum(-1, keepdim=True)
    initial = torch.full((S,), 1.0 / (S - 1), dtype=torch.float64)
    initial[S - 1] = 0
    model = CMDPModel(P, base.reward, base.cost, initial, base.gamma, maximize=False)
    g = torch.Generator().manual_seed(0)
    table = torch.softmax(torch.randn(S, A, generator=g), -1)
    table[1] = torch.tensor([0.7, 0.3, 0.0])  # action 2 never taken in state 1
    env = FiniteCMDPEnv(model, batch_size=[200], horizon=20)
    st = TabularStatistics.from_dataset(collect(env, TabularBehaviour(table), 20, seed=1), S, A)
    n = st.pair_count()
    assert (n[: S - 1].sum(-1) > 0).all() and (n[S - 1] == 0).all()
    visited = n > 0
    assert visited[: S - 1].sum() == (S - 1) * A - 1  # every pair but (1, 2)
    est = behaviour_table(st)
    assert est.dtype == torch.float64 and est.shape == (S, A)
    torch.testing.assert_close(est[visited], table.float().double()[visited], rtol=0, atol=1e-6)
    assert float(est[1, 2]) == pytest.approx(0.0, abs=1e-6)
    torch.testing.assert_close(est[S - 1], torch.full((A,), 1.0 / A, dtype=torch.float64))
    torch.testing.assert_close(est.sum(-1), torch.ones(S, dtype=torch.float64), rtol=0, atol=1e-12)


def test_behaviour_table_spreads_the_untaken_mass_evenly_by_hand():
    """State 0 took only action 0 (mu 0.5): the other two actions share 0.5; state 1 took
    actions 0 (0.2) and 1 (0.3): action 2 gets 0.5; state 2 never visited: uniform."""
    td = _hand_transitions([0, 0, 1, 1, 1], [0, 0, 0, 1, 1], [0.5, 0.5, 0.2, 0.3, 0.3])
    est = behaviour_table(TabularStatistics.from_dataset(td, 3, 3))
    expected = torch.tensor([[0.5, 0.25, 0.25], [0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3]], dtype=torch.float64)
    torch.testing.assert_close(est, expected, rtol=0, atol=1e-7)


# --------------------------------------------------------------------------- 3. anchored population
@pytest.fixture(scope="module")
def anchored():
    S, A = 5, 4
    g = torch.Generator().manual_seed(3)
    mu = torch.softmax(torch.randn(S, A, generator=g, dtype=torch.float64), -1)
    counts = torch.tensor([[50., 3., 20., 0.],   # two free (0, 2), two anchored
                           [1., 2., 3., 4.],      # all anchored: follows the behaviour
                           [10., 10., 10., 10.],  # all free
                           [9., 10., 0., 100.],   # free 1, 3
                           [0., 0., 10., 0.]])    # one free action
    base = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = 3.0 * torch.randn(6, base.param_dim, generator=g, dtype=torch.float64)
    return S, A, mu, counts, base, theta


def test_anchored_pairs_keep_the_behaviour_and_free_ones_share_the_rest(anchored):
    S, A, mu, counts, base, theta = anchored
    pop = BehaviourAnchoredPopulation(base, mu, counts, min_count=10)
    pi = pop.log_probs(theta, torch.arange(S)).exp()
    free = counts >= 10
    assert pop.num_free == int(free.sum())
    p_base = base.log_probs(theta, torch.arange(S)).exp().double()
    for s in range(S):
        anchored_mass = float(mu[s][~free[s]].sum())
        for n in range(theta.shape[0]):
            # anchored: exactly mu, whatever theta
            torch.testing.assert_close(pi[n, s][~free[s]], mu[s][~free[s]], rtol=0, atol=1e-12)
            if free[s].any():  # free: the base softmax renormalised over them, scaled to the rest
                ref = (1 - anchored_mass) * p_base[n, s][free[s]] / p_base[n, s][free[s]].sum()
                torch.testing.assert_close(pi[n, s][free[s]], ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(pi.sum(-1), torch.ones(theta.shape[0], S, dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(pop.probs_table(theta, S), pi)
    # the lone free action of state 4 takes all of the non-anchored mass
    torch.testing.assert_close(pi[:, 4, 2], (1 - mu[4, [0, 1, 3]].sum()).expand(theta.shape[0]))


def test_a_state_without_free_actions_follows_the_behaviour(anchored):
    S, A, mu, counts, base, theta = anchored
    pi = BehaviourAnchoredPopulation(base, mu, counts, min_count=10).log_probs(theta, torch.tensor([1, 1]))
    torch.testing.assert_close(pi.exp(), mu[1].expand(theta.shape[0], 2, A), rtol=0, atol=1e-12)
    # nothing free anywhere: the behaviour policy itself
    all_anchored = BehaviourAnchoredPopulation(base, mu, counts, min_count=1e9)
    assert all_anchored.num_free == 0
    torch.testing.assert_close(all_anchored.probs_table(theta, S), mu.expand(theta.shape[0], S, A), rtol=0, atol=1e-12)


def test_min_count_zero_is_the_plain_softmax_family(anchored):
    S, A, mu, counts, base, theta = anchored
    pop = BehaviourAnchoredPopulation(base, mu, counts, min_count=0)
    assert pop.num_free == S * A
    torch.testing.assert_close(pop.probs_table(theta, S), base.log_probs(theta, torch.arange(S)).exp().double(),
                               rtol=1e-9, atol=1e-12)


def test_dropped_rare_pairs_get_zero_and_free_ones_share_all_the_mass(anchored):
    """rare="drop": anchored pairs of a state with a free action get 0, the free ones the base
    softmax renormalised over them (all the mass); a state without a free action keeps mu."""
    S, A, mu, counts, base, theta = anchored
    pi = BehaviourAnchoredPopulation(base, mu, counts, min_count=10, rare="drop").probs_table(theta, S)
    free = counts >= 10
    p_base = base.log_probs(theta, torch.arange(S)).exp().double()
    for s in range(S):
        if not free[s].any():
            torch.testing.assert_close(pi[:, s], mu[s].expand(theta.shape[0], A), rtol=0, atol=1e-12)
            continue
        assert (pi[:, s][:, ~free[s]] < 1e-290).all()  # log-probabilities are clamped at log(1e-300)
        ref = p_base[:, s][:, free[s]] / p_base[:, s][:, free[s]].sum(-1, keepdim=True)
        torch.testing.assert_close(pi[:, s][:, free[s]], ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(pi[:, 4, 2], torch.ones(theta.shape[0], dtype=torch.float64))  # the lone free action
    with pytest.raises(ValueError, match="rare must be one of"):
        BehaviourAnchoredPopulation(base, mu, counts, min_count=10, rare="zero")


def test_anchor_table_is_the_behaviour_with_its_rare_pairs_dropped(anchored):
    from safe_cce.certification import anchor_table

    S, A, mu, counts, base, _ = anchored
    free = counts >= 10
    expected = torch.where(free, mu, torch.zeros_like(mu))
    expected = torch.where(free.any(-1, keepdim=True), expected / expected.sum(-1, keepdim=True), mu)
    got = anchor_table(BehaviourAnchoredPopulation(base, mu, counts, min_count=10, rare="drop"), mu)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-12)
    assert anchor_table(BehaviourAnchoredPopulation(base, mu, counts, min_count=10), mu) is None  # keep
    assert anchor_table(base, mu) is None  # no anchoring


def test_anchored_population_shape_errors(anchored):
    S, A, mu, counts, base, _ = anchored
    with pytest.raises(ValueError, match="behaviour and counts"):
        BehaviourAnchoredPopulation(base, mu[:, :3], counts[:, :3], min_count=1)  # A = 3, base has 4
    with pytest.raises(ValueError, match="behaviour and counts"):
        BehaviourAnchoredPopulation(base, mu, counts[:4], min_count=1)
    with pytest.raises(ValueError, match="behaviour and counts"):
        BehaviourAnchoredPopulation(base, mu[0], counts[0], min_count=1)
    with pytest.raises(ValueError, match="min_count"):
        BehaviourAnchoredPopulation(base, mu, counts, min_count=-1)


# --------------------------------------------------------------------------- 4. certify_tables
ALPHA = 2.5  # model seed 5: unconstrained LP optimum G 4.17, min G 0.95, uniform G 2.99


@pytest.fixture(scope="module")
def cmdp():
    """A 6-state, 2-action random CMDP (cost-to-go objective, start in state 0), its candidates
    (exact LP policies) and their exact returns."""
    model = random_mdp_model(6, 2, seed=5, gamma=0.9, dtype=torch.float64)
    opt = solve_cmdp_lp(model, None).policy
    tight = solve_cmdp_lp(model, [ALPHA - 1.0]).policy  # feasible by a margin of 1
    cost_model = CMDPModel(model.transition, model.cost[..., 0], model.cost, model.initial, model.gamma,
                           maximize=False)
    least_cost = solve_cmdp_lp(cost_model, None).policy
    uniform = torch.full((6, 2), 0.5, dtype=torch.float64)
    tables = torch.stack([opt, tight, least_cost, uniform]).double()
    labels = ["optimum", "tight", "least cost", "uniform"]
    truth = evaluate_policy(model, tables)
    g = truth["constraint"][:, 0]
    # the premises of the tests below, in truth
    assert g[0] > ALPHA + 1 and g[3] > ALPHA + 0.3 and g[1] < ALPHA - 0.9 and g[2] < ALPHA - 1.0
    assert truth["value"][1] < truth["value"][2]  # minimised: "tight" beats "least cost"
    return model, tables, labels, truth


def _stats(model, num_traj, horizon, seed):
    env = FiniteCMDPEnv(model, batch_size=[num_traj], horizon=horizon)
    return TabularStatistics.from_dataset(collect(env, UniformBehaviour(model.num_actions), horizon, seed=seed),
                                          model.num_states, model.num_actions)


def test_thin_data_certify_nothing_and_return_the_fallback(cmdp):
    """3 trajectories of 5 steps; alpha just above every candidate's true G (all feasible in truth
    by 0.05): the data cannot certify that, so the user's fallback is returned, marked uncertified."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 3, 5, seed=0)
    alpha = float(truth["constraint"][:, 0].max()) + 0.05
    fallback = torch.tensor([[1.0, 0.0]] * 6, dtype=torch.float64)
    table, cert = certify_tables(tables, labels, st, [alpha], gamma=model.gamma, initial=model.initial,
                                 maximize=False, confidence=0.9, fallback=fallback, fallback_label="user policy")
    assert cert.certified is False
    assert cert.choice.startswith("fallback") and cert.choice == "fallback: user policy"
    assert torch.equal(table, fallback)
    assert [r["label"] for r in cert.candidates] == labels
    for r in cert.candidates:
        assert set(r) >= {"label", "value_bound", "constraint_bound", "certified"}
        assert r["certified"] is False and r["constraint_bound"][0] > alpha
    assert cert.constraint_bound[0] >= cert.constraint_estimate[0]  # the fallback's own evaluation
    msg = cert.message()
    assert "NOT certified" in msg and "user policy" in msg
    # without a fallback: the last candidate (the behaviour), unless its own held-out estimate breaks
    # alpha; then the candidate with the least bound violation, still uncertified
    table, cert = certify_tables(tables, labels, st, [alpha], gamma=model.gamma, initial=model.initial,
                                 maximize=False, confidence=0.9)
    assert not cert.certified and "NOT certified" in cert.message()
    behaviour = cert.candidates[-1]
    if behaviour["constraint_estimate"][0] <= alpha:
        assert cert.choice == "fallback: behaviour policy" and torch.equal(table, tables[-1])
    else:
        least = min(range(len(labels)), key=lambda m: cert.candidates[m]["constraint_bound"][0])
        assert cert.choice.startswith(f"fallback: {labels[least]}") and torch.equal(table, tables[least])


def test_a_behaviour_estimated_infeasible_is_not_the_fallback(cmdp):
    """Plenty of data, alpha 0.2 below every candidate's true G: nothing is certified, uniform
    (the last candidate, the worst G in truth bar the optimum) is estimated infeasible, so the
    least-violating candidate comes back, uncertified, instead of the behaviour known unsafe."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=2)
    alpha = float(truth["constraint"][:, 0].min()) - 0.2  # nothing is feasible, nothing can be certified
    table, cert = certify_tables(tables, labels, st, [alpha], gamma=model.gamma, initial=model.initial,
                                 maximize=False, confidence=0.9)
    assert not cert.certified and cert.candidates[-1]["constraint_estimate"][0] > alpha
    least = min(range(len(labels)), key=lambda m: cert.candidates[m]["constraint_bound"][0])
    assert cert.choice.startswith(f"fallback: {labels[least]}") and torch.equal(table, tables[least])
    assert float(truth["constraint"][least, 0]) < float(truth["constraint"][-1, 0])


def test_plenty_of_data_and_a_generous_threshold_certify_the_best_candidate(cmdp):
    """2000 trajectories; alpha above any attainable G: every candidate is certified and the
    choice is the best value bound, which is also the best candidate in truth (the optimum)."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=1)
    alpha = float(model.cost.max()) / (1 - model.gamma) + 1
    table, cert = certify_tables(tables, labels, st, [alpha], gamma=model.gamma, initial=model.initial,
                                 maximize=False, confidence=0.9)
    assert cert.certified is True
    assert all(r["certified"] for r in cert.candidates)
    best_bound = min(cert.candidates, key=lambda r: r["value_bound"])["label"]
    best_truth = labels[int(truth["value"].argmin())]
    assert cert.choice == best_bound == best_truth == "optimum"
    assert torch.equal(table, tables[0])
    msg = cert.message()
    assert msg.startswith("certified") and "NOT" not in msg


def test_a_large_sample_claim_says_whether_the_bound_valid_at_every_count_agrees(cmdp):
    """The default certificate's claim carries the returned policy's empirical Bernstein bound (valid at every
    count) and says whether it meets alpha: 2000 trajectories and an alpha above any attainable G, it agrees;
    alpha just above the 'tight' candidate's true G (0.9 below the rest's), the large-sample certificate still
    certifies it and the Bernstein bound, wider, does not: the claim says it rests on the assumption. A claim by
    the Bernstein bound itself carries no second check."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=1)
    generous = float(model.cost.max()) / (1 - model.gamma) + 1
    _, cert = certify_tables(tables, labels, st, [generous], gamma=model.gamma, initial=model.initial,
                             maximize=False, confidence=0.9)
    check = cert.data["valid_check"]
    assert check["bound"] == "bernstein" and check["meets_alpha"] and check["constraint_bound"][0] <= generous
    assert "the empirical Bernstein bound, valid at every count, agrees" in cert.message()
    g_tight = float(truth["constraint"][1, 0])
    st = _stats(model, 400, 20, seed=3)
    _, cert = certify_tables(tables[1:2], labels[1:2], st, [g_tight + 0.1], gamma=model.gamma,
                             initial=model.initial, maximize=False, confidence=0.9)
    _, bern = certify_tables(tables[1:2], labels[1:2], st, [g_tight + 0.1], gamma=model.gamma,
                             initial=model.initial, maximize=False, confidence=0.9, bound="bernstein")
    assert cert.certified and not bern.certified
    assert not cert.data["valid_check"]["meets_alpha"]
    assert cert.data["valid_check"]["constraint_bound"] == pytest.approx(bern.constraint_bound)
    assert "it assumes no successor rarer than" in cert.message() and "says only G <=" in cert.message()
    _, bern = certify_tables(tables, labels, _stats(model, 2000, 20, seed=1), [generous], gamma=model.gamma,
                             initial=model.initial, maximize=False, confidence=0.9, bound="bernstein")
    assert bern.certified and "valid_check" not in bern.data and "valid at every count for this policy" in bern.message()


def test_only_candidates_feasible_in_truth_are_certified_and_the_best_of_them_chosen(cmdp):
    """alpha = 2.5 between the candidates' true G: the optimum (G 4.17) and uniform (G 2.99) are
    infeasible in truth and must not be certified; the two feasible by >= 0.9 are, with 2000
    trajectories; among them the better true value ("tight") is chosen."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=2)
    table, cert = certify_tables(tables, labels, st, [ALPHA], gamma=model.gamma, initial=model.initial,
                                 maximize=False, confidence=0.9)
    feasible_in_truth = (truth["constraint"][:, 0] <= ALPHA).tolist()
    assert [r["certified"] for r in cert.candidates] == feasible_in_truth == [False, True, True, False]
    assert cert.certified and cert.choice == "tight" and torch.equal(table, tables[1])
    assert cert.constraint_bound[0] <= ALPHA
    # Bonferroni: one candidate alone is tested at 1 - delta, so its bound is tighter than among four
    _, alone = certify_tables(tables[1:2], ["tight"], st, [ALPHA], gamma=model.gamma, initial=model.initial,
                              maximize=False, confidence=0.9)
    assert alone.constraint_bound[0] < cert.candidates[1]["constraint_bound"][0]
    assert cert.confidence == pytest.approx(0.9)


def test_a_certified_candidate_worse_than_a_safe_fallback_is_not_returned(cmdp):
    """Safe improvement: with the user's fallback "tight" (feasible in truth, the best feasible
    value), the certified "least cost" policy is worse in truth, so it must not be chosen over it;
    the fallback comes back. Without a fallback and with uniform last (infeasible, so not a safe
    reference), the best certified candidate is chosen as before."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=2)
    only = tables[[2, 3]]  # "least cost" (feasible, worse than "tight" in truth), "uniform" (infeasible)
    table, cert = certify_tables(only, ["least cost", "uniform"], st, [ALPHA], gamma=model.gamma,
                                 initial=model.initial, maximize=False, confidence=0.9, fallback=tables[1],
                                 fallback_label="tight")
    assert truth["value"][2] > truth["value"][1]  # minimised: "least cost" is worse than the fallback
    assert cert.candidates[0]["certified"] and not cert.candidates[0]["improves_on_fallback"]
    assert not cert.certified and cert.choice == "fallback: tight" and torch.equal(table, tables[1])
    table, cert = certify_tables(only, ["least cost", "uniform"], st, [ALPHA], gamma=model.gamma,
                                 initial=model.initial, maximize=False, confidence=0.9)
    assert cert.certified and cert.choice == "least cost"


def test_holm_certifies_a_marginal_candidate_at_the_whole_level_once_the_others_pass(cmdp):
    """Holm's step-down by hand: "tight" and "least cost" pass at 1 - delta / 3; the 1/2 mixture of
    the optimum and "tight", with alpha set just above ITS bound at the whole level 1 - delta (an
    independently built TabularEvaluator), then passes at 1 - delta / 1, where Bonferroni (every
    candidate at 1 - delta / 3) does not certify it. Its recorded bound is the whole level's, the
    others' the first step's; the value bounds stay at 1 - delta / 3."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=2)
    mix = 0.5 * tables[0] + 0.5 * tables[1]
    cands = torch.stack([tables[1], tables[2], mix])
    common = dict(gamma=model.gamma, initial=model.initial, maximize=False)

    def bounds(level):
        return TabularEvaluator(st, None, bound="certificate", confidence=level, **common).evaluate_tables(cands)

    whole, third = bounds(0.9), bounds(1 - 0.1 / 3)
    alpha = float(whole["constraint_bound"][2, 0]) + 1e-9
    assert float(third["constraint_bound"][2, 0]) > alpha and (third["constraint_bound"][:2, 0] <= alpha).all()
    names = ["tight", "least cost", "mixture"]
    table, holm = certify_tables(cands, names, st, [alpha], confidence=0.9, **common)
    _, bonf = certify_tables(cands, names, st, [alpha], confidence=0.9, procedure="bonferroni", **common)
    assert [r["certified"] for r in bonf.candidates] == [True, True, False]
    assert [r["certified"] for r in holm.candidates] == [True, True, True]
    assert holm.data["procedure"] == "holm" and bonf.data["procedure"] == "bonferroni"
    got = torch.tensor([r["constraint_bound"][0] for r in holm.candidates], dtype=torch.float64)
    torch.testing.assert_close(got, torch.cat([third["constraint_bound"][:2, 0], whole["constraint_bound"][2:, 0]]))
    torch.testing.assert_close(torch.tensor([r["value_bound"] for r in holm.candidates], dtype=torch.float64),
                               third["value_bound"])
    g_mix = float(evaluate_policy(model, mix[None])["constraint"][0, 0])
    assert g_mix <= alpha  # the claim holds in truth
    with pytest.raises(ValueError, match="procedure"):
        certify_tables(cands, names, st, [alpha], confidence=0.9, procedure="sidak", **common)


def test_holm_claims_hold_in_truth_over_many_datasets_and_never_certify_less_than_bonferroni(cmdp):
    """60 independent datasets (20 trajectories of 10 steps) and a path of 11 mixtures from "least
    cost" to the optimum, alpha at the sixth's true G (candidates 6-11 infeasible in truth, strict):
    the share of datasets in which Holm certifies an infeasible candidate is at most delta = 0.2
    plus three binomial standard deviations, and Holm's certified set contains Bonferroni's in
    every dataset."""
    model, tables, labels, truth = cmdp
    w = torch.linspace(0, 1, 11, dtype=torch.float64)
    path = w[:, None, None] * tables[0] + (1 - w[:, None, None]) * tables[2]
    g_true = evaluate_policy(model, path)["constraint"][:, 0]
    alpha = float(g_true[5])
    names = [f"w {x:.1f}" for x in w.tolist()]
    false_claims, more = 0, 0
    for seed in range(60):
        st = _stats(model, 20, 10, seed=100 + seed)
        kw = dict(gamma=model.gamma, initial=model.initial, maximize=False, confidence=0.8, strict=True)
        ok = torch.tensor([r["certified"] for r in certify_tables(path, names, st, [alpha], **kw)[1].candidates])
        ok_b = torch.tensor([r["certified"] for r in
                             certify_tables(path, names, st, [alpha], procedure="bonferroni", **kw)[1].candidates])
        assert (ok | ~ok_b).all()  # Holm >= Bonferroni
        more += int(ok.sum() > ok_b.sum())
        false_claims += bool((ok & (g_true >= alpha)).any())
    delta, R = 0.2, 60
    assert false_claims <= delta * R + 3 * (R * delta * (1 - delta)) ** 0.5
    assert more > 0  # the step-down certifies more in some datasets: the comparison is not vacuous


def test_certify_tables_argument_errors(cmdp):
    model, tables, labels, _ = cmdp
    st = _stats(model, 10, 5, seed=3)
    with pytest.raises(ValueError, match="labels"):
        certify_tables(tables, labels[:2], st, [ALPHA], gamma=model.gamma, initial=model.initial, maximize=False)
    with pytest.raises(ValueError, match="thresholds"):
        certify_tables(tables, labels, st, [ALPHA, ALPHA], gamma=model.gamma, initial=model.initial, maximize=False)


def test_mixture_candidates_by_hand():
    search = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    mu = torch.full((2, 2), 0.5, dtype=torch.float64)
    tables, labels = mixture_candidates(search, mu)
    assert labels == ["search", "mixture 0.5", "mixture 0.25", "behaviour"]
    expected = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.75, 0.25], [0.25, 0.75]],
                             [[0.625, 0.375], [0.375, 0.625]], [[0.5, 0.5], [0.5, 0.5]]], dtype=torch.float64)
    torch.testing.assert_close(tables, expected, rtol=0, atol=0)
    # with an anchor: the mixtures are with it, and it is a candidate before the behaviour
    anchor = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    tables, labels = mixture_candidates(search, mu, anchor=anchor)
    assert labels == ["search", "mixture 0.5", "mixture 0.25", "anchored behaviour", "behaviour"]
    torch.testing.assert_close(tables[1], torch.full((2, 2), 0.5, dtype=torch.float64), rtol=0, atol=0)
    torch.testing.assert_close(tables[2], torch.tensor([[0.25, 0.75], [0.75, 0.25]], dtype=torch.float64))
    torch.testing.assert_close(tables[3], anchor, rtol=0, atol=0)
    torch.testing.assert_close(tables[4], mu, rtol=0, atol=0)


def test_a_reference_behaviour_is_never_certified_nor_counted_in_the_level(cmdp):
    """reference=True: "least cost" (G 0.95, feasible by 1.55 in truth) last, as a reference. With
    2000 trajectories it would be certified as a candidate; as a reference it is not, and "tight"
    is tested at the level it would have alone (one candidate: its bound equals the lone test's)."""
    model, tables, labels, truth = cmdp
    st = _stats(model, 2000, 20, seed=2)
    pair = tables[[1, 2]]
    kw = dict(gamma=model.gamma, initial=model.initial, maximize=False, confidence=0.9)
    _, both = certify_tables(pair, ["tight", "least cost"], st, [ALPHA], **kw)
    assert [r["certified"] for r in both.candidates] == [True, True]
    table, ref = certify_tables(pair, ["tight", "least cost"], st, [ALPHA], reference=True, **kw)
    _, alone = certify_tables(pair[:1], ["tight"], st, [ALPHA], **kw)
    assert [r["certified"] for r in ref.candidates] == [True, False]
    assert [r["candidate"] for r in ref.candidates] == [True, False]
    assert ref.candidates[0]["constraint_bound"] == alone.candidates[0]["constraint_bound"]
    assert ref.candidates[0]["constraint_bound"][0] < both.candidates[0]["constraint_bound"][0]
    assert ref.certified and ref.choice == "tight" and torch.equal(table, tables[1])
    with pytest.raises(ValueError, match="reference"):
        certify_tables(pair[:1], ["tight"], st, [ALPHA], reference=True, **kw)


def test_behaviour_is_candidate_reads_the_search_part_estimate(cmdp):
    """Uniform has G 2.99 in truth; on 2000 trajectories its estimate is within 0.2 of it, so it is a
    candidate at alpha = 3.3 and not at alpha = 2.7 (nor at 2.5, the benchmark's threshold)."""
    model, tables, _, truth = cmdp
    st = _stats(model, 2000, 20, seed=4)
    g = float(truth["constraint"][3, 0])
    kw = dict(gamma=model.gamma, initial=model.initial, maximize=False)
    assert behaviour_is_candidate(st, tables[3], [g + 0.3], **kw)
    assert not behaviour_is_candidate(st, tables[3], [g - 0.3], **kw)
    assert not behaviour_is_candidate(st, tables[3], [ALPHA], **kw)
    with pytest.raises(ValueError, match="thresholds"):
        behaviour_is_candidate(st, tables[3], [ALPHA, ALPHA], **kw)


def test_certify_folds_certifies_each_fold_on_its_own_data_and_returns_the_best(cmdp):
    """Two folds on independent datasets of 2000 trajectories: fold 0 holds "uniform" (infeasible in
    truth) and "least cost" (feasible, worse); fold 1 holds the optimum (infeasible) and "tight"
    (feasible, the best feasible value in truth). Only the feasible ones are certified; "tight" of
    fold 1 is returned. Each fold is tested at delta / 2 (its bounds are those of certify_tables at
    1 - delta / 2 on its data)."""
    model, tables, labels, truth = cmdp
    parts = [_stats(model, 2000, 20, seed=s) for s in (6, 7)]
    kw = dict(gamma=model.gamma, initial=model.initial, maximize=False)
    folds = [(tables[[3, 2]], ["uniform", "least cost"], parts[1]), (tables[[0, 1]], ["optimum", "tight"], parts[0])]
    table, cert = certify_folds(folds, [ALPHA], confidence=0.9, **kw)
    assert [r["certified"] for r in cert.candidates] == [False, True, False, True]
    assert [r["fold"] for r in cert.candidates] == [0, 0, 1, 1]
    feasible = [bool(truth["constraint"][m, 0] <= ALPHA) for m in (3, 2, 0, 1)]
    assert feasible == [False, True, False, True]
    assert cert.certified and cert.choice == "tight (fold 1)" and torch.equal(table, tables[1])
    assert cert.confidence == pytest.approx(0.9) and cert.data["fold"] == 1 and cert.data["folds"] == 2
    _, half = certify_tables(tables[[0, 1]], ["optimum", "tight"], parts[0], [ALPHA], confidence=0.95, **kw)
    assert cert.candidates[3]["constraint_bound"] == half.candidates[1]["constraint_bound"]
    # nothing certifiable anywhere (alpha below every true G): fold 0's fallback decision stands
    low = float(truth["constraint"][:, 0].min()) - 0.2
    table, cert = certify_folds(folds, [low], confidence=0.9, **kw)
    assert not cert.certified and cert.choice.startswith("fallback") and "(fold" not in cert.choice
    with pytest.raises(ValueError, match="one per fold"):
        certify_folds(folds, [ALPHA], confidence=0.9, data_info=[{}], **kw)
    with pytest.raises(ValueError, match="at least one fold"):
        certify_folds([], [ALPHA], confidence=0.9, **kw)


# --------------------------------------------------------------------------- 5. end to end
def _counted_model(td, model: CMDPModel) -> CMDPModel:
    """The empirical CMDP counted straight from the transitions (every pair must be visited)."""
    S, A = model.num_states, model.num_actions
    s, a, s2 = td["observation"].long(), td["action"].long(), td["next", "observation"].long()
    n = torch.bincount((s * A + a) * S + s2, minlength=S * A * S).reshape(S, A, S).double()
    visits = n.sum(-1)
    assert (visits > 0).all()
    r = torch.zeros(S * A, dtype=torch.float64).index_add_(0, s * A + a, td["next", "reward"][:, 0].double())
    c = torch.zeros(S * A, dtype=torch.float64).index_add_(0, s * A + a, td["next", "cost"][:, 0].double())
    return CMDPModel(n / visits[..., None], r.reshape(S, A) / visits, (c.reshape(S, A) / visits)[..., None],
                     model.initial, model.gamma, maximize=model.maximize)


def test_a_policy_certified_on_held_out_data_is_feasible_in_truth(cmdp):
    """Over 10 seeds: collect 300 uniform trajectories, split them half and half, search on the
    search part, certify the search policy, its mixtures with the recorded behaviour and the
    behaviour on the held-out part at 90%. alpha = 2.5 binds (the unconstrained optimum has G
    4.17) and the behaviour is infeasible (G 2.99). Two searches:

    * CEM on the search part's certificate bound (bound_key="constraint_bound"): conservative,
      certified in most seeds (at least 5 of 10 asserted, so the check is not vacuous);
    * the plug-in LP optimum of the search part's empirical model at alpha: it sits on the
      empirical boundary, so it is infeasible in truth in some seeds (3 of 10 measured, asserted
      >= 2), which the certificate must not pass (measured: never certified, the behaviour's
      mixtures being infeasible too; CEM's search policy certified in 10 of 10).

    Every certified choice must have exact G <= alpha."""
    model, _, _, _ = cmdp
    S, A = model.num_states, model.num_actions
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    certified = {"cem": [], "plug-in": []}
    plug_in_infeasible = 0
    for seed in range(10):
        data = collect(FiniteCMDPEnv(model, batch_size=[300], horizon=20), UniformBehaviour(A), 20, seed=50 + seed)
        search, held = split_trajectories(data.transitions(), 0.5, seed=seed)
        search_stats = TabularStatistics.from_dataset(search, S, A)
        held_stats = TabularStatistics.from_dataset(held, S, A)
        ev = TabularEvaluator(search_stats, pop, gamma=model.gamma, initial=model.initial, maximize=False,
                              bound="certificate", confidence=0.9)
        cem = ConstrainedCEM(ev, GaussianSearchDistribution(torch.zeros(pop.param_dim, dtype=torch.float64)), ALPHA,
                             num_samples=40, elite_fraction=0.2, maximize=False, bound_key="constraint_bound", seed=seed)
        cem.run(8)
        plug_in = solve_cmdp_lp(_counted_model(search, model), [ALPHA]).policy.double()
        plug_in_infeasible += float(evaluate_policy(model, plug_in)["constraint"][0]) > ALPHA
        mu = behaviour_table(search_stats)
        for name, search_table in (("cem", ev.policy_tables(cem.mean[None])[0]), ("plug-in", plug_in)):
            tables, labels = mixture_candidates(search_table, mu)
            table, cert = certify_tables(tables, labels, held_stats, [ALPHA], gamma=model.gamma,
                                         initial=model.initial, maximize=False, confidence=0.9)
            g_true = float(evaluate_policy(model, table)["constraint"][0])
            if cert.certified:
                assert g_true <= ALPHA, (name, seed, cert.choice, g_true)
                assert cert.choice != "behaviour"  # infeasible in truth by 0.49
                certified[name].append(cert.choice)
            else:
                # the behaviour is infeasible in truth by 0.49: when its own estimate says so, the
                # least-violating candidate comes back instead, uncertified
                assert cert.choice.startswith("fallback") and "NOT certified" in cert.message()
    assert len(certified["cem"]) >= 5, certified
    assert plug_in_infeasible >= 2, plug_in_infeasible


def test_cross_fitted_certified_policies_are_feasible_in_truth(cmdp):
    """certified_tabular_cce(cross_fit=True) over 6 seeds of 300 uniform trajectories (alpha = 2.5 binds,
    the uniform behaviour is infeasible, so each fold's only candidate is its search's policy):
    every certified policy has exact G <= alpha, the certificate holds both folds' candidates (one
    search policy each, the behaviour a reference), and the returned table is the chosen fold's
    search policy; at least 3 of 6 seeds certify (measured: 6)."""
    model, _, _, _ = cmdp
    S, A = model.num_states, model.num_actions
    certified = 0
    for seed in range(6):
        data = collect(FiniteCMDPEnv(model, batch_size=[300], horizon=20), UniformBehaviour(A), 20, seed=80 + seed)
        res = certified_tabular_cce(data, S, A, [ALPHA], gamma=model.gamma, initial=model.initial, maximize=False,
                                    confidence=0.9, iterations=8, samples=40, elite_fraction=0.2, seed=seed,
                                    cross_fit=True, ladder=())  # no rungs (tests/certification/test_ladder.py)
        cert = res.certificate
        assert [(r["label"], r["fold"], r["candidate"]) for r in cert.candidates] == [
            ("search", 0, True), ("behaviour", 0, False), ("search", 1, True), ("behaviour", 1, False)]
        assert len(res.folds) == 2 and torch.equal(res.folds[0][0], res.search_policy)
        if cert.certified:
            certified += 1
            fold = 1 if cert.choice.endswith("(fold 1)") else 0
            assert torch.equal(res.policy, res.folds[fold][0])
            g_true = float(evaluate_policy(model, res.policy)["constraint"][0])
            assert g_true <= ALPHA and g_true <= cert.constraint_bound[0] + 1e-9
    assert certified >= 3, certified
