"""Data in the TorchRL way: each form a TorchRL pipeline produces is accepted and gives the estimates
of the same data in the library's layout (or of exact evaluation), or is refused with a message that
says how to fix it.

Canonical reference: ``collect`` on a finite benchmark. TorchRL objects: ``GymEnv`` on gymnasium's
slippery FrozenLake-v1 with a cost transform and ``InitTracker``, torchrl's ``Collector``,
``TensorDictReplayBuffer`` and ``SerialEnv``.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer, Unbounded
from torchrl.envs import GymEnv, InitTracker, SerialEnv, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import OneHotCategorical, ProbabilisticActor

import safe_cce_envs as envs
from safe_cce.certification.split import trajectory_ids
from safe_cce.data.dataset import DatasetError, UniformBehaviour, collect
from safe_cce.data.keys import DatasetKeys
from safe_cce.data.layout import (check_actions_were_drawn, check_minority_actions, check_recorded_probabilities,
                                  standardize_transitions)
from safe_cce.data.torchrl_dataset import transitions_from_rollout
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import OffPolicyEvaluator, TabularEvaluator
from safe_cce.prediction.statistics import TabularStatistics, as_transitions

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

B, H, STEPS = 4, 10, 40  # STEPS a multiple of H: every copy's last row ends an episode


# ------------------------------------------------------------------ canonical reference
@pytest.fixture(scope="module")
def canon():
    env = envs.make("random_mdp", num_states=6, num_actions=3, seed=1, batch_size=[B], horizon=H)
    td = collect(env, UniformBehaviour(3), STEPS, seed=0).transitions()
    pop = SoftmaxPopulation(OneHotFeatures(6), 3)
    theta = 0.5 * torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(0))
    return env, td, pop, theta


def _estimates(data, pop, theta, *, keys=None, tabular=True, etd=True):
    out = {}
    if tabular:
        out["ce"] = TabularEvaluator(data, pop, gamma=0.9, num_states=6, dataset_keys=keys)(theta)
    if etd:
        out["etd"] = OffPolicyEvaluator(data, pop, OneHotFeatures(6), gamma=0.9, dataset_keys=keys)(theta)
    return out


def _same(a, b, rtol=0.0, atol=0.0):
    for name in a:
        for key in ("value", "constraint"):
            torch.testing.assert_close(a[name][key], b[name][key], rtol=rtol, atol=atol)


def test_canonical_data_come_back_untouched(canon):
    _, td, _, _ = canon
    assert standardize_transitions(td) is td


def test_action_log_prob_instead_of_behaviour_prob(canon):
    _, td, pop, theta = canon
    ref = _estimates(td, pop, theta)
    theirs = td.exclude("behaviour_prob", "behaviour_probs")
    theirs.set("action_log_prob", td["behaviour_prob"].log())
    _same(_estimates(theirs, pop, theta), ref, rtol=1e-6, atol=1e-9)  # exp(log mu) = mu to float32 rounding
    # any key, holding a log-probability or a probability, named by DatasetKeys
    mine = td.exclude("behaviour_prob", "behaviour_probs")
    mine.set("logmu", td["behaviour_prob"].log())
    _same(_estimates(mine, pop, theta, keys=DatasetKeys(behaviour_prob="logmu", behaviour_prob_is_log=True)), ref,
          rtol=1e-6, atol=1e-9)
    plain = td.exclude("behaviour_prob", "behaviour_probs")
    plain.set("mu", td["behaviour_prob"])
    _same(_estimates(plain, pop, theta, keys=DatasetKeys(behaviour_prob="mu")), _estimates(td.exclude(
        "behaviour_probs"), pop, theta))


def test_one_hot_actions_and_float_costs_of_any_shape(canon):
    _, td, pop, theta = canon
    ref = _estimates(td, pop, theta)
    theirs = td.clone()
    theirs.set("action", torch.nn.functional.one_hot(td["action"], 3))  # GymWrapper's default encoding
    theirs.set(("next", "cost"), td["next", "cost"][:, 0].double())  # [T] float64 (Safety-Gymnasium's)
    _same(_estimates(theirs, pop, theta), ref)
    # the Safety-Gymnasium layout: a top-level (observation-spec) cost beside ("next", "cost")
    theirs.set("cost", torch.zeros(td.shape[0], dtype=torch.float64))
    _same(_estimates(theirs, pop, theta), ref)
    with pytest.raises(DatasetError, match="top-level 'cost'.*DatasetKeys\\(cost='cost'\\)"):
        _estimates(theirs.exclude(("next", "cost")), pop, theta)
    # a reward [T] (float64) is read as TorchRL's [T, 1], as a cost [T] is
    theirs = td.clone()
    theirs.set(("next", "reward"), td["next", "reward"][:, 0].double())
    _same(_estimates(theirs, pop, theta), ref)


def test_a_probability_above_one_is_named_with_its_digits(canon):
    """A probability of 1.00001 (past the rounding allowance) was said to be '1', then refused as outside (0, 1]."""
    _, td, pop, theta = canon
    bad = td.clone()
    prob = bad["behaviour_prob"].clone()
    prob[5] = 1.00001
    bad.set("behaviour_prob", prob)
    with pytest.raises(DatasetError, match=r"behaviour_prob\[5\] = 1\.00001\d*: .* must lie in \(0, 1\]"):
        _estimates(bad, pop, theta)


def test_bad_action_rows_are_refused_with_the_fix(canon):
    _, td, pop, theta = canon
    bad = td.clone()
    rows = torch.nn.functional.one_hot(td["action"], 3).float()
    rows[5] = torch.tensor([0.5, 0.5, 0.0])
    bad.set("action", rows)
    with pytest.raises(DatasetError, match=r"row 5 is \[0.5, 0.5, 0.0\], not one 1 and the rest 0"):
        _estimates(bad, pop, theta)
    bad.set("action", td["action"].float())
    with pytest.raises(DatasetError, match=r"integer indices.*cast them with \.long\(\)"):
        _estimates(bad, pop, theta)


def test_multi_env_data_unflattened(canon):
    _, td, pop, theta = canon
    ref = _estimates(td, pop, theta)
    _same(_estimates(td.reshape(B, STEPS), pop, theta), ref)  # [B, T], as SerialEnv / a Collector give it


def test_missing_is_init_is_derived_from_done(canon):
    _, td, pop, theta = canon
    with pytest.warns(UserWarning, match="InitTracker"):
        out = standardize_transitions(td.exclude("is_init"))
    assert torch.equal(out["is_init"], td["is_init"])
    with pytest.warns(UserWarning, match="InitTracker"):
        _same(_estimates(td.exclude("is_init"), pop, theta), _estimates(td, pop, theta))


def test_missing_terminated_is_done_without_truncated(canon):
    """The canonical data end episodes by the horizon (truncated): terminated = done & ~truncated is the
    recorded one, and the estimates are those of the data with it; done alone is refused with the fix."""
    _, td, pop, theta = canon
    assert td["next", "truncated"].any() and td["next", "done"].any()
    out = standardize_transitions(td.exclude(("next", "terminated")))
    assert torch.equal(out["next", "terminated"].reshape(-1), td["next", "terminated"].reshape(-1))
    _same(_estimates(td.exclude(("next", "terminated")), pop, theta), _estimates(td, pop, theta))
    with pytest.raises(DatasetError, match="no \\('next', 'terminated'\\).*truncated"):
        standardize_transitions(td.exclude(("next", "terminated"), ("next", "truncated")))


def test_order_breaks_are_named_for_etd_and_fine_for_counts(canon):
    _, td, pop, theta = canon
    # time-major instead of copy-major: copy 0 step 0, copy 1 step 0, ...
    # (without the storage's "index", which would show the reordering at once: next test)
    mixed = td.reshape(B, STEPS).transpose(0, 1).reshape(-1).exclude("index")
    first = next(t for t in range(1, mixed.shape[0]) if not mixed["is_init"][t]
                 and not mixed["next", "done"][t - 1] and mixed["next", "observation"][t - 1] != mixed["observation"][t])
    with pytest.raises(DatasetError, match=f"not in trajectory order: row {first - 1}'s next observation differs "
                                           f"from row {first}'s"):
        _estimates(mixed, pop, theta, tabular=False)
    # counts need no order: the tabular estimates are those of the ordered data
    _same(_estimates(mixed, pop, theta, etd=False), _estimates(td, pop, theta, etd=False), rtol=1e-12, atol=1e-12)


def test_a_nan_observation_is_named_as_such_not_as_an_order_break(canon):
    _, td, pop, theta = canon
    bad = td.clone()
    bad.set("observation", bad["observation"].double())
    bad.set(("next", "observation"), bad["next", "observation"].double())
    bad["observation"][5] = float("nan")
    with pytest.raises(DatasetError, match=r"^'observation' contains NaN or inf \(first at transition 5\)"):
        standardize_transitions(bad)


def test_a_log_probability_of_minus_inf_is_a_zero_probability(canon):
    _, td, pop, theta = canon
    theirs = td.exclude("behaviour_prob", "behaviour_probs")
    log_mu = td["behaviour_prob"].log()
    log_mu[3] = -float("inf")
    theirs.set("action_log_prob", log_mu)
    with pytest.raises(DatasetError, match=r"behaviour_prob\[3\] = 0: .*an action_log_prob of -inf is a probability "
                                           "of 0"):
        _estimates(theirs, pop, theta, etd=False)


def test_a_replay_buffer_sample_is_not_trajectories(canon):
    _, td, pop, theta = canon
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(td.shape[0]), batch_size=40,
                                sampler=SliceSampler(slice_len=4, traj_key="traj", strict_length=False))
    rb.extend(td.clone().set("traj", trajectory_ids(td)))
    torch.manual_seed(0)  # the sampler draws from torch's global generator; 10 slices of 4 in 160 rows overlap
    sample = rb.sample()
    stored = td["is_init"][sample["index"].reshape(-1)]
    assert (sample["is_init"] & ~stored).any()  # the sampler marks slice starts that are no starts
    with pytest.raises(DatasetError, match=r"look like a replay buffer's sample \(rb.sample\(\)\).*Pass the buffer "
                                           r"itself or rb\[:\]"):
        _estimates(sample, pop, theta, tabular=False)
    with pytest.warns(UserWarning, match="replay buffer's sample"):
        TabularEvaluator(sample, pop, gamma=0.9, num_states=6)(theta)
    # the buffer's contents (consecutive storage positions) are the data themselves, and so is a slice of them
    _same(_estimates(rb[:], pop, theta), _estimates(td, pop, theta), rtol=1e-12, atol=1e-12)
    assert standardize_transitions(rb[8:40], ordered=False, warn=False).shape[0] == 32


def test_slices_drawn_without_replacement_are_warned_of_and_the_library_s_own_splits_are_not(canon):
    """SliceSamplerWithoutReplacement draws each storage row at most once, so no row gives the sample away,
    but every slice's first row is marked a start (mid-trajectory states in the start distribution): warned,
    with the fix. Whole trajectories the library picks out of rb[:] (its split) carry no index, so no warning."""
    from torchrl.data import SliceSamplerWithoutReplacement

    from safe_cce.certification.split import split_trajectories

    _, td, pop, theta = canon
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(td.shape[0]), batch_size=40,
                                sampler=SliceSamplerWithoutReplacement(slice_len=4, traj_key="traj",
                                                                       strict_length=False))
    rb.extend(td.clone().set("traj", trajectory_ids(td)))
    torch.manual_seed(0)
    sample = rb.sample()
    assert (sample["is_init"] & ~td["is_init"][sample["index"].reshape(-1)]).any()  # false starts, the case itself
    with pytest.warns(UserWarning, match=r"'index' that jumps between storage positions.*biases the start "
                                         r"distribution.*rb\[:\]"):
        TabularEvaluator(sample, pop, gamma=0.9, num_states=6)
    whole = rb[:]
    assert "index" in whole.keys()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for part in split_trajectories(standardize_transitions(whole), 0.5, seed=0):
            assert "index" not in part.keys()
            TabularEvaluator(part, pop, gamma=0.9, num_states=6)


def test_wrapped_circular_buffer(canon):
    _, td, pop, theta = canon
    N = 100
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N))
    rb.extend(td)  # 160 rows into 100 slots: the oldest 60 overwritten, the storage order wrapped
    last = td[-N:]  # the rows it holds, in time order (beginning mid-trajectory)
    ref = TabularEvaluator(last, pop, gamma=0.9, num_states=6)(theta)
    got = TabularEvaluator(rb, pop, gamma=0.9, num_states=6)(theta)
    for key in ("value", "constraint"):
        torch.testing.assert_close(got[key], ref[key], rtol=1e-12, atol=1e-12)
    with pytest.raises(DatasetError, match="wrapped.*counts-only"):
        OffPolicyEvaluator(rb, pop, OneHotFeatures(6), gamma=0.9)


def test_data_that_begin_mid_trajectory_are_a_cut_not_a_start(canon):
    _, td, pop, theta = canon
    part = td[3:]  # a batch that begins mid-trajectory
    out = standardize_transitions(part)
    assert out["segment_start"].nonzero().flatten().tolist() == [0]
    assert torch.equal(out["is_init"], part["is_init"])  # no start invented
    stats = TabularStatistics.from_dataset(part, 6, 3)
    assert stats.start_count.sum() == part["is_init"].sum()
    ev = OffPolicyEvaluator(part, pop, OneHotFeatures(6), gamma=0.9)
    assert ev.starts[0] and int(ev.starts.sum()) == int(part["is_init"].sum()) + 1


# ------------------------------------------------------------------ real torchrl objects on FrozenLake
HOLES = (5, 7, 11, 12)


class LeftColumnCost(Transform):
    """A user's cost: 1 when the next state is in FrozenLake's left column (one-hot observations)."""

    def _step(self, tensordict, next_tensordict):
        s = next_tensordict["observation"].argmax(-1)
        next_tensordict.set("cost", (s % 4 == 0).float().unsqueeze(-1))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset

    def transform_reward_spec(self, reward_spec):
        reward_spec["cost"] = Unbounded(shape=(*reward_spec.shape, 1), dtype=torch.float32)
        return reward_spec


def frozen_lake(init_tracker=True):
    env = TransformedEnv(GymEnv("FrozenLake-v1", is_slippery=True), LeftColumnCost())
    return TransformedEnv(env, InitTracker()) if init_tracker else env


def uniform_actor(spec):
    net = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 4), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(net, in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True,
                              spec=spec)


def collector_batches(make_env, frames, total, seed=0):
    env = make_env()
    env.set_seed(seed)
    torch.manual_seed(seed)
    collector = Collector(env, uniform_actor(env.action_spec), frames_per_batch=frames, total_frames=total)
    try:
        return [b.clone() for b in collector]
    finally:
        collector.shutdown()


def frozen_lake_exact(policy: np.ndarray, gamma: float):
    """Exact V and G of a policy table [16, 4] on slippery FrozenLake (infinite horizon, terminal = 0)."""
    import gymnasium

    P = gymnasium.make("FrozenLake-v1", is_slippery=True).unwrapped.P
    S = 16
    M, r, c = np.zeros((S, S)), np.zeros(S), np.zeros(S)
    for s in range(S):
        for a in range(4):
            for p, s2, rew, term in P[s][a]:
                w = policy[s, a] * p
                r[s] += w * rew
                c[s] += w * float(s2 % 4 == 0)
                if not term:
                    M[s, s2] += w
    A = np.eye(S) - gamma * M
    return np.linalg.solve(A, r)[0], np.linalg.solve(A, c)[0]


def test_collector_batches_in_a_replay_buffer_match_exact_evaluation():
    """Per-batch transitions_from_rollout into a TensorDictReplayBuffer: the starts are the true ones
    (no batch cut counted), and certainty equivalence matches the exact values within its std."""
    batches = collector_batches(frozen_lake, 500, 4000)  # 8 batches; the std tolerance scales with the size
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4000))
    for batch in batches:
        rb.extend(transitions_from_rollout(batch))
    data = rb[:]
    true_starts = torch.cat([b["is_init"].reshape(-1) for b in batches])
    assert torch.equal(data["is_init"], true_starts)  # batch cuts are not starts
    assert int(data["segment_start"].sum()) == sum(int(not b["is_init"].reshape(-1)[0]) for b in batches)
    pop = SoftmaxPopulation(OneHotFeatures(16), 4)
    theta = torch.zeros(1, pop.param_dim)  # the uniform policy
    out = TabularEvaluator(rb, pop, gamma=0.95, num_states=16)(theta)
    v, g = frozen_lake_exact(np.full((16, 4), 0.25), 0.95)
    assert abs(out["value"].item() - v) < 4.5 * out["value_std"].item() + 1e-9, (out["value"].item(), v)
    assert abs(out["constraint"].item() - g) < 4.5 * out["constraint_std"].item(), (out["constraint"].item(), g)


def test_without_init_tracker_previous_batch_tells_cuts_from_starts():
    batches = collector_batches(frozen_lake, 300, 900)
    truth = [transitions_from_rollout(b) for b in batches]
    blind = [b.exclude("is_init", ("next", "is_init")) for b in batches]
    with pytest.warns(UserWarning, match="InitTracker"):
        transitions_from_rollout(blind[1])  # cannot tell whether its first row starts an episode
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # with the previous batch's trajectory ids it can
        got = [transitions_from_rollout(blind[0], warn=False)] + [transitions_from_rollout(b, previous=p)
                                                                  for p, b in zip(blind, blind[1:])]
    for a, b in zip(got, truth):
        assert torch.equal(a["is_init"], b["is_init"])
    assert any(not bool(t["is_init"][0]) for t in truth[1:])  # some batch does begin mid-episode


def test_serial_env_batches_keep_copies_apart():
    """SerialEnv data: [B, T] as the collector gives it is accepted (a copy whose batch begins
    mid-episode is a cut, not a start); flattened with reshape(-1) and stripped of the trajectory
    ids, ETD refuses it at the jump from copy 0 to copy 1."""
    batches = collector_batches(lambda: SerialEnv(2, frozen_lake), 60, 120)
    second = batches[1]
    assert second.batch_size == (2, 30)
    # the setting this test is about (seed 0): copy 1's batch begins mid-episode, elsewhere than copy 0 ended
    assert not second["is_init"][1, 0] and not second["next", "done"][0, -1]
    assert not torch.equal(second["next", "observation"][0, -1], second["observation"][1, 0])
    out = transitions_from_rollout(second)
    assert int(out["is_init"].sum()) == int(second["is_init"].sum())
    assert TabularStatistics.from_dataset(out, 16, 4).start_count.sum() == second["is_init"].sum()
    flat = second.reshape(-1).exclude(("collector", "traj_ids"))
    with pytest.raises(DatasetError, match="row 29's next observation differs from row 30's"):
        standardize_transitions(flat)


def test_collector_over_several_envs_grouped_by_trajectory_ids():
    """A buffer filled batch after batch interleaves the copies; with the collector's traj_ids the rows
    are regrouped into trajectories, and the counts equal those of each copy's series put together."""
    batches = collector_batches(lambda: SerialEnv(2, frozen_lake), 40, 400)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(400))
    for b in batches:
        rb.extend(b.reshape(-1))  # what users do: flat rows, batch after batch
    grouped = standardize_transitions(rb[:].exclude("logits"))
    per_copy = torch.cat([torch.cat([b[i] for b in batches]) for i in range(2)])  # each copy in time order
    assert grouped["is_init"].sum() == per_copy["is_init"].sum()
    ids = grouped["collector", "traj_ids"]
    assert (ids[1:] >= ids[:-1]).all()
    a = TabularStatistics.from_dataset(rb, 16, 4)
    b = TabularStatistics.from_dataset(transitions_from_rollout(per_copy.exclude("logits")), 16, 4)
    assert torch.equal(a.index, b.index) and torch.equal(a.count, b.count) and torch.equal(a.start_count, b.start_count)


