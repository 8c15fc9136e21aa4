"""FiniteCMDPEnv: TorchRL contract, sampling law, seeding and input validation."""
from __future__ import annotations

import json

import pytest
import torch
from torchrl.envs import DTypeCastTransform, ExcludeTransform, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

import safe_cce_envs as envs
from safe_cce_envs import CMDPModel, FiniteCMDPEnv
from factories import step_with_actions

S, A, K = 4, 3, 2


def small_model(gamma: float = 0.9) -> CMDPModel:
    """A hand-written 4-state, 3-action CMDP with two constraints and distinct R/C entries."""
    P = torch.zeros(S, A, S)
    P[:, 0] = torch.tensor([0.2, 0.5, 0.3, 0.0])  # the row whose sampling law is tested
    P[:, 1] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    P[:, 2] = torch.eye(S)  # stay
    reward = torch.arange(S * A, dtype=torch.float32).reshape(S, A)
    cost = torch.stack([-reward, reward * 0.5 + 1.0], dim=-1)
    initial = torch.tensor([0.1, 0.2, 0.3, 0.4])
    return CMDPModel(P, reward, cost, initial, gamma)


def cyclic_policy(td):
    # deterministic and global-RNG free, so rollouts depend on the env generator only
    td["action"] = (td["observation"] + td["time_step"].squeeze(-1)) % A
    return td


@pytest.mark.parametrize("batch_size", [(), (4,)])
@pytest.mark.parametrize("one_hot", [False, True])
def test_check_env_specs(batch_size, one_hot):
    env = FiniteCMDPEnv(small_model(), horizon=7, batch_size=batch_size, one_hot=one_hot, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == batch_size and td["observation"].dtype == torch.int64
    assert td["time_step"].shape == (*batch_size, 1) and (td["time_step"] == 0).all()
    if one_hot:
        oh = td["observation_one_hot"]
        assert oh.shape == (*batch_size, S) and oh.dtype == torch.float32
        assert torch.equal(oh.argmax(-1), td["observation"]) and (oh.sum(-1) == 1).all()
    assert env.action_spec.shape == batch_size and env.action_spec.n == A


def test_rollout_keys_shapes_and_attributes():
    env = FiniteCMDPEnv(small_model(), thresholds=[1.0, 2.0], horizon=50, batch_size=(4,), seed=0)
    td = env.rollout(6, cyclic_policy)
    assert td["next", "cost"].shape == (4, 6, K) and td["next", "cost"].dtype == torch.float32
    assert td["next", "reward"].shape == (4, 6, 1)
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].shape == (4, 6, 1) and td["next", key].dtype == torch.bool
    assert td["action"].shape == (4, 6)
    assert env.num_states == S and env.num_actions == A and env.num_constraints == K
    assert env.gamma == pytest.approx(0.9) and env.horizon == 50
    assert torch.equal(env.thresholds, torch.tensor([1.0, 2.0]))
    assert env.model.transition.is_floating_point()
    json.dumps(env.config)
    assert env.config["name"] == "finite" and env.config["horizon"] == 50


@pytest.mark.parametrize("batch_size", [(), (3,)])
def test_reward_and_cost_are_model_entries_and_moves_are_possible(batch_size):
    m = small_model()
    env = FiniteCMDPEnv(m, horizon=100, batch_size=batch_size, seed=1)
    td = env.rollout(40, cyclic_policy).reshape(-1)
    s, a, s1 = td["observation"], td["action"], td["next", "observation"]
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), m.reward[s, a])
    torch.testing.assert_close(td["next", "cost"], m.cost[s, a])
    assert (m.transition[s, a, s1] > 0).all()
    # the state is carried: next observation at t is the observation at t+1 (no resets here)
    torch.testing.assert_close(td["next", "time_step"], td["time_step"] + 1)


