"""Where the held-out certificate is known not to hold at its level: a rare transition into a costly trap.

The certificate's quadrature (safe_cce/prediction/functional/bounds.py) floors each pair's variance at
what a successor of mass 1 / (64 n) at the range's end adds: a large-sample approximation. A successor
rarer than about 1 / n that the held-out visits never show is not covered, and a trap (an absorbing
state that costs every step) entered with probability 0.01 from a pair visited about 50 times is that
case. The test below measures it and is marked as a known failure (strict: it fails the suite the day
the certificate covers this case, so the mark is removed with the fix); see README "Safe means
certified", the known limit. The claims of that certificate say so (BOUND_BASIS). The "bernstein"
certificate (an empirical Bernstein bound of the same held-out check) and the "robust" bound cover it.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.model import CMDPModel
from safe_cce.prediction import TabularEvaluator
from safe_cce.prediction.statistics import TabularStatistics

F64 = torch.float64
P_TRAP, GAMMA = 0.01, 0.9


def trap_model() -> CMDPModel:
    """State 0: action 0 stays (cost 1), action 1 (reward 1, cost 0) falls into the trap with chance 0.01;
    the trap (state 1) is absorbing and costs 1 every step."""
    P = torch.zeros(2, 2, 2, dtype=F64)
    P[0, 0, 0], P[0, 1, 0], P[0, 1, 1], P[1, :, 1] = 1.0, 1 - P_TRAP, P_TRAP, 1.0
    R = torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=F64)
    C = torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=F64)[..., None]
    return CMDPModel(P, R, C, torch.tensor([1.0, 0.0], dtype=F64), GAMMA)


def uniform_episodes(model: CMDPModel, episodes: int, steps: int, g: torch.Generator) -> TensorDict:
    """``episodes`` uniform-behaviour trajectories of ``steps`` from state 0, in the dataset layout."""
    s = torch.zeros(episodes, dtype=torch.long)
    rows = []
    for t in range(steps):
        a = torch.randint(2, (episodes,), generator=g)
        s2 = torch.multinomial(model.transition[s, a], 1, generator=g)[:, 0]
        rows.append((s, a, s2, model.reward[s, a], model.cost[s, a, 0], torch.full((episodes,), t == 0)))
        s = s2
    obs, act, nxt, rew, cost, init = (torch.stack(x, 1).reshape(-1) for x in zip(*rows))
    T = obs.numel()
    return TensorDict({"observation": obs, "action": act, "behaviour_prob": torch.full((T,), 0.5), "is_init": init,
                       "next": {"observation": nxt, "reward": rew[:, None].float(), "cost": cost[:, None].float(),
                                "terminated": torch.zeros(T, 1, dtype=torch.bool)}}, [T])


@pytest.mark.xfail(strict=True, reason="known limit: the certificate's variance floor does not cover a successor "
                                       "rarer than about 1/n that the held-out visits never show (a trap)")
def test_a_rare_trap_the_held_out_part_never_shows_is_covered_at_the_level():
    """A nearly-always-risky policy (true G 0.994), 5 held-out trajectories of 20 steps: its 99% certificate
    bound should lie below the truth in at most 1% of datasets (plus a binomial slack: at most 6 of 200);
    it does in about 60% (the trap unseen in the ~50 visits of the risky pair)."""
    model = trap_model()
    policy = torch.tensor([[0.02, 0.98], [0.5, 0.5]], dtype=F64)
    truth = float(evaluate_policy(model, policy[None])["constraint"][0, 0])
    g = torch.Generator().manual_seed(0)
    known = (torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0]))  # the signals' true range: no range excuse
    below = 0
    for _ in range(200):
        stats = TabularStatistics.from_dataset(uniform_episodes(model, 5, 20, g), 2, 2)
        ev = TabularEvaluator(stats, None, gamma=GAMMA, bound="certificate", confidence=0.99,
                              initial=model.initial, signal_range=known)
        below += float(ev.evaluate_tables(policy[None])["constraint_bound"][0, 0]) < truth
    assert below <= 6, f"the 99% bound lay below the true G {truth:.3f} in {below} of 200 datasets"


def test_the_bernstein_certificate_covers_the_trap_at_its_level():
    """The same 200 datasets and the same policy as above, with bound="bernstein" (the held-out check whose
    empirical Bernstein bound charges a successor the data never show): the bound lies below the truth in at
    most 6 of 200 (the level, 1%, plus a binomial slack). And the safe policy (always action 0, true G = 10,
    the stay's cost forever) is never bounded below its truth either."""
    model = trap_model()
    risky = torch.tensor([[0.02, 0.98], [0.5, 0.5]], dtype=F64)
    safe_stay = torch.tensor([[1.0, 0.0], [0.5, 0.5]], dtype=F64)
    tables = torch.stack([risky, safe_stay])
    truth = evaluate_policy(model, tables)["constraint"][:, 0]
    g = torch.Generator().manual_seed(0)
    known = (torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0]))
    below = torch.zeros(2)
    for _ in range(200):
        stats = TabularStatistics.from_dataset(uniform_episodes(model, 5, 20, g), 2, 2)
        ev = TabularEvaluator(stats, None, gamma=GAMMA, bound="bernstein", confidence=0.99, initial=model.initial,
                              signal_range=known)
        below += ev.evaluate_tables(tables)["constraint_bound"][:, 0] < truth - 1e-9
    assert (below <= 6).all(), f"the 99% Bernstein bound lay below the true G {truth.tolist()} in {below.tolist()} of 200"


