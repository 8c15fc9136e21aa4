"""The importance mass (functional/doubly_robust.py: importance_mass, mass_consistent) against independent truth:
its mean under the behaviour summed exactly over every path of a small MDP with terminations and a time
limit, and the doubly robust evaluator and held-out check refusing a target the data do not cover."""
from __future__ import annotations

import itertools

import torch
from factories import path_mdp
from tensordict import TensorDict

import safe_cce_envs as envs
from safe_cce.data import collect
from safe_cce.data.torchrl_dataset import make_behaviour
from safe_cce.modules import OneHotFeatures, SoftmaxPopulation
from safe_cce.pipelines.offline_cce import certify_parameters
from safe_cce.prediction import LSTDQEvaluator
from safe_cce.prediction.functional.doubly_robust import importance_mass, mass_consistent

F64 = torch.float64


def test_the_mass_has_mean_exactly_one_under_the_behaviour_for_any_target():
    # a 3-state, 2-action MDP, termination chances per pair, a time limit of 4 steps: summing M over every
    # path weighted by its behaviour probability gives 1 (to rounding) for random targets, and each target's
    # M differs from 1 on single paths (the identity is an average, not a per-path fact)
    S, A, gamma = 3, 2, 0.8
    m = path_mdp(0, S, A, L=4)
    paths, behaviour, traj, step, s_of, a_of = (m[k] for k in ("paths", "behaviour", "traj", "step", "s_of", "a_of"))
    assert abs(float(m["prob"].sum()) - 1.0) < 1e-12  # the enumeration is complete
    targets = torch.softmax(2.0 * torch.randn(3, S, A, generator=m["g"], dtype=F64), -1)  # [N, S, A]
    log_ratio = (targets[:, s_of, a_of] / behaviour[s_of, a_of]).log()  # [N, T]
    mass = importance_mass(log_ratio, traj, step, gamma, len(paths))  # [N, paths]
    torch.testing.assert_close(mass @ m["prob"], torch.ones(3, dtype=F64), rtol=0, atol=1e-12)
    assert (mass - 1).abs().max() > 0.5
    # the behaviour as its own target: every path's mass is 1
    own = importance_mass(torch.zeros(1, traj.shape[0], dtype=F64), traj, step, gamma, len(paths))
    torch.testing.assert_close(own, torch.ones_like(own))


def test_the_consistency_test_by_hand():
    def test(mass, z):
        J = mass.shape[-1]
        return bool(mass_consistent(mass.mean(-1), mass.std(-1) / J**0.5, z)[0])

    # a sample that missed the heavy paths: every mass small and close together
    tight_low = torch.full((1, 40), 0.3, dtype=F64) + 0.01 * torch.arange(40, dtype=F64) / 40
    assert not test(tight_low, 4.75)
    assert test(torch.tensor([[0.0, 0.0, 0.0, 4.0]], dtype=F64), 0.1)  # mean 1 exactly, se 1
    off = torch.tensor([[0.0, 0.0, 0.0, 2.0]], dtype=F64)  # mean 0.5, se 0.5: 1 se below 1
    assert test(off, 1.01) and not test(off, 0.99)


class _Massed:
    """Given estimates with a tiny standard error and given importance masses."""

    def __init__(self, mass, mass_std):
        self.mass, self.mass_std = torch.tensor(mass, dtype=F64), torch.tensor(mass_std, dtype=F64)

    def __call__(self, theta):
        n = theta.shape[0]
        return TensorDict(value=torch.full((n,), 10.0), constraint=torch.full((n, 1), 0.5),
                          value_std=torch.full((n,), 1e-3), constraint_std=torch.full((n, 1), 1e-3),
                          importance_mass=self.mass[:n], importance_mass_std=self.mass_std[:n], batch_size=[n])


def test_a_candidate_whose_sample_missed_its_paths_is_not_certified():
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=F64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    # the search's mass 0.4 +- 0.05 lies 12 se from 1; the fallback's 1 +- 0 is the behaviour's
    cert = certify_parameters(cand, _Massed([0.4, 1.0], [0.05, 0.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng)
    search = cert["candidates"][0]
    assert not search["certified"] and not search["importance_mass_ok"]
    assert cert["choice"] == "fallback" and cert["certified"]
    # alone, it comes back NOT certified, and the message says why
    cert = certify_parameters({"search": torch.zeros(2)}, _Massed([0.4], [0.05]), torch.tensor([2.0]),
                              confidence=0.95, signal_range=rng)
    assert not cert["certified"] and "importance weights average 0.4" in cert["message"]
    # a mass 1 se from 1 is consistent: the same estimates are certified
    cert = certify_parameters({"search": torch.zeros(2)}, _Massed([0.95], [0.05]), torch.tensor([2.0]),
                              confidence=0.95, signal_range=rng)
    assert cert["certified"] and cert["candidates"][0]["importance_mass_ok"]


def test_the_doubly_robust_evaluator_flags_a_target_the_data_do_not_cover():
    # chain walk, uniform behaviour, 8 copies x 200 steps; the target takes action 0 with probability about
    # 1 - 1e-9 everywhere: its ratios are 2^t on the rare all-zero paths and about 0 elsewhere
    env = envs.make("chain_walk")
    data = collect(envs.make("chain_walk", batch_size=[8]), make_behaviour("uniform", env), 200, seed=0)
    S, A = env.num_states, env.num_actions
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    far = torch.zeros(A, S)
    far[0] = 20.0
    theta = torch.stack([torch.zeros(A * S), far.reshape(-1)])
    ev = LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=env.gamma, correction="doubly_robust")
    out = ev(theta)
    assert "importance_mass" in ev.out_keys
    mass, se = out["importance_mass"], out["importance_mass_std"]
    assert abs(float(mass[0]) - 1) < 1e-6 and float(se[0]) < 1e-6  # the behaviour itself
    assert float(mass[1]) < 0.5 and abs(float(mass[1]) - 1) > 4.75 * float(se[1])
    assert out["attainable"].tolist() == [True, False]
    # LSTDQ alone weighs no path: no mass keys
    assert "importance_mass" not in LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=env.gamma).out_keys
