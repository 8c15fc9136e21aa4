"""Off-Pol-CCE on the Random MDP, and ETD vs PTD inside it (the paper's Fig. 6).

    python -m recipes.random_mdp --out runs/random_mdp

The objective is a cost-to-go (minimised); the behaviour data start in state 0 and V, G are
evaluated from state 0, as in the paper. The main run uses the tabular evaluator (certainty
equivalence on 100,000 uniform transitions, feasibility on its 95% upper confidence bound) at the
env's binding threshold alpha = -0.5 (the paper's alpha = 0 does not bind on our draw); then CCE
runs with the paper's closed-form ETD and PTD at the paper's settings (100 samples x 100
iterations, 20,000 transitions of their own; fewer when --iterations, --samples or --data-envs
ask for fewer). fig6_etd_vs_ptd.png shows the exact V and G of each
mean policy over CE iterations beside the LP optimum and the threshold.
"""
from __future__ import annotations


from safe_cce.figures.common import config_from_args, curves_panels, finite_parser, read_rows, report, run, write_json
from safe_cce.pipelines.presets import cce_preset, td_preset
from safe_cce.utils.plotting import plot_curves

# The search: 400 samples, rank-weighted elites moving the mean all the way (smoothing 1) and a slowly
# shrinking std; with the exact evaluator these settings reach 99.9% of the LP optimum in 200 iterations
# where the paper-style 100 x 100 uniform-weight search reaches 61%.
# the training settings live in safe_cce.pipelines.presets (so `safe-cce train cce random_mdp` trains the same way);
# the recipe adds the benchmark's figure threshold
DEFAULTS = {**cce_preset("random_mdp"), "alpha": [-0.5]}
# ETD / PTD at the paper's settings (safe_cce.pipelines.presets.TD_PRESETS, with the reasons); no standard
# error, so no bound
TD_SETTINGS = td_preset("random_mdp")
TD_MARGIN = TD_SETTINGS.pop("margin")


def main(argv: list[str] | None = None) -> dict:
    parser = finite_parser(__doc__, out="runs/random_mdp", defaults=DEFAULTS)
    parser.add_argument("--no-compare", action="store_true", help="run only --evaluator, not ETD and PTD")
    parser.add_argument("--td-margin", type=float, default=TD_MARGIN,
                        help="safety margin of the ETD/PTD runs (default: %(default)s)")
    args = parser.parse_args(argv)
    env_kwargs = {"initial_state": 0}
    first = config_from_args(args, "random_mdp", env_kwargs)
    summaries = {first.evaluator: run(first, args.out / first.evaluator, args)}
    report(first.evaluator, summaries[first.evaluator], args.out / first.evaluator)
    if not args.no_compare:
        for i, method in enumerate(m for m in ("etd-lstd", "ptd-lstd") if m != first.evaluator):
            shared = {} if i == 0 else {"dataset": str(args.out / "etd-lstd" / "dataset")}
            # the paper's budget, or less when the flags ask for less (e.g. reproduce --quick)
            budget = {k: min(TD_SETTINGS[k], getattr(args, k)) for k in ("iterations", "samples", "data_envs")}
            cfg = config_from_args(args, "random_mdp", env_kwargs, evaluator=method, margin=args.td_margin,
                                   **{**TD_SETTINGS, **budget, **shared})
            summaries[method] = run(cfg, args.out / method, args)
            report(method, summaries[method], args.out / method)
    runs = {f"{m.upper()}-OffPol-CCE": read_rows(args.out / m) for m in summaries}
    s = summaries[first.evaluator]
    plot_curves(args.out / "fig6_etd_vs_ptd.png", curves_panels(runs, s["thresholds"][0], s["lp_value"], exact_only=True),
                title="Random MDP (cost-to-go, minimised): tabular, ETD and PTD inside Off-Pol-CCE")
    write_json(args.out / "summary.json", summaries)
    print(f"figures and summary in {args.out}")
    return summaries
