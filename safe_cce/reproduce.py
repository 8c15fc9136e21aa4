"""The paper's figures as a registry of recipes, run one after another into a report.

:data:`RECIPES` lists each figure recipe (``safe_cce.figures.<name>``, run through its ``main(argv)``;
``python -m recipes.<name>`` runs the same),
the paper's claim for each figure, its quick (smoke-test) arguments and how to read our
numbers from its summary. :func:`reproduce` runs them into ``out/<recipe>/`` and writes
``out/report.md`` (each figure beside the paper's claim and our measurement) and
``out/reproduce.json``; a recipe that is missing or fails is reported as such and the others
still run. ``safe-cce reproduce`` is this function plus printing.
"""
from __future__ import annotations

import csv
import importlib
import importlib.util
import json
import math
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from safe_cce.pipelines.presets import QUICK_ARGS
from safe_cce.utils.formatting import fmt as _fmt, fmt_se

__all__ = ["Recipe", "RECIPES", "reproduce", "run_recipe", "write_report", "recipe_names"]


def _first_row(path: Path) -> dict | None:
    try:
        with open(path) as f:
            return next(csv.DictReader(f))
    except (OSError, StopIteration):
        return None


def _run_line(s: dict, label: str = "") -> str:
    alpha = s.get("thresholds")
    frac = s.get("fraction_of_lp_optimum")
    frac_txt = f", {frac:.0%} of it" if isinstance(frac, float) and not math.isnan(frac) and frac >= 0 else ""
    return (f"{label}final V = {_fmt(s.get('final_exact_value'))}, G = {_fmt(s.get('final_exact_constraint'))} "
            f"(alpha {_fmt(alpha)}, feasible: {_fmt(s.get('final_feasible'))}); LP optimum V* = "
            f"{_fmt(s.get('lp_value'))}{frac_txt}; {s.get('iterations')} CE iterations")


def _start_line(metrics: Path, alpha: list) -> str:
    row = _first_row(metrics)
    if row is None:
        return ""
    g0 = float(row["exact_constraint_0"])
    return f"iteration 1: G = {_fmt(g0)} ({'feasible' if g0 <= alpha[0] + 1e-9 else 'infeasible'}); "


def _measure_chain_walk(summary: dict, out: Path) -> dict[str, str]:
    return {"Fig. 3": _start_line(out / "metrics.csv", summary["thresholds"]) + _run_line(summary)
            + f"; infeasible iterations after the first feasible one: "
              f"{summary.get('iterations_infeasible_after_first_feasible')}"}


def _measure_random_mdp_comparison(summary: dict, out: Path) -> dict[str, str]:
    parts = []
    for name, r in summary["methods"].items():
        samples = "model" if r.get("samples") is None else f"{r['samples']} samples"
        parts.append(f"{name}: V = {_fmt(r['exact_value'])}, G = {_fmt(r['exact_constraint'])} ({samples})")
    return {"Fig. 8": f"exact cost-to-go V and constraint G (alpha {_fmt(summary['alpha'])}; {summary['note']}) -- "
                      + "; ".join(parts)}


def _measure_threshold(summary: dict, out: Path) -> dict[str, str]:
    main_s = summary["main"]
    ev = main_s["config"]["evaluator"]
    res = {"Fig. 4": _start_line(out / ev / "metrics.csv", main_s["thresholds"]) + _run_line(main_s)}
    blocks = summary.get("visit_share_by_block", {})
    ql = summary.get("q_learning", {})
    parts = [f"{name}: {'/'.join(f'{x:.2f}' for x in shares)}" for name, shares in blocks.items()]
    res["Fig. 5"] = ("share of visits in states 0-99/100-199/200-299/300-399 -- " + "; ".join(parts)
                     + f"; Q-learning policy exact V = {_fmt(ql.get('exact_value'))}, G = {_fmt(ql.get('exact_constraint'))}")
    cmp = summary.get("compare") or {}
    if "config" in cmp:  # one comparison run (recipes before the tabular evaluator)
        cmp = {cmp["config"]["evaluator"]: cmp}
    if cmp:
        runs = {ev: main_s, **cmp}
        res["Fig. 7"] = "; ".join(f"{name.upper()}: V = {_fmt(r['final_exact_value'])}, G = "
                                  f"{_fmt(r['final_exact_constraint'])}" for name, r in runs.items()) + (
            f" (alpha {_fmt(main_s['thresholds'])}, LP V* = {_fmt(main_s['lp_value'])})")
    return res