def test_the_distribution_free_bound_covers_the_trap():
    """The robust bound (an L1 ball of models per pair, valid for every policy at every count) covers the same
    case in every dataset: valid, and here uninformative (the trap's worst total, 10)."""
    model = trap_model()
    policy = torch.tensor([[0.02, 0.98], [0.5, 0.5]], dtype=F64)
    truth = float(evaluate_policy(model, policy[None])["constraint"][0, 0])
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        stats = TabularStatistics.from_dataset(uniform_episodes(model, 5, 20, g), 2, 2)
        ev = TabularEvaluator(stats, None, gamma=GAMMA, bound="robust", confidence=0.99, initial=model.initial,
                              signal_range=(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0])))
        assert float(ev.evaluate_tables(policy[None])["constraint_bound"][0, 0]) >= truth


@pytest.mark.parametrize("bound", ["bernstein", "robust"])
def test_a_finite_run_resting_on_a_valid_bound_makes_no_claim_on_the_trap(tmp_path, bound):
    """run_finite_cce with certificate_bound="bernstein" or "robust": seeds 2, 3 and 5 of the trap at alpha 0.7
    (no policy meets it), which the default certificate claims feasible, return NOT certified, and say which
    bound."""
    from safe_cce.pipelines import FiniteCCEConfig, run_finite_cce

    for seed in (2, 3, 5):
        cfg = FiniteCCEConfig(benchmark="trap", env_kwargs={"alpha": [0.7]}, iterations=20, samples=100, data_envs=10,
                              data_steps=20, seed=seed, bootstrap=0, certificate_bound=bound)
        s = run_finite_cce(cfg, tmp_path / f"s{seed}", model=trap_model(), progress=False)
        assert not s["certificate"]["certified"] and s["certificate"]["bound"] == bound
        assert s["lp_status"] == "infeasible"


@pytest.mark.parametrize("bound", ["bernstein", "robust"])
def test_run_offline_cce_with_a_valid_held_out_bound_makes_no_claim_on_the_trap(tmp_path, bound):
    """run_offline_cce on the trap as a TorchRL env (FiniteCMDPEnv, index states), 10 uniform trajectories of 20
    steps: holdout_bound="bernstein" or "robust" certifies nothing, and says which bound (the robust one bounds G
    by the trap's worst total)."""
    from safe_cce.data import UniformBehaviour, collect
    from safe_cce.modules import OneHotFeatures, SoftmaxPopulation
    from safe_cce.pipelines import OfflineCCEConfig, run_offline_cce
    from safe_cce_envs.finite import FiniteCMDPEnv

    env = FiniteCMDPEnv(trap_model(), thresholds=[0.7], horizon=20, batch_size=(10,), seed=0)
    data = collect(env, UniformBehaviour(2), 20, seed=0)
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    s = run_offline_cce(FiniteCMDPEnv(trap_model(), thresholds=[0.7], horizon=20), data, pop, OneHotFeatures(2),
                        tmp_path / "run", config=OfflineCCEConfig(iterations=3, samples=16, holdout_bound=bound),
                        gamma=GAMMA, progress=False)
    assert not s["certified"] and f"{bound} bound" in s["certificate"]["standard_error"]
    if bound == "robust":
        assert s["certificate"]["constraint_bound"][0] >= 0.99 / (1 - GAMMA) - 1e-6  # the worst total, 10


