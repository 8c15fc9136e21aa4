"""The threshold MDP figure's own helpers (Fig. 5)."""
from __future__ import annotations


def test_threshold_mdp_reachable_states():
    import safe_cce_envs as envs
    from safe_cce.figures.threshold_mdp import reachable_states

    assert reachable_states(envs.make("threshold_mdp").model) == [0, 100, 200, 300]  # each action enters one block
