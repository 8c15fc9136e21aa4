"""Certified CCE on a problem this project did not write (issue 20): gymnasium's FrozenLake-v1
(4x4, slippery) through torchrl's GymWrapper and Collector, with a cost from a torchrl
transform (1 on entering cell 6 or 10), judged by exact evaluation of gymnasium's own model."""
import gymnasium as gym
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Unbounded
from torchrl.envs import GymWrapper, InitTracker, Transform, TransformedEnv

from safe_cce.certification import certified_tabular_cce
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.model import CMDPModel
from safe_cce.cmdp.solvers import solve_cmdp_lp
from safe_cce.cmdp.toy_text import toy_text_model

COSTLY = (6, 10)
GAMMA, ALPHA = 0.95, 0.2


class CellCost(Transform):
    """("next", "cost") [1]: 1 when the step enters one of ``COSTLY``."""

    def _step(self, tensordict, next_tensordict):
        obs = next_tensordict.get("observation")
        next_tensordict.set("cost", torch.isin(obs, torch.tensor(COSTLY)).float().reshape(*obs.shape, 1))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        obs = tensordict_reset.get("observation")
        return tensordict_reset.set("cost", torch.zeros(*obs.shape, 1))

    def transform_observation_spec(self, observation_spec):
        observation_spec["cost"] = Unbounded(shape=(*observation_spec.shape, 1), dtype=torch.float32)
        return observation_spec


def gym_table_model(name: str, costly, start: int, **kwargs) -> CMDPModel:
    """A gymnasium toy-text env's own transition table (``env.unwrapped.P``) as a CMDP: terminal steps lead
    to an absorbing state worth 0 (the last index), cost 1 on entering a cell of ``costly``, started at ``start``."""
    table = gym.make(name, **kwargs).unwrapped.P
    initial = torch.zeros(len(table), dtype=torch.float64)
    initial[start] = 1.0
    return toy_text_model(table, lambda s: float(s in costly), initial, GAMMA)


def frozen_lake_model() -> CMDPModel:
    """gymnasium's own transition table, terminal cells leading to an absorbing state 16 worth 0."""
    return gym_table_model("FrozenLake-v1", COSTLY, 0, is_slippery=True)


def _behaviour_table(model: CMDPModel) -> torch.Tensor:
    lp = solve_cmdp_lp(model, torch.tensor([ALPHA / 2], dtype=torch.float64))
    return (0.5 * lp.policy + 0.5 / 4)[:16].float()  # half the LP policy at alpha / 2, half uniform


def collect_frozen_lake(table: torch.Tensor, frames: int, seed: int) -> TensorDict:
    """Transitions in the dataset layout from a torchrl Collector (the glue a user writes today)."""
    env = TransformedEnv(GymWrapper(gym.make("FrozenLake-v1", is_slippery=True), categorical_action_encoding=True),
                         InitTracker())
    env.append_transform(CellCost())
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(seed)

    def act(obs):
        probs = table[obs.long()]
        action = torch.multinomial(probs.reshape(-1, 4), 1, generator=gen).reshape(obs.shape)
        return action, probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)

    policy = TensorDictModule(act, in_keys=["observation"], out_keys=["action", "behaviour_prob"])
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames)
    batch = next(iter(collector))
    collector.shutdown()
    nxt = batch.get("next")
    return TensorDict({
        "observation": batch["observation"], "action": batch["action"], "behaviour_prob": batch["behaviour_prob"],
        "is_init": batch["is_init"].reshape(-1),
        "next": TensorDict({"observation": nxt["observation"], "reward": nxt["reward"].float(),
                            "cost": nxt["cost"], "terminated": nxt["terminated"], "truncated": nxt["truncated"],
                            "done": nxt["done"]}, batch_size=[frames]),
    }, batch_size=[frames])


def test_certified_policies_are_feasible_in_truth_on_frozen_lake():
    """Seeds 0 and 3 (3: the search's own policy is infeasible in truth, G = 0.35 > 0.2): every
    certified policy meets alpha exactly and its value bound holds; the others say NOT certified.
    (Seed 1, which certifies like seed 0, is left out: each 10,000-frame collection takes ~15 s.)"""
    model = frozen_lake_model()
    certified = 0
    for seed in (0, 3):
        data = collect_frozen_lake(_behaviour_table(model), 10_000, seed)
        res = certified_tabular_cce(data, 17, 4, [ALPHA], gamma=GAMMA, initial=model.initial, iterations=40,
                                    samples=150, seed=seed, weighting="rank")
        exact = evaluate_policy(model, res.policy)
        if res.certificate.certified:  # the promise: certified means feasible in truth
            certified += 1
            assert float(exact["constraint"][0]) <= ALPHA
            assert float(exact["constraint"][0]) <= res.certificate.constraint_bound[0] + 1e-9
            assert float(exact["value"]) >= res.certificate.value_bound - 1e-9
        else:
            assert "NOT certified" in res.certificate.message()
    assert certified >= 1  # the check has power: a seed certifies an improvement


