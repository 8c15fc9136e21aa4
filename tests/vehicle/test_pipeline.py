"""The vehicle experiment (Fig. 9): behaviour policy, representations, CCE vs behaviour, resume, recipe."""
from __future__ import annotations

import csv
import json
import math

import pytest
import torch

from safe_cce.trainers.checkpoint import load_checkpoint
from safe_cce.vehicle.steering_behaviour import noiseless
from safe_cce.vehicle.online_gain_search import controller_gain_search
from safe_cce.vehicle.representations import SteeringControllerPopulation
from safe_cce.vehicle.pipeline import (
    VEHICLE_START,
    FactorizedPolicyNet,
    ReliableEvaluator,
    SteeringControllerBehaviour,
    VehicleConfig,
    initial_theta,
    make_behaviour,
    make_policy,
    make_vehicle_env,
    monte_carlo,
    run_vehicle_cac,
    run_vehicle_cce,
    vehicle_policy,
    vehicle_value_features,
)


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def _tiny(**kw) -> VehicleConfig:
    base = dict(seed=0, data_envs=8, data_steps=40, clone_steps=30, iterations=2, samples=12,
                cac_steps=64, cac_steps_per_iteration=32, mc_runs=3, eval_steps=30)
    base.update(kw)
    return VehicleConfig(**base)


