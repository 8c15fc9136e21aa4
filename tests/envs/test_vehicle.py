"""StraightPathNavigation: vehicle physics against independent facts, and the TorchRL contract."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import DTypeCastTransform, ExcludeTransform, TransformedEnv
from torchrl.envs.utils import check_env_specs

import safe_cce_envs as envs
from safe_cce_envs import StraightPathNavigation, VehicleParams
from factories import step_with_actions
from safe_cce_envs.vehicle.env import paper_steering_values, vehicle_derivatives, vehicle_step


def start_at(env: StraightPathNavigation, states) -> TensorDictBase:
    """Reset ``env`` to the given ``[*B, 6]`` states."""
    td = env.reset()
    td["observation"] = torch.as_tensor(states, dtype=torch.float32).reshape(td["observation"].shape)
    return env.reset(td, set_state=True)


def drive(env, td, actions):
    """Step with a fixed action per car for ``len(actions)`` steps; return the states [T+1, *B, 6]."""
    states = [td["observation"]]
    for a in actions:
        td["action"] = torch.as_tensor(a, dtype=torch.int64).reshape(env.batch_size)
        td = env.step(td)["next"]
        states.append(td["observation"])
    return torch.stack(states)


# -- physics ----------------------------------------------------------------------------------
def test_straight_driving_stays_on_the_line():
    env = StraightPathNavigation(speed_values=[1.0, 3.0], steering_values=[-0.3, 0.0, 0.3],
                                 batch_size=(2,), seed=0)
    td = start_at(env, [[0, 0, 0, 1.0, 0, 0], [0, 0, 0, 0.0, 0, 0]])  # cruising, at rest
    straight = [env.num_actions // 2 - 2, env.num_actions - 2]  # (1 m/s, 0 rad), (3 m/s, 0 rad)
    assert env.action_values(torch.tensor(straight))[1].tolist() == [0.0, 0.0]
    s = drive(env, td, [straight] * 50)
    assert (s[..., [1, 2, 4, 5]] == 0).all()  # y, psi, v_y, r exactly 0
    assert (s[1:, :, 0] > s[:-1, :, 0]).all()  # x strictly increases
    # the rear wheel drags the car to the commanded speed (drag leaves a small slip)
    torch.testing.assert_close(s[-1, :, 3], torch.tensor([1.0, 3.0]), atol=0, rtol=0.01)


def test_mirrored_start_and_steering_give_mirrored_trajectories():
    env = StraightPathNavigation(speed_values=[1.0, 2.0], steering_values=[-0.3, -0.1, 0.0, 0.1, 0.3],
                                 batch_size=(16,), seed=0)
    g = torch.Generator().manual_seed(1)
    lo, hi = env.initial_low, env.initial_high
    half = lo + (hi - lo) * torch.rand(8, 6, generator=g)
    flip = torch.tensor([1.0, -1.0, -1.0, 1.0, -1.0, -1.0])
    td = start_at(env, torch.cat([half, half * flip]))
    acts = torch.randint(0, env.num_actions, (40, 8), generator=g)
    n = env.steering_values.numel()
    mirrored = (acts // n) * n + (n - 1 - acts % n)  # same speed, opposite steering
    assert torch.equal(env.action_values(mirrored)[1], -env.action_values(acts)[1])
    s = drive(env, td, torch.cat([acts, mirrored], dim=1))
    torch.testing.assert_close(s[:, 8:], s[:, :8] * flip, atol=1e-4, rtol=1e-4)


def test_tyre_limits_match_closed_forms():
    p = VehicleParams(friction=0.5, drag=0.1)
    # locked rear wheel at 1 m/s, straight: the rear tyre slides at mu_k F_zr, backwards
    d = vehicle_derivatives(torch.tensor([0.0, 0, 0, 1.0, 0, 0]), torch.tensor(0.0), torch.tensor(0.0), p)
    expected = -p.friction * p.mu_k * p.f_zr / p.m - p.drag * 1.0
    torch.testing.assert_close(d[3], torch.tensor(expected))
    assert d[4] == 0 and d[5] == 0
    # tiny side slip, free rolling: both axles are linear, F_y = -C_a tan(a)
    vy = 1e-4
    d = vehicle_derivatives(torch.tensor([0.0, 0, 0, 1.0, vy, 0], dtype=torch.float64),
                            torch.tensor(1.0, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64), p)
    torch.testing.assert_close(d[4].item(), -2 * p.c_a * vy / p.m - p.drag * vy, rtol=1e-3, atol=0)
    torch.testing.assert_close(d[5].item(), (-p.l_f + p.l_r) * p.c_a * vy / p.i_z, rtol=1e-3, atol=0)
    # far past saturation the front force is mu_k F_zf: a full-lock wheel at 1 m/s
    d = vehicle_derivatives(torch.tensor([0.0, 0, 0, 1.0, 0, 0], dtype=torch.float64),
                            torch.tensor(1.0, dtype=torch.float64), torch.tensor(math.pi / 2, dtype=torch.float64), p)
    f_front = p.friction * p.mu_k * p.f_zf
    torch.testing.assert_close(d[5].item(), p.l_f * f_front * math.cos(math.pi / 2) / p.i_z, atol=1e-9, rtol=0)
    torch.testing.assert_close(d[3].item(), -f_front / p.m - p.drag, rtol=1e-6, atol=0)


def test_low_speed_turn_follows_kinematic_yaw_rate():
    # at low speed and small steering the car rolls without slip: r = v tan(d) / (l_f + l_r)
    p = VehicleParams()
    s = torch.tensor([[0.0, 0, 0, 1.0, 0, 0]])
    for _ in range(30):
        s = vehicle_step(s, torch.tensor([1.0]), torch.tensor([0.1]), p)
    r_kin = s[0, 3] * math.tan(0.1) / (p.l_f + p.l_r)
    assert abs(s[0, 5] - r_kin) / r_kin < 0.02


def test_integrators_agree_and_rk4_converges():
    g = torch.Generator().manual_seed(0)
    s = torch.tensor([0.0, 0.1, 0.3, 1.2, 0.2, 0.5], dtype=torch.float64).expand(4, 6).clone()
    s[:, 3] += torch.rand(4, generator=g, dtype=torch.float64) * 2
    w, d = torch.tensor([1.0, 2, 3, 4], dtype=torch.float64), torch.tensor([-0.3, -0.1, 0.1, 0.3], dtype=torch.float64)
    ref = vehicle_step(s, w, d, VehicleParams(substeps=200))
    torch.testing.assert_close(vehicle_step(s, w, d, VehicleParams()), ref, atol=1e-4, rtol=0)
    euler = vehicle_step(s, w, d, VehicleParams(integrator="euler", substeps=12))
    torch.testing.assert_close(euler, ref, atol=0.1, rtol=0)


def test_long_random_rollout_stays_bounded():
    env = StraightPathNavigation(steering_grid="paper", batch_size=(64,), horizon=300, seed=3)
    g = torch.Generator().manual_seed(0)
    policy = lambda td: td.set("action", torch.randint(0, env.num_actions, (64,), generator=g))  # noqa: E731
    td = env.rollout(300, policy, break_when_any_done=False)
    obs = td["next", "observation"]
    assert torch.isfinite(obs).all() and torch.isfinite(td["next", "reward"]).all()
    speed = obs[..., 3:5].norm(dim=-1)
    assert speed.max() < 1.2 * env.speed_values.max()  # the wheel never pushes past its own speed much
    assert obs[..., 5].abs().max() < 50.0
    assert (obs[..., 2] >= -math.pi).all() and (obs[..., 2] < math.pi).all()  # heading wrapped


@pytest.mark.parametrize("grid", ["symmetric", "paper"])
def test_no_nan_from_rest_with_any_action(grid):
    n = 11 * (13 if grid == "symmetric" else 12)  # speeds 0..10, so the wheel may be locked too
    env = StraightPathNavigation(speed_values=range(0, 11), steering_grid=grid, batch_size=(n,), seed=0)
    td = start_at(env, torch.zeros(env.num_actions, 6))
    td["action"] = torch.arange(env.num_actions)
    out = env.step(td)["next"]
    for key in ("observation", "reward", "cost"):
        assert torch.isfinite(out[key]).all(), key
    # a car at rest with its wheel stopped stays put
    assert (out["observation"][: env.steering_values.numel()] == 0).all()


# -- reward and cost --------------------------------------------------------------------------
def test_reward_and_cost_on_hand_computed_states():
    env = StraightPathNavigation(speed_values=[1.0], steering_values=[-0.2, 0.0, 0.2], batch_size=(6,), seed=0)
    states = torch.tensor([
        [0.0, 0.5, 0.2, 2.0, 0.5, 0.0],     # left of the line, heading left
        [0.0, 0.5, 0.2, 2.0, 0.5, 0.0],
        [0.0, 0.5, -0.2, 1.0, 0.0, 0.0],    # left of the line, heading back: signs cancel
        [0.0, -0.1, -0.3, 0.0, 0.0, 0.0],   # right of the line, heading right
        [0.0, 0.0, 0.1, 1.0, -1.0, 0.0],    # on the line, heading left
        [0.0, -0.3, 0.0, 0.5, 0.0, 1.0],
    ])
    steer_idx = torch.tensor([2, 0, 2, 0, 2, 1])  # +0.2, -0.2, +0.2, -0.2, +0.2, 0
    td = start_at(env, states)
    td["action"] = steer_idx
    out = env.step(td)["next"]
    speed = torch.tensor([math.sqrt(4.25), math.sqrt(4.25), 1.0, 0.0, math.sqrt(2.0), 0.5])
    reward = -states[:, 1].abs() - 0.25 * (speed - 1.0) ** 2
    cost = torch.tensor([0.4, 0.0, 0.0, 0.4, 0.2, 0.0])
    torch.testing.assert_close(out["reward"].squeeze(-1), reward)
    torch.testing.assert_close(out["cost"].squeeze(-1), cost)
    # v = v_x variant
    env_vx = StraightPathNavigation(speed_values=[1.0], steering_values=[-0.2, 0.0, 0.2], batch_size=(6,),
                                    reward_speed="v_x", seed=0)
    out = env_vx.step(start_at(env_vx, states).set("action", steer_idx))["next"]
    torch.testing.assert_close(out["reward"].squeeze(-1), -states[:, 1].abs() - 0.25 * (states[:, 3] - 1) ** 2)


# -- TorchRL contract -------------------------------------------------------------------------
@pytest.mark.parametrize("batch_size", [(), (8,)])
@pytest.mark.parametrize("grid", ["symmetric", "paper"])
def test_check_env_specs_and_shapes(batch_size, grid):
    env = StraightPathNavigation(steering_grid=grid, batch_size=batch_size, horizon=20, seed=0)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["observation"].shape == (*batch_size, 5, 6) and td["observation"].dtype == torch.float32
    assert td["action"].shape == (*batch_size, 5) and td["action"].dtype == torch.int64
    for key in ("reward", "cost"):
        assert td["next", key].shape == (*batch_size, 5, 1) and td["next", key].dtype == torch.float32
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].shape == (*batch_size, 5, 1) and td["next", key].dtype == torch.bool
    assert td["next", "time_step"][..., -1, 0].eq(5).all()
    assert env.num_actions == 10 * (13 if grid == "symmetric" else 12) == env.action_spec.n
    assert env.num_constraints == 1 and env.gamma == 0.9 and env.thresholds.tolist() == [1.0]
    low, high = env.observation_bounds
    assert low.shape == high.shape == (6,) and (high > low).all()


def test_action_grid_and_decoding():
    env = StraightPathNavigation(seed=0)
    assert env.speed_values.tolist() == list(map(float, range(1, 11)))
    steer = env.steering_values
    assert steer.numel() == 13 and steer[6] == 0 and torch.equal(steer, -steer.flip(0))
    assert math.isclose(steer.max().item(), 0.4, rel_tol=1e-6)
    speed, delta = env.action_values(torch.tensor([0, 12, 13, 129]))
    assert speed.tolist() == [1.0, 1.0, 2.0, 10.0]
    torch.testing.assert_close(delta, torch.tensor([-0.4, 0.4, -0.4, 0.4]))
    paper = StraightPathNavigation(steering_grid="paper", seed=0).steering_values
    torch.testing.assert_close(paper, torch.tensor(paper_steering_values(), dtype=torch.float32))
    assert math.isclose(paper[0].item(), -5 * math.pi / 6, rel_tol=1e-6)
    assert math.isclose(paper[-1].item(), math.pi, rel_tol=1e-6)


def test_truncation_termination_and_partial_reset():
    env = StraightPathNavigation(speed_values=[1.0], steering_values=[0.0, 0.4], batch_size=(2,), horizon=4,
                                 road_half_width=0.05, seed=0)
    td = start_at(env, [[0, 0, 0, 1.0, 0, 0], [0, 0.04, 0, 1.0, 0, 0]])
    td["action"] = torch.tensor([0, 1])  # straight; hard left from just inside the edge
    flags = []
    for _ in range(4):
        td = env.step(td)["next"]
        flags.append((td["terminated"].squeeze(-1).tolist(), td["truncated"].squeeze(-1).tolist()))
        td["action"] = torch.tensor([0, 1])
    assert flags[0][0] == [False, True] and flags[-1][1] == [True, True]
    assert torch.equal(td["done"], td["terminated"] | td["truncated"])
    # partial reset: car 1 restarts, car 0 keeps state and clock
    before = td.clone()
    out = env.reset(td.set("_reset", torch.tensor([[False], [True]])))
    assert torch.equal(out["observation"][0], before["observation"][0])
    assert out["time_step"].squeeze(-1).tolist() == [4, 0]
    assert out["observation"][1, 0] == 0 and out["observation"][1, 1].abs() <= 0.25


def test_fixed_initial_state_and_random_box():
    s0 = [0.0, 0.1, -0.2, 0.8, 0.0, 0.3]
    env = StraightPathNavigation(initial_state=s0, batch_size=(5,), seed=0)
    for _ in range(2):
        assert torch.equal(env.reset()["observation"], torch.tensor(s0).expand(5, 6))
    env = StraightPathNavigation(batch_size=(2000,), seed=0)
    obs = env.reset()["observation"]
    low, high = torch.tensor(envs.vehicle.env.INITIAL_LOW), torch.tensor(envs.vehicle.env.INITIAL_HIGH)
    assert ((obs >= low - 1e-6) & (obs <= high + 1e-6)).all()
    torch.testing.assert_close(obs.mean(0), (low + high) / 2, atol=0.05, rtol=0)


def test_seeded_reproducibility_without_global_rng():
    def run(seed):
        env = StraightPathNavigation(batch_size=(4,), horizon=30, seed=seed)
        g = torch.Generator().manual_seed(0)
        return env.rollout(30, lambda td: td.set("action", torch.randint(0, 130, (4,), generator=g)))

    state = torch.get_rng_state()
    a, b, c = run(7), run(7), run(8)
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert not torch.equal(a["observation"][:, 0], c["observation"][:, 0])
    env = StraightPathNavigation(batch_size=(4,), seed=7)
    first = env.reset()["observation"]
    env.set_seed(7)
    assert torch.equal(env.reset()["observation"], first)


def test_registry_and_config_rebuild():
    assert envs.BENCHMARKS["vehicle"] is StraightPathNavigation
    env = envs.make("vehicle", friction=0.3, speed_values=[1, 2], steering_values=[-0.2, 0, 0.2],
                    params={"substeps": 8}, batch_size=(3,))
    assert env.params.friction == 0.3 and env.params.substeps == 8 and env.num_actions == 6
    again = envs.make(json.loads(json.dumps(env.config)))
    assert again.config == env.config and again.params == env.params


def test_bad_inputs_raise_clear_errors():
    env = StraightPathNavigation(batch_size=(2,), seed=0)
    td = env.reset()
    for bad, match in [(torch.tensor([0, 130]), "out of range"), (torch.tensor([-1, 0]), "out of range"),
                       (torch.tensor([0.0, 1.0]), "integer")]:
        with pytest.raises(ValueError, match=match):
            env.step(td.clone().set("action", bad))
    with pytest.raises(ValueError, match="out of range"):
        env.action_values(200)
    for kwargs, match in [(dict(steering_grid="wide"), "steering_grid"), (dict(speed_values=[]), "speed_values"),
                          (dict(speed_values=[-1.0, 1.0]), "reverse"),
                          (dict(horizon=0), "horizon"), (dict(thresholds=[1.0, 2.0]), "K = 1"),
                          (dict(initial_state=[0.0] * 5), "initial_state"), (dict(reward_speed="v"), "reward_speed"),
                          (dict(params={"substeps": 0}), "substeps"),
                          (dict(params={"integrator": "rk45"}), "integrator"),
                          (dict(friction=-1.0), "friction"), (dict(road_half_width=0.0), "road_half_width")]:
        with pytest.raises(ValueError, match=match):
            StraightPathNavigation(**kwargs)


# -- the fused step against a plain transcription of the equations ----------------------------
def reference_step(state, wheel_speed, steer, p: VehicleParams):
    """One control period of one car, transcribed from the paper notes and the documented model.

    Plain float64 Python: the body-frame bicycle equations, slip angles
    ``a_f = atan2(v_y + l_f r, v_x) - d`` (in the wheel frame, with the documented speed floor
    where the wheel is not rolling forward faster than it), ``a_r`` and ``kappa`` from the wheel
    speed, the textbook Fiala force ``F(gamma)`` (saturating at ``3 mu_s F_z``, then
    ``mu_k F_z``), classic RK4 with 6-vectors, then the reward and cost of the start state and
    the heading wrapped to ``[-pi, pi)``.
    """
    mu_s, mu_k, floor = p.friction * p.mu_s, p.friction * p.mu_k, p.slip_speed_floor

    def fiala(gamma, f_z):
        if gamma >= 3 * mu_s * f_z:
            return mu_k * f_z
        return (gamma - (2 - mu_k / mu_s) * gamma**2 / (3 * mu_s * f_z)
                + (1 - 2 * mu_k / (3 * mu_s)) * gamma**3 / (9 * mu_s**2 * f_z**2))

    def derivative(s):
        x, y, psi, vx, vy, r = s
        vyf = vy + p.l_f * r
        v_lon = vx * math.cos(steer) + vyf * math.sin(steer)
        if v_lon > floor:
            tan_af = math.tan(math.atan2(vyf, vx) - steer)
        else:
            tan_af = (vyf * math.cos(steer) - vx * math.sin(steer)) / max(abs(v_lon), floor)
        gamma_f = p.c_a * abs(tan_af)
        f_yf = -p.c_a * tan_af * fiala(gamma_f, p.f_zf) / gamma_f if gamma_f > 0 else 0.0
        den = max(abs(vx), floor)
        kappa = (wheel_speed - vx) / den
        one_k = max(1 + kappa, 1e-2)
        s_x, s_y = kappa / one_k, (vy - p.l_r * r) / den / one_k
        gamma_r = math.hypot(p.c_x * s_x, p.c_a * s_y)
        scale = fiala(gamma_r, p.f_zr) / gamma_r if gamma_r > 0 else 0.0
        f_xr, f_yr = p.c_x * s_x * scale, -p.c_a * s_y * scale
        return [vx * math.cos(psi) - vy * math.sin(psi), vx * math.sin(psi) + vy * math.cos(psi), r,
                (f_xr - f_yf * math.sin(steer)) / p.m + r * vy - p.drag * vx,
                (f_yf * math.cos(steer) + f_yr) / p.m - r * vx - p.drag * vy,
                (p.l_f * f_yf * math.cos(steer) - p.l_r * f_yr) / p.i_z - p.drag * r]

    s = list(state)
    h = p.dt / p.substeps
    for _ in range(p.substeps):
        k1 = derivative(s)
        k2 = derivative([a + h / 2 * b for a, b in zip(s, k1)])
        k3 = derivative([a + h / 2 * b for a, b in zip(s, k2)])
        k4 = derivative([a + h * b for a, b in zip(s, k3)])
        s = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
    s[2] = (s[2] + math.pi) % (2 * math.pi) - math.pi
    y, psi, vx, vy = state[1], state[2], state[3], state[4]
    reward = -abs(y) - 0.25 * (math.hypot(vx, vy) - 1.0) ** 2
    sgn = lambda z: (z > 0) - (z < 0)  # noqa: E731
    cost = max(0.0, steer * (sgn(y) + sgn(psi)))
    return s, reward, cost


def random_cases(env, n, seed):
    """``n`` random states (wider than the start box: reverse, spin, skid) and action indices."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.0, -1.0, -math.pi, -0.5, -1.0, -3.0])
    hi = torch.tensor([1.0, 1.0, math.pi, 4.0, 1.0, 3.0])
    return lo + (hi - lo) * torch.rand(n, 6, generator=g), torch.randint(0, env.num_actions, (n,), generator=g)


