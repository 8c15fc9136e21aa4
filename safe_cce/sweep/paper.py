"""The paper's finite figures over seeds: the sweep behind ``safe-cce reproduce --seeds``.

One grid over the three finite benchmarks at their recipes' settings and thresholds, with each
figure's methods: CCE with the recipe's evaluator (chain walk, Fig. 3; threshold MDP, Fig. 4;
random MDP, Fig. 6), CCE with ETD and with PTD (Figs. 4, 6 and 7), CAC (Fig. 8, random MDP), and
the empirical-model LP as a reference on every benchmark.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from safe_cce.pipelines.presets import QUICK_CONFIG
from safe_cce.sweep.spec import FINITE, SweepSpec

__all__ = ["paper_spec", "run_paper_seeds", "QUICK"]

# the reproduce command's --quick settings: the one definition of quick (safe_cce.pipelines.presets)
QUICK = QUICK_CONFIG
# the figures' methods beside the recipe's own CCE evaluator
FIGURE_METHODS = {"chain_walk": [], "threshold_mdp": ["cce-etd-lstd", "cce-ptd-lstd"],
                  "random_mdp": ["cce-etd-lstd", "cce-ptd-lstd", "cac"]}


def paper_spec(seeds: Sequence[int], *, quick: bool = False) -> SweepSpec:
    """The grid of the finite figures over ``seeds`` (``quick``: the tiny :data:`QUICK` settings).

    Examples:
        >>> spec = paper_spec([0, 1], quick=True)
        >>> spec.benchmarks, spec.methods["random_mdp"], spec.config["iterations"]
        (['chain_walk', 'random_mdp', 'threshold_mdp'], ['cce-tabular', 'cce-etd-lstd', 'cce-ptd-lstd', 'cac', 'empirical-lp'], 2)
    """
    from safe_cce.pipelines.config import FiniteCCEConfig
    from safe_cce.sweep.methods import recipe_settings

    methods = {}
    for benchmark in FINITE:  # the chain walk first: its long trials start at once instead of closing the sweep
        main = f"cce-{recipe_settings(benchmark).get('evaluator', FiniteCCEConfig().evaluator)}"
        methods[benchmark] = list(dict.fromkeys([main, *FIGURE_METHODS.get(benchmark, []), "empirical-lp"]))
    return SweepSpec(benchmarks=list(FINITE), methods=methods, seeds=list(seeds), config=dict(QUICK) if quick else {})


def run_paper_seeds(out: str | Path, seeds: Sequence[int], *, quick: bool = False, engine: str = "local",
                    num_cpus: int | None = None, address: str | None = None, on_trial=None) -> dict:
    """Run :func:`paper_spec` into ``out`` (resumable); returns :func:`~safe_cce.sweep.run_sweep`'s dict
    with ``"markdown"``: the results table, for a report."""
    from safe_cce.sweep.engine import run_sweep

    result = run_sweep(paper_spec(seeds, quick=quick), out, engine=engine, num_cpus=num_cpus, address=address,
                       on_trial=on_trial)
    result["markdown"] = Path(result["files"]["markdown"]).read_text()
    return result
