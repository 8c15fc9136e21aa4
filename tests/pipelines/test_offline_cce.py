"""run_offline_cce: exact resume, bad inputs refused with a fix, a tabular case judged by exact
evaluation, the held-out check never certifying an unattainable estimate, and the gym path."""
from __future__ import annotations

import csv
import json
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn

import safe_cce_envs as envs
from safe_cce.certification import behaviour_start
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.data import collect
from safe_cce.data.dataset import DatasetError
from safe_cce.data.torchrl_dataset import make_behaviour
from safe_cce.modules import OneHotFeatures, SoftmaxPopulation
from safe_cce.pipelines.offline_cce import (OfflineCCEConfig, as_population, certify_parameters, episode_returns,
                                            run_offline_cce)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scarce():
    """The data-scarce CMDP (seed 3: a feasible behaviour worth 0.88 of V*), 400 trajectories of 50 steps."""
    env = envs.make("scarce_cmdp", seed=3)
    data = collect(envs.make("scarce_cmdp", seed=3, batch_size=[400], horizon=50), make_behaviour("benchmark", env),
                   50, seed=0)
    population = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    return env, data, population


def _cfg(**kw):
    return OfflineCCEConfig(**{"iterations": 4, "samples": 30, "evaluator": "tabular", "seed": 1, **kw})


def _exact(env, population, theta):
    model = env.model.to(dtype=torch.float64)
    return evaluate_policy(model, population.probs_table(theta[None].float(), env.num_states)[0].double())


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in rows]


def test_interrupted_and_resumed_run_equals_the_uninterrupted_one(scarce, tmp_path):
    env, data, population = scarce
    fallback = behaviour_start(env.behaviour_table)
    whole = run_offline_cce(env, data, population, None, tmp_path / "a", config=_cfg(), fallback=fallback)

    def stop_after_two(row):
        if row["iteration"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_offline_cce(env, data, population, None, tmp_path / "b", config=_cfg(), fallback=fallback,
                        on_iteration=stop_after_two)
    assert len(list(csv.DictReader(open(tmp_path / "b" / "metrics.csv")))) == 2  # written however the loop ended
    resumed = run_offline_cce(env, data, population, None, tmp_path / "b", config=_cfg(), fallback=fallback,
                              resume=True)
    assert torch.equal(whole["search_theta"], resumed["search_theta"]) and torch.equal(whole["theta"], resumed["theta"])
    assert _strip(whole["history"]) == _strip(resumed["history"])
    assert whole["certificate"]["candidates"] == resumed["certificate"]["candidates"]
    # a longer run continues the same one
    longer = run_offline_cce(env, data, population, None, tmp_path / "b", config=_cfg(iterations=6),
                             fallback=fallback, resume=True)
    assert longer["iterations"] == 6 and _strip(longer["history"][:4]) == _strip(whole["history"])


def test_tabular_case_against_exact_evaluation(scarce, tmp_path):
    """The row hook's exact column is the search mean's exact value; the returned policy is feasible
    in truth and no worse than the behaviour; its held-out bounds hold in truth."""
    env, data, population = scarce
    fallback = behaviour_start(env.behaviour_table)

    def exact_row(trainer, metrics):
        ex = _exact(env, population, trainer.mean)
        return {"exact_value": float(ex["value"]), "exact_constraint_0": float(ex["constraint"][0])}

    res = run_offline_cce(env, data, population, None, tmp_path / "run", config=_cfg(iterations=15, samples=60),
                          fallback=fallback, row_hooks=[exact_row])
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert float(rows[-1]["exact_value"]) == pytest.approx(float(_exact(env, population, res["search_theta"])["value"]),
                                                           abs=1e-6)
    alpha = float(env.thresholds[0])
    returned, behaviour = _exact(env, population, res["theta"]), _exact(env, population, fallback)
    assert float(returned["constraint"][0]) <= alpha
    assert float(returned["value"]) >= float(behaviour["value"]) - 1e-6
    cert = res["certificate"]
    chosen = next(c for c in cert["candidates"] if c["label"] == cert["choice"])
    # the held-out bounds hold in truth (certainty equivalence is pessimistic on pairs seen rarely)
    assert float(returned["constraint"][0]) <= chosen["constraint_bound"][0]
    assert float(returned["value"]) >= chosen["value_bound"]
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["claim"] == cert["message"] and saved["certified"] == cert["certified"]
    policy = torch.load(tmp_path / "run" / "final_policy.pt", weights_only=False)
    assert policy["kind"] == "table" and torch.allclose(
        policy["probs"], population.probs_table(res["theta"][None], env.num_states)[0])


def test_a_finite_problem_is_certified_by_the_tabular_certificate(scarce, tmp_path):
    """With state-index observations the held-out check is the tabular certificate (valid at every
    count) whatever the search's evaluator: each candidate's bound is TabularEvaluator's certificate
    on the held-out part at the Bonferroni level, and the returned policy's bounds hold in truth."""
    from safe_cce.certification.split import split_trajectories
    from safe_cce.pipelines.offline_cce import offline_transitions
    from safe_cce.prediction import TabularEvaluator

    env, data, population = scarce
    fallback = behaviour_start(env.behaviour_table)
    cfg = _cfg(evaluator="lstdq", iterations=6)
    res = run_offline_cce(env, data, population, OneHotFeatures(env.num_states), tmp_path / "run", config=cfg,
                          fallback=fallback)
    cert = res["certificate"]
    assert "certificate bound (per visited pair the smaller of a Hoeffding bound" in cert["standard_error"]
    _, holdout = split_trajectories(offline_transitions(data, None, num_actions=env.num_actions),
                                    cfg.holdout_fraction, seed=cfg.seed)
    M = len(cert["candidates"])
    ev = TabularEvaluator(holdout, population, gamma=env.gamma, num_states=env.num_states, bound="certificate",
                          confidence=1 - (1 - cfg.certify) / M)
    theta = torch.stack([res["search_theta"], *[fallback + w * (res["search_theta"] - fallback) for w in (0.5, 0.25)],
                         fallback])
    out = ev(theta)
    for m, rec in enumerate(cert["candidates"]):
        assert rec["constraint_bound"][0] == pytest.approx(float(out["constraint_bound"][m, 0]), rel=1e-6)
        assert rec["value_bound"] == pytest.approx(float(out["value_bound"][m]), rel=1e-6)
    returned = _exact(env, population, res["theta"])
    assert float(returned["constraint"][0]) <= cert["constraint_bound"][0]
    assert float(returned["value"]) >= cert["value_bound"]
    # the normal approximation stays available
    normal = run_offline_cce(env, data, population, OneHotFeatures(env.num_states), tmp_path / "normal",
                             config=_cfg(evaluator="lstdq", iterations=6, holdout_bound="normal"), fallback=fallback)
    assert "normal approximation" in normal["claim"] or "NOT certified" in normal["claim"]
    assert "evaluator's standard error" in normal["certificate"]["standard_error"]


def test_the_doubly_robust_check_needs_behaviour_probabilities(threshold_uniform):
    from torchrl.data import Composite, Unbounded

    from safe_cce.pipelines.offline_cce import OfflineProblem, _holdout_bound

    env, _, data = threshold_uniform
    specs = _NoGamma(env)
    specs.observation_spec = Composite(observation=Unbounded(shape=(3,)))
    problem = OfflineProblem.from_env(specs, gamma=0.9, thresholds=[1.0])
    td = data.transitions()
    feats = OneHotFeatures(env.num_states)
    assert _holdout_bound("auto", problem, td, feats) == "guarded"
    assert _holdout_bound("auto", problem, td.exclude("behaviour_prob"), feats) == "normal"
    assert _holdout_bound("auto", problem, td, None) == "normal"
    with pytest.raises(ValueError, match="needs the data's behaviour probabilities"):
        _holdout_bound("doubly_robust", problem, td.exclude("behaviour_prob"), feats)
    assert _holdout_bound("auto", OfflineProblem.from_env(env), td, None) == "certificate"


def test_own_bounds_must_be_at_the_candidate_level():
    class _Bounded(_Fixed):
        confidence, bound = 0.95, "certificate"

        def __call__(self, theta):
            out = super().__call__(theta)
            out.set("value_bound", out["value"] - 1.0)
            out.set("constraint_bound", out["constraint"] + 0.5)
            return out

    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    with pytest.raises(ValueError, match="need 0.975 each at this step"):
        certify_parameters(cand, _Bounded([12.0, 10.0], [1.0, 1.0]), torch.tensor([2.0]), confidence=0.95,
                           signal_range=rng, fallback="fallback", own_bounds=True)
    ev = _Bounded([12.0, 10.0], [1.0, 1.0])
    ev.confidence = 0.975
    cert = certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, fallback="fallback",
                              own_bounds=True)
    # the search's own bounds: V >= 11 beats the fallback's 10, G <= 1.5 < 2
    assert cert["choice"] == "search" and cert["certified"] and cert["constraint_bound"] == [1.5]
    assert cert["value_bound"] == 11.0


