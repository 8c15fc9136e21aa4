"""Discrete action sets read off TorchRL specs (modules/action_specs.py) and the actor writing each encoding,
checked on gymnasium's Pendulum-v1 through torchrl's ActionDiscretizer (both of its encodings)."""
from __future__ import annotations

import logging

import pytest
import torch
from torchrl.data import Bounded, Categorical, MultiCategorical, MultiOneHot, OneHot

from safe_cce.modules.action_specs import discrete_actions
from safe_cce.modules.features import PolynomialFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines.offline_cce import OfflineProblem, offline_transitions

logging.getLogger("torchrl").setLevel(logging.WARNING)


@pytest.mark.parametrize("spec, n, encoding", [
    (Categorical(4), 4, "index"),
    (OneHot(4), 4, "one_hot"),
    (MultiCategorical(nvec=torch.tensor([5]), shape=(1,), remove_singleton=False), 5, "box_index"),
    (MultiOneHot(nvec=[5]), 5, "box_one_hot"),
    (MultiCategorical(nvec=torch.tensor([5]), shape=(1,), remove_singleton=False).expand(3, 1), 5, "box_index"),
    (MultiOneHot(nvec=[5]).expand(3, 5), 5, "box_one_hot"),
])
def test_each_discrete_encoding_is_read(spec, n, encoding):
    got = discrete_actions(spec)
    assert (got.num_actions, got.encoding) == (n, encoding)


def test_continuous_and_multi_dimensional_actions_are_refused_with_the_fix():
    with pytest.raises(ValueError, match="ActionDiscretizer"):
        discrete_actions(Bounded(low=-2.0, high=2.0, shape=(1,)))
    with pytest.raises(ValueError, match="over 2 action dimensions"):
        discrete_actions(MultiCategorical(nvec=torch.tensor([3, 3]), shape=(2,)))


def _pendulum(categorical: bool):
    from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv, UnaryTransform
    from torchrl.envs.transforms import ActionDiscretizer

    cost = UnaryTransform(in_keys=["observation"], out_keys=["cost"], fn=lambda o: (o[..., 2:3].abs() > 1.5).float())
    return TransformedEnv(GymEnv("Pendulum-v1"), Compose(ActionDiscretizer(5, categorical=categorical), InitTracker(),
                                                         cost))


@pytest.mark.parametrize("categorical", [True, False])
def test_the_actor_steps_pendulum_through_action_discretizer(categorical):
    # the actor writes what the discretised spec reads ([1] indices or a boolean one-hot row [5]); its
    # recorded log-probability is the population's of the action taken; the data go in as indices
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = _pendulum(categorical)
    high = torch.tensor([1.0, 1.0, 8.0])
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=-high, high=high), 5)
    theta = torch.randn(pop.param_dim, generator=torch.Generator().manual_seed(0))
    env.set_seed(0)
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(30, pop.actor(theta, env=env))
    assert td["action"].shape == ((30, 1) if categorical else (30, 5))
    data = offline_transitions(td, num_actions=5)
    index = data["action"]
    assert index.shape == (30,) and int(index.max()) < 5 and len(set(index.tolist())) > 1
    want = pop.log_probs(theta, td["observation"])[0].gather(-1, index[:, None])[:, 0]
    torch.testing.assert_close(td["action_log_prob"], want)
    torch.testing.assert_close(data["behaviour_prob"].double(), want.exp().double(), rtol=1e-6, atol=1e-7)
    # the greedy actor plays one action, also in this encoding
    greedy = env.rollout(3, pop.actor(theta, env=env))["action"]
    assert greedy.shape[0] == 3
    problem = OfflineProblem.from_env(env, gamma=0.95, thresholds=[1.0])
    assert problem.num_actions == 5 and problem.num_states is None
    with pytest.raises(ValueError, match="ActionDiscretizer"):
        OfflineProblem.from_env(GymEnv("Pendulum-v1"), gamma=0.95, thresholds=[1.0])