def test_truncation_at_horizon_and_auto_reset():
    env = FiniteCMDPEnv(small_model(), horizon=5, batch_size=(2,), seed=0)
    td = env.rollout(12, cyclic_policy, break_when_any_done=False)
    trunc = td["next", "truncated"].squeeze(-1)
    expected = torch.zeros(12, dtype=torch.bool)
    expected[[4, 9]] = True
    assert torch.equal(trunc, expected.expand(2, 12))
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    assert not td["next", "terminated"].any()
    # after the truncation the env was reset: the clock restarts at 0
    assert (td["time_step"][:, 5] == 0).all() and (td["next", "time_step"][:, 4] == 5).all()
    assert env.rollout(100, cyclic_policy).shape == (2, 5)  # break_when_any_done stops at the horizon


def test_reward_sum_and_step_counter_transforms():
    env = TransformedEnv(
        FiniteCMDPEnv(small_model(), horizon=20, batch_size=(3,), seed=0),
        RewardSum(in_keys=["reward", "cost"]),
    )
    env.append_transform(StepCounter())
    check_env_specs(env)
    td = env.rollout(6, cyclic_policy)
    torch.testing.assert_close(td["next", "episode_cost"], td["next", "cost"].cumsum(1))
    torch.testing.assert_close(td["next", "episode_reward"], td["next", "reward"].cumsum(1))
    assert td["next", "step_count"][:, -1].squeeze(-1).tolist() == [6, 6, 6]


def test_collector_carries_cost():
    from torchrl.collectors import Collector

    env = FiniteCMDPEnv(small_model(), horizon=10, batch_size=(2,), seed=0)
    collector = Collector(env, cyclic_policy, frames_per_batch=8, total_frames=8)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["next", "cost"].shape == (2, 4, K)


def test_seeding_reproducible_and_global_rng_untouched():
    torch.manual_seed(123)
    state = torch.get_rng_state()
    runs = [FiniteCMDPEnv(small_model(), batch_size=(8,), seed=s).rollout(30, cyclic_policy) for s in (5, 5, 6)]
    FiniteCMDPEnv(small_model(), batch_size=(8,)).rollout(3, cyclic_policy)  # seed=None: OS entropy
    assert torch.equal(torch.get_rng_state(), state), "the env must not consume the global torch RNG"
    assert torch.equal(runs[0]["next", "observation"], runs[1]["next", "observation"])
    assert not torch.equal(runs[0]["next", "observation"], runs[2]["next", "observation"])
    # set_seed restarts the stream
    env = FiniteCMDPEnv(small_model(), batch_size=(8,), seed=0)
    env.set_seed(5)
    assert torch.equal(env.rollout(30, cyclic_policy)["next", "observation"], runs[0]["next", "observation"])


def test_empirical_next_state_law_matches_P():
    """One (s, a) = (2, 0) for N = 40000 batched copies; tolerance: 5 standard errors per entry."""
    m, N = small_model(), 40_000
    env = FiniteCMDPEnv(m, batch_size=(N,), seed=3)
    td = env.reset(env.reset().set("observation", torch.full((N,), 2)), set_state=True)
    assert (td["observation"] == 2).all()
    nxt = env.step(td.set("action", torch.zeros(N, dtype=torch.int64)))["next", "observation"]
    freq = torch.bincount(nxt, minlength=S).double() / N
    p = m.transition[2, 0].double()
    se = (p * (1 - p) / N).sqrt()
    assert ((freq - p).abs() <= 5 * se + 1e-12).all(), (freq, p)
    assert freq[3] == 0  # a zero-probability successor is never drawn
    # the start law: s_0 ~ model.initial
    freq0 = torch.bincount(env.reset()["observation"], minlength=S).double() / N
    beta = m.initial.double()
    assert ((freq0 - beta).abs() <= 5 * (beta * (1 - beta) / N).sqrt()).all(), (freq0, beta)


def test_partial_reset_keeps_other_copies():
    env = FiniteCMDPEnv(small_model(), horizon=100, batch_size=(4,), seed=0)
    td = env.rollout(3, cyclic_policy)[:, -1]
    from torchrl.envs.utils import step_mdp

    cur = step_mdp(td)
    before_obs, before_t = cur["observation"].clone(), cur["time_step"].clone()
    mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
    out = env.reset(cur.set("_reset", mask))
    keep = ~mask.squeeze(-1)
    assert torch.equal(out["observation"][keep], before_obs[keep])
    assert torch.equal(out["time_step"][keep], before_t[keep]) and (before_t[keep] == 3).all()
    assert (out["time_step"][~keep] == 0).all()


