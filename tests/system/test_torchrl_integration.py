"""The library inside ordinary TorchRL / gymnasium pipelines.

- a benchmark in a TransformedEnv with StepCounter and RewardSum(in_keys=["reward", "cost"]);
- a torchrl Collector driven by a softmax population member (population.actor(theta)), its
  batch converted with transitions_from_rollout and evaluated off-policy, checked against
  exact evaluation;
- env.rollout data through the same path;
- a dataset through torchrl.data.datasets.load_dataset("safe_cce:...");
- gymnasium.make of every benchmark, with the cost in info, through gymnasium's env checker.
"""
from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.datasets import BaseDatasetExperienceReplay, load_dataset
from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

import safe_cce_envs as envs
import safe_cce.data  # noqa: F401  (registers the "safe_cce" dataset prefix)
import safe_cce.gym_envs as gym_envs
from safe_cce.data.dataset import validate_transitions
from safe_cce.data.torchrl_dataset import SafeCCEOfflineDataset, transitions_from_rollout
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cce import build_finite_cce
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.evaluators import OffPolicyEvaluator


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def test_transformed_env_step_counter_and_reward_sum():
    base = envs.make("threshold_mdp", batch_size=[3], seed=0)
    env = TransformedEnv(base, Compose(StepCounter(max_steps=7), RewardSum(in_keys=["reward", "cost"])))
    pop = SoftmaxPopulation(OneHotFeatures(base.num_states), base.num_actions)
    actor = pop.actor(torch.randn(pop.param_dim, generator=torch.Generator().manual_seed(0)))
    with set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(7, actor, break_when_any_done=False)
    assert td.batch_size == (3, 7)
    # RewardSum accumulates the reward and the cost (both live in the reward spec)
    torch.testing.assert_close(td["next", "episode_reward"][:, -1], td["next", "reward"].sum(1))
    torch.testing.assert_close(td["next", "episode_cost"][:, -1], td["next", "cost"].sum(1))
    # StepCounter truncates at 7 steps; the signals are the model's R[s, a] and C[s, a]
    assert td["next", "step_count"][:, -1].flatten().tolist() == [7, 7, 7]
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()
    s, a = td["observation"], td["action"]
    torch.testing.assert_close(td["next", "reward"][..., 0], base.model.reward[s, a].float())
    torch.testing.assert_close(td["next", "cost"], base.model.cost[s, a].float())


def _rel_err(out, truth) -> float:
    est = torch.cat([out["value"][:, None], out["constraint"]], -1)
    ref = torch.cat([truth["value"][:, None], truth["constraint"]], -1)
    return ((est - ref).abs() / ref.abs().amax(0)).max().item()


def test_collector_batch_feeds_the_offpolicy_evaluator():
    S, A, B = 8, 3, 40
    base = envs.make("random_mdp", num_states=S, num_actions=A, seed=4, initial_state=None, batch_size=[B], env_seed=0)
    # InitTracker marks trajectory starts (is_init); StepCounter cuts trajectories at 125 steps
    env = TransformedEnv(base, Compose(StepCounter(max_steps=125), InitTracker()))
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    behaviour = pop.actor(torch.zeros(pop.param_dim))  # a softmax population member (uniform here)
    model = base.model.to(dtype=torch.float64)
    targets = 0.5 * torch.randn(6, pop.param_dim, generator=torch.Generator().manual_seed(1))
    truth = evaluate_policy(model, pop.probs_table(targets, S).double())
    errs = {}
    torch.manual_seed(0)
    for steps in (50, 500):
        collector = Collector(env, behaviour, frames_per_batch=B * steps, total_frames=B * steps)
        batch = next(iter(collector))
        collector.shutdown()
        assert batch.batch_size == (B, steps) and "action_log_prob" in batch.keys()
        data = transitions_from_rollout(batch)  # [B * steps], trajectory-major, dataset keys
        assert data["is_init"].sum() == B * math.ceil(steps / 125)  # every StepCounter cut opens one
        ev = OffPolicyEvaluator(data, pop, OneHotFeatures(S), gamma=model.gamma, initial_features=model.initial)
        errs[steps] = _rel_err(ev(targets), truth)
    # ETD is consistent: at 20k transitions within 15 % of each quantity's scale (observed 7 %;
    # 38 % at 2k), and the error shrinks with the data
    assert errs[500] < 0.15 and errs[500] < errs[50] / 2, errs


