"""Matplotlib figures of the experiments, built as `Figure` objects (no pyplot state, no display needed)."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

_STYLE = {
    "admit_safe": ("tab:green", "-"),
    "reject_safe": ("tab:orange", "--"),
    "admit_unsafe": ("tab:red", "-"),
    "reject_unsafe": ("tab:blue", "--"),
}


def confusion_curves(
    frame: pd.DataFrame, title: str, label: str = "next", reference: float | None = None
) -> Figure:
    """Figure 4.6: per-class admit/reject ratios of the fixed pair set over exploration episodes; ``reference``
    is the share of safe pairs the oracle model admits (the ceiling for admit_safe), drawn dotted. ``label`` is
    the metric prefix: "next" (next state safe, figure 4.5) or "cbc" (true CBC > ζ)."""
    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    ax = fig.subplots()
    if reference is not None:
        ax.axhline(100 * reference, color="tab:green", ls=":", lw=1.2, label="admit_safe, oracle model")
    for cls, (color, style) in _STYLE.items():
        ax.plot(
            frame["episode"], 100 * frame[f"{label}/ratio/{cls}"], style, color=color, marker="o", label=cls
        )
    ax.set_xlabel("episode (GP refit after each)")
    ax.set_ylabel(f"share of its class, {'next-state' if label == 'next' else 'oracle'} label [%]")
    ax.set_ylim(-3, 103)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    ax.grid(alpha=0.3)
    return fig


def sweep_bars(table: pd.DataFrame, swept: str, title: str) -> Figure:
    """Tables 4.3/4.4 as grouped bars: ours (solid) beside the thesis (hatched), percent of all pairs."""
    classes = list(_STYLE)
    values = table[swept].to_numpy()
    fig = Figure(figsize=(3.2 * len(values), 3.6), layout="constrained")
    axes = fig.subplots(1, len(values), sharey=True)
    axes = np.atleast_1d(axes)
    x = np.arange(len(classes))
    for ax, (_, row) in zip(axes, table.iterrows(), strict=True):
        ours = [row[f"{c} (ours)"] for c in classes]
        thesis = [row[f"{c} (thesis)"] for c in classes]
        colors = [_STYLE[c][0] for c in classes]
        ax.bar(x - 0.2, ours, 0.4, color=colors, label="ours")
        ax.bar(x + 0.2, thesis, 0.4, color=colors, alpha=0.35, hatch="//", label="thesis")
        ax.set_xticks(x, [c.replace("_", "\n") for c in classes], fontsize="small")
        ax.set_title(f"{swept} = {row[swept]:g}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("share of all pairs [%]")
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    return fig


def pair_outcomes(
    X: np.ndarray,
    admit: np.ndarray,
    safe: np.ndarray,
    h: np.ndarray,
    grid: tuple[np.ndarray, np.ndarray],
    title: str,
) -> Figure:
    """The verification set in the state plane, each pair coloured by its outcome (figure 4.5), with the unsafe
    region {h < 0} shaded. ``h`` is the barrier on the meshgrid ``grid`` (two (g1, g2) arrays)."""
    fig = Figure(figsize=(6.4, 4.4), layout="constrained")
    ax = fig.subplots()
    ax.contourf(*grid, h, levels=[-np.inf, 0.0], colors=["tab:red"], alpha=0.15)
    ax.contour(*grid, h, levels=[0.0], colors=["tab:red"], linewidths=1.0)
    outcome = {
        "admit_safe": admit & safe,
        "reject_safe": ~admit & safe,
        "admit_unsafe": admit & ~safe,
        "reject_unsafe": ~admit & ~safe,
    }
    for cls, mask in outcome.items():
        color, _ = _STYLE[cls]
        marker = "o" if cls.startswith("admit") else "x"
        ax.scatter(
            X[mask, 0], X[mask, 1], s=12, color=color, marker=marker, label=f"{cls} ({int(mask.sum())})"
        )
    ax.set_xlabel("x1 (position)")
    ax.set_ylabel("x2 (velocity)")
    ax.set_title(title)
    ax.legend(fontsize="small", loc="best")
    ax.grid(alpha=0.3)
    return fig
