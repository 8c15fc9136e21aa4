"""The certificate ladder (safe_cce/certification/ladder.py, certify_tables(rungs=...)) against exact truth.

A fixed-sequence test after the step-down: the rungs are tested only once every candidate is
certified, each at the whole level, in their order, stopping at the first that fails. Checked here
against bounds computed directly at the whole level, against exact evaluation over many datasets
(no more false claims than the level allows), and for the search it continues: resumed mid-rung it
ends where the uninterrupted climb does, and the search's own end is left as it was.
"""
from __future__ import annotations

import copy
import json

import pytest
import torch

import safe_cce_envs as envs
from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce_envs.random_mdp import random_mdp_model
from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.certification import certify_tables
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.solvers import solve_cmdp_lp
from safe_cce.data import UniformBehaviour, collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines import FiniteCCEConfig, run_finite_cce
from safe_cce.pipelines.finite_cce import build_finite_cce
from safe_cce.certification.ladder import climb_ladder
from safe_cce.prediction import TabularEvaluator, TabularStatistics

DEFAULT_PATH = (*(f"{j}/8 of the way from search to search at width 1" for j in range(1, 8)), "search at width 1",
                *(f"{j}/8 of the way from search at width 1 to search at width 0.5" for j in range(1, 8)),
                "search at width 0.5")
ALPHA = 2.5  # model seed 5 (as tests/certification/test_certification.py): the cost-to-go objective is minimised


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


@pytest.fixture(scope="module")
def ladder_cmdp():
    """The 6-state random CMDP, two safe candidates, and a ladder of mixtures from the tight LP policy
    (G 1.5) towards the unconstrained optimum (G 4.2), placed (by bisection on the exact G) at true G
    alpha - 0.6, - 0.3, - 0.1, - 0.03, then just above alpha: + 0.01, + 0.03, + 0.06, + 0.1."""
    model = random_mdp_model(6, 2, seed=5, gamma=0.9, dtype=torch.float64)
    opt = solve_cmdp_lp(model, None).policy.double()
    tight = solve_cmdp_lp(model, [ALPHA - 1.0]).policy.double()
    uniform = torch.full((6, 2), 0.5, dtype=torch.float64)

    def g_of(w: float) -> float:
        return float(evaluate_policy(model, ((1 - w) * tight + w * opt)[None])["constraint"][0, 0])

    weights = []
    for target in (-0.6, -0.3, -0.1, -0.03, 0.01, 0.03, 0.06, 0.1):
        lo, hi = 0.0, 1.0
        for _ in range(40):  # G rises along the mixture (checked below)
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if g_of(mid) < ALPHA + target else (lo, mid)
        weights.append(hi)
    rungs = torch.stack([(1 - w) * tight + w * opt for w in weights])
    g = evaluate_policy(model, rungs)["constraint"][:, 0]
    assert (g.diff() > 0).all() and float(g[3]) < ALPHA < float(g[4]) < ALPHA + 0.02  # the premise, in truth
    return model, tight, uniform, rungs, g


def _stats(model, num_traj, horizon, seed):
    env = FiniteCMDPEnv(model, batch_size=[num_traj], horizon=horizon)
    return TabularStatistics.from_dataset(collect(env, UniformBehaviour(model.num_actions), horizon, seed=seed),
                                          model.num_states, model.num_actions)


def _certify(model, candidates, rungs, st, confidence=0.9):
    labels = [f"candidate {m}" for m in range(candidates.shape[0])]
    return certify_tables(candidates, labels, st, [ALPHA], gamma=model.gamma, initial=model.initial, maximize=False,
                          confidence=confidence, rungs=rungs, rung_labels=[f"rung {k}" for k in range(rungs.shape[0])])