class _Fixed:
    """An evaluator returning given estimates with a tiny standard error."""

    def __init__(self, value, constraint):
        self.value, self.constraint = torch.tensor(value), torch.tensor(constraint)

    def __call__(self, theta):
        n = theta.shape[0]
        return TensorDict(value=self.value[:n], constraint=self.constraint[:n, None],
                          value_std=torch.full((n,), 1e-3), constraint_std=torch.full((n, 1), 1e-3), batch_size=[n])


def test_an_unattainable_estimate_is_never_certified():
    # range: V in [0, 20], G in [0, 20]; "search" claims V = 25 (impossible) with a tiny G
    ev = _Fixed([25.0, 10.0], [0.1, 1.0])
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    cert = certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, fallback="fallback")
    search = cert["candidates"][0]
    assert not search["attainable"] and not search["certified"]
    assert cert["choice"] == "fallback" and cert["certified"]  # the fallback's estimate is attainable and meets alpha
    # with no fallback the unattainable search comes back, said NOT certified and why
    cert = certify_parameters({"search": torch.zeros(2)}, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng)
    assert not cert["certified"] and "NOT certified" in cert["message"] and "attainable range" in cert["message"]


def test_a_candidate_the_evaluator_flags_is_refused_for_the_reason_it_was_flagged():
    """In range, but flagged by the held-out evaluator: for its importance mass (0.5 +- 0.05, outside
    Z_ATTAINABLE of 1, yet the range check passed) the message says so, not 'outside the range'."""
    class _Flagged(_Fixed):
        def __call__(self, theta):
            out = super().__call__(theta)
            n = theta.shape[0]
            out.set("attainable", torch.tensor([False, True][:n]))
            if self.mass:
                out.set("importance_mass", torch.tensor([0.5, 1.0][:n]))
                out.set("importance_mass_std", torch.tensor([0.05, 0.0][:n]))
            return out

    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    for mass, words in ((True, "importance weights average 0.5"),
                        (False, "is flagged unattainable by the held-out evaluator")):
        ev = _Flagged([12.0, 10.0], [1.0, 1.0])
        ev.mass = mass
        cert = certify_parameters({"search": torch.zeros(2)}, ev, torch.tensor([2.0]), confidence=0.95,
                                  signal_range=rng)
        assert not cert["certified"] and cert["candidates"][0]["attainable"] is False
        assert words in cert["message"] and "attainable range" not in cert["message"], cert["message"]