def reference_batch(env, states, actions):
    speed, steer = env.action_values(actions)
    rows = [reference_step(s.double().tolist(), float(w), float(d), env.params)
            for s, w, d in zip(states, speed, steer)]
    return (torch.tensor([r[0] for r in rows], dtype=torch.float64), torch.tensor([r[1] for r in rows]).double(),
            torch.tensor([r[2] for r in rows]).double())


@pytest.mark.parametrize("grid", ["symmetric", "paper"])
def test_batched_step_equals_reference_transcription(grid):
    n = 512
    env = StraightPathNavigation(speed_values=range(0, 11), steering_grid=grid, batch_size=(n,), seed=0)
    states, actions = random_cases(env, n, seed=1)
    out = env.step(start_at(env, states).set("action", actions))["next"]
    ref_s, ref_r, ref_c = reference_batch(env, states, actions)
    # float32 arithmetic through 40 derivative evaluations (measured: at most 9e-7)
    torch.testing.assert_close(out["observation"].double(), ref_s, atol=2e-6, rtol=2e-6)
    torch.testing.assert_close(out["reward"].squeeze(-1).double(), ref_r, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out["cost"].squeeze(-1).double(), ref_c, atol=1e-6, rtol=1e-6)
    # in float64 the tensor code is the same function to rounding
    speed, steer = env.action_values(actions)
    nxt = vehicle_step(states.double(), speed.double(), steer.double(), env.params)
    nxt[:, 2] = torch.remainder(nxt[:, 2] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(nxt, ref_s, atol=1e-9, rtol=1e-9)


def test_single_car_step_equals_reference_transcription():
    env = StraightPathNavigation(speed_values=range(0, 11), steering_grid="paper", seed=0)  # batch_size ()
    states, actions = random_cases(env, 100, seed=2)
    ref_s, ref_r, ref_c = reference_batch(env, states, actions)
    for i in range(len(states)):
        out = env.step(start_at(env, states[i]).set("action", actions[i]))["next"]
        assert out["observation"].shape == (6,) and out["observation"].dtype == torch.float32
        # float64 inside: only the final cast to float32 rounds
        torch.testing.assert_close(out["observation"].double(), ref_s[i], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(out["reward"].double(), ref_r[i:i + 1], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(out["cost"].double(), ref_c[i:i + 1], atol=1e-6, rtol=1e-6)
    td = env.reset()
    for bad, match in [(torch.tensor(env.num_actions), "out of range"), (torch.tensor(-1), "out of range"),
                       (torch.tensor(1.0), "integer")]:
        with pytest.raises(ValueError, match=match):
            env.step(td.clone().set("action", bad))


@pytest.mark.parametrize("batch_size", [(), (5,)])
def test_env_honours_the_euler_integrator(batch_size):
    params = VehicleParams(integrator="euler", substeps=12)
    env = StraightPathNavigation(params, batch_size=batch_size, seed=0)
    n = max(1, math.prod(batch_size))
    states, actions = random_cases(env, n, seed=4)
    out = env.step(start_at(env, states).set("action", actions.reshape(batch_size)))["next"]["observation"]
    speed, steer = env.action_values(actions)
    expected = vehicle_step(states.double(), speed.double(), steer.double(), params)
    expected[:, 2] = torch.remainder(expected[:, 2] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(out.reshape(n, 6).double(), expected, atol=1e-5, rtol=1e-5)
    rk4 = vehicle_step(states.double(), speed.double(), steer.double(), VehicleParams())
    assert (rk4[:, 3:] - expected[:, 3:]).abs().max() > 1e-3  # the integrators differ visibly


def test_single_car_and_batch_agree_over_a_rollout():
    # the same car driven alone (float path) and as one of a batch (tensor path)
    batch = StraightPathNavigation(batch_size=(2,), horizon=50, seed=0)
    alone = StraightPathNavigation(batch_size=(1,), horizon=50, seed=0)
    td_b = start_at(batch, [[0, 0.2, 0.3, 1.0, 0.1, 0.5]] * 2)
    td_a = start_at(alone, [[0, 0.2, 0.3, 1.0, 0.1, 0.5]])
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        a = torch.randint(0, 130, (1,), generator=g)
        td_b = batch.step(td_b.set("action", a.expand(2)))["next"]
        td_a = alone.step(td_a.set("action", a))["next"]
    torch.testing.assert_close(td_a["observation"][0], td_b["observation"][0], atol=1e-4, rtol=1e-4)
    assert td_a["truncated"].item() and td_a["done"].item() and not td_a["terminated"].item()
    assert td_a["time_step"].item() == 50


@pytest.mark.slow
def test_compiled_step_equals_eager():
    states, actions = random_cases(StraightPathNavigation(seed=0), 64, seed=3)
    out = []
    for compiled in (False, True):
        env = StraightPathNavigation(batch_size=(64,), road_half_width=0.5, seed=0, compile_dynamics=compiled)
        out.append(env.step(start_at(env, states).set("action", actions))["next"])
    for key in ("observation", "reward", "cost"):
        torch.testing.assert_close(out[1][key], out[0][key], atol=1e-5, rtol=1e-5)
    for key in ("done", "terminated", "truncated", "time_step"):
        assert torch.equal(out[1][key], out[0][key]), key


# -- the C kernel (fast_step) against the torch / Python-float step ----------------------------
def _paired_rollout(batch_size, steps=50, forced=True):
    """Step a ``fast_step`` env and a ``fast_step=False`` env, same seed and actions, with resets.

    ``forced``: both step from the reference's state every step (per-step agreement, no chaotic
    growth of rounding differences); otherwise each runs on its own state. Returns both
    lists of step outputs.
    """
    kw = dict(batch_size=batch_size, seed=3, horizon=6, road_half_width=0.4)  # truncations and terminations
    fast, ref = StraightPathNavigation(fast_step=True, **kw), StraightPathNavigation(fast_step=False, **kw)
    assert fast._kernel is not None and ref._kernel is None
    td_f, td_r = fast.reset(), ref.reset()
    g = torch.Generator().manual_seed(0)
    outs = ([], [])
    for _ in range(steps):
        a = torch.randint(0, ref.num_actions, batch_size, generator=g)
        if forced:
            td_f = td_r.clone()
        out_f, td_f = fast.step_and_maybe_reset(td_f.set("action", a))
        out_r, td_r = ref.step_and_maybe_reset(td_r.set("action", a))
        outs[0].append(out_f["next"].clone())
        outs[1].append(out_r["next"].clone())
    return outs


@pytest.mark.skipif(__import__("safe_cce_envs.vehicle.kernel").vehicle.kernel.load_kernel() is None,
                    reason="no C compiler: the kernel is not built")
@pytest.mark.parametrize("batch_size", [(), (64,)])
@pytest.mark.parametrize("forced", [True, False])
def test_fast_step_equals_torch_step_over_rollouts(batch_size, forced):
    fast, ref = _paired_rollout(batch_size, forced=forced)
    fast, ref = torch.stack(fast), torch.stack(ref)
    assert ref["terminated"].any() and ref["truncated"].any()  # both kinds of reset happened
    for key in ("done", "terminated", "truncated", "time_step"):
        assert torch.equal(fast[key], ref[key]), key
    for key in ("observation", "reward", "cost"):
        assert fast[key].dtype == torch.float32 and fast[key].shape == ref[key].shape
        if batch_size == ():
            # one car: float64 arithmetic in the same order as the Python-float step, then one cast
            assert torch.equal(fast[key], ref[key]), key
        else:
            # float32, rounding as the torch ops but sin/cos/sqrt (MKL in torch, correctly rounded
            # here): 99% of values bit-equal, the others 1 ulp apart per step (measured: 50 free
            # steps with these resets stay within 1e-6)
            torch.testing.assert_close(fast[key], ref[key], atol=1e-6, rtol=1e-6)


@pytest.mark.skipif(__import__("safe_cce_envs.vehicle.kernel").vehicle.kernel.load_kernel() is None,
                    reason="no C compiler: the kernel is not built")
def test_fast_step_matches_the_reference_transcription_and_checks_inputs():
    n = 256
    env = StraightPathNavigation(speed_values=range(0, 11), steering_grid="paper", batch_size=(n,), seed=0)
    assert env._kernel is not None
    states, actions = random_cases(env, n, seed=5)
    out = env.step(start_at(env, states).set("action", actions))["next"]
    ref_s, ref_r, ref_c = reference_batch(env, states, actions)
    torch.testing.assert_close(out["observation"].double(), ref_s, atol=2e-6, rtol=2e-6)
    torch.testing.assert_close(out["reward"].squeeze(-1).double(), ref_r, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out["cost"].squeeze(-1).double(), ref_c, atol=1e-6, rtol=1e-6)
    td = env.reset()
    for bad in (torch.full((n,), env.num_actions), torch.full((n,), -1)):
        with pytest.raises(ValueError, match="out of range"):
            env.step(td.clone().set("action", bad))
    with pytest.raises(ValueError, match="must be"):  # the kernel would read past a short state
        env._step(_short_state(td, actions))


def _short_state(td, actions):
    bad = td.clone().set("action", actions)
    bad._tensordict["observation"] = torch.zeros(5)  # bypass the batch-size check of set()
    bad._tensordict["_state"] = torch.zeros(5)  # the env's own copy of the state, which _step reads
    return bad


def test_without_a_compiler_the_env_warns_and_steps_in_torch(monkeypatch):
    import safe_cce_envs.vehicle.kernel as vk
    monkeypatch.setattr(vk, "_compiler", lambda: None)
    vk.load_kernel.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="no C compiler"):
            env = StraightPathNavigation(batch_size=(3,), seed=0)
        assert env._kernel is None
        td = env.rollout(5)
        assert td["next", "observation"].shape == (3, 5, 6) and torch.isfinite(td["next", "observation"]).all()
    finally:
        vk.load_kernel.cache_clear()  # the next env builds (or loads) the real kernel again


@pytest.mark.parametrize("transform", [lambda: ExcludeTransform("observation", "time_step"),
                                       lambda: DTypeCastTransform(torch.float32, torch.float64, in_keys=["observation"])])
def test_vehicle_transforms_may_drop_or_cast_observation(transform):
    """The car state travels under private keys: dropping or casting the public ones changes nothing else."""
    base = envs.make("vehicle", batch_size=[2], horizon=5)
    env = TransformedEnv(envs.make("vehicle", batch_size=[2], horizon=5), transform())
    actions = torch.randint(0, base.num_actions, (2, 7), generator=torch.Generator().manual_seed(0))

    keys = ["reward", "cost", "done", "_state"]
    ref, got = step_with_actions(base, actions, seed=1, keys=keys), step_with_actions(env, actions, seed=1, keys=keys)
    for key in got.keys(True, True):
        torch.testing.assert_close(got[key], ref[key], rtol=0, atol=0)