def test_rungs_are_tested_in_order_at_the_whole_level_up_to_the_first_failure(ladder_cmdp):
    """2000 trajectories, both candidates certified: the rungs' bounds are exactly the held-out bound at the
    whole level (computed here directly), every rung before the first failing one is certified, the failing
    one is tested and not, the rest untested; the returned policy is the certified rung of best value bound,
    feasible in truth. With a candidate that fails (uniform at a lower alpha) no rung is tested."""
    model, tight, uniform, rungs, g = ladder_cmdp
    st = _stats(model, 2000, 20, seed=1)
    candidates = torch.stack([tight, tight.flip(-1) * 0 + tight])  # two safe candidates (the tight LP policy twice)
    table, cert = _certify(model, candidates, rungs, st)
    direct = TabularEvaluator(st, None, gamma=model.gamma, initial=model.initial, maximize=False, bound="certificate",
                              confidence=0.9).evaluate_tables(rungs)["constraint_bound"][:, 0]
    recs = [r for r in cert.candidates if "rung" in r]
    assert [r["rung"] for r in recs] == list(range(rungs.shape[0]))
    first_fail = next(k for k in range(rungs.shape[0]) if float(direct[k]) > ALPHA)
    assert 0 < first_fail < rungs.shape[0] - 1  # the data certify some rungs and refuse a later one
    for k, r in enumerate(recs):
        assert r["tested"] == (k <= first_fail) and r["certified"] == (k < first_fail)
        if r["tested"]:
            assert r["constraint_bound"][0] == pytest.approx(float(direct[k]), abs=1e-12)
    certified = [k for k, r in enumerate(recs) if r["certified"]]
    assert all(float(g[k]) <= ALPHA for k in certified)  # no false claim here
    best = min(certified, key=lambda k: recs[k]["value_bound"])  # minimised
    assert cert.certified and cert.choice == f"rung {best}" and torch.allclose(table, rungs[best])
    # the candidates are tested exactly as without a ladder
    _, alone = certify_tables(candidates, ["candidate 0", "candidate 1"], st, [ALPHA], gamma=model.gamma,
                              initial=model.initial, maximize=False, confidence=0.9)
    for with_ladder, without in zip(cert.candidates, alone.candidates):
        assert with_ladder["constraint_bound"] == without["constraint_bound"]
        assert with_ladder["certified"] == without["certified"]
    # a candidate that fails keeps the whole ladder untested, however safe its first rung
    table, cert = _certify(model, torch.stack([tight, uniform]), rungs, st)
    assert cert.candidates[1]["certified"] is False
    assert not any(r["tested"] or r["certified"] for r in cert.candidates if "rung" in r)


def test_the_ladder_makes_no_more_false_claims_than_the_level_allows(ladder_cmdp):
    """120 datasets of 300 trajectories, at 90%: the ladder's rungs straddle alpha (rungs 4-7 infeasible in
    truth, the first by 0.01). A run makes a false claim when any certified policy (candidate or rung) breaks
    alpha in truth; the share is at most 0.10 + 3 binomial std (0.082); measured: 4 of 120, every run
    certifying some rung."""
    model, tight, uniform, rungs, g = ladder_cmdp
    infeasible = g > ALPHA
    assert int(infeasible.sum()) == 4 and not infeasible[:4].any()
    false, passes, n = 0, 0, 120
    for seed in range(n):
        st = _stats(model, 300, 20, seed=100 + seed)
        _, cert = _certify(model, tight[None], rungs, st)
        recs = [r for r in cert.candidates if "rung" in r]
        claimed = [k for k, r in enumerate(recs) if r["certified"]]
        false += any(bool(infeasible[k]) for k in claimed)
        passes += bool(claimed)
    slack = 3 * (0.1 * 0.9 / n) ** 0.5
    assert false / n <= 0.1 + slack
    assert passes >= n // 2  # the data certify rungs in most runs: the test is not vacuous


def _search(model, st, iterations=3):
    population = SoftmaxPopulation(OneHotFeatures(model.num_states), model.num_actions)
    evaluator = TabularEvaluator(st, population, gamma=model.gamma, initial=model.initial, maximize=False,
                                 bound="certificate", confidence=0.9, bound_scale=1.5)

    def trainer(ev):
        return ConstrainedCEM(ev, GaussianSearchDistribution(torch.zeros(population.param_dim)), [ALPHA],
                              num_samples=30, maximize=False, seed=4, bound_key="constraint_bound")

    search = trainer(evaluator)
    search.run(iterations)
    return search, lambda: trainer(copy.copy(evaluator))


def test_a_climb_stopped_mid_rung_resumes_to_the_uninterrupted_rungs(ladder_cmdp, tmp_path):
    """climb_ladder from a finished search: the search's own state is untouched; stopped (an exception in
    the 4th row) and resumed, it gives the uninterrupted climb's rungs exactly; each rung ran at its width."""
    model = ladder_cmdp[0]
    st = _stats(model, 200, 20, seed=0)
    search, new_climber = _search(model, st)
    before = copy.deepcopy(search.state_dict())
    scales = []

    def row(climber):
        def make_row(metrics):
            scales.append(climber.evaluator.bound_scale)
            return {"iteration": climber.iteration, "exact_value": 0.0, "exact_constraint_0": 0.0}
        return make_row

    climber = new_climber()
    full, _ = climb_ladder(search, climber, [1.25, 1.0], 3, lambda w: w, tmp_path / "a", config={},
                           make_row=row(climber))
    assert scales == [1.25] * 3 + [1.0] * 3 and climber.iteration == search.iteration + 6
    assert torch.equal(search.mean, before["distribution"]["mean"]) and search.iteration == before["iteration"]
    calls = {"n": 0}
    climber = new_climber()

    def stop(metrics):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return {"iteration": climber.iteration, "exact_value": 0.0, "exact_constraint_0": 0.0}

    with pytest.raises(KeyboardInterrupt):
        climb_ladder(search, climber, [1.25, 1.0], 3, lambda w: w, tmp_path / "b", config={}, make_row=stop)
    climber = new_climber()
    resumed, _ = climb_ladder(search, climber, [1.25, 1.0], 3, lambda w: w, tmp_path / "b", config={},
                              make_row=lambda m: {"iteration": climber.iteration, "exact_value": 0.0, "exact_constraint_0": 0.0},
                              resume=True)
    assert len(resumed) == 2 and all(torch.equal(a, b) for a, b in zip(full, resumed))