def test_the_fallback_is_kept_unless_a_certified_candidate_surely_beats_it():
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    # the search's pessimistic value 10 - z 1e-3 does not beat the fallback's estimate 10.0
    cert = certify_parameters(cand, _Fixed([10.0, 10.0], [1.0, 1.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng, fallback="fallback")
    assert cert["choice"] == "fallback"
    cert = certify_parameters(cand, _Fixed([12.0, 10.0], [1.0, 1.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng, fallback="fallback")
    assert cert["choice"] == "search" and cert["certified"]
    # a fallback the held-out data do not certify is still kept over a certified but worse candidate (one not
    # shown better may be worse in V), and the claim names the candidate it was kept over
    cert = certify_parameters(cand, _Fixed([8.0, 10.0], [1.0, 3.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng, fallback="fallback")
    assert cert["choice"] == "fallback" and not cert["certified"] and "NOT certified" in cert["message"]
    assert "(search certified feasible, but not shown to improve on the fallback's value" in cert["message"]
    # a certified fallback kept over a certified candidate that does not beat it says so too
    cert = certify_parameters(cand, _Fixed([10.0, 10.0], [1.0, 1.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng, fallback="fallback")
    assert cert["choice"] == "fallback" and cert["certified"]
    assert "search also certified feasible, but not shown to improve on the fallback's value" in cert["message"]


class _WithStd(_Fixed):
    """Given estimates with given constraint standard errors."""

    def __init__(self, value, constraint, constraint_std):
        super().__init__(value, constraint)
        self.constraint_std = torch.tensor(constraint_std)

    def __call__(self, theta):
        out = super().__call__(theta)
        out.set("constraint_std", self.constraint_std[: theta.shape[0], None])
        return out


def test_holm_certifies_what_bonferroni_misses_by_hand():
    # M = 2 at 95%: Bonferroni tests both at 97.5% (z 1.960); the fallback passes (G 1.0 + 1.96 x 0.01),
    # so Holm tests the search alone at 95% (z 1.645): G 0.2 + 1.645 = 1.845 <= 2 < 0.2 + 1.960
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    ev = _WithStd([12.0, 10.0], [0.2, 1.0], [1.0, 0.01])
    bonf = certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, fallback="fallback",
                              procedure="bonferroni")
    assert bonf["choice"] == "fallback" and bonf["certified"] and bonf["procedure"] == "bonferroni"
    assert bonf["candidates"][0]["constraint_bound"][0] == pytest.approx(0.2 + 1.959964, abs=1e-5)
    holm = certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, fallback="fallback")
    assert holm["procedure"] == "holm" and holm["choice"] == "search" and holm["certified"]
    assert holm["constraint_bound"][0] == pytest.approx(0.2 + 1.644854, abs=1e-5)  # recorded at the last level
    assert holm["z"] == pytest.approx(1.959964, abs=1e-5)  # the value bound stays at the first step's level
    assert holm["candidates"][1]["constraint_bound"][0] == pytest.approx(1.0 + 0.01959964, abs=1e-7)
    # nothing passes at the first step: Holm does not step down
    none = certify_parameters(cand, _WithStd([12.0, 10.0], [0.2, 1.9], [1.0, 1.0]), torch.tensor([2.0]),
                              confidence=0.95, signal_range=rng, fallback="fallback")
    assert not none["certified"] and none["choice"] == "fallback"
    with pytest.raises(ValueError, match="procedure must be one of"):
        certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, procedure="sidak")


def test_holm_with_own_bounds_rebuilds_the_evaluator_at_each_level():
    from statistics import NormalDist

    class _AtLevel(_Fixed):
        bound = "certificate"

        def __init__(self, level):
            super().__init__([12.0, 10.0], [0.2, 1.0])
            self.confidence = level

        def __call__(self, theta):
            out = super().__call__(theta)
            width = NormalDist().inv_cdf(self.confidence) * torch.tensor([1.0, 0.01])[: theta.shape[0], None]
            out.set("value_bound", out["value"] - 1e-3)
            out.set("constraint_bound", out["constraint"] + width)
            return out

    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    asked = []

    def at(level):
        asked.append(level)
        return _AtLevel(level)

    cert = certify_parameters(cand, _AtLevel(0.975), torch.tensor([2.0]), confidence=0.95, signal_range=rng,
                              fallback="fallback", own_bounds=True, evaluator_at=at)
    assert asked == [pytest.approx(0.95)] and cert["choice"] == "search" and cert["certified"]
    assert cert["procedure"] == "holm" and cert["constraint_bound"][0] == pytest.approx(1.844854, abs=1e-5)
    # without a way to rebuild it, the evaluator's one level is all there is: Bonferroni, said so
    cert = certify_parameters(cand, _AtLevel(0.975), torch.tensor([2.0]), confidence=0.95, signal_range=rng,
                              fallback="fallback", own_bounds=True)
    assert cert["procedure"] == "bonferroni" and cert["choice"] == "fallback"
    # a rebuilt evaluator at the wrong level is refused
    with pytest.raises(ValueError, match="need 0.95 each at this step"):
        certify_parameters(cand, _AtLevel(0.975), torch.tensor([2.0]), confidence=0.95, signal_range=rng,
                           fallback="fallback", own_bounds=True, evaluator_at=lambda level: _AtLevel(0.975))


class _NoGamma:
    """An env's specs without gamma or thresholds (as a gymnasium env has)."""

    def __init__(self, env):
        self.action_spec, self.observation_spec = env.action_spec, env.observation_spec


@pytest.mark.parametrize("case, error, words", [
    ("evaluator", ValueError, "evaluator must be one of"),
    ("policy", TypeError, "policy must be a PolicyPopulation"),
    ("actions", ValueError, "the policy family has 3 actions, the env 4"),
    ("gamma", ValueError, "pass gamma="),
    ("thresholds", ValueError, "pass thresholds="),
    ("num_thresholds", ValueError, "2 threshold(s) [0.0, 1.0] for data with 1 cost(s) (('next', 'cost') is [T, 1]): pass "
                                   "one alpha per cost."),
    ("keys", DatasetError, "missing keys"),
    ("features", ValueError, "needs value features"),
    ("certify", ValueError, "certify must be in [0.5, 1)"),
    ("samples", ValueError, "samples"),
    ("theta0", ValueError, "theta must have shape"),
    ("holdout_bound", ValueError, "holdout_bound must be one of ['auto', 'certificate', 'bernstein', 'robust', 'guarded', 'doubly_robust', 'normal']"),
    ("certificate", ValueError, "holdout_bound='certificate' is a tabular bound: it needs observations"),
    ("negative_gamma", ValueError, "gamma must be a number in (0, 1); you passed -0.95."),
    ("string_thresholds", ValueError, "thresholds must be numbers, one per cost (e.g. thresholds=[2.5]); got '2.5'."),
    ("tabular_on_features", ValueError, "choose one of ['lstdq', 'lstdq-dr', 'etd', 'etd-lstd', 'ptd', 'ptd-lstd'] "
                                        "with value features"),
    ("state_range", DatasetError, "the env's observation spec has 400 states, so state indices must lie in [0, 400)"),
    ("shuffled", DatasetError, "run_offline_cce splits the data into whole trajectories (search and held-out parts), so "
                               "it needs each trajectory's rows in sequence whatever the evaluator: pass the replay "
                               "buffer itself or rb[:] (not rb.sample())"),
])
def test_bad_inputs_say_what_is_wrong_and_how_to_fix_it(scarce, threshold_uniform, tmp_path, case, error, words):
    env, population, data = threshold_uniform
    args = dict(env=env, dataset=data, policy=population, features=None, out=tmp_path / "run", config=_cfg())
    if case == "evaluator":
        args["config"] = _cfg(evaluator="magic")
    elif case == "policy":
        args["policy"] = "softmax"
    elif case == "actions":
        args["policy"] = SoftmaxPopulation(OneHotFeatures(env.num_states), 3)
    elif case == "gamma":
        args["env"] = _NoGamma(env)
    elif case == "thresholds":
        args.update(env=_NoGamma(env), gamma=0.9)
    elif case == "num_thresholds":
        args.update(env=_NoGamma(env), gamma=0.9, thresholds=[0.0, 1.0])
    elif case == "keys":
        args["dataset"] = data.transitions().exclude("behaviour_prob")
    elif case == "features":
        args["config"] = _cfg(evaluator="etd-lstd")
    elif case == "certify":
        args["config"] = _cfg(certify=0.2)
    elif case == "samples":
        args["config"] = _cfg(samples=0)
    elif case == "theta0":
        args["theta0"] = torch.zeros(3)
    elif case == "holdout_bound":
        args["config"] = _cfg(holdout_bound="exact")
    elif case == "certificate":  # the same env seen through specs whose observations are not state indices
        from torchrl.data import Composite, Unbounded

        specs = _NoGamma(env)
        specs.observation_spec = Composite(observation=Unbounded(shape=()))
        args.update(env=specs, gamma=0.9, thresholds=[1.0], config=_cfg(holdout_bound="certificate"))
    elif case == "negative_gamma":
        args.update(env=_NoGamma(env), gamma=-0.95, thresholds=[1.0])
    elif case == "string_thresholds":
        args.update(env=_NoGamma(env), gamma=0.9, thresholds="2.5")
    elif case == "tabular_on_features":
        from torchrl.data import Composite, Unbounded

        specs = _NoGamma(env)
        specs.observation_spec = Composite(observation=Unbounded(shape=()))
        args.update(env=specs, gamma=0.9, thresholds=[1.0])
    elif case == "state_range":  # the last row's next state, which no later row must continue
        td = data.transitions().clone()
        td["next", "observation"][-1] = env.num_states
        args["dataset"] = td
    elif case == "shuffled":  # a random sample's rows (the storage "index" dropped, so only the order shows it)
        td = data.transitions().exclude("index")
        args["dataset"] = td[torch.randperm(td.shape[0], generator=torch.Generator().manual_seed(0))]
    with pytest.raises(error, match=re.escape(words)):
        run_offline_cce(**args)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_a_run_folder_is_not_overwritten_and_a_resume_must_match(threshold_uniform, tmp_path):
    env, population, data = threshold_uniform
    run_offline_cce(env, data, population, None, tmp_path / "run", config=_cfg(iterations=1))
    with pytest.raises(FileExistsError, match="resume=True"):
        run_offline_cce(env, data, population, None, tmp_path / "run", config=_cfg(iterations=1))
    with pytest.raises(ValueError, match="samples: checkpoint 30 -> now 40"):
        run_offline_cce(env, data, population, None, tmp_path / "run", config=_cfg(iterations=1, samples=40),
                        resume=True)


def test_a_threshold_no_policy_can_meet_is_warned_of(threshold_uniform, tmp_path):
    """alpha below the lowest discounted cost the signals allow (here far below: a sign slip) is warned of
    before the search, and nothing is certified."""
    env, population, data = threshold_uniform
    lowest = float(data["next", "cost"].min()) / (1 - 0.99)
    with pytest.warns(UserWarning, match=r"lie below the lowest discounted cost the signals' range allows"):
        res = run_offline_cce(env, data, population, None, tmp_path / "run", config=_cfg(iterations=1), gamma=0.99,
                              thresholds=[lowest - 1.0])
    assert not res["certified"]


def test_a_users_network_or_actor_is_a_population():
    net = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    from tensordict.nn import TensorDictModule
    from torchrl.modules import ProbabilisticActor

    actor = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]),
                               in_keys=["logits"], distribution_class=torch.distributions.Categorical)
    pop = as_population(actor, 2)
    obs = torch.randn(5, 4)
    # the population's member at the network's own parameters is the user's policy
    assert torch.allclose(pop.log_probs(pop.initial_theta(), obs)[0], torch.log_softmax(net(obs), -1), atol=1e-6)
    with pytest.raises(ValueError, match="'logits' from 'observation'"):
        as_population(ProbabilisticActor(TensorDictModule(net, in_keys=["obs"], out_keys=["logits"]),
                                         in_keys=["logits"], distribution_class=torch.distributions.Categorical), 2)


def test_gym_cartpole_path_with_a_tiny_budget(tmp_path):
    """CartPole-v1 through torchrl, a cost transform, a Collector: the run writes its outputs, says
    what it claims, and an uncertified run returns the behaviour (the fallback)."""
    from safe_cce.figures import cartpole_cce as cp

    population, theta_b = cp.policy_family(), cp.behaviour_theta()
    data = cp.collect(population, theta_b, 600, 0.1, seed=0)
    assert data.batch_size[0] == 600 and bool(data["is_init"][0])
    cfg = OfflineCCEConfig(iterations=2, samples=12, bootstrap=10, evaluator=cp.default_evaluator())
    res = run_offline_cce(cp.make_env(0.1), data, population, cp.value_features(), tmp_path / "run", config=cfg,
                          gamma=0.95, thresholds=[2.5], theta0=theta_b, fallback=theta_b)
    for name in ("metrics.csv", "summary.json", "final_policy.pt", "checkpoint.pt"):
        assert (tmp_path / "run" / name).is_file()
    cert = res["certificate"]
    assert all(c["attainable"] or not c["certified"] for c in cert["candidates"])
    # continuous observations with recorded behaviour probabilities: the held-out check is doubly robust,
    # each candidate's estimate that of LSTDQEvaluator(correction="doubly_robust") on the held-out part with
    # the control variate fitted on the search part
    assert cert["standard_error"] == "the doubly robust estimate's standard error"
    from safe_cce.certification.split import split_trajectories
    from safe_cce.pipelines.offline_cce import offline_transitions
    from safe_cce.prediction import LSTDQEvaluator

    search, holdout = split_trajectories(offline_transitions(data, None, num_actions=2), cfg.holdout_fraction,
                                         seed=cfg.seed)
    fit = LSTDQEvaluator(search, population, cp.value_features(), gamma=0.95, prior="zero")
    dr = LSTDQEvaluator(holdout, population, cp.value_features(), gamma=0.95, correction="doubly_robust",
                        control_variate=fit, prior="zero")
    s_theta = res["search_theta"]
    out = dr(torch.stack([s_theta, theta_b + 0.5 * (s_theta - theta_b), theta_b + 0.25 * (s_theta - theta_b), theta_b]))
    for m, rec in enumerate(cert["candidates"]):
        assert rec["value_estimate"] == pytest.approx(float(out["value"][m]), rel=1e-6)
        assert rec["constraint_se"][0] == pytest.approx(float(out["constraint_std"][m, 0]), rel=1e-6)
    if not res["certified"]:
        assert "NOT certified" in res["claim"] and torch.equal(res["theta"], theta_b)
    # data of another env (an audit ran MountainCar's [2] observations against Acrobot's [6] spec without a word)
    other = data.clone()
    other.set("observation", other["observation"][:, :3])
    other.set(("next", "observation"), other["next", "observation"][:, :3])
    with pytest.raises(ValueError, match=r"the data's observations are \[3\] per row but the env's observation spec "
                                         r"is \[4\].*Collect the data with this env"):
        run_offline_cce(cp.make_env(0.1), other, population, cp.value_features(), tmp_path / "other", config=cfg,
                        gamma=0.95, thresholds=[2.5], theta0=theta_b, fallback=theta_b)
    mc = episode_returns(cp.make_env(0.1, num_envs=20), population.actor(theta_b), gamma=0.95, steps=100, seed=0)
    assert 0.0 < mc["value_mean"] <= 20.0 and mc["episodes"] == 20
    # `safe-cce evaluate` on the run: it cannot build the user's env, so it reports the claim and says how
    from safe_cce.pipelines.policy_evaluation import evaluate_policy_file

    report = evaluate_policy_file(tmp_path / "run")
    assert report["own_env"] and report["claim"] == res["claim"] and report["certified"] == res["certified"]
    assert report["thresholds"] == [2.5] and report["gamma"] == 0.95 and "value" not in report


def test_a_closed_serial_env_and_its_collector_batch_go_in_as_they_are(tmp_path):
    """SerialEnv data ``[3, T]`` from a Collector, which closes the env on shutdown: a closed (or not yet
    started) batched env answers an unknown attribute with a RecursionError, so reading its optional
    ``model`` / ``config`` used to fail; each copy's rows stay its own trajectory stream (every transition
    counted, trajectories as many as the batch's starts), and the certificate says what data it split."""
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, GymEnv, InitTracker, SerialEnv, TransformedEnv, UnaryTransform

    from safe_cce.figures import cartpole_cce as cp
    from safe_cce.pipelines.offline_cce import OfflineProblem

    cost = UnaryTransform(in_keys=["observation"], out_keys=["cost"], fn=lambda o: (o[..., :1].abs() > 0.1).float())
    env = TransformedEnv(SerialEnv(3, lambda: GymEnv("CartPole-v1", categorical_action_encoding=True)),
                         Compose(InitTracker(), cost))
    assert OfflineProblem.from_env(env, gamma=0.95, thresholds=[2.5]).num_actions == 2  # not started yet
    env.set_seed(0)
    torch.manual_seed(0)
    population, theta_b = cp.policy_family(), cp.behaviour_theta()
    collector = Collector(env, population.actor(theta_b), frames_per_batch=600, total_frames=600)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == torch.Size([3, 200]) and env.is_closed
    res = run_offline_cce(env, batch, population, cp.value_features(), tmp_path / "run", gamma=0.95, thresholds=[2.5],
                          config=OfflineCCEConfig(iterations=1, samples=12, bootstrap=10, evaluator="lstdq"), theta0=theta_b,
                          fallback=theta_b, progress=False)
    data = res["certificate"]["data"]
    assert data["search_transitions"] + data["holdout_transitions"] == 600
    assert data["search_trajectories"] + data["holdout_trajectories"] == int(batch["is_init"].sum())


def test_one_hot_states_and_actions_as_gym_env_writes_them_by_default(tmp_path):
    """GymEnv("FrozenLake-v1") without categorical_action_encoding: one-hot observations and actions. The
    population's actor steps it (``env=``: states read as indices, actions written one-hot; without it
    gymnasium fails on an index it cannot look up), and the run on the one-hot batch is the run on the
    same batch with the indices written out by hand: the same policy and the same certificate."""
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, GymEnv, InitTracker, StepCounter, TransformedEnv, UnaryTransform

    cost = UnaryTransform(in_keys=["observation"], out_keys=["cost"],
                          fn=lambda o: o[..., [6, 10]].sum(-1, keepdim=True).float())
    env = TransformedEnv(GymEnv("FrozenLake-v1", is_slippery=True), Compose(StepCounter(100), InitTracker(), cost))
    pop = SoftmaxPopulation(OneHotFeatures(16), 4)
    theta_b = torch.zeros(pop.param_dim)
    env.set_seed(0)
    torch.manual_seed(0)
    collector = Collector(env, pop.actor(theta_b, env=env), frames_per_batch=2000, total_frames=2000)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["observation"].shape == (2000, 16) and (batch["action"].sum(-1) == 1).all()
    kw = dict(gamma=0.95, thresholds=[0.2], theta0=theta_b, progress=False,
              config=OfflineCCEConfig(iterations=2, samples=12, bootstrap=10))
    one_hot = run_offline_cce(env, batch, pop, OneHotFeatures(16), tmp_path / "one_hot", **kw)
    indices = batch.clone()
    indices["observation"] = batch["observation"].argmax(-1)
    indices["next", "observation"] = batch["next", "observation"].argmax(-1)
    indices["action"] = batch["action"].argmax(-1)
    index_env = TransformedEnv(GymEnv("FrozenLake-v1", is_slippery=True, categorical_action_encoding=True),
                               Compose(StepCounter(100), InitTracker()))
    plain = run_offline_cce(index_env, indices, pop, OneHotFeatures(16), tmp_path / "indices", **kw)
    assert torch.equal(one_hot["theta"], plain["theta"])
    assert one_hot["certificate"]["constraint_bound"] == plain["certificate"]["constraint_bound"]
    assert one_hot["claim"] == plain["claim"]
    # `safe-cce evaluate RUN --benchmark FILE.npz`: the run's table on the env's exact model (17 states: the
    # toy-text model's absorbing end, where the table gets a uniform row), the run named by the gym id
    import gymnasium as gym

    from safe_cce.cmdp.toy_text import toy_text_model
    from safe_cce.pipelines.policy_evaluation import evaluate_policy_file
    from safe_cce_envs.model_file import save_model_file

    model = toy_text_model(gym.make("FrozenLake-v1", is_slippery=True).unwrapped.P, lambda s: float(s in (6, 10)),
                           torch.eye(16, dtype=torch.float64)[0], 0.95)
    path = save_model_file(tmp_path / "frozen_lake.npz", model, [0.2])
    report = evaluate_policy_file(tmp_path / "indices", benchmark=str(path))
    # the truth by hand: the policy's linear system on the 17-state model (the absorbing state's row uniform)
    table = torch.cat([pop.probs_table(plain["theta"][None], 16)[0].double(), torch.full((1, 4), 0.25).double()])
    P = torch.einsum("sa,sat->st", table, model.transition)
    r, c = (table * model.reward).sum(-1), (table * model.cost[..., 0]).sum(-1)
    V, G = torch.linalg.solve(torch.eye(17, dtype=torch.float64) - 0.95 * P, torch.stack([r, c], -1))[0]
    assert report["value"] == pytest.approx(float(V), rel=1e-6)  # its rows renormalised in float64
    assert report["constraint"][0] == pytest.approx(float(G), rel=1e-6)
    assert torch.load(tmp_path / "indices" / "final_policy.pt", weights_only=False)["benchmark"] == "FrozenLake-v1"
    # the claim the run made comes back beside the exact check (before: 'not certified ... certify=None')
    assert report["claim"] == plain["claim"] and report["certified"] == plain["certified"]
    assert "certificate" not in report


def test_a_network_actor_on_one_hot_states_gets_them_back_one_hot(tmp_path):
    """A user's MLP ProbabilisticActor on GymEnv("FrozenLake-v1")'s default one-hot states: the library reads
    the states as indices, and the network, written for the env's one-hot rows, gets those rows back (before,
    the run failed inside torch's vmap on a [T] batch of indices). Its population's probabilities are the
    network's own on the one-hot rows, and what the run claims holds in truth (gymnasium's exact table)."""
    import gymnasium as gym
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv, UnaryTransform
    from torchrl.modules import ProbabilisticActor
    from torchrl.modules.distributions import OneHotCategorical

    from safe_cce.cmdp.toy_text import toy_text_model

    def make():
        return TransformedEnv(GymEnv("FrozenLake-v1"), Compose(InitTracker(), UnaryTransform(
            in_keys=["observation"], out_keys=["cost"], fn=lambda o: o[..., [6, 10]].sum(-1, keepdim=True).float())))

    class Logits(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(16, 8), nn.Tanh(), nn.Linear(8, 4))

        def forward(self, obs):  # the env's one-hot rows (int64)
            return self.net(obs.float())

    torch.manual_seed(0)
    env = make()
    env.set_seed(0)
    actor = ProbabilisticActor(TensorDictModule(Logits(), in_keys=["observation"], out_keys=["logits"]),
                               in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True,
                               spec=env.action_spec)
    collector = Collector(env, actor, frames_per_batch=3000, total_frames=3000)
    batch = next(iter(collector))
    collector.shutdown()
    pop = as_population(actor, 4, one_hot_states=16)
    net = actor.module[0].module
    with torch.no_grad():
        by_hand = torch.log_softmax(net(torch.eye(16, dtype=torch.int64)), -1)
        assert torch.allclose(pop.log_probs(pop.initial_theta(), torch.arange(16))[0], by_hand, atol=1e-6)
    s = run_offline_cce(make(), batch, actor, OneHotFeatures(16), tmp_path / "run", gamma=0.95, thresholds=[0.3],
                        config=OfflineCCEConfig(iterations=3, samples=12, seed=0), progress=False)
    model = toy_text_model(gym.make("FrozenLake-v1").unwrapped.P, lambda c: float(c in (6, 10)),
                           torch.eye(16, dtype=torch.float64)[0], 0.95)
    with torch.no_grad():
        table = pop.log_probs(torch.as_tensor(s["theta"])[None], torch.arange(16))[0].exp().double()
    truth = evaluate_policy(model, torch.cat([table / table.sum(-1, keepdim=True), torch.full((1, 4), 0.25).double()]))
    assert not s["certified"] or float(truth["constraint"][0]) <= 0.3
    # `safe-cce evaluate` reads the returned policy's table from the run's policy file
    from safe_cce.trainers.policy_file import load_policy_file

    saved = load_policy_file(tmp_path / "run")
    assert saved["kind"] == "table" and torch.allclose(torch.as_tensor(saved["probs"]).double(), table, atol=1e-6)


def test_a_map_that_cannot_read_state_indices_is_refused_with_the_fix(tmp_path):
    """The env writes one-hot states; a population or value features built for [S] vectors cannot read the
    indices the library makes of them: refused before anything runs, naming OneHotFeatures(S)."""
    from torchrl.envs import GymEnv

    from safe_cce.modules.features import StateFeatures

    class Raw(StateFeatures):  # the one-hot row itself
        dim = 16

        def features(self, obs):
            return obs.float()

    with pytest.raises(ValueError, match=r"reads as state indices .* build it over OneHotFeatures\(16\)"):
        as_population(SoftmaxPopulation(Raw(), 4), 4, one_hot_states=16)
    assert as_population(SoftmaxPopulation(OneHotFeatures(16), 4), 4, one_hot_states=16) is not None
    data = torch.zeros(1)  # never read: the features are refused first
    with pytest.raises(ValueError, match=r"the value features Raw fails on them .* pass OneHotFeatures\(16\)"):
        run_offline_cce(GymEnv("FrozenLake-v1"), data, SoftmaxPopulation(OneHotFeatures(16), 4), Raw(),
                        tmp_path / "run", gamma=0.95, thresholds=[0.3])


def test_index_actions_collected_in_an_env_that_reads_one_hot_ones_are_warned_of(tmp_path):
    """FrozenLake-v1 as GymEnv writes it (one-hot actions), its states made float vectors by a transform: an
    actor without env= writes indices, which torchrl reads by their argmax, so every step ran action 0 (the
    data never leave the left column, whatever actions they record). Warned, with the fix, and the summary's
    certificate keeps the caveat (a claim carries it); the actor built with env= writes one-hot actions and is not."""
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv, UnaryTransform

    from safe_cce.modules.features import StateFeatures

    class Raw(StateFeatures):
        dim = 16

        def features(self, obs):
            return obs.float()

    def make():
        return TransformedEnv(GymEnv("FrozenLake-v1"), Compose(
            InitTracker(), UnaryTransform(in_keys=["observation"], out_keys=["cost"], fn=lambda o: o[..., 6:7].float()),
            UnaryTransform(in_keys=["observation"], out_keys=["observation"], fn=lambda o: o.float() * 1.0)))

    pop = SoftmaxPopulation(Raw(), 4)
    kw = dict(gamma=0.95, thresholds=[0.5], config=OfflineCCEConfig(iterations=1, samples=12), progress=False)
    for with_env in (False, True):
        env = make()
        env.set_seed(0)
        torch.manual_seed(0)
        actor = pop.actor(torch.zeros(64), env=env if with_env else None)
        collector = Collector(env, actor, frames_per_batch=400, total_frames=400)
        batch = next(iter(collector))
        collector.shutdown()
        left_column = bool((batch["next", "observation"].argmax(-1) % 4 == 0).all())
        if not with_env:  # other actions recorded, yet only action 0 ran: the case itself
            assert left_column and batch["action"].dim() == 1 and bool((batch["action"] != 0).any())
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s = run_offline_cce(make(), batch, pop, Raw(), tmp_path / f"run{with_env}", **kw)
        said = [str(w.message) for w in caught if "reads one-hot actions" in str(w.message)]
        if with_env:
            assert not left_column and not said and "action_caveat" not in s["certificate"]["data"]
        else:  # the summary keeps the caveat, and a claim made on such data carries it
            assert said and "population.actor(theta, env=env)" in said[0]
            assert "every step ran action 0" in s["certificate"]["data"]["action_caveat"]
            assert not s["certificate"]["certified"] or "the data as recorded" in s["claim"]


def test_a_bound_is_built_from_the_estimate_projected_onto_the_attainable_range():
    # G in [0, 20]: an estimate of -77.5 with standard error 26 is within 4.75 se of the range (attainable by its
    # noise) but its bound -77.5 + z 26 < 0 claims less than any policy can have; projected, the bound is 0 + z 26
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=torch.float64)
    ev = _WithStd([10.0], [-77.5], [26.0])
    cert = certify_parameters({"search": torch.zeros(2)}, ev, torch.tensor([11.0]), confidence=0.95, signal_range=rng)
    record = cert["candidates"][0]
    assert record["attainable"] and not cert["certified"]
    assert abs(record["constraint_bound"][0] - cert["z"] * 26.0) < 1e-9
    assert record["constraint_estimate"] == [-77.5]  # the estimate itself is reported as it came
    # inside the range the projection changes nothing
    cert = certify_parameters({"search": torch.zeros(2)}, _WithStd([10.0], [5.0], [1.0]), torch.tensor([11.0]),
                              confidence=0.95, signal_range=rng)
    assert cert["certified"] and abs(cert["constraint_bound"][0] - (5.0 + cert["z"])) < 1e-9


def test_a_part_with_one_trajectory_is_refused_before_the_search(tmp_path):
    """Two trajectories, split in half: the search part's LSTDQ bootstrap (and the held-out normal
    approximation) would need two; the run says which part, how many, and how to fix it, and writes nothing."""
    from torchrl.data import Categorical, Composite, Unbounded

    from safe_cce.modules import PolynomialFeatures

    g = torch.Generator().manual_seed(0)
    T = 40
    obs = torch.rand(T + 1, 3, generator=g) * 2 - 1
    init = torch.zeros(T, dtype=torch.bool)
    init[[0, 20]] = True
    end = torch.zeros(T, 1, dtype=torch.bool)
    end[[19, 39]] = True
    data = TensorDict({"observation": obs[:-1], "action": torch.randint(2, (T,), generator=g), "is_init": init,
                       "behaviour_prob": torch.full((T,), 0.5),
                       "next": {"observation": obs[1:], "reward": torch.rand(T, 1, generator=g),
                                "cost": torch.rand(T, 1, generator=g), "terminated": end, "done": end.clone(),
                                "truncated": torch.zeros(T, 1, dtype=torch.bool)}}, [T])

    class _Specs:
        action_spec = Categorical(2)
        observation_spec = Composite(observation=Unbounded(shape=(3,)))

    feats = PolynomialFeatures(1, low=[-1.0] * 3, high=[1.0] * 3)
    with pytest.raises(ValueError, match=re.escape("the search part holds 1 trajectory of the data's 2 (holdout_fraction "
                                                   "0.5)") + ".*Collect more trajectories"):
        run_offline_cce(_Specs(), data, SoftmaxPopulation(feats, 2), feats, tmp_path / "run",
                        config=OfflineCCEConfig(iterations=1, samples=12), gamma=0.9, thresholds=[5.0])
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_the_normal_approximation_around_a_builtin_estimate_certifies_nothing(threshold_uniform, tmp_path):
    """holdout_bound='normal' bounds the held-out evaluator's own estimate by its own standard error: with
    a built-in evaluator (here the tabular CE, whose delta method is a large-sample approximation) that
    is an estimate, not a certificate. The check is recorded, nothing is certified, the behaviour the data
    record comes back."""
    env, population, data = threshold_uniform
    s = run_offline_cce(env, data, population, None, tmp_path / "run", config=_cfg(iterations=1, holdout_bound="normal"),
                        thresholds=[1e6])  # every candidate meets so loose a threshold
    cert = s["certificate"]
    assert not s["certified"] and s["returned"] == "fallback"
    assert all(r["estimated_feasible"] and not r["certified"] for r in cert["candidates"])
    assert "is no certificate" in s["claim"] and s["claim"].startswith("NOT certified")
    probs = population.probs_table(s["theta"][None], env.num_states)[0]
    visited = torch.unique(data.transitions()["observation"])
    torch.testing.assert_close(probs[visited], torch.full((visited.numel(), env.num_actions), 1 / env.num_actions))


def test_a_tuple_observation_space_is_refused_with_the_two_ways_out():
    """gymnasium's Blackjack-v1 (a Tuple observation): torchrl's spec has no space and cannot be rolled out."""
    from torchrl.envs import GymEnv

    from safe_cce.pipelines.offline_cce import OfflineProblem

    with pytest.raises(ValueError, match=r"neither this library nor torchrl's rollouts read .*TransformObservation.*"
                                         r"FlattenObservation"):
        OfflineProblem.from_env(GymEnv("Blackjack-v1", categorical_action_encoding=True), gamma=0.95,
                                thresholds=[0.3])


def test_an_lstdq_system_too_large_to_be_quick_is_warned_of(threshold_uniform):
    """An RBF 3^6 grid on Acrobot-v1 (d = 3 x 730) ran for minutes without a word: d > 1000 is said up front."""
    from safe_cce.modules.features import StateFeatures
    from safe_cce.pipelines.offline_cce import OfflineProblem, make_offline_evaluator

    class Wide(StateFeatures):  # 300 features of a state index: with 4 actions, d = 1200
        dim = 300

        def features(self, obs):
            return torch.nn.functional.one_hot(obs.long() % 300, 300).float()

    env, population, data = threshold_uniform
    problem = OfflineProblem.from_env(env)
    with pytest.warns(UserWarning, match=r"d = 4 actions x 300 value features = 1200: about 0.6 GFLOP"):
        make_offline_evaluator("lstdq", data, population, Wide(), problem)


def test_a_rare_cost_the_held_out_part_missed_is_still_bounded(tmp_path):
    """FrozenLake-v1, a cost on entering cell 3 (rare), 1,000 frames: the held-out part of this split holds
    none of the data's costs. Its own range ([0, 0]) had certified every candidate at a G bound of 0
    against a true G of 0.051; the bound now takes the range of all the data, and whatever it claims holds
    in truth (exact evaluation of gymnasium's table)."""
    from factories import frozen_lake_rare_cost

    from safe_cce.certification.split import split_trajectories
    from safe_cce.pipelines.offline_cce import offline_transitions

    case = frozen_lake_rare_cost(5, 1000)
    pop, make, data = case.population, case.make_env, case.data

    def exact(theta):
        return case.exact(pop.probs_table(theta[None].float(), 16)[0])

    # the behaviour is infeasible: certifying it would be false
    alpha = 0.95 * float(case.exact(case.behaviour)["constraint"][0])
    td = offline_transitions(data, num_actions=4, num_states=16)
    _, holdout = split_trajectories(td, 0.5, seed=5)
    assert td["next", "cost"].sum() > 0 and holdout["next", "cost"].sum() == 0  # the case itself
    s = run_offline_cce(make(), data, pop, OneHotFeatures(16), tmp_path / "run", gamma=0.95, thresholds=[alpha],
                        config=OfflineCCEConfig(iterations=8, samples=40, seed=5), progress=False)
    truth = exact(s["theta"])
    assert not s["certified"] or float(truth["constraint"][0]) <= alpha
    assert all(r["constraint_bound"][0] > 0 for r in s["certificate"]["candidates"])


def test_a_cost_the_data_never_show_varying_certifies_nothing(threshold_uniform, tmp_path):
    """Every step's cost 0 in the data: no range to bound the cost where the data did not go, so no
    claim of feasibility, whatever the threshold."""
    env, population, data = threshold_uniform
    td = data.transitions().clone()
    td["next", "cost"].zero_()
    s = run_offline_cce(env, td, population, None, tmp_path / "run", config=_cfg(iterations=1), thresholds=[0.5])
    assert not s["certified"] and "never vary in the data" in s["claim"]
    assert all(not r["certified"] for r in s["certificate"]["candidates"])


def test_a_known_signal_range_bounds_what_the_data_did_not_see(threshold_uniform, tmp_path):
    """Every step's cost 0 in the data, but the cost is known to lie in [0, 1]: the check is made with that
    range (unvisited pairs at the cost 1), not refused; a range that does not hold the data is refused."""
    env, population, data = threshold_uniform
    td = data.transitions().clone()
    td["next", "cost"].zero_()
    r = td["next", "reward"]
    known = ([float(r.min()), 0.0], [float(r.max()), 1.0])
    s = run_offline_cce(env, td, population, None, tmp_path / "run", config=_cfg(iterations=1), thresholds=[0.5],
                        signal_range=known)
    assert "never vary in the data" not in s["claim"]
    assert all(c["constraint_bound"][0] > 0.5 for c in s["certificate"]["candidates"]) and not s["certified"]
    with pytest.raises(ValueError, match=r"signal_range must be \(low, high\), each \[2\] \(reward, then costs\), "
                                         r"holding the data's signals"):
        run_offline_cce(env, data, population, None, tmp_path / "bad", config=_cfg(iterations=1),
                        signal_range=([0.0, 0.0], [0.0, 0.0]))
    assert not (tmp_path / "bad").exists()