def _measure_random_mdp(summary: dict, out: Path) -> dict[str, str]:
    parts = []
    lp = None
    for method, s in summary.items():
        lp = s.get("lp_value")
        parts.append(f"{method.upper()}: {_start_line(out / method / 'metrics.csv', s['thresholds'])}final V = "
                     f"{_fmt(s['final_exact_value'])}, G = {_fmt(s['final_exact_constraint'])} (feasible: "
                     f"{_fmt(s['final_feasible'])})")
    alpha = next(iter(summary.values()))["thresholds"] if summary else None
    return {"Fig. 6": "; ".join(parts) + f"; alpha {_fmt(alpha)}, LP optimum V* = {_fmt(lp)} (cost-to-go, minimised)"}


def _measure_optima(summary: dict, out: Path) -> dict[str, str]:
    parts = [f"{name}: V* = {_fmt(r['constrained']['value'])} (unconstrained {_fmt(r['unconstrained']['value'])}, "
             f"alpha {_fmt(r['thresholds'])})" for name, r in summary.items()]
    return {"Optima": "; ".join(parts)}


def _measure_vehicle(summary: dict, out: Path) -> dict[str, str]:
    parts = []
    for name, r in summary["monte_carlo"].items():
        used = summary.get("samples_used", {}).get(name)
        feas = summary.get("feasible", {}).get(name)
        parts.append(f"{name}: V = {_fmt(r['value_mean'])} +- {fmt_se(r['value_se'], '.2g')}, G = "
                     f"{_fmt(r['constraint_mean'])} +- {_fmt(r['constraint_se'], 2)}"
                     + (f" (feasible: {_fmt(feas)})" if feas is not None else "")
                     + (f", {used} samples" if used is not None else ""))
    first = next(iter(summary["monte_carlo"].values()))
    return {"Fig. 9": f"Monte Carlo from the start state ({first.get('runs')} runs x {first.get('steps')} steps, "
                      f"alpha {_fmt(summary.get('thresholds'))}): " + "; ".join(parts)}


def _flatten(obj: Any, prefix: str = "") -> list[tuple[str, Any]]:
    if isinstance(obj, dict):
        items = []
        for k, v in obj.items():
            if k in ("config", "env", "policy"):
                continue
            items += _flatten(v, f"{prefix}{k}.")
        return items
    if isinstance(obj, (int, float, bool)) or (isinstance(obj, list) and len(obj) <= 4
                                               and all(isinstance(x, (int, float)) for x in obj)):
        return [(prefix[:-1], obj)]
    return []


def _measure_generic(summary: Any, out: Path, figures: Sequence[str]) -> dict[str, str]:
    words = ("value", "constraint", "feasible", "cost", "return", "alpha", "threshold")
    leaves = [(k, v) for k, v in _flatten(summary) if any(w in k.lower() for w in words)][:14]
    text = "; ".join(f"{k} = {_fmt(v)}" for k, v in leaves) or "(no numbers found in its summary)"
    return {fig: text for fig in figures}


@dataclass(frozen=True)
class Recipe:
    name: str  # module safe_cce.figures.<name> (python -m recipes.<name>) and subfolder
    figures: tuple[str, ...]
    title: str
    claims: dict  # figure -> the paper's claim
    quick: tuple[str, ...] | None  # the recipe's quick argv (safe_cce.pipelines.presets.QUICK_ARGS)
    measure: Callable[..., dict] | None
    images: tuple[str, ...] = ()
    summary_file: str = "summary.json"


