"""ETD vs PTD inside Off-Pol-CCE on the Random MDP (the paper's Fig. 6).

    python -m recipes.random_mdp --out runs/random_mdp

The objective is a cost-to-go (minimised); the behaviour data start in state 0 and V, G
are evaluated from state 0, as in the paper. Runs CCE once with closed-form ETD and once with
closed-form PTD on the same dataset and writes fig6_etd_vs_ptd.png with the exact V and G
of each mean policy over 100 CE iterations, beside the LP optimum and the threshold.
The paper's alpha = 0 does not bind on our draw of the model; --alpha -0.5 makes it bind.
"""
from __future__ import annotations


from recipes._common import config_from_args, finite_parser, read_rows, report, run, write_json
from recipes.threshold_mdp import curves_panels
from safe_cce.plotting import plot_curves

# 1000 behaviour paths of 20 steps from state 0: long paths made ETD's estimates overfit
# (estimated -1.07 vs exact -0.02 with 20 x 1000-step paths, measured in the Fig. 8 recipe).
DEFAULTS = dict(iterations=100, samples=100, elite_fraction=0.1, alpha=[0.0], data_envs=1000, data_steps=20)


def main(argv: list[str] | None = None) -> dict:
    parser = finite_parser(__doc__, out="runs/random_mdp", defaults=DEFAULTS)
    parser.add_argument("--no-compare", action="store_true", help="run only --evaluator, not both ETD and PTD")
    args = parser.parse_args(argv)
    env_kwargs = {"initial_state": 0}
    first = config_from_args(args, "random_mdp", env_kwargs)
    methods = [first.evaluator] if args.no_compare else [first.evaluator, "ptd-lstd" if first.evaluator.startswith("etd") else "etd-lstd"]
    runs, summaries = {}, {}
    for method in methods:
        dataset = None if method == first.evaluator else str(args.out / first.evaluator / "dataset")
        cfg = config_from_args(args, "random_mdp", env_kwargs, evaluator=method, **({"dataset": dataset} if dataset else {}))
        summaries[method] = run(cfg, args.out / method, args)
        report(method, summaries[method], args.out / method)
        runs[f"{method.upper()}-OffPol-CCE"] = read_rows(args.out / method)
    s = summaries[first.evaluator]
    plot_curves(args.out / "fig6_etd_vs_ptd.png", curves_panels(runs, s["thresholds"][0], s["lp_value"], exact_only=True),
                title="Random MDP (cost-to-go, minimised): ETD vs PTD inside Off-Pol-CCE")
    write_json(args.out / "summary.json", summaries)
    print(f"figures and summary in {args.out}")
    return summaries


if __name__ == "__main__":
    from recipes._common import script

    script(main)
