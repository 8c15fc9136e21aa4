"""The paper's finite figures over seeds: the sweep behind ``safe-cce reproduce --seeds``.

One grid over the three finite benchmarks at their recipes' settings and thresholds (chain walk,
Fig. 3; threshold MDP, Figs. 4 and 7; random MDP, Figs. 6 and 8) with the figures' methods:
CCE with ETD and with PTD (Figs. 3-7), CAC (Fig. 8) and CCE with the library's default evaluator.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from safe_cce.sweep.spec import FINITE, SweepSpec

__all__ = ["paper_spec", "run_paper_seeds", "QUICK"]

# the reproduce command's --quick settings (a smoke test of the pipelines, not the paper's numbers)
QUICK = {"iterations": 2, "samples": 12, "data_steps": 200, "data_envs": 1, "steps_per_iteration": 100,
         "bootstrap": 0}


def paper_spec(seeds: Sequence[int], *, quick: bool = False, methods: Sequence[str] | None = None) -> SweepSpec:
    """The grid of the finite figures over ``seeds``.

    Args:
        seeds: config seeds (e.g. 0-4).
        quick: tiny settings (:data:`QUICK`).
        methods: instead of the figures' methods.

    Examples:
        >>> spec = paper_spec([0, 1], quick=True)
        >>> spec.benchmarks, spec.methods[:3], spec.config["iterations"]
        (['chain_walk', 'random_mdp', 'threshold_mdp'], ['cce-etd-lstd', 'cce-ptd-lstd', 'cac'], 2)
    """
    from safe_cce.experiment import FiniteCCEConfig

    if methods is None:
        methods = ["cce-etd-lstd", "cce-ptd-lstd", "cac"]
        default = f"cce-{FiniteCCEConfig().evaluator}"
        methods += [default] if default not in methods else []
    # the slowest benchmark first: its long trials start at once instead of closing the sweep
    return SweepSpec(benchmarks=list(FINITE), methods=list(methods), seeds=list(seeds),
                     config=dict(QUICK) if quick else {})


def run_paper_seeds(out: str | Path, seeds: Sequence[int], *, quick: bool = False, engine: str = "local",
                    num_cpus: int | None = None, address: str | None = None, on_trial=None) -> dict:
    """Run :func:`paper_spec` into ``out`` (resumable); returns :func:`~safe_cce.sweep.run_sweep`'s dict
    with ``"markdown"``: the results table, for a report."""
    from safe_cce.sweep.engine import run_sweep

    result = run_sweep(paper_spec(seeds, quick=quick), out, engine=engine, num_cpus=num_cpus, address=address,
                       on_trial=on_trial)
    result["markdown"] = Path(result["files"]["markdown"]).read_text()
    return result