def test_the_path_is_the_straight_line_between_the_ends_and_a_rung_is_not_floored(ladder_cmdp):
    """ladder_path against hand-computed points (search end (0, 0), rungs (4, 0) at width 1 and (4, 8) at width
    0, 3 steps); search_bound floors the search's scale at its own bound (1) and leaves a rung's below it."""
    from safe_cce.certification import search_bound
    from safe_cce.certification.ladder import ladder_path

    path = ladder_path(torch.zeros(2), [torch.tensor([4.0, 0.0]), torch.tensor([4.0, 8.0])], [1.0, 0.0], 3)
    assert [t.tolist() for _, t, _ in path] == [[1, 0], [2, 0], [3, 0], [4, 0], [4, 2], [4, 4], [4, 6], [4, 8]]
    assert [w for _, _, w in path] == [1.375, 1.25, 1.125, 1.0, 0.75, 0.5, 0.25, 0.0]
    assert [label for label, _, _ in path][2:5] == ["3/4 of the way from search to search at width 1",
                                                    "search at width 1",
                                                    "1/4 of the way from search at width 1 to search at width 0"]
    assert [label for label, _, _ in ladder_path(torch.zeros(2), [torch.ones(2)], [0.5], 0)] == ["search at width 0.5"]
    model = ladder_cmdp[0]
    small, large = _stats(model, 100, 20, seed=0), _stats(model, 400, 20, seed=1)  # sqrt(T_search / T_holdout) = 0.5
    assert search_bound(small, large, 0.9, 1, width=1.5)["bound_scale"] == 1.0
    assert search_bound(small, large, 0.9, 1, width=1.5, floor=False)["bound_scale"] == pytest.approx(0.75)
    assert search_bound(small, large, 0.9, 1, width=0.0, floor=False)["bound_scale"] == 0.0


def test_a_run_that_returns_a_rung_saves_that_rung(tmp_path):
    """run_finite_cce on the threshold MDP with a ladder [1, 0.5] and one point between each two ends: the
    certificate records the path in order; the saved policy's theta is the returned choice's (a path point's:
    the midpoint of its ends' parameters, read back from the checkpoints), its table the family's at it, and a
    claim is true in truth. With ladder_iterations=0 there are no rungs."""
    cfg = dict(benchmark="threshold_mdp", iterations=6, samples=40, data_steps=50, data_envs=200, seed=1,
               evaluator="tabular", confidence=0.99, bootstrap=0, ladder_iterations=3, ladder=[1.0, 0.5],
               ladder_steps=1)
    s = run_finite_cce(FiniteCCEConfig(**cfg), tmp_path / "run")
    rungs = [r for r in s["certificate"]["candidates"] if "rung" in r]
    path = ["1/2 of the way from search to search at width 1", "search at width 1",
            "1/2 of the way from search at width 1 to search at width 0.5", "search at width 0.5"]
    assert [r["label"] for r in rungs] == path
    certified = [r for r in s["certificate"]["candidates"] if r["certified"]]
    best = max(certified, key=lambda r: r["value_bound"])  # the rule: the best pessimistic value certified
    assert rungs[0]["certified"] and s["certificate"]["choice"] == best["label"]
    saved = torch.load(tmp_path / "run" / "final_policy.pt", weights_only=False)
    env = envs.make("threshold_mdp")
    population = build_finite_cce(FiniteCCEConfig(**cfg), tmp_path / "run")["population"]  # the anchored family
    climbed = torch.load(tmp_path / "run" / "ladder" / "checkpoint.pt", weights_only=False)  # the last rung: its end
    ends = [torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["trainer"]["distribution"]["mean"],
            *climbed["rungs"], climbed["trainer"]["distribution"]["mean"]]
    thetas = [(ends[0] + ends[1]) / 2, ends[1], (ends[1] + ends[2]) / 2, ends[2]]
    choice = s["certificate"]["choice"]
    assert choice in path  # this seed certifies a point of the path (the premise)
    assert torch.allclose(saved["theta"].float(), thetas[path.index(choice)].float(), atol=1e-6)
    assert torch.allclose(population.probs_table(saved["theta"], env.num_states)[0].double(),
                          saved["probs"].double(), atol=1e-6)
    if s["certificate"]["certified"]:
        g = evaluate_policy(env.model.to(dtype=torch.float64), saved["probs"].double())["constraint"]
        assert bool((g <= env.thresholds.double() + 1e-9).all())
    assert (tmp_path / "run" / "ladder" / "metrics.csv").is_file()
    off = run_finite_cce(FiniteCCEConfig(**{**cfg, "ladder_iterations": 0}), tmp_path / "off")
    assert not any("rung" in r for r in off["certificate"]["candidates"])
    assert json.loads((tmp_path / "off" / "summary.json").read_text())["config"]["ladder_iterations"] == 0


