"""Figures in the paper's style, written to PNG files (matplotlib, no display needed)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

__all__ = ["plot_curves", "plot_visits", "plot_trajectories", "value_constraint_panels"]


def value_constraint_panels(runs: Mapping[str, Sequence[Mapping]], alpha: float, lp_value: float,
                            exact_only: bool = False) -> list[dict]:
    """The two panels of a training run for :func:`plot_curves`: V and G of the mean policy per iteration.

    Args:
        runs: name -> metrics rows (``iteration``, ``exact_value``, ``exact_constraint_0``, and
            ``estimated_*`` unless ``exact_only``).
        alpha: the threshold line of the G panel; lp_value: the optimum line of the V panel.
    """
    value, constraint, x, xs = {}, {}, [], {}
    for name, rows in runs.items():
        run_x = [r["iteration"] for r in rows]
        x = run_x if len(run_x) > len(x) else x
        kinds = ("exact",) if exact_only else ("exact", "estimated")
        for kind in kinds:
            xs[f"{name} ({kind})"] = run_x  # runs of different lengths (e.g. Fig. 6's 200 vs 100 iterations)
        value[f"{name} (exact)"] = [r["exact_value"] for r in rows]
        constraint[f"{name} (exact)"] = [r["exact_constraint_0"] for r in rows]
        if not exact_only:
            value[f"{name} (estimated)"] = [r["estimated_value"] for r in rows]
            constraint[f"{name} (estimated)"] = [r["estimated_constraint_0"] for r in rows]
    return [
        {"ylabel": "V^beta of the mean policy", "curves": value, "hlines": {"LP optimum": lp_value}, "x": x, "xs": xs},
        {"ylabel": "G^beta of the mean policy", "curves": constraint, "hlines": {"threshold alpha": alpha}, "x": x,
         "xs": xs},
    ]


def plot_curves(
    path: str | Path,
    panels: Sequence[Mapping],
    *,
    xlabel: str = "CE iteration",
    title: str | None = None,
    styles: Mapping[str, Mapping] | None = None,
    legend: str = "inside",
) -> Path:
    """One row of panels, each with named curves and optional horizontal reference lines.

    Shaded bands are drawn under every line, so a curve inside another's band stays visible.

    Args:
        path: PNG file to write.
        panels: each a mapping with ``"ylabel"``, ``"curves"`` (name -> y values, or
            name -> (y, band) with band the half-width of a shaded region) and optionally
            ``"hlines"`` (name -> y), ``"x"`` (shared x values), ``"xs"`` (name -> x values
            of that curve), ``"logx"`` (a log-scaled x axis), ``"ylim"`` (``(low, high)``) and ``"markers"``
            (a marker on every point; always for a curve of one point).
        xlabel: x-axis label.
        title: figure title.
        styles: optional name -> matplotlib line keywords (``color``, ``linestyle``, ...) of a curve.
        legend: ``"inside"`` (a legend in each panel, default) or ``"below"`` (one legend under
            the panels, so that it covers no curve or reference line).

    Returns:
        the written path.
    """
    if legend not in ("inside", "below"):
        raise ValueError(f"legend must be 'inside' or 'below', got {legend!r}.")
    styles = styles or {}
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), squeeze=False)
    handles: dict = {}
    for ax, panel in zip(axes[0], panels):
        xs = np.asarray(panel.get("x", []), dtype=float)
        if xs.size == 0 or np.all(xs == np.round(xs)):  # iterations and steps: no fractional ticks
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        for name, ys in panel["curves"].items():
            band = None
            if isinstance(ys, tuple):
                ys, band = ys
            ys = np.asarray(ys, dtype=float)
            x = np.asarray(panel.get("xs", {}).get(name, panel.get("x", np.arange(len(ys)))), dtype=float)
            # a line of one point draws nothing without its marker
            marked = len(ys) == 1 or (len(ys) <= 30 and ("xs" in panel or panel.get("markers")))
            (line,) = ax.plot(x, ys, label=name, **{"marker": "o" if marked else None, "zorder": 3,
                                                    **styles.get(name, {})})
            handles.setdefault(name, line)
            if band is not None:
                band = np.asarray(band, dtype=float)
                ax.fill_between(x, ys - band, ys + band, color=line.get_color(), alpha=0.15, linewidth=0, zorder=1)
        for i, (name, y) in enumerate(panel.get("hlines", {}).items()):
            handles.setdefault(name, ax.axhline(y, linestyle="--", color=f"C{(i + 5) % 10}", label=name, zorder=2))
        if panel.get("logx"):
            ax.set_xscale("log")
        if panel.get("ylim") is not None:
            ax.set_ylim(*panel["ylim"])
        ax.set_xlabel(xlabel)
        ax.set_ylabel(panel["ylabel"])
        ax.grid(alpha=0.3)
        if legend == "inside":
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    if legend == "below":
        fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(4, len(handles)), fontsize=8,
                   frameon=False)
        rows = -(-len(handles) // min(4, len(handles)))
        fig.tight_layout(rect=(0, 0.06 * rows + 0.02, 1, 1))
    else:
        fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _finish(fig, ax, path, title) -> Path:
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_visits(
    path: str | Path,
    proportions: Mapping[str, np.ndarray],
    *,
    title: str | None = None,
    state_label: Callable[[int], str] | None = None,
    min_share: float = 0.005,
    max_states: int = 24,
) -> Path:
    """Grouped bars of state-visit proportions for several policies (the paper's Fig. 5).

    Only states that some policy visits at least ``min_share`` of the time get a bar (each
    labelled with its share); the rest are pooled into one "other states" bar. With more than
    ``max_states`` such states the proportions are drawn as step curves over all states.

    Args:
        path: PNG file to write.
        proportions: policy name -> visit proportions ``[S]``.
        title: figure title.
        state_label: state index -> tick label (default ``"state s"``).
    """
    props = {name: np.asarray(p, dtype=float) for name, p in proportions.items()}
    S = len(next(iter(props.values())))
    shown = sorted({int(s) for p in props.values() for s in np.flatnonzero(p >= min_share)})
    label = state_label or (lambda s: f"state {s}")
    if len(shown) > max_states:
        fig, ax = plt.subplots(figsize=(9, 3.8))
        for name, p in props.items():
            ax.step(np.arange(S), p, where="mid", label=name)
        ax.set_xlabel("state")
        ax.set_ylabel("proportion of visits")
        return _finish(fig, ax, path, title)
    rest = {name: 1.0 - float(p[shown].sum()) for name, p in props.items()}
    with_rest = any(r >= min_share for r in rest.values())
    ticks = [label(s) for s in shown] + (["other states"] if with_rest else [])
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(ticks) + 2), 4.2))
    n, width = len(props), 0.8 / len(props)
    for i, (name, p) in enumerate(props.items()):
        heights = [float(p[s]) for s in shown] + ([rest[name]] if with_rest else [])
        pos = np.arange(len(ticks)) + (i - (n - 1) / 2) * width
        bars = ax.bar(pos, heights, width=width, label=name)
        ax.bar_label(bars, labels=[f"{h:.0%}" if h >= min_share else "" for h in heights], fontsize=8, padding=2)
    ax.set_xticks(np.arange(len(ticks)), ticks, fontsize=8)
    ax.set_ylim(0, 1.08 * max(1e-9, max(max(float(p[shown].max()) if shown else 0, rest[k]) for k, p in props.items())) + 0.05)
    ax.set_ylabel("proportion of visits")
    return _finish(fig, ax, path, title)


def plot_trajectories(path: str | Path, paths: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]], *,
                      title: str | None = None) -> Path:
    """y over x for a few runs of each policy (vehicle benchmark), with the target line y = 0."""
    fig, ax = plt.subplots(figsize=(8, 3.8))
    for i, (name, runs) in enumerate(paths.items()):
        for j, (x, y) in enumerate(runs):
            ax.plot(x, y, color=f"C{i}", alpha=0.7, label=name if j == 0 else None)
    ax.axhline(0.0, color="k", linestyle="--", linewidth=1, label="target y = 0")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return _finish(fig, ax, path, title)