def test_a_rollout_that_played_the_actor_s_mode_is_refused():
    """env.rollout(n, actor) outside set_exploration_type(RANDOM): torchrl's actor plays its mode (a uniform
    OneHotCategorical writes all four tied actions at once) and records the probability of what it wrote; the
    data claim a behaviour that never ran, so they are refused with the fix. Sampled (as a Collector does), the same actor's rollout
    goes in."""
    env = frozen_lake()
    env.set_seed(0)
    torch.manual_seed(0)
    tied = env.rollout(300, uniform_actor(env.action_spec), break_when_any_done=False)
    assert (tied["action"] == 1).all()  # OneHotCategorical's mode where all four tie: every action at once
    with pytest.raises(DatasetError, match=r"row 0 is \[1, 1, 1, 1\].*played its mode"):
        standardize_transitions(tied)
    # one-hot actions of a mode without ties, and index actions: the run is refused for its chance
    torch.manual_seed(0)
    played_mode = tied.clone()
    played_mode["logits"] = torch.randn(300, 4)
    played_mode["action"] = torch.nn.functional.one_hot(played_mode["logits"].argmax(-1), 4)
    played_mode["action_log_prob"] = played_mode["logits"].log_softmax(-1).amax(-1)
    with pytest.raises(DatasetError, match=r"the actor played its mode .* set_exploration_type\(ExplorationType.RANDOM\)"):
        standardize_transitions(played_mode)
    played_mode["action"] = played_mode["logits"].argmax(-1)
    with pytest.raises(DatasetError, match="played its mode"):  # counts-only readers too: mu is wrong for them
        TabularStatistics.from_dataset(played_mode, 16, 4)
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = env.rollout(300, uniform_actor(env.action_spec), break_when_any_done=False)
    out = standardize_transitions(sampled)
    assert out["action"].unique().numel() == 4
    # a mode run whose recorded probabilities make it likely (a nearly deterministic actor) is no evidence
    sure = TensorDict({"logits": torch.tensor([[8.0, 0.0]]).expand(50, 2)}, [50])
    check_actions_were_drawn(sure, torch.zeros(50, dtype=torch.long))  # chance 0.9997^50 = 0.98