def test_certified_tabular_cce_climbs_a_ladder_in_each_fold_and_claims_only_the_truth(ladder_cmdp):
    """certified_tabular_cce(cross_fit=True) with its default ladder, 4 seeds of 300 uniform trajectories: each
    fold's records hold its search, the behaviour (a reference) and its path (7 points, the rung at width 1, 7
    points, the rung at width 0.5), in that order; every claim
    is feasible in truth, within its bound."""
    from safe_cce.certification import certified_tabular_cce

    model = ladder_cmdp[0]
    S, A = model.num_states, model.num_actions
    for seed in range(4):
        data = collect(FiniteCMDPEnv(model, batch_size=[300], horizon=20), UniformBehaviour(A), 20, seed=80 + seed)
        res = certified_tabular_cce(data, S, A, [ALPHA], gamma=model.gamma, initial=model.initial, maximize=False,
                                    confidence=0.9, iterations=8, samples=40, elite_fraction=0.2, seed=seed,
                                    cross_fit=True)
        cert = res.certificate
        assert [(r["label"], r["fold"]) for r in cert.candidates] == [
            (label, f) for f in (0, 1) for label in ("search", "behaviour", *DEFAULT_PATH)]
        if cert.certified:
            g_true = float(evaluate_policy(model, res.policy)["constraint"][0])
            assert g_true <= ALPHA and g_true <= cert.constraint_bound[0] + 1e-9


def test_odd_ladders_are_refused_before_any_search_and_a_mixture_saves_no_theta(tmp_path):
    """A ladder that widens, repeats a width to ten digits, holds a NaN or a width below 0, or is a bare number
    is refused by run_finite_cce and certified_tabular_cce alike, before the search (an audit ran a whole
    search into a TypeError). A returned mixture, behaviour or fallback is no policy of the searched family:
    the policy file holds no theta for it (it held the search's), and the summary's final estimate says so."""
    from safe_cce.certification import certified_tabular_cce
    from safe_cce.certification.ladder import ladder_error

    def refused(match: str, **bad) -> None:  # by both entry points, before any search
        with pytest.raises(ValueError, match=match):
            run_finite_cce(FiniteCCEConfig(benchmark="threshold_mdp", iterations=1, samples=20, data_steps=20,
                                           data_envs=10, **bad), tmp_path / "bad")
        with pytest.raises(ValueError, match=match):
            certified_tabular_cce(collect(envs.ThresholdMDP(batch_size=[10], horizon=5), UniformBehaviour(4), 5),
                                  400, 4, [0.0], gamma=0.9, iterations=1, **bad)

    for bad in ([1.0, 1.25], [1.0, 1.0], [1.0000000000001, 1.0], [float("nan")], [-0.5], 1.0):
        assert ladder_error(bad) is not None
        refused("ladder", ladder=bad)
    assert ladder_error([1.0000001, 1.0]) is None  # distinct to ten digits, so distinct names
    assert ladder_error([1.0, 0.5, 0.0]) is None  # below 1, to the search part's estimate itself
    for bad in (-1, 1.5, True):
        refused("ladder_steps", ladder_steps=bad)
    cfg = dict(benchmark="threshold_mdp", iterations=4, samples=30, data_steps=5, data_envs=4, seed=0,
               evaluator="tabular", confidence=0.99, bootstrap=0)  # 4 short paths: the behaviour comes back
    for seed in range(4):
        s = run_finite_cce(FiniteCCEConfig(**{**cfg, "seed": seed}), tmp_path / f"s{seed}")
        saved = torch.load(tmp_path / f"s{seed}" / "final_policy.pt", weights_only=False)
        choice = s["certificate"]["choice"]
        if not choice.startswith("search"):
            assert "theta" not in saved and s["final_estimate"]["policy"] == choice
            break
    else:
        pytest.fail("no seed returned a mixture or the behaviour: the premise of this test is gone")