def test_unbatched_step():
    env = FiniteCMDPEnv(small_model(), horizon=3, seed=0)
    td = env.reset()
    td = env.step(td.set("action", torch.tensor(1)))
    assert td["next", "observation"].item() == 3  # action 1 moves to state 3 surely
    assert td["next", "cost"].shape == (K,) and td["next", "reward"].shape == (1,)


# -- bad input ---------------------------------------------------------------------------
def test_rows_not_summing_to_one():
    P = small_model().transition.clone()
    P[1, 2, 1] = 0.7
    with pytest.raises(ValueError, match=r"transition\[1, 2\] sums to"):
        CMDPModel(P, torch.zeros(S, A), torch.zeros(S, A, 1), torch.full((S,), 0.25), 0.9)


def test_negative_probability():
    P = small_model().transition.clone()
    P[0, 0] = torch.tensor([1.2, -0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match="negative probability at state 0, action 0"):
        CMDPModel(P, torch.zeros(S, A), torch.zeros(S, A, 1), torch.full((S,), 0.25), 0.9)


def test_shape_mismatches():
    P = small_model().transition
    with pytest.raises(ValueError, match="reward has shape"):
        CMDPModel(P, torch.zeros(S, A + 1), torch.zeros(S, A, 1), torch.full((S,), 0.25), 0.9)
    with pytest.raises(ValueError, match="cost has shape"):
        CMDPModel(P, torch.zeros(S, A), torch.zeros(S + 1, A, 1), torch.full((S,), 0.25), 0.9)
    with pytest.raises(ValueError, match="cost must have 3 dimensions"):
        CMDPModel(P, torch.zeros(S, A), torch.zeros(S, A), torch.full((S,), 0.25), 0.9)


def test_thresholds_wrong_length():
    with pytest.raises(ValueError, match="expected K=2"):
        FiniteCMDPEnv(small_model(), thresholds=[1.0, 2.0, 3.0])
    env = FiniteCMDPEnv(small_model(), thresholds=0.5)  # a scalar is broadcast
    assert env.thresholds.tolist() == [0.5, 0.5]
    assert FiniteCMDPEnv(small_model()).thresholds.tolist() == [0.0, 0.0]


@pytest.mark.parametrize("bad", [3, -1])
def test_action_out_of_range(bad):
    env = FiniteCMDPEnv(small_model(), batch_size=(2,), seed=0)
    td = env.reset().set("action", torch.tensor([0, bad]))
    with pytest.raises(ValueError, match=r"action .* out of range.*\[0, 3\)"):
        env.step(td)


def test_bad_horizon_and_model_type():
    with pytest.raises(ValueError, match="horizon"):
        FiniteCMDPEnv(small_model(), horizon=0)
    with pytest.raises(TypeError, match="CMDPModel"):
        FiniteCMDPEnv(small_model().transition)


@pytest.mark.parametrize("transform", [
    lambda: ExcludeTransform("observation"),
    lambda: ExcludeTransform("time_step"),
    lambda: DTypeCastTransform(torch.int64, torch.float32, in_keys=["observation", "time_step"]),
])
def test_transforms_may_drop_or_cast_observation_and_time_step(transform):
    """The env keeps its state under private keys, so a transform of the public ones does not
    break stepping: the rollout under the transform is the plain one (same seed) on every kept key."""
    base = envs.make("threshold_mdp", batch_size=[3], horizon=4)
    env = TransformedEnv(envs.make("threshold_mdp", batch_size=[3], horizon=4), transform())
    check_env_specs(env)
    actions = torch.randint(0, 4, (3, 9), generator=torch.Generator().manual_seed(0))

    keys = ["reward", "cost", "done", "observation", "time_step", "terminated", "truncated"]
    ref, got = step_with_actions(base, actions, seed=1, keys=keys), step_with_actions(env, actions, seed=1, keys=keys)
    assert set(got.keys()) <= set(ref.keys())  # the transform's key is gone (or cast), the rest kept
    for key in got.keys(True, True):
        torch.testing.assert_close(got[key], ref[key].to(got[key].dtype), rtol=0, atol=0)
