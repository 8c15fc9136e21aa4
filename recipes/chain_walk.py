"""Off-Pol-CCE on the 450-state chain walk (the paper's Fig. 3).

    python -m recipes.chain_walk --out runs/chain_walk

Constrained CEM with ETD from one uniform-behaviour dataset; writes metrics.csv,
summary.json, final_policy.pt and fig3_value_constraint.png (exact and estimated V and G of
the mean policy over CE iterations, with the threshold alpha = 8 and the LP optimum).
"""
from __future__ import annotations

import sys

from recipes._common import config_from_args, finite_parser, read_rows, report, run
from recipes.threshold_mdp import curves_panels
from safe_cce.plotting import plot_curves

# The uniform-policy start has no feasible sample (G ~ 10.5 > 8): the paper's objective ranking of
# infeasible samples then ignores the constraint, so we rank them by least violation (Wen & Topcu).
# A slowly shrinking std (std_smoothing 0.2) and 20% elites keep the 900-dimensional search moving.
DEFAULTS = dict(iterations=60, samples=100, elite_fraction=0.2, alpha=[8.0], data_envs=20, data_steps=2000, margin=0.3,
                infeasible_rank="violation", std_smoothing=0.2)


def main(argv: list[str] | None = None) -> dict:
    args = finite_parser(__doc__, out="runs/chain_walk", defaults=DEFAULTS).parse_args(argv)
    cfg = config_from_args(args, "chain_walk", {})
    summary = run(cfg, args.out, args)
    report("chain_walk", summary, args.out)
    rows = {f"{cfg.evaluator.upper()}-OffPol-CCE": read_rows(args.out)}
    plot_curves(args.out / "fig3_value_constraint.png",
                curves_panels(rows, summary["thresholds"][0], summary["lp_value"]),
                title="Chain walk: Off-Pol-CCE")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
