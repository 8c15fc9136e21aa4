"""Off-Pol-CCE on the threshold MDP (the paper's Figs. 4, 5 and 7).

    python -m recipes.threshold_mdp --out runs/threshold_mdp

Runs constrained CEM with the tabular evaluator (certainty equivalence, feasibility tested on
its upper confidence bound at --confidence) from one uniform-behaviour dataset, then the same CCE with the
paper's closed-form ETD and PTD on the same data (no standard error: a fixed --td-margin), and:
  fig4_value_constraint.png   V and G of the mean policy over CE iterations (exact and
                              estimated) for the tabular and the ETD run, with alpha and the LP optimum;
  fig5_state_visits.png       state-visit proportions over 4000 steps of the learned policy
                              and of Q-learning trained on as many samples as CCE used;
  fig7_etd_vs_ptd.png         exact V and G of the ETD and PTD runs (the paper's Fig. 7).
Each run's metrics.csv, summary.json and final_policy.pt are in its subfolder; the
recipe's summary.json gathers them.
"""
from __future__ import annotations


import torch

import safe_cce_envs as envs
from safe_cce.figures.common import config_from_args, curves_panels, finite_parser, read_rows, report, run, write_json
from safe_cce.modules.rollouts import table_actor, visit_proportions
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.presets import cce_preset, td_preset
from safe_cce.utils.plotting import plot_curves, plot_visits
from safe_cce.baselines.qlearning import q_learning

# 200 uniform-behaviour paths of 100 steps from state 0 (20,000 transitions): short paths keep the
# variance of ETD's follow-on trace down. The tabular run: rank-weighted elites moving the mean all the
# way (smoothing 1) and a slowly shrinking std (seeds 0/1: 99.3%/99.9% of the LP optimum vs 95.7%/98.8%
# with uniform weights and smoothing 0.7); its bound needs no margin. ETD/PTD have no standard error:
# their runs keep the settings of the paper-era recipe, with the fixed margin that absorbed their error.
# the training settings live in safe_cce.pipelines.presets (so `safe-cce train cce threshold_mdp` trains the same way);
# the recipe adds the benchmark's figure threshold
DEFAULTS = {**cce_preset("threshold_mdp"), "alpha": [0.0], "gamma": 0.9}
# ETD/PTD's settings and margin: safe_cce.pipelines.presets.TD_PRESETS (the sweep reads them there too)
TD_SETTINGS = td_preset("threshold_mdp")
TD_MARGIN = TD_SETTINGS.pop("margin")


def reachable_states(model) -> list[int]:
    """The states some policy reaches from the start distribution (a closure over every action's transitions).

    Fig. 5 shows each of them even where a policy never visits it (state 100 is the low-cost block's entry).
    """
    reach = model.initial > 0
    while True:
        grown = reach | (model.transition[reach] > 0).any(0).any(0)
        if bool((grown == reach).all()):
            return [int(s) for s in reach.nonzero().flatten()]
        reach = grown


