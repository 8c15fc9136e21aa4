"""Per-benchmark training settings of Off-Pol-CCE: the figure recipes' defaults, for every caller.

``safe-cce train cce BENCHMARK`` starts from these (then a ``--config`` file, then flags),
so the command and ``python -m recipes.BENCHMARK`` train the same way. The reasons for each
value are in the recipe (``recipes/<benchmark>.py``); ``tests/test_user_inputs.py`` checks
that the two agree. The env settings (alpha, gamma) are not here: every command takes them
from the benchmark itself (``envs.make(name)``), so ``solve`` and ``train`` of one benchmark
report one optimum.
"""
from __future__ import annotations

__all__ = ["CCE_PRESETS", "cce_preset"]

CCE_PRESETS: dict[str, dict] = {
    "threshold_mdp": dict(iterations=50, samples=100, elite_fraction=0.1, margin=1.0, data_envs=200, data_steps=100),
    "chain_walk": dict(iterations=150, samples=200, elite_fraction=0.1, data_envs=4000, data_steps=10, margin=0.3,
                       infeasible_rank="violation", weighting="rank", smoothing=1.0, std_smoothing=0.2),
    "random_mdp": dict(iterations=100, samples=100, elite_fraction=0.1, data_envs=1000, data_steps=20),
}


def cce_preset(benchmark: str) -> dict:
    """A copy of the CCE training settings of ``benchmark`` (empty for a benchmark without a preset).

    Examples:
        >>> cce_preset("threshold_mdp")["margin"]
        1.0
    """
    return dict(CCE_PRESETS.get(benchmark, {}))