def test_an_action_changed_after_the_actor_recorded_it_is_refused():
    """torchrl's EGreedyModule after a ProbabilisticActor replaces 30% of the actions at random and leaves the
    actor's log-probability of its own pick: the recorded probability is then not the logits' probability of
    the action taken (row 7 here), and the data are refused with the probability to record instead."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import EGreedyModule

    env = frozen_lake()
    pop = SoftmaxPopulation(OneHotFeatures(16), 4)
    theta = torch.zeros(4, 16)
    theta[1:3] = 2.0  # mostly down and right
    policy = TensorDictSequential(pop.actor(theta.reshape(-1), env=env),
                                  EGreedyModule(env.action_spec, eps_init=0.3, eps_end=0.3))
    env.set_seed(0)
    torch.manual_seed(0)
    collector = Collector(env, policy, frames_per_batch=2000, total_frames=2000)
    data = next(iter(collector))
    collector.shutdown()
    with pytest.raises(DatasetError, match=r"is not the probability its logits give the action it took.*EGreedyModule"):
        TabularStatistics.from_dataset(data, 16, 4)
    # recorded as the epsilon mixture the actions came from, the data go in (the logits are the actor's own)
    mixture = 0.3 / 4 + 0.7 * data["logits"].softmax(-1)
    fixed = data.exclude("logits", "action_log_prob")
    fixed["behaviour_prob"] = (mixture * data["action"]).sum(-1)
    TabularStatistics.from_dataset(fixed, 16, 4)


def test_recorded_probabilities_the_action_counts_contradict_are_refused():
    """sum of 1 / mu over a pair's takes has mean n(s) for any behaviour: 200 correctly recorded datasets
    (random tables with actions as rare as 1e-3, and a decaying epsilon) are all accepted; mis-recorded ones
    (1 / A for a greedy behaviour, a mode played without logits) are refused, naming the pair."""
    g = torch.Generator().manual_seed(0)
    S, A, T = 20, 4, 5000
    for _ in range(200):
        table = torch.softmax(3 * torch.randn(S, A, generator=g, dtype=torch.float64), -1).clamp_min(1e-3)
        table /= table.sum(-1, keepdim=True)
        s = torch.randint(S, (T,), generator=g)
        a = torch.multinomial(table[s], 1, generator=g)[:, 0]
        check_recorded_probabilities(s, a, table[s, a], S, A)
    eps = torch.linspace(1.0, 0.05, T, dtype=torch.float64)[:, None]
    greedy = torch.nn.functional.one_hot(torch.randint(A, (S,), generator=g), A)
    probs = eps / A + (1 - eps) * greedy[s]
    a = torch.multinomial(probs, 1, generator=g)[:, 0]
    check_recorded_probabilities(s, a, probs[torch.arange(T), a], S, A)  # not stationary, recorded right
    with pytest.raises(DatasetError, match=r"contradict how often the actions were taken: in state \d+ action \d+"):
        check_recorded_probabilities(s, a, torch.full((T,), 1 / A), S, A)
    with pytest.raises(DatasetError, match="taken 250 times in 250 visits"):
        check_recorded_probabilities(torch.zeros(250, dtype=torch.long), torch.zeros(250, dtype=torch.long),
                                     torch.full((250,), 0.25), 1, A)


def test_a_collector_that_played_its_mode_is_refused_without_logits():
    """CartPole-v1 (continuous states: no state repeats, so no per-state count can tell) with a softmax actor
    collected at ExplorationType.DETERMINISTIC records the log-probability of the mode it played; with the logits
    dropped only the taken actions' probabilities are left, and they alone refuse the data. Collected sampling
    (the Collector's default), the same actor's data go in."""
    env = TransformedEnv(GymEnv("CartPole-v1"), InitTracker())
    weights = torch.tensor([[0.0, 1.0, 0.0, 2.0], [0.0, -1.0, 0.0, -2.0]])  # pushes toward the pole's lean
    net = TensorDictModule(lambda o: 0.5 * (o @ weights.T), in_keys=["observation"], out_keys=["logits"])
    actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True,
                               spec=env.action_spec)
    batches = {}
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        env.set_seed(0)
        torch.manual_seed(0)
        collector = Collector(env, actor, frames_per_batch=2000, total_frames=2000, exploration_type=mode)
        batches[mode] = next(iter(collector)).exclude("logits")
        collector.shutdown()
    played = batches[ExplorationType.DETERMINISTIC]
    assert (played["action_log_prob"].exp() >= 0.5).all()  # the mode each time, recorded as if drawn
    with pytest.raises(DatasetError,
                       match=r"of 2000 rows .* played its most likely action.*ExplorationType.DETERMINISTIC"):
        standardize_transitions(played)
    out = standardize_transitions(batches[ExplorationType.RANDOM])
    assert (out["behaviour_prob"] < 0.5).any()


def test_correctly_recorded_minority_actions_are_never_refused():
    """The supermartingale's level holds for any behaviour: 300 correctly recorded datasets (2 to 6 actions,
    probabilities as skewed as 1e-3, some deterministic states, a decaying epsilon) all pass; the same
    behaviours' modes, recorded as drawn, are refused for every two-action behaviour (the likeliest action is
    then above 1/2), for fewer of the many-action ones (their likeliest is often below 1/2: no evidence)."""
    g = torch.Generator().manual_seed(0)
    refused = {A: 0 for A in range(2, 7)}
    for k in range(300):
        A, T = 2 + k % 5, 3000
        logits = (0.5 + 3 * torch.rand(1, generator=g)) * torch.randn(T, A, generator=g, dtype=torch.float64)
        probs = logits.softmax(-1).clamp_min(1e-3)
        if k % 3 == 0:  # a tenth of the states deterministic
            sure = torch.rand(T, generator=g) < 0.1
            probs[sure] = torch.nn.functional.one_hot(probs[sure].argmax(-1), A).double()
        if k % 7 == 0:  # not stationary: epsilon decays over the data
            eps = torch.linspace(1.0, 0.05, T, dtype=torch.float64)[:, None]
            probs = eps / A + (1 - eps) * probs
        probs /= probs.sum(-1, keepdim=True)
        a = torch.multinomial(probs, 1, generator=g)[:, 0]
        check_minority_actions(probs[torch.arange(T), a])
        try:
            check_minority_actions(probs.amax(-1))
        except DatasetError:
            refused[A] += 1
    assert refused[2] == 60 and refused[3] >= 30 and sum(refused.values()) >= 150
    two = torch.tensor([0.8]).expand(500)  # two actions at 0.8: Z = 0.25 per row against Azuma's 0.235 at T = 500
    with pytest.raises(DatasetError, match="of 500 rows the 500 whose action was recorded above 1/2 expect about 125"):
        check_minority_actions(two)


def test_a_list_of_collector_batches_is_the_batches_joined_along_time():
    """A user who keeps the collector's batches in a list passes the list: [2, 30] SerialEnv batches
    joined along time give the counts of each copy's series in time order; batches out of order are named
    at the row where they do not run on."""
    batches = collector_batches(lambda: SerialEnv(2, frozen_lake), 60, 240)
    pop = SoftmaxPopulation(OneHotFeatures(16), 4)
    got = TabularStatistics.from_dataset(batches, 16, 4)
    per_copy = torch.cat([torch.cat([b[i] for b in batches]) for i in range(2)])
    want = TabularStatistics.from_dataset(transitions_from_rollout(per_copy.exclude("logits")), 16, 4)
    assert torch.equal(got.index, want.index) and torch.equal(got.count, want.count)
    assert torch.equal(got.start_count, want.start_count)
    theta = torch.zeros(1, pop.param_dim)
    a, b = (TabularEvaluator(d, pop, gamma=0.95, num_states=16)(theta) for d in (batches, torch.cat(batches, -1)))
    assert torch.equal(a["value"], b["value"]) and torch.equal(a["constraint"], b["constraint"])
    # a batch of another collector starts afresh (is_init), so it joins as new trajectories; batches out of
    # order do not run on, and the first such row is named
    other = collector_batches(lambda: SerialEnv(2, frozen_lake), 60, 60, seed=1)
    fresh = as_transitions(batches[:1] + other)
    assert int(fresh["is_init"].sum()) == int(batches[0]["is_init"].sum() + other[0]["is_init"].sum())
    swapped = [b.exclude(("collector", "traj_ids")) for b in (batches[3], batches[1])]
    with pytest.raises(DatasetError, match="next observation differs"):
        as_transitions(swapped)
    with pytest.raises(TypeError, match="collector's TensorDict batches; got dict"):
        as_transitions([{"observation": torch.zeros(3)}])
    with pytest.raises(ValueError, match="different env batch shapes"):
        as_transitions([batches[0], batches[1][0]])


def test_split_trajectories_batch_drops_the_padding():
    """A Collector with split_trajs=True gives [trajectories, longest] padded with zeros where
    ('collector', 'mask') is False: the padding is no data (before, 1,604 zero rows of 2,604 were counted
    as transitions of state 0), and the same frames collected unsplit give the same counts and ETD estimate."""
    env = frozen_lake()
    env.set_seed(0)
    torch.manual_seed(0)
    collector = Collector(env, uniform_actor(env.action_spec), frames_per_batch=300, total_frames=300,
                          split_trajs=True)
    split = next(iter(collector)).clone()
    collector.shutdown()
    plain = collector_batches(frozen_lake, 300, 300)[0]  # the same seed: the same frames, unsplit
    mask = split["collector", "mask"]
    assert split.batch_size.numel() > 300 and int(mask.sum()) == 300  # padded
    got = standardize_transitions(split)
    assert got.batch_size == (300,)
    assert int(got["is_init"].sum()) == int(plain["is_init"].sum())
    a, b = TabularStatistics.from_dataset(split, 16, 4), TabularStatistics.from_dataset(plain, 16, 4)
    assert torch.equal(a.index, b.index) and torch.equal(a.count, b.count) and torch.equal(a.start_count, b.start_count)
    pop = SoftmaxPopulation(OneHotFeatures(16), 4)
    theta = torch.zeros(1, pop.param_dim)

    def indexed(data):  # GymEnv's one-hot FrozenLake states as indices, for ETD's one-hot features
        td = standardize_transitions(data)
        for key in ("observation", ("next", "observation")):
            td.set(key, td.get(key).argmax(-1))
        return td

    etd = [OffPolicyEvaluator(indexed(d), pop, OneHotFeatures(16), gamma=0.9)(theta) for d in (split, plain)]
    torch.testing.assert_close(etd[0]["value"], etd[1]["value"])
    with pytest.raises(DatasetError, match="mask"):
        standardize_transitions(split.set(("collector", "mask"), torch.zeros_like(mask)))