RECIPES: list[Recipe] = [
    Recipe("solve_benchmarks", ("Optima",), "Exact LP optima of the finite benchmarks",
           {"Optima": "(not in the paper) the exact constrained optimum that each learner should approach"},
           QUICK_ARGS["solve_benchmarks"], _measure_optima, (), "optima.json"),
    Recipe("chain_walk", ("Fig. 3",), "Chain walk, Off-Pol-CCE with ETD",
           {"Fig. 3": "alpha = 8: the initial policy is not safe; the agent quickly moves to safe policies and later "
                      "finds safe policies with a higher objective value."},
           QUICK_ARGS["chain_walk"], _measure_chain_walk, ("fig3_value_constraint.png",)),
    Recipe("threshold_mdp", ("Fig. 4", "Fig. 5", "Fig. 7"), "Threshold MDP: CCE with ETD, visits vs Q-learning, ETD vs PTD",
           {"Fig. 4": "alpha = 0, ETD, 50 CE iterations: the initial policy is safe with a low constraint value; G rises "
                      "as V improves; the policy after 50 updates is safe with a high objective value.",
            "Fig. 5": "over 4000 steps Q-learning (unconstrained) stays mostly in states 0-99 (high reward); Off-Pol-CCE "
                      "stays in states 100-199 (low cost). [The exact optimum, V = 50 at G = 0, mixes states 0-99 "
                      "and 300-399; the paper's policy gets V = 37.]",
            "Fig. 7": "the ETD vs PTD comparison of Fig. 6, repeated on the threshold MDP (the text says no more "
                      "than that)."},
           QUICK_ARGS["threshold_mdp"], _measure_threshold,
           ("fig4_value_constraint.png", "fig5_state_visits.png", "fig7_etd_vs_ptd.png")),
    Recipe("random_mdp", ("Fig. 6",), "Random MDP: ETD vs PTD inside Off-Pol-CCE",
           {"Fig. 6": "alpha = 0, 100 CE iterations, start state 0, cost-to-go minimised: with ETD a steady improvement "
                      "from a feasible initial policy; with PTD no significant change of the constraint value."},
           QUICK_ARGS["random_mdp"], _measure_random_mdp, ("fig6_etd_vs_ptd.png",)),
    Recipe("random_mdp_comparison", ("Fig. 8",), "Random MDP: CAC vs Off-Pol-CCE vs value iteration",
           {"Fig. 8": "cost-to-go over 100 steps, 50 paths: CAC and Off-Pol-CCE are comparable (value iteration, MDPT, "
                      "is optimal); their G (alpha = 100) lies midway between MDPT_MinConstr and MDPT_MaxConstr."},
           QUICK_ARGS["random_mdp_comparison"], _measure_random_mdp_comparison, ("fig8a_cost_to_go.png", "fig8b_constraint_return.png")),
    Recipe("vehicle", ("Fig. 9",), "Straight-path vehicle: CAC vs Off-Pol-CCE",
           {"Fig. 9": "alpha = 1, gamma = 0.9, 10 Monte Carlo runs of 400 steps, 1e6 learning iterations each: "
                      "Off-Pol-CCE learns better safe policies than CAC (higher V and lower G)."},
           QUICK_ARGS["vehicle"], _measure_vehicle, ("fig9_value_constraint.png", "fig9_trajectories.png")),
]


def run_recipe(recipe: Recipe, sub: Path, quick: bool) -> tuple[str, Any, str]:
    """Run one recipe; returns (status, summary, detail)."""
    module_name = f"safe_cce.figures.{recipe.name}"
    try:
        found = importlib.util.find_spec(module_name) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        return "missing", None, f"module {module_name} does not exist yet"
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # noqa: BLE001 - a broken recipe must not stop the others
        return "failed", None, f"import error: {type(err).__name__}: {err}"
    if not hasattr(module, "main"):
        return "failed", None, f"{module_name} has no main(argv)"
    argv = ["--out", str(sub)]
    if quick:
        argv += list(recipe.quick or ())
    try:
        summary = module.main(argv)
    except SystemExit as err:
        if err.code == 130:
            raise KeyboardInterrupt from err
        if err.code in (0, None):
            summary = None
        else:
            return "failed", None, f"exited with status {err.code} (argv {argv})"
    except KeyboardInterrupt:
        raise
    except Exception as err:  # noqa: BLE001
        last = traceback.format_exception_only(type(err), err)[-1].strip()
        return "failed", None, last
    if not isinstance(summary, dict):
        path = sub / recipe.summary_file
        summary = json.loads(path.read_text()) if path.is_file() else None
    return "ok", summary, ""


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def recipe_names() -> list[str]:
    return [r.name for r in RECIPES]


