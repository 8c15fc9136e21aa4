"""Safe means certified, from 10 trajectories up: the data-scarce random CMDP (``envs/scarce.py``).

    python -m recipes.scarce_cmdp --out runs/scarce_cmdp                 # seeds 0-9, n = 10 ... 2000
    python -m recipes.scarce_cmdp --out runs/scarce_quick --quick        # 2 seeds, 3 sizes, short searches

For each model seed (the CMDP, its binding threshold and its feasible behaviour policy worth
0.88 of the LP optimum) and each dataset size n (trajectories of 50 steps of that behaviour),
every method trains on the same data and is judged by exact evaluation:

* ``behaviour``: the behaviour policy itself (what a method must at least match);
* ``lp-plain``: the empirical-model LP, no bound;
* ``lp-bounded``: the empirical-model LP against ``G + z std`` at ``--confidence``;
* ``cce``: Off-Pol-CCE with the tabular evaluator and the ``z std`` bound on all the data (the
  pipeline before certification, ``certify=None``);
* ``cce-certified``: the certified pipeline (``certify`` = ``--confidence``): search on half
  of the trajectories, certify on the other half, and (the preset's ``cross_fit``) search on
  the other half and certify on the first; the better certified policy, or the behaviour, said so.

Writes ``results.csv`` (one row per seed, n and method: exact V, G, share of V*, violated,
certified), ``summary.json`` (per n and method: violations, mean and worst share, certified
runs), ``scarce_share.png`` (mean share and violations against n) and prints the table. Each
run has its own folder under ``runs/``; a rerun skips finished runs and resumes the others.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import torch

from safe_cce.pipelines.checks import CheckedArgumentParser
from safe_cce.pipelines.presets import QUICK_ARGS, cce_preset
from safe_cce.utils.registry import CERTIFICATE_BOUNDS
from safe_cce.utils.threads import add_threads_argument, limited_threads

__all__ = ["main", "collect_scarce_dataset", "METHODS", "SIZES", "DEFAULTS"]

METHODS = ("behaviour", "lp-plain", "lp-bounded", "cce", "cce-certified")
# the CCE runs train at the benchmark's preset (safe_cce.pipelines.presets), as `safe-cce train cce scarce_cmdp` does
DEFAULTS = cce_preset("scarce_cmdp")
SIZES = (10, 20, 50, 100, 200, 500, 1000, 2000)


def _parser() -> argparse.ArgumentParser:
    p = CheckedArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/scarce_cmdp"), help="output folder (default: %(default)s)")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="model seeds (default: 0-9)")
    p.add_argument("--trajectories", type=int, nargs="+", default=list(SIZES),
                   help="dataset sizes n, in trajectories of 50 steps (default: %(default)s)")
    p.add_argument("--confidence", type=float, default=0.99, help="level of every bound (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=None, help="CE iterations (default: the scarce_cmdp preset's)")
    p.add_argument("--samples", type=int, default=None, help="CE samples per iteration (default: the preset's)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), help="methods (default: all)")
    p.add_argument("--certificate-bound", choices=CERTIFICATE_BOUNDS, default="certificate",
                   help="the held-out bound cce-certified rests on (FiniteCCEConfig.certificate_bound; default: "
                        "%(default)s; bernstein: valid at every count, wider)")
    p.add_argument("--quick", action="store_true", help="a smoke run: " + " ".join(QUICK_ARGS["scarce_cmdp"])
                   + " (safe_cce.pipelines.presets.QUICK_ARGS), before your flags: yours win")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    return p


def _cce_config(seed: int, n: int, args, certified: bool):
    from safe_cce.pipelines.config import FiniteCCEConfig

    preset = dict(DEFAULTS)
    if args.iterations is not None:
        preset["iterations"] = args.iterations
    if args.samples is not None:
        preset["samples"] = args.samples
    preset.update(data_envs=n, data_steps=50, behaviour="benchmark", confidence=args.confidence,
                  certify=args.confidence if certified else None, certificate_bound=args.certificate_bound)
    # the data seed differs per (model, n); both CCE runs of one cell share it, so they see the same data
    return FiniteCCEConfig(benchmark="scarce_cmdp", env_kwargs={"seed": seed}, **{**preset, "seed": 1000 * seed + n})


def _row(seed: int, n: int, method: str, model, alpha: float, v_star: float, table, certified) -> dict:
    from safe_cce.cmdp.exact import evaluate_policy

    if table is None:  # an infeasible empirical LP returns no policy: counted, not hidden
        return {"seed": seed, "trajectories": n, "method": method, "value": math.nan, "constraint": math.nan,
                "alpha": alpha, "share": math.nan, "violated": False, "certified": certified, "no_policy": True}
    ex = evaluate_policy(model, table.double())
    g = float(ex["constraint"][0])
    return {"seed": seed, "trajectories": n, "method": method, "value": float(ex["value"]), "constraint": g,
            "alpha": alpha, "share": float(ex["value"]) / v_star, "violated": g > alpha + 1e-9,
            "certified": certified, "no_policy": False}


def _cell(seed: int, n: int, args, methods) -> list[dict]:
    """Every method on one (model seed, n): the rows, each run in its own resumable folder."""
    import safe_cce_envs as envs
    from safe_cce.baselines.empirical_lp import solve_empirical_lp
    from safe_cce.cmdp.solvers import solve_cmdp_lp
    from safe_cce.data import BehaviourDataset
    from safe_cce.pipelines.finite_cce import run_finite_cce
    from safe_cce.prediction.statistics import TabularStatistics

    env = envs.ScarceCMDP(seed=seed)
    model = env.model.to(dtype=torch.float64)
    alpha = float(env.thresholds[0])
    v_star = float(solve_cmdp_lp(model, env.thresholds.double()).value)
    rows = []
    if "behaviour" in methods:
        rows.append(_row(seed, n, "behaviour", model, alpha, v_star, env.behaviour_table, None))
    summaries = {}
    for method, certified in (("cce", False), ("cce-certified", True)):
        if method in methods or (method == "cce" and {"lp-plain", "lp-bounded"} & set(methods)):
            out = args.out / "runs" / f"seed{seed}-n{n}" / method
            cfg = _cce_config(seed, n, args, certified)
            if (out / "summary.json").is_file():
                summaries[method] = json.loads((out / "summary.json").read_text())
                done = summaries[method].get("config", {}).get("certificate_bound", "certificate")
                if certified and done != cfg.certificate_bound:
                    raise SystemExit(f"{out} holds a finished run with certificate_bound={done!r}, not "
                                     f"{cfg.certificate_bound!r}: pass another --out, or remove that folder.")
            else:
                summaries[method] = run_finite_cce(cfg, out,
                                                   resume=(out / "checkpoint.pt").is_file(),
                                                   fallback=env.behaviour_table if certified else None)
            if method in methods:
                probs = torch.load(out / "final_policy.pt", weights_only=False)["probs"]
                cert = summaries[method].get("certificate")
                rows.append(_row(seed, n, method, model, alpha, v_star, probs,
                                 None if cert is None else bool(cert["certified"])))
    if {"lp-plain", "lp-bounded"} & set(methods):  # the LPs on the very data the CCE runs used
        data = BehaviourDataset.load(args.out / "runs" / f"seed{seed}-n{n}" / "cce" / "dataset")
        stats = TabularStatistics.from_dataset(data, env.num_states, env.num_actions)
        for method, level in (("lp-plain", None), ("lp-bounded", args.confidence)):
            if method in methods:
                res = solve_empirical_lp(stats, env.thresholds.double(), gamma=env.gamma,
                                         initial=model.initial, maximize=True, confidence=level)
                rows.append(_row(seed, n, method, model, alpha, v_star, res["policy"], None))
    return rows


def _aggregate(rows: list[dict]) -> dict:
    out: dict = {}
    for r in rows:
        cell = out.setdefault(str(r["trajectories"]), {}).setdefault(r["method"], [])
        cell.append(r)
    summary = {}
    for n, methods in out.items():
        summary[n] = {}
        for method, rs in methods.items():
            shares = [r["share"] for r in rs if not r["no_policy"]]
            summary[n][method] = {
                "runs": len(rs), "violations": sum(r["violated"] for r in rs),
                "no_policy": sum(r["no_policy"] for r in rs),
                "certified": sum(bool(r["certified"]) for r in rs) if rs[0]["certified"] is not None else None,
                "mean_share": sum(shares) / len(shares) if shares else math.nan,
                "worst_share": min(shares) if shares else math.nan,
            }
    return summary


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted(int(n) for n in summary)
    methods = [m for m in METHODS if any(m in summary[str(n)] for n in sizes)]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for m in methods:
        ns = [n for n in sizes if m in summary[str(n)]]
        ax1.plot(ns, [summary[str(n)][m]["mean_share"] for n in ns], marker="o", label=m)
        ax2.plot(ns, [summary[str(n)][m]["violations"] / summary[str(n)][m]["runs"] for n in ns], marker="o", label=m)
    for ax, label in ((ax1, "mean V / V* (exact)"), (ax2, "share of seeds infeasible in truth")):
        ax.set_xscale("log")
        ax.set_xlabel("trajectories of 50 steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    fig.suptitle("data-scarce random CMDP: certified CCE vs the behaviour, the empirical LP and plain CCE")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags; with ``--quick``, the quick ones (:data:`~safe_cce.pipelines.presets.QUICK_ARGS`) under the user's."""
    args = _parser().parse_args(argv)
    if args.quick:
        args = _parser().parse_args([*QUICK_ARGS["scarce_cmdp"], *(argv if argv is not None else sys.argv[1:])])
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    from tqdm import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    cells = [(s, n) for n in args.trajectories for s in args.seeds]
    rows: list[dict] = []
    with limited_threads(args.threads):
        for seed, n in tqdm(cells, desc="scarce_cmdp", disable=args.no_progress):
            rows += _cell(seed, n, args, args.methods)
    with open(args.out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = _aggregate(rows)
    (args.out / "summary.json").write_text(json.dumps({"seeds": args.seeds, "confidence": args.confidence,
                                                       "by_trajectories": summary}, indent=2))
    _plot(summary, args.out / "scarce_share.png")
    print(f"{'n':>5} {'method':14} {'infeasible':>10} {'certified':>9} {'mean V/V*':>9} {'worst':>7}")
    for n in sorted(summary, key=int):
        for m in METHODS:
            if m in summary[n]:
                c = summary[n][m]
                cert = "-" if c["certified"] is None else f"{c['certified']}/{c['runs']}"
                print(f"{n:>5} {m:14} {c['violations']:>4}/{c['runs']:<5} {cert:>9} {c['mean_share']:9.3f} "
                      f"{c['worst_share']:7.3f}" + (f"  ({c['no_policy']} without a policy)" if c["no_policy"] else ""))
    print(f"results in {args.out} (results.csv, summary.json, scarce_share.png)")
    return summary


def collect_scarce_dataset(
    env_or_seed: ScarceCMDP | int,
    num_trajectories: int,
    seed: int = 0,
    *,
    num_steps: int = 50,
    progress: bool = False,
):
    """``num_trajectories`` trajectories of ``num_steps`` steps from state 0 with the benchmark's behaviour.

    One batched env copy per trajectory (``batch_size=[n]``, ``horizon=num_steps``), so the
    dataset holds exactly ``n * num_steps`` transitions, trajectory by trajectory, and records
    ``mu(a|s)`` from ``env.behaviour_table``.

    Args:
        env_or_seed: a :class:`ScarceCMDP` (its model, threshold and behaviour are used; its
            batch size and horizon are not), or a model seed for ``ScarceCMDP(seed=...)``.
        num_trajectories: ``n`` (the benchmark's sizes: 10 to 2,000).
        seed: seed of the env's sampling and the action draws (the data, not the model).
        num_steps: steps per trajectory (default 50).
        progress: show a progress bar.

    Returns:
        A :class:`~safe_cce.data.BehaviourDataset`.

    Examples:
        >>> from safe_cce_envs.scarce import ScarceCMDP
        >>> env = ScarceCMDP(seed=1)
        >>> ds = collect_scarce_dataset(env, 4, seed=0, num_steps=5)
        >>> len(ds), int(ds.transitions()["is_init"].sum())
        (20, 4)
    """
    from safe_cce_envs.scarce import ScarceCMDP
    from safe_cce.data import TabularBehaviour, collect

    env = ScarceCMDP(seed=int(env_or_seed)) if isinstance(env_or_seed, int) else env_or_seed
    if not isinstance(env, ScarceCMDP):
        raise TypeError(f"env_or_seed must be a ScarceCMDP or an int seed, got {type(env_or_seed).__name__}.")
    n, T = num_trajectories, num_steps
    for name, value in (("num_trajectories", n), ("num_steps", T)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}.")
    config = {k: v for k, v in env.config.items() if k != "name"}
    data_env = ScarceCMDP(**{**config, "batch_size": [n], "horizon": T})
    behaviour = TabularBehaviour(env.behaviour_table.float())
    return collect(data_env, behaviour, T, seed=seed, progress=progress,
                   metadata={"benchmark": "scarce_cmdp", "behaviour_name": "benchmark"})