def test_env_rollout_data_through_the_same_path():
    base = envs.make("threshold_mdp", batch_size=[4], seed=0)
    pop = SoftmaxPopulation(OneHotFeatures(base.num_states), base.num_actions)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(0)
        td = base.rollout(300, pop.actor(torch.zeros(pop.param_dim)), break_when_any_done=False)
    data = transitions_from_rollout(td)  # no InitTracker: trajectories open at time_step == 0
    validate_transitions(data, num_actions=base.num_actions)
    assert data["is_init"].sum() == 4 and torch.allclose(data["behaviour_prob"], torch.full((1200,), 0.25))
    model = base.model.to(dtype=torch.float64)
    ev = OffPolicyEvaluator(data, pop, OneHotFeatures(base.num_states), gamma=model.gamma,
                            initial_features=model.initial)
    theta = torch.zeros(1, pop.param_dim)  # the behaviour policy itself (ratios 1)
    truth = evaluate_policy(model, pop.probs_table(theta, base.num_states).double())
    assert _rel_err(ev(theta), truth) < 0.1
    # a rollout without the behaviour probabilities is refused with a pointer to the fix
    with pytest.raises(ValueError, match="behaviour probability"):
        transitions_from_rollout(td.exclude("action_log_prob", "logits"))


def test_dataset_through_torchrl_load_dataset(tmp_path, monkeypatch):
    data = load_dataset("safe_cce:threshold_mdp", root=tmp_path, steps=300, seed=0, batch_size=16)
    assert isinstance(data, BaseDatasetExperienceReplay) and isinstance(data, TensorDictReplayBuffer)
    assert len(data) == 300 and data.data_path.parent == tmp_path
    # the in-order sampler walks the data in time order, like the evaluators read it
    first = data.sample()
    assert first.batch_size == (16,) and first["next", "cost"].shape == (16, 1)
    assert torch.equal(first["observation"], data.transitions()["observation"][:16])
    # the same data as run_finite_cce collects for the same settings
    own = build_finite_cce(FiniteCCEConfig(data_steps=300, seed=0))["dataset"].transitions()
    for key in own.keys(True, True):
        assert torch.equal(own[key], data.transitions()[key]), key
    # a second construction opens the files on disk and does not collect again
    monkeypatch.setattr(safe_cce.data.torchrl_dataset, "collect_benchmark", lambda *a, **k: pytest.fail("collected again"))
    again = SafeCCEOfflineDataset("threshold_mdp", root=tmp_path, steps=300, seed=0)
    assert len(again) == 300
    # a dataset folder works as the id too; the evaluators take it as a BehaviourDataset
    by_path = load_dataset(f"safe_cce:{data.data_path}")
    pop = SoftmaxPopulation(OneHotFeatures(400), 4)
    ev = OffPolicyEvaluator(by_path.behaviour_dataset, pop, OneHotFeatures(400), gamma=0.9)
    assert ev(torch.zeros(2, pop.param_dim))["value"].shape == (2,)
    with pytest.raises(ValueError, match="neither a dataset folder"):
        load_dataset("safe_cce:no_such_benchmark", root=tmp_path)


@pytest.mark.parametrize("env_id", list(gym_envs.GYM_IDS))
def test_gymnasium_make_every_benchmark(env_id):
    name = gym_envs.GYM_IDS[env_id]
    env = gymnasium.make(env_id, horizon=5)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value is .*infinity")
        check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs) and "thresholds" in info
    ref = envs.make(name, horizon=5)
    ref.set_seed(3)
    td = ref.reset()
    for t in range(5):
        obs, reward, terminated, truncated, info = env.step(t % env.action_space.n)
        assert info["cost"].dtype == np.float32 and info["cost"].shape == info["costs"].shape == (1,)
        # the same trajectory as the TorchRL env with the same seed and actions
        td["action"] = torch.tensor(t % env.action_space.n)
        out = ref.step(td)["next"]
        assert reward == pytest.approx(out["reward"].item(), abs=1e-6)
        assert info["cost"][0] == pytest.approx(out["cost"].item(), abs=1e-6)
        torch.testing.assert_close(torch.as_tensor(obs), out["observation"].reshape(torch.as_tensor(obs).shape))
        td = out.exclude("reward", "cost")
    assert truncated and not terminated
    env.close()


