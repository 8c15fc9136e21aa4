"""The library's one shape: the trainer contract, the composed CE iteration, estimator objects,
dataset keys, and the core's independence from the benchmark package."""
from __future__ import annotations

import ast
import pathlib

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

import safe_cce_envs as envs
from safe_cce.cac import ConstrainedActorCritic
from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution, select_elites
from safe_cce.cem.modules import EliteSelector, ParameterSampler, elites
from safe_cce.data.keys import DatasetKeys
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import (
    EmphaticLSTD, ExactEvaluator, OffPolicyEvaluator, PerturbedTD, TabularEvaluator, make_estimator,
)
from safe_cce.utils.schedules import PowerSchedule, decaying_step_size
from safe_cce.trainers.contract import TRAINER_METRICS, Trainer, estimate_row, run_trainer

pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py
ROOT = pathlib.Path(__file__).resolve().parents[2]


def _cem(model, pop, alpha, seed=0):
    ev = ExactEvaluator(model, pop)
    return ConstrainedCEM(ev, GaussianSearchDistribution(torch.zeros(pop.param_dim, dtype=torch.float64)), alpha,
                          num_samples=30, elite_fraction=0.2, maximize=model.maximize, seed=seed)


def test_cem_and_cac_are_trainers_driven_by_the_same_loop():
    env = envs.make("random_mdp", num_states=6, num_actions=2, batch_size=[4], seed=0)
    model = env.model.to(dtype=torch.float64)
    pop = SoftmaxPopulation(OneHotFeatures(6), 2)
    cem = _cem(model, pop, env.thresholds.double())
    cac = ConstrainedActorCritic(env, pop, OneHotFeatures(6), steps_per_iteration=10)
    for trainer in (cem, cac):
        assert isinstance(trainer, Trainer)
        history = run_trainer(trainer, 5)
        assert trainer.iteration == 5 and history.batch_size == (5,)
        for key in TRAINER_METRICS:
            assert key in history.keys(), (type(trainer).__name__, key)
        assert history["constraint_estimate"].shape == (5, 1)
        assert trainer.policy_parameters.shape == (pop.param_dim,)
        # the loop stops when the callback says so
        assert run_trainer(trainer, 10, callback=lambda m: True).batch_size == (1,)
    # CEM's estimate is the evaluator's score of the mean it returns: the exact V of that policy
    estimate = run_trainer(cem, 1)["value_estimate"][-1]
    exact = evaluate_policy(model, pop.probs_table(cem.policy_parameters[None], 6))
    torch.testing.assert_close(estimate, exact["value"][0])
    # the CSV row of either trainer's metrics has the same columns
    row = estimate_row(cac.step())
    assert set(row) == {"iteration", "estimated_value", "estimated_constraint_0"} and row["iteration"] == 7  # 5 + 1 steps, then this one (1-based)


def test_cac_state_lives_in_module_buffers():
    env = envs.make("random_mdp", num_states=6, num_actions=2, batch_size=[4], seed=0)
    cac = ConstrainedActorCritic(env, SoftmaxPopulation(OneHotFeatures(6), 2), OneHotFeatures(6))
    cac.run(150)  # past one actor move (every 100 steps)
    buffers = dict(cac.named_buffers(recurse=False))
    assert {"theta", "multiplier", "critic", "constraint_critic", "Delta"} <= set(buffers)
    assert buffers["theta"] is cac.theta and cac.theta.abs().sum() > 0
    state = cac.state_dict()
    assert torch.equal(state["theta"], cac.theta) and torch.equal(state["critic"], buffers["critic"])


def test_one_ce_iteration_composed_in_a_tensordict_sequential_matches_cem_step():
    """Sampler -> evaluator -> elite selector as a TensorDictSequential, then the refit: the same
    distribution as ConstrainedCEM.step, and elites equal to Algorithm 2 applied by hand."""
    env = envs.make("random_mdp", num_states=6, num_actions=2, seed=0)
    model = env.model.to(dtype=torch.float64)
    pop = SoftmaxPopulation(OneHotFeatures(6), 2)
    alpha = env.thresholds.double()
    cem = _cem(model, pop, alpha, seed=3)
    dist = GaussianSearchDistribution(torch.zeros(pop.param_dim, dtype=torch.float64))
    gen = torch.Generator().manual_seed(3)
    iteration = TensorDictSequential(ParameterSampler(dist, gen), ExactEvaluator(model, pop),
                                     EliteSelector(alpha, maximize=model.maximize))
    td = TensorDict(batch_size=[30])
    td.set_non_tensor("num_elites", 6)
    td = iteration(td)
    by_hand = select_elites(td["value"], td["constraint"], alpha, 6, maximize=model.maximize)
    rank = td["elite_rank"]
    assert torch.equal(rank[by_hand.indices], torch.arange(6)) and int((rank >= 0).sum()) == 6
    torch.testing.assert_close(td["elite_weight"].sum(), torch.tensor(1.0, dtype=torch.float64))
    dist.update(*elites(td))
    cem.step()
    assert torch.equal(dist.mean, cem.distribution.mean) and torch.equal(dist.std, cem.distribution.std)
    # a plain TensorDictModule works as the evaluator link too
    score = TensorDictModule(lambda t: (-(t ** 2).sum(-1), t[:, :1]), ["theta"], ["value", "constraint"])
    td2 = TensorDict(batch_size=[12])
    td2.set_non_tensor("num_elites", 3)
    out = TensorDictSequential(ParameterSampler(dist, gen), score, EliteSelector([0.0]))(td2)
    assert out["feasible"].equal(out["theta"][:, 0] < 0)


