"""ConstrainedActorCritic: SPSA gradients, timescales, convergence against the exact LP, checkpoints."""
from __future__ import annotations

import pytest
import torch

import safe_cce_envs as envs
from safe_cce_envs import CMDPModel, FiniteCMDPEnv
from safe_cce_envs.random_mdp import random_mdp_model
from safe_cce.cac import ConstrainedActorCritic, PowerSchedule, check_timescales, rademacher, spsa_gradient
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.cmdp.solvers import solve_cmdp_lp, value_iteration


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


# ----------------------------------------------------------------------------- SPSA
def test_spsa_gradient_quadratic():
    """f(x) = a.x + x.Q x, gradient a + (Q + Q^T) x.

    A one-sided SPSA sample is g_i + sum_{j != i} g_j D_j D_i + delta (D.Q D) D_i: unbiased for a
    quadratic (every odd Rademacher moment vanishes) with per-sample error bounded by
    B_i = sum_{j != i} |g_j| + delta sum |Q|, so the mean of n samples is within 4 B_i / sqrt(n)
    of g_i except with probability 2 exp(-8) (Hoeffding) per coordinate.
    """
    g = torch.Generator().manual_seed(0)
    d = 6
    a = torch.randn(d, generator=g, dtype=torch.float64)
    M = torch.randn(d, d, generator=g, dtype=torch.float64)
    Q = M @ M.T / d
    x0 = torch.randn(d, generator=g, dtype=torch.float64)
    f = lambda x: x @ a + torch.einsum("...i,ij,...j->...", x, Q, x)  # noqa: E731
    grad = a + (Q + Q.T) @ x0
    delta, n = 0.1, 20_000
    est = spsa_gradient(f, x0, delta, torch.Generator().manual_seed(1), n)
    bound = (grad.abs().sum() - grad.abs()) + delta * Q.abs().sum()
    tol = 4 * bound / n**0.5
    assert ((est - grad).abs() <= tol).all(), (est, grad, tol)
    big = grad.abs() > tol
    assert big.sum() >= 3 and torch.equal(est[big].sign(), grad[big].sign())
    # scale: norm within 10 % (tol.norm() / grad.norm() is ~0.06 here)
    assert abs(est.norm() / grad.norm() - 1) < 0.1
    # a wrong answer is rejected by the same tolerance (the test can fail)
    assert not ((est - 2 * grad).abs() <= tol).all()
    # two-sided and batched: one estimate per row
    both = spsa_gradient(f, torch.stack([x0, -x0]), delta, torch.Generator().manual_seed(2), n, two_sided=True)
    assert both.shape == (2, d)
    assert ((both[0] - grad).abs() <= tol).all()
    assert ((both[1] - (a - (Q + Q.T) @ x0)).abs() <= tol).all()


def test_rademacher():
    D = rademacher((1000, 4), torch.Generator().manual_seed(0))
    assert set(D.unique().tolist()) == {-1.0, 1.0}
    assert D.mean().abs() < 0.1


# ----------------------------------------------------------------------------- timescales
def test_check_timescales():
    a, b, c = PowerSchedule(1, 0.55), PowerSchedule(1, 0.8), PowerSchedule(1, 1.0)
    res = check_timescales(a, b, c, 10**6)
    assert res and res.ok
    assert (res.b_over_a[1:] <= res.b_over_a[:-1]).all() and (res.c_over_b[1:] <= res.c_over_b[:-1]).all()
    assert torch.allclose(res.tail_slopes, torch.tensor([-0.25, -0.2], dtype=torch.float64), atol=1e-3)
    assert not check_timescales(b, a, c)  # actor faster than critic
    assert not check_timescales(a, c, b)  # multiplier faster than actor
    assert not check_timescales(a, b, PowerSchedule(5, 0.8))  # c ~ b: ratio constant
    assert not check_timescales(0.1, 0.01, 0.001)  # constants
    # the trainer's defaults satisfy the ordering
    model = random_mdp_model(4, 2, seed=0)
    env = FiniteCMDPEnv(model, batch_size=(2,), seed=0)
    cac = ConstrainedActorCritic(env, SoftmaxPopulation(OneHotFeatures(4), 2), OneHotFeatures(4))
    assert check_timescales(cac.critic_step, cac.actor_step, cac.multiplier_step)
    with pytest.raises(ValueError, match="timescale"):
        ConstrainedActorCritic(env, SoftmaxPopulation(OneHotFeatures(4), 2), OneHotFeatures(4), actor_step=0.1)


