"""A sweep's results over seeds: ``trials.csv``, ``results.csv``, ``results.md`` and one PNG per benchmark.

- ``trials.csv``: one row per trial (each seed): status, error, exact V, V/V*, G, feasible, times.
- ``results.csv`` / ``results.md``: one row per benchmark x method x threshold (x grid values):
  the mean, std (over seeds, ddof 1) and worst seed of exact V/V* and G, the mean +- std of V and
  of the wall time, the fraction of seeds whose final policy is feasible, and the failed seeds.
- ``<benchmark>_vs_threshold.png``: V/V* and G against the threshold, one line per method.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from safe_cce.trainers.runloop import write_rows_csv

__all__ = ["summarize", "write_results"]

_ROW_KEYS = {"benchmark", "method", "threshold", "seeds", "failed", "failed_seeds", "V_mean", "V_std", "ratio_mean",
             "ratio_std", "ratio_worst", "G_mean", "G_std", "G_worst", "feasible_fraction", "wall_mean", "wall_std",
             "trial_seconds_mean", "lp_value"}


def _threshold(record: dict) -> float | None:
    """The first constraint's alpha: from the run's summary, else the trial's own setting."""
    alpha = record.get("alpha") or record.get("threshold")
    return None if not alpha else float(alpha[0])


def _extra(record: dict) -> tuple:
    """The trial's values of the grid's extra axes."""
    return tuple((k, record[k]) for k in record.get("grid", ()))


def _stats(xs: Sequence[float], worst) -> tuple[float, float, float]:
    a = np.asarray([x for x in xs if x is not None], dtype=float)
    if a.size == 0:
        return math.nan, math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else math.nan, float(worst(a))


def summarize(records: Sequence[dict]) -> list[dict]:
    """One row per benchmark x method x threshold x grid values, over the seeds that finished.

    Examples:
        >>> recs = [{"benchmark": "b", "method": "m", "seed": s, "status": "done", "value": v, "ratio": v / 2,
        ...          "constraint": [g], "feasible": g <= 1, "wall_seconds": 1.0, "alpha": [1.0], "lp_value": 2.0}
        ...         for s, v, g in [(0, 1.0, 0.5), (1, 2.0, 1.5)]]
        >>> row = summarize(recs)[0]
        >>> row["seeds"], row["ratio_mean"], row["ratio_worst"], row["G_worst"], row["feasible_fraction"]
        (2, 0.75, 0.5, 1.5, 0.5)
    """
    groups: dict[tuple, list[dict]] = {}
    for r in records:  # grid values may be lists: grouped by their JSON
        key = (r["benchmark"], r["method"], _threshold(r), json.dumps(_extra(r), default=str))
        groups.setdefault(key, []).append(r)
    rows = []
    for (benchmark, method, alpha, _), rs in groups.items():
        extra = _extra(rs[0])
        ok = [r for r in rs if r["status"] != "failed"]
        row = {"benchmark": benchmark, "method": method, "threshold": alpha, **dict(extra),
               "seeds": len(ok), "failed": len(rs) - len(ok),
               "failed_seeds": " ".join(str(r["seed"]) for r in rs if r["status"] == "failed")}
        v = _stats([r["value"] for r in ok], np.min)
        ratio = _stats([r["ratio"] for r in ok], np.min)
        g = _stats([r["constraint"][0] for r in ok], np.max)
        wall = _stats([r.get("wall_seconds") for r in ok], np.max)
        trial = _stats([r.get("seconds") for r in ok], np.max)
        row.update(V_mean=v[0], V_std=v[1], ratio_mean=ratio[0], ratio_std=ratio[1], ratio_worst=ratio[2],
                   G_mean=g[0], G_std=g[1], G_worst=g[2],
                   feasible_fraction=sum(bool(r["feasible"]) for r in ok) / len(ok) if ok else math.nan,
                   wall_mean=wall[0], wall_std=wall[1], trial_seconds_mean=trial[0],
                   lp_value=ok[0]["lp_value"] if ok else math.nan)
        rows.append(row)
    return rows


def _pm(mean: float, std: float) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.4g}" if math.isnan(std) else f"{mean:.4g} +- {std:.2g}"