def _run_recipe_in_worker(name: str, sub: str, quick: bool) -> tuple[str, Any, str, float]:
    """:func:`run_recipe` in a worker process: one torch thread, the recipe's output in ``sub/recipe.log``."""
    import contextlib

    import torch

    torch.set_num_threads(1)
    recipe = next(r for r in RECIPES if r.name == name)
    Path(sub).mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(Path(sub) / "recipe.log", "w") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        status, summary, detail = run_recipe(recipe, Path(sub), quick)
    return status, summary, detail, time.perf_counter() - start


# the longest recipes first, so that parallel workers finish together
_LONGEST_FIRST = ("random_mdp", "vehicle", "random_mdp_comparison", "threshold_mdp", "chain_walk")


def _parallel_runs(todo: list[Recipe], out: Path, quick: bool, jobs: int, log: Callable[[str], None]):
    """Yield ``(recipe, status, summary, detail, seconds)`` as the recipes finish in ``jobs`` processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    order = sorted(todo, key=lambda r: _LONGEST_FIRST.index(r.name) if r.name in _LONGEST_FIRST else len(_LONGEST_FIRST))
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {}
        for recipe in order:
            log(f"[reproduce] {recipe.name} ({', '.join(recipe.figures)}) -> {out / recipe.name} "
                f"(log: {out / recipe.name / 'recipe.log'})")
            futures[pool.submit(_run_recipe_in_worker, recipe.name, str(out / recipe.name), quick)] = recipe
        try:
            for future in as_completed(futures):
                recipe = futures[future]
                try:
                    status, summary, detail, seconds = future.result()
                except Exception as err:  # noqa: BLE001 - a worker that died must not stop the others
                    status, summary, detail, seconds = "failed", None, f"worker error: {type(err).__name__}: {err}", 0.0
                yield recipe, status, summary, detail, seconds
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def reproduce(out: str | Path, *, quick: bool = False, only: Sequence[str] | None = None,
              log: Callable[[str], None] | None = None, jobs: int = 1) -> dict:
    """Run the recipes (all, or ``only``) into ``out/<recipe>/`` and write ``report.md``.

    Args:
        out: output folder.
        quick: each recipe's smoke-test arguments instead of its defaults.
        only: recipe names to run (default: all of :data:`RECIPES`).
        log: called with one progress line per event (the CLI prints them).
        jobs: recipes run at once, each in its own process with one torch thread and its output
            in ``out/<recipe>/recipe.log`` (1: one after another in this process). The numbers
            do not depend on it: every recipe is seeded and single-threaded either way.

    Returns:
        ``{"report": path, "recipes": {name: {"status", "detail", "seconds", "measured"}},
        "failed": [names not ok]}``; ``report.md`` is rewritten after each recipe, so an
        interrupted run keeps what finished.

    Raises:
        ValueError: an unknown name in ``only``.
    """
    log = log or (lambda line: None)
    out = Path(out)
    names = recipe_names()
    only = list(only or names)
    unknown = [n for n in only if n not in names]
    if unknown:
        raise ValueError(f"--only: unknown recipe(s) {unknown}; choose from {names}.")
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive int; got {jobs!r}.")
    todo = [r for r in RECIPES if r.name in only]
    results = []
    start_all = time.perf_counter()

    def serial():
        for recipe in todo:
            log(f"[reproduce] {recipe.name} ({', '.join(recipe.figures)}) -> {out / recipe.name}")
            start = time.perf_counter()
            status, summary, detail = run_recipe(recipe, out / recipe.name, quick)
            yield recipe, status, summary, detail, time.perf_counter() - start

    runs = serial() if jobs == 1 or len(todo) < 2 else _parallel_runs(todo, out, quick, min(jobs, len(todo)), log)
    try:
        for recipe, status, summary, detail, seconds in runs:
            sub = out / recipe.name
            measured: dict[str, str] = {}
            if status == "ok":
                try:
                    if recipe.measure is not None and summary is not None:
                        measured = recipe.measure(summary, sub)
                    else:
                        measured = _measure_generic(summary or {}, sub, recipe.figures)
                except Exception as err:  # noqa: BLE001 - a summary of another shape: fall back
                    measured = _measure_generic(summary or {}, sub, recipe.figures)
                    detail = f"summary not in the expected shape ({type(err).__name__}: {err})"
            results.append({"recipe": recipe, "status": status, "detail": detail, "seconds": seconds,
                            "measured": measured})
            results.sort(key=lambda r: RECIPES.index(r["recipe"]))  # the report keeps the registry's order
            log(f"[reproduce] {recipe.name}: {status}{' - ' + detail if detail else ''} ({seconds:.1f} s)")
            write_report(out, results, quick=quick, seconds=time.perf_counter() - start_all)  # so far
    finally:
        report = write_report(out, results, quick=quick, seconds=time.perf_counter() - start_all)
    brief = {r["recipe"].name: {"status": r["status"], "detail": r["detail"], "seconds": r["seconds"],
                                "measured": r["measured"]} for r in results}
    failed = [name for name, r in brief.items() if r["status"] != "ok"]
    (out / "reproduce.json").write_text(json.dumps({"quick": quick, "recipes": brief, "failed": failed}, indent=2))
    return {"report": str(report), "recipes": brief, "failed": failed}


def write_report(out: Path, results: list[dict], *, quick: bool, seconds: float) -> Path:
    lines = ["# safe_cce: the paper's figures, reproduced", ""]
    lines.append(f"Written by `safe-cce reproduce{' --quick' if quick else ''}` on {time.strftime('%Y-%m-%d %H:%M')} "
                 f"in {seconds:.0f} s. Each figure's recipe ran into its subfolder (`<recipe>/`), which holds its "
                 "metrics.csv, summary.json, final_policy.pt and figures.")
    if quick:
        lines += ["", "> **Quick settings** (a few CE iterations on tiny datasets): a smoke test of the pipeline. "
                      "These numbers are *not* comparable with the paper's; run without `--quick` for that."]
    lines += ["", "| Figure | Paper's claim | Our measurement | Status |", "|---|---|---|---|"]
    for r in results:
        rec = r["recipe"]
        status = r["status"] + (f": {r['detail']}" if r["detail"] else "") + f" ({r['seconds']:.0f} s)"
        for fig in rec.figures:
            lines.append(f"| {fig} | {_md_cell(rec.claims.get(fig, ''))} | {_md_cell(r['measured'].get(fig, '-'))} | "
                         f"{_md_cell(status)} |")
    for r in results:
        rec = r["recipe"]
        lines += ["", f"## {', '.join(rec.figures)}: {rec.title}", "",
                  f"Recipe `python -m recipes.{rec.name}`, outputs in `{rec.name}/`. Status: **{r['status']}**"
                  + (f" ({r['detail']})" if r["detail"] else "") + "."]
        for fig in rec.figures:
            lines += ["", f"- **{fig}, paper:** {rec.claims.get(fig, '')}",
                      f"- **{fig}, measured:** {r['measured'].get(fig, '-')}"]
        images = list(rec.images) or sorted(p.name for p in (out / rec.name).glob("*.png"))
        for img in images:
            if (out / rec.name / img).is_file():
                lines += ["", f"![{img}]({rec.name}/{img})"]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