# ----------------------------------------------------------------------------- helpers
S, A = 10, 2


def binding_model(seed: int = 1) -> CMDPModel:
    """10 states, 2 actions, gamma 0.8, uniform start; cost = 0.5 U(0,1) + 0.5 reward, so the
    rewarding actions are the costly ones and a low threshold binds."""
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(S, A, S, generator=g, dtype=torch.float64) ** 3  # uneven rows
    P = P / P.sum(-1, keepdim=True)
    R = torch.rand(S, A, generator=g, dtype=torch.float64)
    C = 0.5 * torch.rand(S, A, 1, generator=g, dtype=torch.float64) + 0.5 * R.unsqueeze(-1)
    return CMDPModel(P, R, C, torch.full((S,), 1.0 / S, dtype=torch.float64), 0.8)


def make_cac(model, alpha, *, replicas=2, seed=0, env_seed=None, **kw) -> ConstrainedActorCritic:
    env = FiniteCMDPEnv(model.to(dtype=torch.float32), thresholds=[alpha], batch_size=(2 * replicas,),
                        seed=seed if env_seed is None else env_seed)
    feats = OneHotFeatures(S)
    return ConstrainedActorCritic(env, SoftmaxPopulation(feats, A), feats, seed=seed, **kw)


def lagrangian_policy(model, lam, maximize=True):
    signal = model.reward - lam * model.cost[..., 0] if maximize else model.reward + lam * model.cost[..., 0]
    return value_iteration(model, signal, maximize=maximize).policy