# ---------------------------------------------------------------- CliffWalking through run_offline_cce
CLIFF, CLIFF_ALPHA = "CliffWalkingSlippery-v1", 2.5
CLIFF_COSTLY = tuple(range(12, 24))  # row 1: the way round the cliff's edge to the top row crosses it


def cliff_model() -> CMDPModel:
    """gymnasium's own slippery CliffWalking table (its goal absorbing, worth 0; the cliff sends back to the
    start with reward -100), cost 1 on entering row 1, started at cell 36."""
    return gym_table_model(CLIFF, CLIFF_COSTLY, 36)


def _cliff_run(seed: int, frames: int, tmp_path, **config):
    """A TorchRL user's run: GymEnv with a cost transform and a step limit, a Collector driving the
    behaviour (a softmax over the lambda = 1 Lagrangian policy, logit 3), run_offline_cce with LSTDQ."""
    from torchrl.envs import Compose, GymEnv, StepCounter, UnaryTransform

    from safe_cce.cmdp.solvers import value_iteration
    from safe_cce.modules import OneHotFeatures, SoftmaxPopulation
    from safe_cce.pipelines import OfflineCCEConfig, run_offline_cce

    model = cliff_model()
    pop = SoftmaxPopulation(OneHotFeatures(48), 4)
    best = value_iteration(model, model.reward - model.cost[..., 0]).policy[:48].argmax(-1)
    theta_b = torch.zeros(4, 48)
    theta_b[best, torch.arange(48)] = 3.0
    theta_b = theta_b.reshape(-1)
    cost = UnaryTransform(in_keys=["observation"], out_keys=["cost"],
                          fn=lambda o: torch.isin(o, torch.tensor(CLIFF_COSTLY)).float().unsqueeze(-1))
    env = TransformedEnv(GymEnv(CLIFF, categorical_action_encoding=True), Compose(StepCounter(100), InitTracker(), cost))
    env.set_seed(seed)
    torch.manual_seed(seed)
    collector = Collector(env, pop.actor(theta_b), frames_per_batch=frames, total_frames=frames)
    data = next(iter(collector))
    collector.shutdown()
    res = run_offline_cce(env, data, pop, OneHotFeatures(48), tmp_path / f"cliff-{seed}-{len(config)}",
                          config=OfflineCCEConfig(iterations=4, samples=32, seed=seed, **config), gamma=GAMMA,
                          thresholds=[CLIFF_ALPHA], theta0=theta_b, fallback=theta_b)
    table = lambda theta: torch.nn.functional.pad(pop.probs_table(theta[None], 48)[0].double(), (0, 0, 0, 1), value=0.25)  # noqa: E731
    return res, evaluate_policy(model, table(res["theta"])), evaluate_policy(model, table(theta_b))


def test_offline_cce_claims_hold_in_truth_on_cliff_walking(tmp_path):
    """2,000 transitions (about 20 paths): the held-out certificate's bounds hold in truth and the returned
    policy is no worse than the behaviour (seeds 1 and 2: with LSTDQ's old Q = 0 on untaken pairs and the
    normal approximation, both were certified feasible at G bounds below the truth, and infeasible)."""
    for seed in (1, 2):
        res, exact, behaviour = _cliff_run(seed, 2000, tmp_path)
        cert = res["certificate"]
        assert float(exact["constraint"][0]) <= cert["constraint_bound"][0] + 1e-9
        assert float(exact["value"]) >= cert["value_bound"] - 1e-9
        if res["certified"]:
            assert float(exact["constraint"][0]) <= CLIFF_ALPHA
        assert float(exact["value"]) >= float(behaviour["value"]) - 1e-9 or res["certified"]


@pytest.mark.slow
def test_the_normal_approximation_with_a_zero_prior_claims_what_is_false_on_cliff_walking(tmp_path):
    """The check above has teeth: on the same runs the old path's bound lies below the truth."""
    misses = 0
    for seed in (0, 1, 2):
        res, exact, _ = _cliff_run(seed, 2000, tmp_path, holdout_bound="normal",
                                   evaluator_settings={"prior": "zero"})
        misses += float(exact["constraint"][0]) > res["certificate"]["constraint_bound"][0]
    assert misses >= 1
