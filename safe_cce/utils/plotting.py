"""Figures in the paper's style, written to PNG files (matplotlib, no display needed)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

__all__ = ["plot_curves", "plot_visits", "plot_trajectories", "value_constraint_panels", "METHOD_COLOURS",
           "method_colour", "method_style"]


# one colour per method in every figure (Figs. 3, 4, 6, 7, 8, train cce): the curve's method is found
# in its name (see method_colour); the tab10 colours, so an unknown method still gets a distinct one
METHOD_COLOURS: dict[str, str] = {
    "tabular": "#1f77b4", "tabular-td0": "#17becf", "etd-lstd": "#2ca02c", "etd": "#bcbd22", "ptd-lstd": "#ff7f0e",
    "ptd": "#8c564b", "exact": "#7f7f7f", "cac": "#d62728", "empirical-lp": "#9467bd", "q-learning": "#e377c2",
}
# line style marks what a curve measures: the exact value solid, the estimate dashed with markers on top
KIND_STYLES: dict[str, dict] = {
    "exact": {"linestyle": "-", "linewidth": 3.0, "alpha": 0.5, "marker": None, "zorder": 3},
    "estimated": {"linestyle": "--", "linewidth": 1.3, "marker": "x", "markersize": 5, "zorder": 4},
}


def method_colour(name: str) -> str | None:
    """The colour of the method a curve name names (``"ETD-LSTD-OffPol-CCE (exact)"`` -> ETD-LSTD's).

    The longest method name found in ``name`` (case-insensitive, ``_`` read as ``-``) wins, so
    ``etd-lstd`` is not taken for ``etd``; None when no method is named.

    Examples:
        >>> method_colour("ETD-LSTD-OffPol-CCE (estimated)") == METHOD_COLOURS["etd-lstd"]
        True
        >>> method_colour("ETD-OffPol-CCE") == METHOD_COLOURS["etd"], method_colour("something else")
        (True, None)
    """
    text = name.lower().replace("_", "-")
    found = [m for m in METHOD_COLOURS if m in text and _whole(text, m)]
    return METHOD_COLOURS[max(found, key=len)] if found else None


def _whole(text: str, word: str) -> bool:
    """``word`` occurs in ``text`` not as a part of a longer word (``ptd`` is not in ``mdpt``)."""
    i = text.find(word)
    while i >= 0:
        before = text[i - 1] if i > 0 else " "
        after = text[i + len(word)] if i + len(word) < len(text) else " "
        if not before.isalnum() and not after.isalnum():
            return True
        i = text.find(word, i + 1)
    return False


def method_style(name: str, kind: str | None = None) -> dict:
    """Matplotlib line keywords of a curve: its method's colour and, for ``kind``, the exact/estimated style."""
    style = dict(KIND_STYLES.get(kind, {}))
    colour = method_colour(name)
    if colour is not None:
        style["color"] = colour
    return style


def value_constraint_panels(runs: Mapping[str, Sequence[Mapping]], alpha: float, lp_value: float,
                            exact_only: bool = False, selection: Mapping[str, float] | None = None) -> list[dict]:
    """The two panels of a training run for :func:`plot_curves`: V and G of the mean policy per iteration.

    Colour marks the method (:func:`method_colour`), line style what is drawn: the exact value
    solid, the estimate dashed with markers over it, so a run whose estimate equals its exact
    value still shows both lines.

    Args:
        runs: name -> metrics rows (``iteration``, ``exact_value``, ``exact_constraint_0``, and
            ``estimated_*`` unless ``exact_only``).
        alpha: the threshold line of the G panel; lp_value: the optimum line of the V panel.
        selection: run name -> the level its search selected against (``alpha - margin``), drawn
            in the run's colour on the G panel where it differs from alpha.
    """
    value, constraint, x, xs, styles = {}, {}, [], {}, {}
    unnamed = iter(_RUN_COLOURS)
    for name, rows in runs.items():
        run_x = [r["iteration"] for r in rows]
        x = run_x if len(run_x) > len(x) else x
        kinds = ("exact",) if exact_only else ("exact", "estimated")
        colour = method_colour(name) or next(unnamed, None)  # a run's exact and estimated lines share one colour
        for kind in kinds:
            xs[f"{name} ({kind})"] = run_x  # runs of different lengths (e.g. Fig. 6's 200 vs 100 iterations)
            styles[f"{name} ({kind})"] = {**KIND_STYLES[kind], **({"color": colour} if colour else {})}
        value[f"{name} (exact)"] = [r["exact_value"] for r in rows]
        constraint[f"{name} (exact)"] = [r["exact_constraint_0"] for r in rows]
        if not exact_only:
            value[f"{name} (estimated)"] = [r["estimated_value"] for r in rows]
            constraint[f"{name} (estimated)"] = [r["estimated_constraint_0"] for r in rows]
    g_lines: dict = {"threshold alpha": alpha}
    levels: dict[float, list[str]] = {}  # runs selecting at one level share one line (none hides another)
    for name, level in (selection or {}).items():
        if abs(level - alpha) > 1e-12:
            levels.setdefault(float(level), []).append(name)
    for level, names in levels.items():
        colour = (method_colour(names[0]) or "k") if len(names) == 1 else "0.25"
        g_lines[f"{', '.join(names)} select{'s' if len(names) == 1 else ''} at alpha - margin = {level:g}"] = (
            level, {"color": colour, "linestyle": "-.", "linewidth": 1.2})
    return [
        {"ylabel": "V^beta of the mean policy", "curves": value, "hlines": {"LP optimum": lp_value}, "x": x, "xs": xs,
         "styles": styles},
        {"ylabel": "G^beta of the mean policy", "curves": constraint, "hlines": g_lines, "x": x, "xs": xs,
         "styles": styles},
    ]


# runs whose name names no method: colours that no method has
_RUN_COLOURS = ("#393b79", "#000000", "#8c6d31", "#6b6ecf", "#7b4173", "#3b6e6e")
# reference lines without a style of their own: black and grey, so that no method's colour is taken
_HLINE_STYLES = ({"color": "k", "linestyle": "--", "linewidth": 1.0}, {"color": "0.45", "linestyle": ":", "linewidth": 1.4})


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
            ``"hlines"`` (name -> y, or name -> (y, line keywords)), ``"x"`` (shared x values),
            ``"xs"`` (name -> x values of that curve), ``"styles"`` (name -> line keywords, over
            ``styles``), ``"logx"`` (a log-scaled x axis), ``"ylim"`` (``(low, high)``) and ``"markers"``
            (a marker on every point; always for a curve of one point).
        xlabel: x-axis label.
        title: figure title.
        styles: optional name -> matplotlib line keywords (``color``, ``linestyle``, ...) of a curve;
            a curve that names a method (:func:`method_colour`) and has no ``color`` gets the method's,
            any other one a colour that no method has (the same in every panel).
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
    plain: dict = {}
    others: dict = {}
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
            style = {"marker": "o" if marked else None, "zorder": 3,
                     **styles.get(name, {}), **panel.get("styles", {}).get(name, {})}
            if "color" not in style:  # a method has one colour in every figure; other curves get none of those
                style["color"] = method_colour(name) or others.setdefault(name, _RUN_COLOURS[len(others) % len(_RUN_COLOURS)])
            (line,) = ax.plot(x, ys, label=name, **style)
            handles.setdefault(name, line)
            if band is not None:
                band = np.asarray(band, dtype=float)
                ax.fill_between(x, ys - band, ys + band, color=line.get_color(), alpha=0.15, linewidth=0, zorder=1)
        for name, y in panel.get("hlines", {}).items():
            if isinstance(y, tuple):
                y, style = y
            else:  # one style per reference line of the figure, so the shared legend tells them apart
                style = plain.setdefault(name, _HLINE_STYLES[len(plain) % len(_HLINE_STYLES)])
            handles.setdefault(name, ax.axhline(y, label=name, zorder=2, **style))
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
    always: Sequence[int] = (),
) -> Path:
    """Grouped bars of state-visit proportions for several policies (the paper's Fig. 5).

    Only states that some policy visits at least ``min_share`` of the time get a bar (each
    labelled with its share); the rest are pooled into one "other states" bar. With more than
    ``max_states`` such states the proportions are drawn as step curves over all states.

    Args:
        path: PNG file to write.
        proportions: policy name -> visit proportions ``[S]`` (a name that names a method gets its colour).
        title: figure title.
        state_label: state index -> tick label (default ``"state s"``).
        always: states that get a bar even where no policy reaches ``min_share`` (e.g. every
            state reachable from the start, so that a policy's 0% is visible, not dropped).
    """
    props = {name: np.asarray(p, dtype=float) for name, p in proportions.items()}
    S = len(next(iter(props.values())))
    shown = sorted({int(s) for p in props.values() for s in np.flatnonzero(p >= min_share)} | {int(s) for s in always})
    label = state_label or (lambda s: f"state {s}")
    if len(shown) > max_states:
        fig, ax = plt.subplots(figsize=(9, 3.8))
        for name, p in props.items():
            ax.step(np.arange(S), p, where="mid", label=name, color=method_colour(name))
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
        bars = ax.bar(pos, heights, width=width, label=name, color=method_colour(name))
        ax.bar_label(bars, labels=[f"{h:.0%}" if h >= min_share or s in always else ""
                                   for h, s in zip(heights, shown + [None])], fontsize=8, padding=2)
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