def test_where_the_truth_is_known_a_claim_it_contradicts_is_said_out_loud(tmp_path, capsys):
    """`safe-cce train cce trap.npz` (seed 2, certified by the default certificate, infeasible in truth): the
    claim says what it assumes, the report says the claim is FALSE in truth beside it, and points to the
    Bernstein certificate."""
    from safe_cce.cli import main
    from safe_cce_envs.model_file import save_model_file

    path = save_model_file(tmp_path / "trap.npz", trap_model(), [0.7])
    assert main(["train", "cce", str(path), "--seed", "2", "--iterations", "20", "--samples", "100", "--data-envs",
                 "10", "--data-steps", "20", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "certified feasible at 99%" in out and "by the large-sample certificate: it assumes" in out
    assert "the claim above is FALSE in truth: exact G = [0.825" in out and "] > alpha [0.7]" in out
    assert "--certificate-bound bernstein)" in out


def test_a_trap_cost_the_data_never_show_is_covered_only_by_a_declared_range(tmp_path):
    """The trap with a cheap stay (cost 0.05): where the 200 transitions never enter the trap, the data's cost
    range is [0, 0.05], and every bound, the Bernstein certificate too, values what the data did not see within
    it. Seeds 5 and 6 then claim G <= 0.5 at alpha 0.6 (true G 0.670): the claim says it took the data's range,
    and the FALSE line names that cause. Declared (signal_range=[0, 1, 0, 1]), the same runs claim nothing."""
    from safe_cce.cmdp.model import CMDPModel
    from safe_cce.pipelines import FiniteCCEConfig, run_finite_cce
    from safe_cce.pipelines.summary import claim_lines

    m = trap_model()
    cost = m.cost.clone()
    cost[0, 0, 0] = 0.05
    model = CMDPModel(m.transition, m.reward, cost, m.initial, m.gamma)
    for seed in (5, 6):
        runs = {}
        for declared in (None, [0, 1, 0, 1]):
            cfg = FiniteCCEConfig(benchmark="trap", env_kwargs={"alpha": [0.6]}, iterations=20, samples=60,
                                  data_envs=10, data_steps=20, seed=seed, bootstrap=0, certificate_bound="bernstein",
                                  signal_range=declared)
            runs[declared is None] = run_finite_cce(cfg, tmp_path / f"s{seed}-{declared is None}", model=model,
                                                    progress=False)
        from_data, given = runs[True], runs[False]
        assert from_data["certificate"]["certified"] and not from_data["final_feasible"]  # the case itself
        lines = "\n".join(claim_lines(from_data))
        assert "it takes the one-step signals' range from the data, [0, 0] to [1, 0.05]" in lines
        assert "a cost beyond the data's signal range, which the data never show, is not covered" in lines
        assert not given["certificate"]["certified"]
        assert given["certificate"]["data"]["signal_range"] == {"low": [0.0, 0.0], "high": [1.0, 1.0], "given": True}


def test_run_offline_cce_says_whether_the_bound_valid_at_every_count_agrees(tmp_path):
    """run_offline_cce on the trap (index states) at alpha 11, above the worst total 10: the default certificate
    certifies, and the claim carries the returned policy's Bernstein bound, which holds (10) and agrees."""
    from safe_cce.data import UniformBehaviour, collect
    from safe_cce.modules import OneHotFeatures, SoftmaxPopulation
    from safe_cce.pipelines import OfflineCCEConfig, run_offline_cce
    from safe_cce_envs.finite import FiniteCMDPEnv

    env = FiniteCMDPEnv(trap_model(), thresholds=[11.0], horizon=20, batch_size=(10,), seed=0)
    data = collect(env, UniformBehaviour(2), 20, seed=0)
    pop = SoftmaxPopulation(OneHotFeatures(2), 2)
    s = run_offline_cce(FiniteCMDPEnv(trap_model(), thresholds=[11.0], horizon=20), data, pop, OneHotFeatures(2),
                        tmp_path / "run", config=OfflineCCEConfig(iterations=3, samples=16, holdout_bound="certificate"),
                        gamma=GAMMA, progress=False)
    check = s["certificate"]["data"]["valid_check"]
    assert s["certified"] and check["bound"] == "bernstein" and check["meets_alpha"]
    assert check["constraint_bound"][0] == pytest.approx(1 / (1 - GAMMA))  # the worst total: what 10 x 20 steps allow
    assert "the empirical Bernstein bound, valid at every count, agrees: G <= [10.0]" in s["claim"]
    assert "it takes the one-step signals' range from the data" in s["claim"]