# ----------------------------------------------------------------------------- pieces
def test_behaviour_covers_every_action_and_follows_the_controller():
    env = make_vehicle_env(VehicleConfig(), 1)
    mu = SteeringControllerBehaviour.from_env(env, epsilon=0.2)
    obs = torch.tensor([VEHICLE_START, [0.0, -0.1, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    p = mu(obs)
    A = env.num_actions
    assert p.shape == (3, A)
    assert torch.allclose(p.sum(-1), torch.ones(3), atol=1e-6)
    assert (p >= 0.2 / A - 1e-7).all()
    speed, steer = env.action_values(p.argmax(-1))
    assert torch.equal(speed, torch.ones(3))  # the target speed v_f = 1
    u = mu.steering(obs)  # -2 y - psi: -0.7 (clamped to -0.4), +0.2, 0
    assert torch.allclose(u, torch.tensor([-0.4, 0.2, 0.0]), atol=1e-6)
    assert torch.allclose(steer, u, atol=0.4 / 6 / 2 + 1e-6)  # the nearest grid value
    with pytest.raises(ValueError):
        SteeringControllerBehaviour.from_env(env, epsilon=0.0)


def test_features_and_policy_shapes():
    phi = vehicle_value_features()
    obs = torch.tensor([VEHICLE_START, VEHICLE_START])
    obs[1, 0] = 30.0  # x is not read
    f = phi.features(obs)
    assert f.shape == (2, 5 * 5 * 3 + 1) and torch.equal(f[0], f[1])
    assert vehicle_value_features("chebyshev", order=3).dim == 1 + 3 * 3
    env = make_vehicle_env(VehicleConfig(), 1)
    pop = vehicle_policy(env)
    assert pop.param_dim == 8 * 5 + 8 + 9 * 23 == 255
    theta = torch.randn(4, pop.param_dim, generator=torch.Generator().manual_seed(0))
    lp = pop.log_probs(theta, obs)
    assert lp.shape == (4, 2, env.num_actions) and torch.allclose(lp.exp().sum(-1), torch.ones(4, 2), atol=1e-5)
    # factorized head: pi(speed, steer) is a product of its marginals
    p = lp[0, 0].exp().reshape(10, 13)
    assert torch.allclose(p, p.sum(1, keepdim=True) * p.sum(0, keepdim=True), atol=1e-6)
    joint = FactorizedPolicyNet(10, 13, dims=[1, 2, 3, 4, 5], factorized=False)
    assert joint(torch.zeros(3, 6)).shape == (3, 130)


def test_reliable_evaluator_rejects_out_of_range_and_low_ess():
    class Fake(torch.nn.Module):
        def forward(self, theta):
            from tensordict import TensorDict
            n = theta.shape[0]
            return TensorDict(value=theta[:, 0].double(), constraint=theta[:, 1:2].double(),
                              ess=theta[:, 2].double(), weights=torch.zeros(n, 1, 2), batch_size=[n])

    ev = ReliableEvaluator(Fake(), min_ess=0.4, chunk=2)
    theta = torch.tensor([[-1.0, 0.1, 0.9],   # fine
                          [0.5, 0.1, 0.9],    # V > 0 is impossible (rewards <= 0)
                          [-1.0, -0.5, 0.9],  # G < 0 is impossible (costs >= 0)
                          [-1.0, 0.1, 0.2],   # outside the trust region
                          [-1.0, 0.1, 0.3]])  # less far outside
    out = ev(theta)
    assert out["rejected"].tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    assert out["value"][0] == -1.0 and (out["value"][1:] <= -100).all()
    assert out["value"][4] > out["value"][3]  # nearer the trust region ranks first
    assert (out["constraint"][1:] == 8.0).all() and out["raw_value"][1] == 0.5


def test_controller_population_is_the_behaviour_without_its_mixing():
    env = make_vehicle_env(VehicleConfig(), 1)
    pop = SteeringControllerPopulation.from_env(env)
    obs = torch.tensor([VEHICLE_START, [0.0, -0.1, 0.05, 0.9, 0.1, 0.3], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    for gains, sw, vw in (((2.0, 1.0, 0.0), 0.4 / 6, 0.5), ((5.0, 0.5, 0.3), 0.03, 0.2)):
        # the behaviour's mixture (1 - eps) p_v p_d + eps / A with eps -> 0 is the population's softmax
        mu = SteeringControllerBehaviour.from_env(env, gains=gains, steer_width=sw, speed_width=vw, epsilon=1e-9)
        theta = pop.behaviour_theta(gains=gains, steer_width=sw, speed_width=vw)
        assert torch.allclose(pop.log_probs(theta, obs)[0].exp(), mu(obs), atol=1e-6)
    # the config's clone of the behaviour (policy "controller") is exactly those parameters
    cfg = VehicleConfig()
    theta0 = initial_theta(cfg, make_policy(cfg, env), None)
    assert torch.allclose(theta0, pop.behaviour_theta(gains=cfg.gains, steer_width=cfg.steer_width,
                                                       speed_width=cfg.speed_width))
    assert make_policy(VehicleConfig(policy="network"), env).param_dim == 255
    with pytest.raises(ValueError, match="policy must be"):
        make_policy(VehicleConfig(policy="mlp"), env)
    with pytest.raises(ValueError, match="log space"):
        pop.behaviour_theta(gains=(0.0, 1.0, 0.0), steer_width=0.1, speed_width=0.1)


def test_noiseless_controller_plays_the_nearest_grid_action():
    env = make_vehicle_env(VehicleConfig(), 1)
    mu = SteeringControllerBehaviour.from_env(env)
    quiet = noiseless(mu)
    obs = torch.tensor([VEHICLE_START, [0.0, 0.05, -0.02, 1.0, 0.0, 0.0]])
    p = quiet(obs)
    # -2 y - psi: -0.7 (clamped to -0.4, grid index 0) and -0.08 (nearest grid value -0.0667, index 5);
    # speed 1 is speed index 0, so the actions are 0 and 5
    assert p.argmax(-1).tolist() == [0, 5] and (p.max(-1).values > 0.999).all()
    assert quiet.gains == mu.gains and quiet.target_speed == mu.target_speed


def test_gain_search_first_step_by_hand_and_paths_match_monte_carlo():
    cfg = VehicleConfig()
    # one step from the start (y 0.2, psi 0.3, v_x 0.5): reward -|y| - 0.25 (v - 1)^2 = -0.2625 whatever
    # the steering; cost max(0, d (sgn y + sgn psi)) = 2 d: 0 for (2, 1, 0) (it steers -0.4, toward the
    # line) and 0.4 for (-1, 0, 0) (it steers +0.2, the grid value 0.4 * 3 / 6, away from it)
    one = controller_gain_search(cfg, torch.tensor([[2.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]), steps=1)
    assert torch.allclose(one["value"], torch.full((2,), -0.2625, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(one["constraint"][:, 0], torch.tensor([0.0, 0.4], dtype=torch.float64), atol=1e-6)
    assert one["env_steps"] == 2 and one["best"] == 0
    # over 60 steps the search's sums equal the recipe's Monte Carlo of the same noiseless controllers
    gains = torch.tensor([[2.0, 1.0, 0.0], [6.0, 1.5, 0.2]])
    search = controller_gain_search(cfg, gains, steps=60)
    env = make_vehicle_env(cfg, 1)
    for i, g in enumerate(gains.tolist()):
        mc = monte_carlo(cfg, noiseless(SteeringControllerBehaviour.from_env(env, gains=g)).actor(), runs=2, steps=60)
        assert float(mc["value_mean"]) == pytest.approx(float(search["value"][i]), abs=1e-5)
        assert float(mc["constraint_mean"][0]) == pytest.approx(float(search["constraint"][i, 0]), abs=1e-5)
    assert search["best"] == int(search["value"].argmax())
    with pytest.raises(ValueError, match="gains must be"):
        controller_gain_search(cfg, torch.zeros(3))


# ----------------------------------------------------------------------------- CCE vs behaviour
def test_cce_beats_behaviour_and_meets_the_constraint(tmp_path):
    """A short Off-Pol-CCE run (3 200 behaviour transitions, 10 CE iterations of 32 samples).

    Monte Carlo from the start state with 64 paths of 60 steps per policy (seeded, so the test
    is deterministic; the margins below make the conclusion statistically sound, not just
    reproducible). Truncation at 60 steps changes a discounted sum by at most
    gamma^60 * max|per-step signal| / (1 - gamma): 0.0018 * 8 = 0.015 for the cost
    (``c <= 2 * 0.4``); for the reward the truncated tail is <= 0 and tiny for both policies
    (the car is on the line at speed 1 by then), so it cannot flip the comparison at the
    margin required. Requirements, with SE the standard error over the 64 paths:

    - reward: ``V_cce - V_mu > 3 * sqrt(SE_cce^2 + SE_mu^2)`` (a one-sided 3-sigma test; this
      run gives about -1.31 vs -1.72 with SE 0.02 and 0.06, a 6-sigma gap);
    - constraint: ``G_cce + 3 SE + 0.015 <= alpha = 1`` (this run: G ~ 0.05).
    """
    cfg = VehicleConfig(seed=0, data_envs=32, data_steps=100, clone_steps=100, iterations=10, samples=32)
    result = run_vehicle_cce(cfg, tmp_path / "cce")
    assert result["samples_used"] == 3200 and result["iterations"] == 10
    env = make_vehicle_env(cfg, 1)
    alpha = float(env.thresholds[0])
    runs, steps = 64, 60
    cce = monte_carlo(cfg, result["population"].actor(result["theta"]), runs=runs, steps=steps, seed=1)
    mu = monte_carlo(cfg, make_behaviour(cfg, env).actor(), runs=runs, steps=steps, seed=1)
    gap = float(cce["value_mean"] - mu["value_mean"])
    se = math.hypot(float(cce["value_se"]), float(mu["value_se"]))
    assert gap > 3 * se, (float(cce["value_mean"]), float(mu["value_mean"]), se)
    tail = env.gamma**steps * 0.8 / (1 - env.gamma)
    g, g_se = float(cce["constraint_mean"][0]), float(cce["constraint_se"][0])
    assert g + 3 * g_se + tail <= alpha, (g, g_se)
    # the learning curve is logged and the estimate of the final mean policy is feasible
    rows = list(csv.DictReader(open(tmp_path / "cce" / "metrics.csv")))
    assert len(rows) == 10 and float(rows[-1]["estimated_constraint_0"]) < alpha


def test_resume_equals_uninterrupted(tmp_path):
    cfg = _tiny(iterations=3)
    full = run_vehicle_cce(cfg, tmp_path / "a")
    run_vehicle_cce(_tiny(iterations=1), tmp_path / "b")
    with pytest.raises(FileExistsError):
        run_vehicle_cce(cfg, tmp_path / "b")
    with pytest.raises(ValueError, match="different configuration"):
        run_vehicle_cce(_tiny(iterations=3, samples=16), tmp_path / "b", resume=True)
    resumed = run_vehicle_cce(cfg, tmp_path / "b", resume=True)
    assert torch.equal(full["theta"], resumed["theta"])
    assert [r["estimated_value"] for r in full["history"]] == [r["estimated_value"] for r in resumed["history"]]
    # CAC: the cars' states, critics and generators are checkpointed too
    cfg = _tiny(cac_steps=96)
    full = run_vehicle_cac(cfg, tmp_path / "c")
    run_vehicle_cac(_tiny(cac_steps=32), tmp_path / "d")
    resumed = run_vehicle_cac(cfg, tmp_path / "d", resume=True)
    assert torch.equal(full["theta"], resumed["theta"]) and resumed["samples_used"] == 2 * 96
    assert load_checkpoint(tmp_path / "d" / "checkpoint.pt")["trainer"]["iteration"] == 3


# ----------------------------------------------------------------------------- recipe
def test_recipe_end_to_end(tmp_path, capsys):
    from safe_cce.figures.vehicle import main

    out = tmp_path / "run"
    args = ["--out", str(out), "--data-envs", "8", "--data-steps", "40", "--iterations", "2", "--samples", "12",
            "--cac-steps", "64", "--cac-steps-per-iteration", "32", "--mc-runs", "3", "--eval-steps", "30",
            "--plot-steps", "20", "--search-steps", "20", "--no-progress"]
    summary = main(args)
    for name in ("metrics.csv", "curves.csv", "summary.json", "fig9_value_constraint.png", "fig9_trajectories.png",
                 "cce/final_policy.pt", "cac/final_policy.pt", "dataset/safe_cce_dataset.json"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "summary.json").read_text())
    assert saved["samples_used"] == {"Off-Pol-CCE": 320, "CAC": 128, "gain search (online)": 128 * 20}
    assert saved["thresholds"] == [1.0] and saved["gamma"] == 0.9
    baselines = ("behaviour cloning", "behaviour", "noiseless controller", "gain search (online)")
    assert set(saved["monte_carlo"]) == {"Off-Pol-CCE", "CAC", *baselines}
    for name in saved["monte_carlo"]:
        s = saved["monte_carlo"][name]
        assert s["runs"] == 3 and s["steps"] == 30
        assert s["value_mean"] <= 0 and s["constraint_mean"][0] >= 0  # rewards <= 0, costs >= 0
    assert set(saved["feasible"]) == set(saved["monte_carlo"])
    online = saved["online_upper_bound"]
    assert online["env_steps"] == online["candidates"] * 20 and "online, not offline" in online["method"]
    assert saved["samples_used"]["gain search (online)"] == online["env_steps"]
    assert saved["wall_seconds"] > 0 and saved["iterations"] == {"Off-Pol-CCE": 2, "CAC": 2}
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [r["method"] for r in rows] == ["Off-Pol-CCE"] * 2 + ["CAC"] * 2
    curves = list(csv.DictReader(open(out / "curves.csv")))
    assert len(curves) == 30 and "CAC_constraint_se" in curves[0]
    assert "Off-Pol-CCE" in capsys.readouterr().out
    assert summary["monte_carlo"]["CAC"] == saved["monte_carlo"]["CAC"]
    # an existing run is not overwritten; --resume extends it
    with pytest.raises(FileExistsError):
        main(args)
    again = main(args[:7] + ["3"] + args[8:] + ["--resume"])
    assert again["iterations"]["Off-Pol-CCE"] == 3


@pytest.mark.slow
def test_cce_beats_the_noiseless_controller_at_the_defaults(tmp_path):
    """Issue 16's claim at the recipe defaults, seed 0 (about 4 min on 2 cores).

    Off-Pol-CCE learns only from the behaviour data; the controller that generated them,
    without its noise, has V = -1.113 and G = 0 from the start state. Measured: CCE
    V = -1.095 +- 0.004, G = 0.001 (10 runs x 400 steps); a one-sided 3-sigma margin is
    required, and G with 3 SE must stay under alpha = 1.
    """
    cfg = VehicleConfig(seed=0)
    result = run_vehicle_cce(cfg, tmp_path / "cce")
    env = make_vehicle_env(cfg, 1)
    cce = monte_carlo(cfg, result["population"].actor(result["theta"]))
    quiet = monte_carlo(cfg, noiseless(make_behaviour(cfg, env)).actor())
    assert float(quiet["value_mean"]) == pytest.approx(-1.1132, abs=1e-3) and float(quiet["value_se"]) < 1e-6
    assert float(cce["value_mean"] - quiet["value_mean"]) > 3 * float(cce["value_se"])
    assert float(cce["constraint_mean"][0] + 3 * cce["constraint_se"][0]) <= float(env.thresholds[0])


def test_vehicle_monte_carlo_is_rollout_returns():
    """The vehicle's Monte Carlo is the one rollout_returns (same paths, same sums) and its standard error."""
    from safe_cce.modules.rollouts import mean_and_standard_error, rollout_returns
    from safe_cce.vehicle.pipeline import VehicleConfig, make_vehicle_env, monte_carlo
    from safe_cce.vehicle.steering_behaviour import SteeringControllerBehaviour

    cfg = VehicleConfig()
    actor = SteeringControllerBehaviour.from_env(make_vehicle_env(cfg, 1)).actor()
    mc = monte_carlo(cfg, actor, runs=3, steps=15, seed=4)
    ref = rollout_returns(make_vehicle_env(cfg, 3, horizon=15, seed=4), actor, 15, seed=4, with_path=True)
    assert torch.equal(mc["value_curve"], ref["value_curve"]) and torch.equal(mc["x"], ref["path"][..., 0])
    assert torch.equal(mc["value_se"], mean_and_standard_error(ref["value"])[1])
    assert torch.isnan(monte_carlo(cfg, actor, runs=1, steps=5, seed=4)["value_se"])
