"""The paper's figures: each one's settings, runs, plots and printed lines, as ``main(argv)``.

One module per figure recipe (``python -m recipes.NAME`` runs ``safe_cce.figures.NAME.main``):
``solve_benchmarks`` (the exact optima), ``chain_walk`` (Fig. 3), ``threshold_mdp`` (Figs. 4, 5,
7), ``random_mdp`` (Fig. 6), ``random_mdp_comparison`` (Fig. 8), ``vehicle`` (Fig. 9) and
``data_efficiency``, and ``cartpole_cce`` (the generic offline pipeline on a gymnasium problem);
``common`` is the finite recipes' shared command line. Their training
settings are :mod:`safe_cce.pipelines.presets`' (``CCE_PRESETS``, ``TD_PRESETS``, ``QUICK_ARGS``),
read also by :mod:`safe_cce.sweep` and ``safe-cce train``; :mod:`safe_cce.reproduce` runs them all
into one report.
"""
from __future__ import annotations

__all__ = ["common", "solve_benchmarks", "chain_walk", "threshold_mdp", "random_mdp", "random_mdp_comparison",
           "vehicle", "data_efficiency", "cartpole_cce"]