def check_convergence(model, alpha, steps, maximize, lam_range, replicas=8, seed=0):
    """Run CAC and compare the exact returns of its final policies with the LP optimum.

    Tolerances are fractions of the problem's own scales: the constraint's price
    band_V = |V_unc - V_LP| and the unconstrained optimum's violation band_G = G_unc - alpha.
    The learned policies (mixed uniformly over the R replicas, whose exact return is the
    replica mean) must remove >= 90 % of that violation and pay within 10 % of that price.
    """
    sign = 1.0 if maximize else -1.0
    unc = evaluate_policy(model, value_iteration(model).policy)
    V_unc, G_unc = unc["value"].item(), unc["constraint"].item()
    lp = solve_cmdp_lp(model, [alpha])
    assert lp.status == "optimal"
    assert G_unc > alpha + 0.3  # the constraint binds: the unconstrained optimum violates it
    uniform = evaluate_policy(model, torch.full((S, A), 1.0 / A, dtype=torch.float64))
    assert uniform["constraint"].item() > alpha  # the start policy (theta = 0) is infeasible
    # alpha sits just above the return of one deterministic policy that is Lagrangian-optimal
    # for every multiplier in lam_range (checked here), so the constrained optimum is well
    # conditioned: the multiplier must only enter that range, not hit one exact value.
    lo, hi = (lagrangian_policy(model, lam, maximize) for lam in lam_range)
    assert torch.equal(lo, hi) and 0 < alpha - evaluate_policy(model, lo)["constraint"].item() < 0.01

    cac = make_cac(model, alpha, replicas=replicas, seed=seed, steps_per_iteration=steps // 20)
    assert cac.maximize == maximize
    hist = cac.run(20)
    ev = evaluate_policy(model, cac.policy_table(S).double())
    V, G = ev["value"].mean().item(), ev["constraint"].mean().item()
    band_V, band_G = abs(V_unc - lp.value), G_unc - alpha
    # multiplier rises from 0 while the estimated constraint is violated
    lam = hist["multiplier"][:, 0]
    assert hist["constraint_estimate"][0, 0] > alpha and lam[0] > 0 and lam[9] > lam[0]
    assert lam[-1] >= 0.8 * lam_range[0]
    assert G <= alpha + 0.1 * band_G, (G, alpha, band_G)
    assert abs(V - lp.value) <= 0.1 * band_V, (V, lp.value, band_V)
    assert sign * (V - uniform["value"].item()) > 0  # better than the start policy
    # the critics track the exact returns of the current policies (replica means)
    est = cac.replica_estimates()
    assert abs(est["value_estimate"].mean().item() - V) <= 0.1 * band_V
    assert abs(est["constraint_estimate"].mean().item() - G) <= 0.1 * band_G
    assert int(hist["env_steps"][-1]) == steps * 2 * replicas
    return dict(V=V, G=G, V_lp=lp.value, alpha=alpha, band_V=band_V, band_G=band_G, lam=lam[-1].item())


# ----------------------------------------------------------------------------- convergence
def test_converges_to_lp_optimum_maximize():
    # vertex policy: Lagrangian-optimal for lambda in [1.25, 3.7], G = 2.015, V = 2.925
    out = check_convergence(binding_model(1), 2.02, 40_000, True, (1.3, 3.6))
    print(out)


@pytest.mark.slow
def test_converges_to_lp_optimum_minimize():
    """A second model, minimising (80 s). The default suite keeps the maximising run above, and
    test_minimize_is_the_sign_flip shows that minimising -r runs exactly the same algorithm (equal
    parameters, multipliers and sign-flipped estimates), so it converges where maximising does."""
    # Random MDP (cost-to-go, maximize=False); vertex policy optimal for lambda in [0.8, 2.0]
    model = random_mdp_model(S, A, seed=0, initial_state=None, gamma=0.8, dtype=torch.float64)
    assert not model.maximize
    out = check_convergence(model, -0.365, 40_000, False, (0.85, 1.95))
    print(out)


def test_minimize_is_the_sign_flip():
    """Minimising -r runs exactly the same algorithm as maximising r; reports keep the user's sign."""
    m = binding_model(1)
    neg = CMDPModel(m.transition, -m.reward, m.cost, m.initial, m.gamma, maximize=False)
    a = make_cac(m, 2.02, actor_every=10, steps_per_iteration=100)
    b = make_cac(neg, 2.02, actor_every=10, steps_per_iteration=100)
    assert a.maximize and not b.maximize
    ha, hb = a.run(8), b.run(8)
    assert torch.equal(a.theta, b.theta) and torch.equal(a.multiplier, b.multiplier)
    assert (a.theta != 0).any() and (a.multiplier > 0).any()
    assert torch.equal(ha["value_estimate"], -hb["value_estimate"])
    assert torch.equal(ha["lagrangian"], -hb["lagrangian"])
    assert torch.equal(ha["constraint_estimate"], hb["constraint_estimate"])


# ----------------------------------------------------------------------------- mechanics
def test_actions_follow_nominal_and_perturbed_parameters():
    theta0 = torch.randn(3, S * A, generator=torch.Generator().manual_seed(0))
    cac = make_cac(binding_model(1), 2.02, replicas=3, initial_theta=theta0)
    obs = cac._td["observation"]
    probs = cac._action_probs(obs)
    pop = cac.policy
    for j in range(6):
        theta = cac.theta[j] if j < 3 else cac.perturbed_theta[j - 3]
        ref = pop.log_probs(theta[None], obs[j : j + 1]).exp()[0, 0]
        assert torch.allclose(probs[j], ref, atol=1e-6)
    assert not torch.allclose(cac.perturbed_theta, cac.theta)
    assert cac.policy_table(S).shape == (3, S, A)


def test_metrics_and_validation():
    cac = make_cac(binding_model(1), 2.02, replicas=3, steps_per_iteration=7)
    m = cac.step()
    assert int(m["iteration"]) == 0 and int(m["env_steps"]) == 7 * 6
    for key, shape in (("lagrangian", ()), ("value_estimate", ()), ("constraint_estimate", (1,)),
                       ("multiplier", (1,)), ("theta_norm", ()), ("env_steps", ())):
        assert m[key].shape == shape, key
    est = cac.replica_estimates()
    assert est.batch_size == (3,) and est["constraint_estimate"].shape == (3, 1)
    assert torch.allclose(m["value_estimate"], est["value_estimate"].mean())
    env_odd = FiniteCMDPEnv(binding_model(1).to(dtype=torch.float32), thresholds=[2.0], batch_size=(3,), seed=0)
    with pytest.raises(ValueError, match=r"\[2R\]"):
        ConstrainedActorCritic(env_odd, SoftmaxPopulation(OneHotFeatures(S), A), OneHotFeatures(S))
    with pytest.raises(ValueError, match="initial_theta"):
        make_cac(binding_model(1), 2.02, initial_theta=torch.zeros(5))


def test_same_seed_same_result():
    m = binding_model(1)
    ha = make_cac(m, 2.02, actor_every=10, steps_per_iteration=50).run(10)
    hb = make_cac(m, 2.02, actor_every=10, steps_per_iteration=50).run(10)
    hc = make_cac(m, 2.02, seed=1, actor_every=10, steps_per_iteration=50).run(10)
    for key in ha.keys():
        assert torch.equal(ha[key], hb[key]), key
    assert not torch.equal(ha["theta_norm"], hc["theta_norm"])


def test_resume_is_exact(tmp_path):
    m = binding_model(1)
    kw = dict(replicas=2, actor_every=7, steps_per_iteration=30)
    a = make_cac(m, 2.02, **kw)
    a.run(5)
    torch.save(a.state_dict(), tmp_path / "cac.pt")
    tail_a = a.run(4)
    # another seed everywhere: only the checkpoint can make the runs agree
    b = make_cac(m, 2.02, seed=123, env_seed=456, **kw)
    b.load_state_dict(torch.load(tmp_path / "cac.pt", weights_only=True))
    tail_b = b.run(4)
    for key in tail_a.keys():
        assert torch.equal(tail_a[key], tail_b[key]), key
    for name in ("theta", "multiplier", "critic", "constraint_critic", "Delta"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert (a._td == b._td).all()
    assert a.generator.get_state().equal(b.generator.get_state())


def test_critics_track_exact_returns_two_constraints():
    """K = 2; with the actor and multipliers frozen (theta = 0: the uniform policy) the TD(0)
    critics' start-distribution estimates approach the exact V and G of that policy."""
    m = binding_model(1)
    cost = torch.cat([m.cost, 1.0 - m.cost], dim=-1)  # two constraints, [S, A, 2]
    m2 = CMDPModel(m.transition, m.reward, cost, m.initial, m.gamma)
    env = FiniteCMDPEnv(m2.to(dtype=torch.float32), thresholds=[2.0, 2.0], batch_size=(8,), seed=0)
    feats = OneHotFeatures(S)
    frozen = PowerSchedule(1e-12, 0.7)
    cac = ConstrainedActorCritic(env, SoftmaxPopulation(feats, A), feats, actor_step=frozen,
                                 multiplier_step=frozen, validate_timescales=False, steps_per_iteration=3000,
                                 initial_multiplier=[0.5, 0.25])
    cac.step()
    exact = evaluate_policy(m2, torch.full((S, A), 0.5, dtype=torch.float64))
    est = cac.replica_estimates()
    assert est["constraint_estimate"].shape == (4, 2) and est["multiplier"].shape == (4, 2)
    err_G = (est["constraint_estimate"].double().mean(0) - exact["constraint"]).abs()
    err_V = (est["value_estimate"].double().mean() - exact["value"]).abs()
    # returns are ~2.5 (one-step signals in [0, 1], 1 / (1 - gamma) = 5); 0.03 is ~1 % of that
    # (measured after 3,000 steps: 0.014 for G, 0.003 for V)
    assert (err_G < 0.03).all() and err_V < 0.03
    lam_alpha = (cac.multiplier * cac.thresholds).sum(-1)
    lag = est["value_estimate"] - (est["multiplier"] * est["constraint_estimate"]).sum(-1) + lam_alpha
    assert torch.allclose(est["lagrangian"], lag, atol=1e-5)


def test_divergence_is_named_and_the_default_critic_step_fits_the_features():
    """21 Chebyshev features (mean ||phi||^2 ~ 13): the old fixed step a = 0.2 breaks the TD(0)
    stability condition a ||phi||^2 < 2 and the critic diverges; the error names the critic weights
    (not torch.multinomial's "inf, nan"). The default step, scaled by the mean squared feature norm,
    stays finite; with one-hot features (norm 1) it is the tuned 0.2 exactly."""
    from safe_cce.modules.features import ChebyshevFeatures

    env = envs.make("random_mdp", num_states=10, num_actions=2, seed=0, batch_size=[4])
    feats = ChebyshevFeatures(20, low=0, high=9)
    assert feats.dim == 21
    pop = SoftmaxPopulation(OneHotFeatures(10), 2)
    old = ConstrainedActorCritic(env, pop, feats, critic_step=PowerSchedule(0.2, 0.55, 1e4))
    with pytest.raises(FloatingPointError, match=r"critic weights u .* not finite.*mean \|\|phi\|\|\^2 = 12.9"):
        old.run(2000)
    new = ConstrainedActorCritic(env, pop, feats)
    phi = feats.features(torch.arange(10)).double()
    assert new.feature_scale == pytest.approx(float((phi ** 2).sum(-1).mean()))
    assert new.critic_step(0) == pytest.approx(0.2 / new.feature_scale)
    new.run(1200)  # twice the ~600 iterations after which the old step diverged
    assert torch.isfinite(new.critic).all() and torch.isfinite(new.theta).all()
    tabular = ConstrainedActorCritic(env, pop, OneHotFeatures(10))
    assert tabular.feature_scale == 1.0 and tabular.critic_step(7) == PowerSchedule(0.2, 0.55, 1e4)(7)