def main(argv: list[str] | None = None) -> dict:
    parser = finite_parser(__doc__, out="runs/threshold_mdp", defaults=DEFAULTS)
    parser.add_argument("--visit-steps", type=int, default=4000, help="steps of the Fig. 5 visit count (default: %(default)s)")
    parser.add_argument("--no-compare", action="store_true", help="skip the ETD and PTD runs (Figs. 4 and 7)")
    parser.add_argument("--td-margin", type=float, default=TD_MARGIN,
                        help="safety margin of the ETD/PTD runs, which have no standard error (default: %(default)s)")
    args = parser.parse_args(argv)
    out = args.out
    main_cfg = config_from_args(args, "threshold_mdp", {})
    summary = run(main_cfg, out / main_cfg.evaluator, args)
    report(main_cfg.evaluator, summary, out / main_cfg.evaluator)
    runs = {f"{main_cfg.evaluator.upper()}-OffPol-CCE": read_rows(out / main_cfg.evaluator)}
    alpha, lp_value = summary["thresholds"][0], summary["lp_value"]
    compare = {}
    if not args.no_compare:
        for other in ("etd-lstd", "ptd-lstd"):
            if other == main_cfg.evaluator:
                continue
            cfg = config_from_args(args, "threshold_mdp", {}, evaluator=other, margin=args.td_margin, **TD_SETTINGS,
                                   dataset=str(out / main_cfg.evaluator / "dataset"))
            compare[other] = run(cfg, out / other, args)
            report(other, compare[other], out / other)
    fig4 = dict(runs)
    selection = {}
    if "etd-lstd" in compare:
        fig4["ETD-LSTD-OffPol-CCE"] = read_rows(out / "etd-lstd")
        # ETD has no standard error: its search selects against alpha - margin, drawn beside alpha
        selection["ETD-LSTD-OffPol-CCE"] = alpha - compare["etd-lstd"]["config"]["margin"]
    plot_curves(out / "fig4_value_constraint.png", curves_panels(fig4, alpha, lp_value, selection=selection),
                title="Threshold MDP: Off-Pol-CCE (tabular and ETD estimators)", legend="below")

    # Fig. 5: visits of the learned policy vs Q-learning with as many samples as CCE's dataset
    env = envs.make("threshold_mdp", **main_cfg.env_kwargs, batch_size=[1], horizon=args.visit_steps)
    policy = torch.load(out / main_cfg.evaluator / "final_policy.pt")["probs"]
    samples = summary["dataset_transitions"]
    ql = q_learning(envs.make("threshold_mdp", **main_cfg.env_kwargs, batch_size=[1]), samples, seed=args.seed)
    ql_policy = ql["policy"][0]
    visits = {
        "Off-Pol-CCE": visit_proportions(env, table_actor(policy), args.visit_steps, seed=args.seed).numpy(),
        "Q-learning": visit_proportions(env, table_actor(ql_policy), args.visit_steps, seed=args.seed).numpy(),
    }
    block = lambda s: f"state {s}\nblock {s // 100}: r {env.model.reward[s, 0]:g}, c {env.model.cost[s, 0, 0]:g}"  # noqa: E731
    model64 = env.model.to(dtype=torch.float64)
    ql_exact = evaluate_policy(model64, ql_policy)
    exact = {"Off-Pol-CCE": evaluate_policy(model64, policy), "Q-learning": ql_exact}
    method = {"Off-Pol-CCE": f"Off-Pol-CCE ({main_cfg.evaluator.upper()})", "Q-learning": "Q-learning"}
    labels = {name: f"{method[name]}: exact V = {float(e['value']):.2f}, G = {float(e['constraint'][0]):.2f} (alpha {alpha:g})"
              for name, e in exact.items()}
    plot_visits(out / "fig5_state_visits.png", {labels[n]: v for n, v in visits.items()}, state_label=block,
                always=reachable_states(env.model),
                title=f"Threshold MDP: state visits over {args.visit_steps} steps from state 0")
    blocks = {name: [float(v[100 * b : 100 * (b + 1)].sum()) for b in range(4)] for name, v in visits.items()}

    result = {"main": summary, "q_learning": {"samples": samples, "exact_value": float(ql_exact["value"]),
                                              "exact_constraint": ql_exact["constraint"].tolist()},
              "visit_share_by_block": blocks}
    if compare:
        fig7 = {f"{m.upper()}-OffPol-CCE": read_rows(out / m) for m in ("etd-lstd", "ptd-lstd") if (out / m).is_dir()}
        selection7 = {f"{m.upper()}-OffPol-CCE": alpha - r["config"]["margin"] for m, r in compare.items()}
        plot_curves(out / "fig7_etd_vs_ptd.png", curves_panels(fig7, alpha, lp_value, exact_only=True,
                                                               selection=selection7), legend="below",
                    title="Threshold MDP: ETD vs PTD inside Off-Pol-CCE (exact V and G of the mean policy)")
        result["compare"] = compare
    write_json(out / "summary.json", result)
    print(f"figures and summary in {out}")
    return result