def test_set_keys_on_the_tabular_evaluator_and_on_cem(threshold_uniform):
    env, pop, data = threshold_uniform
    ev = TabularEvaluator(data, pop, gamma=env.gamma, num_states=env.num_states, initial=env.model.initial)
    ev.set_keys(theta="params", value="reward_return", constraint="cost_return", constraint_std="cost_std")
    assert ev.in_keys == ["params"] and {"reward_return", "cost_return", "cost_std"} <= set(ev.out_keys)
    cem = ConstrainedCEM(ev, GaussianSearchDistribution(torch.zeros(pop.param_dim)), env.thresholds,
                         num_samples=20, elite_fraction=0.2, confidence=0.9)
    cem.set_keys(theta="params", value="reward_return", constraint="cost_return", constraint_std="cost_std")
    metrics = cem.step()
    assert torch.isfinite(metrics["value_estimate"]) and "constraint_bound" in metrics.keys()
    with pytest.raises(ValueError, match="no key 'rewards'"):
        cem.set_keys(rewards="r")


def test_estimator_objects_equal_the_method_string_and_refuse_foreign_settings(threshold_uniform):
    env, pop, data = threshold_uniform
    feats, init = OneHotFeatures(env.num_states), env.model.initial.double()
    theta = torch.randn(4, pop.param_dim, generator=torch.Generator().manual_seed(1))
    a = EmphaticLSTD(data, pop, feats, gamma=env.gamma, lam=0.3, initial_features=init)(theta)
    b = OffPolicyEvaluator(data, pop, feats, gamma=env.gamma, method="etd-lstd", lam=0.3, initial_features=init)(theta)
    torch.testing.assert_close(a["value"], b["value"], rtol=0, atol=0)
    c = make_estimator("ptd", data, pop, feats, gamma=env.gamma, pt=0.2, step_size=decaying_step_size(0.05),
                       initial_features=init)
    assert isinstance(c, PerturbedTD) and c.method == "ptd" and c.pt == 0.2
    with pytest.raises(ValueError, match=r"not \['lam'\]"):
        make_estimator("ptd-lstd", data, pop, feats, gamma=env.gamma, lam=0.1)


def test_one_step_size_formula():
    """The CAC timescales and the incremental ETD/PTD step are one schedule class."""
    assert decaying_step_size(0.2, 1.0, 10.0) == PowerSchedule(0.2, 1.0, 10.0)
    assert PowerSchedule(0.2, 1.0, 10.0)(10) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="finite"):
        PowerSchedule(float("nan"), 1.0)


def test_data_with_other_key_names_through_dataset_keys(threshold_uniform, tmp_path):
    """A user's dataset with its own key names gives the same estimates as the library's layout;
    a missing entry is named."""
    env, pop, data = threshold_uniform
    td = data.transitions()
    theirs = TensorDict({"s": td["observation"], "a": td["action"], "mu": td["behaviour_prob"],
                         "first": td["is_init"], "s_next": td["next", "observation"],
                         "r": td["next", "reward"], "c": td["next", "cost"], "end": td["next", "terminated"]},
                        batch_size=td.batch_size)
    keys = DatasetKeys(observation="s", action="a", behaviour_prob="mu", is_init="first",
                       next_observation="s_next", reward="r", cost="c", terminated="end")
    theta = torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(2))
    kw = dict(gamma=env.gamma, num_states=env.num_states, initial=env.model.initial)
    ours = TabularEvaluator(data, pop, **kw)(theta)
    mine = TabularEvaluator(theirs, pop, dataset_keys=keys, **kw)(theta)
    torch.testing.assert_close(ours["value"], mine["value"], rtol=0, atol=0)
    etd = EmphaticLSTD(theirs, pop, OneHotFeatures(env.num_states), gamma=env.gamma, dataset_keys=keys,
                       initial_features=env.model.initial.double())(theta)
    ref = EmphaticLSTD(data, pop, OneHotFeatures(env.num_states), gamma=env.gamma,
                       initial_features=env.model.initial.double())(theta)
    torch.testing.assert_close(etd["value"], ref["value"], rtol=0, atol=0)
    with pytest.raises(KeyError, match=r"cost \(looked up as 'costs'\)"):
        TabularEvaluator(theirs, pop, dataset_keys=DatasetKeys(**{**keys.__dict__, "cost": "costs"}), **kw)


