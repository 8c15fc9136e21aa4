"""Per-benchmark training settings of Off-Pol-CCE: the figure recipes' defaults, for every caller.

``safe-cce train cce BENCHMARK`` starts from these (then a ``--config`` file, then flags),
so the command and ``python -m recipes.BENCHMARK`` train the same way. The reasons for each
value are in the figure (``safe_cce/figures/<benchmark>.py``); ``tests/system/test_user_inputs.py`` checks
that the two agree. The env settings (alpha, gamma) are not here: every command takes them
from the benchmark itself (``envs.make(name)``), so ``solve`` and ``train`` of one benchmark
report one optimum.
"""
from __future__ import annotations

__all__ = ["CCE_PRESETS", "cce_preset", "TD_PRESETS", "td_preset", "QUICK_CONFIG", "QUICK_ARGS"]

CCE_PRESETS: dict[str, dict] = {
    "threshold_mdp": dict(iterations=50, samples=100, elite_fraction=0.1, margin=0.0, confidence=0.99, data_envs=200,
                          data_steps=100, weighting="rank", smoothing=1.0, std_smoothing=0.2),
    # holdout_fraction=0.75: the ladder's dense path ends where the held-out bound meets alpha, so what the
    # certificate costs is its held-out width, ~ 1 / sqrt(T_holdout); 2.5 x 10^5 search transitions still find
    # the policy. Seeds 0-4 (exact): 97.08 / 97.59 / 96.94 / 97.57 / 97.30% of V* against 97.19 / 96.69 / 96.62 /
    # 96.76 / 97.08% with half held out, all certified and feasible
    "chain_walk": dict(iterations=150, samples=800, elite_fraction=0.1, data_envs=100_000, data_steps=10,
                       evaluator="tabular", confidence=0.99, margin=0.0, infeasible_rank="violation", weighting="rank",
                       smoothing=1.0, std_smoothing=0.2, holdout_fraction=0.75),
    # cross_fit=True (seeds 0-4, 10^5 transitions): the single split left seeds 2 and 4 NOT certified (97.6 / 97.8 /
    # 99.0 / 98.2 / 98.7% of the optimum, the two NOT certified shares their search policies'); cross-fitted, all five
    # certified (with the ladder's dense path, shares of the returned policy) at 98.05 / 98.62 / 98.67 / 98.57 / 98.62%
    "random_mdp": dict(iterations=200, samples=400, elite_fraction=0.1, data_envs=5000, data_steps=20, weighting="rank",
                       smoothing=1.0, std_smoothing=0.2, confidence=0.99, margin=0.0, infeasible_rank="violation",
                       cross_fit=True),
    # the random MDP's search on the benchmark's data: 100 trajectories of 50 steps of its own behaviour.
    # anchor_rare="drop": its behaviour puts 0.005 on each rare action, which the held-out estimate
    # values at the worst cost forever; dropping them (SPIBB's rare pairs at 0) raised the certified
    # V/V* at 1000 trajectories from 0.924 to 0.959 (seeds 0-4), none infeasible. On FrozenLake's
    # near-uniform behaviour it certified fewer seeds (1 of 3 against 2 of 3), so it is not the default.
    # cross_fit=True: a second search on the held-out half, certified on the first, both at one level:
    # V/V* (seeds 0-9) at 100 trajectories 0.924 -> 0.933 (certified 6 -> 8 of 10), 500 0.956 -> 0.962,
    # 1000 0.961 -> 0.974, 2000 0.963 -> 0.971 (certified 9 -> 10), none infeasible; twice the search time.
    "scarce_cmdp": dict(iterations=200, samples=400, elite_fraction=0.1, data_envs=100, data_steps=50,
                        behaviour="benchmark", weighting="rank", smoothing=1.0, std_smoothing=0.2, confidence=0.99,
                        margin=0.0, infeasible_rank="violation", anchor_rare="drop", cross_fit=True),
}


# The figures' ETD/PTD runs (Figs. 4, 6, 7, and the sweep's cce-etd*/cce-ptd* methods): over the CCE preset.
# They have no standard error, so no confidence bound: a fixed margin instead. The threshold MDP keeps the
# paper-era recipe's settings with the margin that absorbed their error; the random MDP runs the paper's
# budget, 100 x 100 on 1000 paths of 20 steps (long paths made ETD's estimates overfit: estimated -1.07 vs
# exact -0.02 with 20 x 1000-step paths).
TD_PRESETS: dict[str, dict] = {
    "threshold_mdp": dict(confidence=None, weighting="uniform", smoothing=0.7, std_smoothing=0.5, margin=1.0),
    "random_mdp": dict(iterations=100, samples=100, data_envs=1000, data_steps=20, weighting="uniform", smoothing=0.7,
                       std_smoothing=0.5, confidence=None, margin=0.0),
}


def td_preset(benchmark: str) -> dict:
    """A copy of the ETD/PTD settings of ``benchmark`` over its CCE preset (empty without one).

    Examples:
        >>> td_preset("threshold_mdp")["margin"], td_preset("chain_walk")
        (1.0, {})
    """
    return dict(TD_PRESETS.get(benchmark, {}))


def cce_preset(benchmark: str) -> dict:
    """A copy of the CCE training settings of ``benchmark`` (empty for a benchmark without a preset).

    Examples:
        >>> cce_preset("threshold_mdp")["confidence"]
        0.99
    """
    return dict(CCE_PRESETS.get(benchmark, {}))


# ---------------------------------------------------------------------------- quick
# What "quick" means, in one place: a smoke test of the pipelines (seconds, not the paper's numbers).
# QUICK_CONFIG: the config fields of `safe-cce reproduce --seeds ... --quick` (the sweep's trials);
# QUICK_ARGS: each figure recipe's arguments under `safe-cce reproduce --quick`, and the scarce-data
# study's own --quick (placed before the user's flags, so those win).
QUICK_CONFIG: dict = {"iterations": 2, "samples": 12, "data_steps": 200, "data_envs": 1, "steps_per_iteration": 100,
                      "bootstrap": 0}
_FINITE_QUICK = ("--iterations", str(QUICK_CONFIG["iterations"]), "--samples", str(QUICK_CONFIG["samples"]),
                 "--data-steps", str(QUICK_CONFIG["data_steps"]), "--data-envs", str(QUICK_CONFIG["data_envs"]),
                 "--no-progress")
QUICK_ARGS: dict[str, tuple[str, ...]] = {
    "solve_benchmarks": (),
    "chain_walk": _FINITE_QUICK,
    "threshold_mdp": (*_FINITE_QUICK, "--visit-steps", "100"),
    "random_mdp": _FINITE_QUICK,
    "random_mdp_comparison": ("--cce-iterations", "2", "--samples", "12", "--data-steps", "20", "--data-envs", "10",
                              "--cac-steps", "200", "--cac-replicas", "1", "--cac-checkpoint-every", "100",
                              "--eval-paths", "4", "--eval-steps", "10", "--no-progress"),
    "vehicle": ("--iterations", "1", "--samples", "12", "--data-steps", "20", "--data-envs", "4", "--cac-steps", "64",
                "--cac-steps-per-iteration", "32", "--mc-runs", "2", "--eval-steps", "20", "--plot-steps", "10",
                "--no-progress"),
    "scarce_cmdp": ("--seeds", "0", "1", "--trajectories", "10", "100", "1000", "--iterations", "30", "--samples", "100"),
}