def _markdown(rows: list[dict], records: Sequence[dict]) -> str:
    extra = list(dict.fromkeys(k for r in rows for k in r if k not in _ROW_KEYS))
    lines = ["# Sweep results over seeds", "",
             "Mean +- std over the seeds that finished (worst seed in brackets). V/V*: V / V* for a maximised V, "
             "(V_worst - V) / (V_worst - V*) for a minimised cost-to-go (V_worst: the largest cost-to-go of any "
             "policy); 1 is the constrained optimum. G: the first constraint, alpha its threshold. train s: the "
             "training loop (the summary's wall_seconds); trial s: the whole trial (data, set-up, LP), mean.", ""]
    head = ["benchmark", "method", "alpha", *extra, "seeds", "V", "V*", "V/V*", "G", "feasible", "train s", "trial s"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        seeds = f"{r['seeds']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        cells = [r["benchmark"], r["method"], "default" if r["threshold"] is None else f"{r['threshold']:g}",
                 *(str(r.get(k, "")) for k in extra), seeds, _pm(r["V_mean"], r["V_std"]), _pm(r["lp_value"], math.nan),
                 _pm(r["ratio_mean"], r["ratio_std"]) + ("" if math.isnan(r["ratio_worst"]) else f" [{r['ratio_worst']:.3g}]"),
                 _pm(r["G_mean"], r["G_std"]) + ("" if math.isnan(r["G_worst"]) else f" [{r['G_worst']:.3g}]"),
                 "-" if math.isnan(r["feasible_fraction"]) else f"{r['feasible_fraction']:.0%}",
                 _pm(r["wall_mean"], r["wall_std"]), _pm(r["trial_seconds_mean"], math.nan)]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in records if r["status"] == "failed"]
    if failed:
        lines += ["", "## Failed trials", "", "The traceback is in each trial folder's error.txt; running the sweep "
                  "again retries them.", ""]
        lines += [f"- `{r['key']}`: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def _plot(rows: list[dict], out: Path) -> list[Path]:
    from safe_cce.utils.plotting import plot_curves

    paths = []
    for benchmark in dict.fromkeys(r["benchmark"] for r in rows):
        # groups where every seed failed have no numbers to draw
        mine = [r for r in rows if r["benchmark"] == benchmark and r["threshold"] is not None and r["seeds"] > 0]
        xs = sorted({r["threshold"] for r in mine})
        if not xs:
            continue
        lines: dict[str, dict[float, dict]] = {}
        for r in mine:
            extra = ", ".join(f"{k}={r[k]}" for k in r if k not in _ROW_KEYS)
            lines.setdefault(r["method"] + (f" ({extra})" if extra else ""), {})[r["threshold"]] = r
        curves = {q: {name: ([pts[x][f"{q}_mean"] if x in pts else math.nan for x in xs],
                             [0.0 if x not in pts or math.isnan(pts[x][f"{q}_std"]) else pts[x][f"{q}_std"] for x in xs])
                      for name, pts in lines.items()} for q in ("ratio", "G")}
        curves["G"]["alpha (G = alpha)"] = (xs, [0.0] * len(xs))
        path = out / f"{benchmark}_vs_threshold.png"
        plot_curves(path, [{"ylabel": "V / V* (1: constrained optimum)", "curves": curves["ratio"], "x": xs,
                            "markers": True},
                           {"ylabel": "exact G", "curves": curves["G"], "x": xs, "markers": True}],
                    xlabel="threshold alpha", title=f"{benchmark}: mean +- std over seeds")
        paths.append(path)
    return paths


def write_results(records: Sequence[dict], out: str | Path) -> tuple[list[dict], dict]:
    """Write trials.csv, results.csv, results.md and the PNGs into ``out``; returns (rows, files)."""
    out = Path(out)
    flat = [{**{k: v for k, v in r.items() if k not in ("constraint", "alpha", "threshold")},
             "threshold": _threshold(r), "G": r["constraint"][0] if r.get("constraint") else None}
            for r in records]
    write_rows_csv(flat, out / "trials.csv")
    rows = summarize(records)
    write_rows_csv(rows, out / "results.csv")
    (out / "results.md").write_text(_markdown(rows, records))
    files = {"trials": out / "trials.csv", "results": out / "results.csv", "markdown": out / "results.md",
             "figures": _plot(rows, out)}
    return rows, files