CORE = ["safe_cce/prediction", "safe_cce/cem", "safe_cce/cac", "safe_cce/trainers/contract.py", "safe_cce/utils/schedules.py",
        "safe_cce/cmdp/solvers.py", "safe_cce/cmdp/exact.py", "safe_cce/baselines/full_model.py", "safe_cce/baselines/empirical_lp.py",
        "safe_cce/modules/policies.py", "safe_cce/modules/features.py", "safe_cce/data/dataset.py", "safe_cce/cmdp/model.py",
        "safe_cce/utils/seeding.py", "safe_cce/data/keys.py"]


def _imports(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_the_core_imports_nothing_from_the_benchmarks_or_the_recipes():
    files = [p for entry in CORE for p in ((ROOT / entry).rglob("*.py") if (ROOT / entry).is_dir() else [ROOT / entry])]
    assert len(files) > 20
    offenders = {str(p.relative_to(ROOT)): sorted(m for m in _imports(p) if m.split(".")[0] in ("envs", "safe_cce_envs", "recipes"))
                 for p in files}
    assert not {k: v for k, v in offenders.items() if v}


def test_one_dataset_type(threshold_uniform, tmp_path):
    """collect() returns the TorchRL dataset class; load_dataset builds the same type; save/load keeps it."""
    from torchrl.data import TensorDictReplayBuffer
    from torchrl.data.datasets import BaseDatasetExperienceReplay, load_dataset

    import safe_cce.data  # noqa: F401  (registers the "safe_cce" prefix)
    from safe_cce.data.dataset import BehaviourDataset

    env, pop, data = threshold_uniform
    assert isinstance(data, BaseDatasetExperienceReplay) and isinstance(data, TensorDictReplayBuffer)
    assert data.data_path is None and len(data) == 400
    back = BehaviourDataset.load(data.save(tmp_path / "d"))
    assert back.data_path == tmp_path / "d" and back.metadata["num_transitions"] == 400
    assert torch.equal(back.transitions()["next", "cost"], data.transitions()["next", "cost"])
    served = load_dataset(f"safe_cce:{tmp_path / 'd'}", batch_size=8)
    assert isinstance(served, BehaviourDataset) and served.sample().batch_size == (8,)


def test_every_pipeline_writes_the_one_policy_file_schema(tmp_path):
    """final_policy.pt of CCE, CAC and the empirical LP: one schema, read by `safe-cce evaluate`
    through its fields; the exact V it reports is the pipeline's own."""
    from safe_cce.pipelines.config import FiniteCCEConfig
    from safe_cce.pipelines.finite_cce import run_finite_cce
    from safe_cce.pipelines.finite_cac import FiniteCACConfig, run_finite_cac
    from safe_cce.pipelines.empirical_lp import run_empirical_lp
    from safe_cce.pipelines.policy_evaluation import evaluate_policy_file
    from safe_cce.trainers.policy_file import POLICY_FORMAT, load_policy_file, policy_kind

    cce = FiniteCCEConfig(iterations=1, samples=12, data_steps=20, data_envs=5)
    runs = {"cce": run_finite_cce(cce, tmp_path / "cce"), "empirical-lp": run_empirical_lp(cce, tmp_path / "lp"),
            "cac": run_finite_cac(FiniteCACConfig(benchmark="threshold_mdp", iterations=2, steps_per_iteration=10,
                                                  replicas=1), tmp_path / "cac")}
    folders = {"cce": "cce", "empirical-lp": "lp", "cac": "cac"}
    for algorithm, summary in runs.items():
        policy = load_policy_file(tmp_path / folders[algorithm])
        assert policy["format_version"] == POLICY_FORMAT and policy_kind(policy) == "table"
        assert (policy["benchmark"], policy["algorithm"]) == ("threshold_mdp", algorithm)
        report = evaluate_policy_file(tmp_path / folders[algorithm])
        assert report["value"] == pytest.approx(summary["final_exact_value"], abs=1e-5), algorithm
