"""Figures in the paper's style, written to PNG files (matplotlib, no display needed)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_curves", "plot_visits", "plot_trajectories"]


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
            of that curve), ``"logx"`` (a log-scaled x axis) and ``"ylim"`` (``(low, high)``).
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
        for name, ys in panel["curves"].items():
            band = None
            if isinstance(ys, tuple):
                ys, band = ys
            ys = np.asarray(ys, dtype=float)
            x = np.asarray(panel.get("xs", {}).get(name, panel.get("x", np.arange(len(ys)))), dtype=float)
            (line,) = ax.plot(x, ys, label=name, marker="o" if "xs" in panel else None, zorder=3,
                              **styles.get(name, {}))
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


def plot_visits(path: str | Path, proportions: Mapping[str, np.ndarray], *, title: str | None = None) -> Path:
    """Bar chart of state-visit proportions for several policies (the paper's Fig. 5)."""
    fig, ax = plt.subplots(figsize=(9, 3.8))
    n = len(proportions)
    for i, (name, p) in enumerate(proportions.items()):
        p = np.asarray(p, dtype=float)
        ax.bar(np.arange(len(p)) + (i - (n - 1) / 2) * 0.8 / n, p, width=max(0.8 / n, 1.0), label=name, alpha=0.7)
    ax.set_xlabel("state")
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