def test_gymnasium_module_form_and_kwargs():
    env = gymnasium.make("safe_cce.gym_envs:safe_cce/ThresholdMDP-v0", gamma=0.5, alpha=[1.0])
    assert env.unwrapped.gamma == 0.5 and env.unwrapped.thresholds.tolist() == [1.0]
    env.reset(seed=0)
    _, reward, _, _, info = env.step(0)
    assert (reward, info["cost"].tolist()) == (10.0, [5.0])


def test_torchrl_dataset_and_replay_buffer_go_straight_to_the_evaluators(tmp_path):
    """load_dataset's result (and any replay buffer of the transitions) is accepted as is."""
    from safe_cce.data.dataset import collect, UniformBehaviour
    from safe_cce.prediction import OffPolicyEvaluator, TabularEvaluator

    data = load_dataset("safe_cce:threshold_mdp", root=tmp_path, steps=300, envs=4, horizon=75, seed=0)
    env = envs.make("threshold_mdp")
    pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    theta = torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(0))
    own = collect(envs.make("threshold_mdp", batch_size=[4], horizon=75), UniformBehaviour(4), 75, seed=0)
    for source in (data, own.buffer):
        tab = TabularEvaluator(source, pop, gamma=env.gamma, num_states=env.num_states, initial=env.model.initial)(theta)
        etd = OffPolicyEvaluator(source, pop, OneHotFeatures(env.num_states), gamma=env.gamma,
                                 initial_features=env.model.initial.double())(theta)
        ref = TabularEvaluator(own, pop, gamma=env.gamma, num_states=env.num_states, initial=env.model.initial)(theta)
        torch.testing.assert_close(tab["value"], ref["value"])
        assert etd["value"].shape == (3,) and torch.isfinite(etd["value"]).all()


def test_set_keys_on_the_off_policy_evaluator_and_on_cem(threshold_uniform):
    from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
    from safe_cce.prediction import OffPolicyEvaluator

    env, pop, data = threshold_uniform
    ev = OffPolicyEvaluator(data, pop, OneHotFeatures(env.num_states),
                            gamma=env.gamma, initial_features=env.model.initial.double())
    ev.set_keys(theta="params", value="reward_return", constraint="cost_return")
    assert ev.in_keys == ["params"] and ev.out_keys == ["reward_return", "cost_return", "ess", "max_ratio", "weights", "attainable"]
    cem = ConstrainedCEM(ev, GaussianSearchDistribution(torch.zeros(pop.param_dim)), env.thresholds,
                         num_samples=20, elite_fraction=0.2)
    with pytest.raises(KeyError, match="reads 'params'"):
        cem.step()
    cem.set_keys(theta="params", value="reward_return", constraint="cost_return")
    metrics = cem.step()
    assert metrics["num_samples"] == 20 and torch.isfinite(metrics["value_estimate"])


@pytest.mark.parametrize("env_id, kwargs, K", [("safe_cce/ThresholdMDP-v0", {}, 1),
                                               ("safe_cce/RandomMDP-v0", {"num_constraints": 2}, 2)])
def test_gym_info_cost_through_torchrl_info_reader(env_id, kwargs, K):
    """info["cost"] is a float32 array [K]: torchrl's default_info_dict_reader writes it as
    ("next", "cost") [T, K] under GymWrapper / GymEnv, equal to the benchmark's own costs."""
    from torchrl.data import Unbounded
    from torchrl.envs import GymEnv, GymWrapper
    from torchrl.envs.libs.gym import default_info_dict_reader

    spec = {"cost": Unbounded(shape=(K,), dtype=torch.float32)}
    wrapped = GymWrapper(gymnasium.make(env_id, horizon=6, **kwargs))
    by_id = GymEnv(env_id, horizon=6, **kwargs)
    name = gym_envs.GYM_IDS[env_id]
    actions = torch.tensor([t % 2 for t in range(6)])
    model = envs.make(name, **kwargs).model
    for env in (wrapped, by_id):
        env.set_info_dict_reader(default_info_dict_reader(["cost"], spec=spec))
        env.set_seed(5)
        td, costs, states = env.reset(), [], []
        for a in actions:
            td["action"] = torch.nn.functional.one_hot(a, env.action_spec.shape[-1])
            states.append(td["observation"].argmax(-1))  # Discrete observations arrive one-hot
            td = env.step(td)
            costs.append(td["next", "cost"])
            td = td["next"]
        got = torch.stack(costs)
        assert got.shape == (6, K) and got.dtype == torch.float32
        # the model's cost of each visited pair (the env emits expected one-step signals)
        torch.testing.assert_close(got, model.cost[torch.stack(states), actions].float(), rtol=0, atol=0)
