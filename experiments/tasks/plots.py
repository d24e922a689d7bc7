"""Matplotlib figures of the experiments, built as `Figure` objects (no pyplot state, no display needed).

Matplotlib loads with the first figure (`_figure`), not with this module: a run that draws nothing (every job
of a sweep; its parent draws) does not pay its import."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import torch

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _figure(**kwargs: Any) -> Figure:
    """A matplotlib Figure with these keyword arguments."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _integer_ticks(axis: Any) -> None:
    """Integer tick positions on a matplotlib axis (iterations, episodes)."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(integer=True))


_STYLE = {
    "admit_safe": ("tab:green", "-"),
    "reject_safe": ("tab:orange", "--"),
    "admit_unsafe": ("tab:red", "-"),
    "reject_unsafe": ("tab:blue", "--"),
}


def confusion_curves(
    frame: pd.DataFrame, title: str, reference: float | None = None, spread: pd.DataFrame | None = None
) -> Figure:
    """Figure 4.6: per-class admit/reject ratios of the fixed pair set over exploration episodes, by both labels:
    the next-state label h(x') ≥ 0 (thesis figure 4.5, left) and the oracle label, true CBC⁽ʳ⁾ > ζ (right),
    which is what the constraint claims. ``reference`` is the share of next-state-safe pairs the oracle model
    admits (the ceiling for admit_safe), drawn dotted. The columns of ``frame`` are ``episode`` and
    ``{next,cbc}/ratio/<class>``; ``spread`` (same columns: a standard deviation over seeds) shades ± spread."""
    fig = _figure(figsize=(11.0, 4.0), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, label, name in zip(
        axes, ("next", "cbc"), ("next-state label h(x') ≥ 0", "oracle label CBC > ζ"), strict=True
    ):
        if reference is not None and label == "next":
            ax.axhline(100 * reference, color="tab:green", ls=":", lw=1.2, label="admit_safe, oracle model")
        for cls, (color, style) in _STYLE.items():
            y = 100 * frame[f"{label}/ratio/{cls}"]
            ax.plot(frame["episode"], y, style, color=color, marker="o", label=cls)
            if spread is not None:
                band = 100 * spread[f"{label}/ratio/{cls}"]
                ax.fill_between(frame["episode"], y - band, y + band, color=color, alpha=0.12, lw=0)
        ax.set_xlabel("episode (GP refit after each)")
        ax.set_title(name, fontsize="medium")
        ax.set_ylim(-3, 103)
        _integer_ticks(ax.xaxis)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of its class [%]")
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle(title)
    return fig


def sweep_bars(table: pd.DataFrame, swept: str, title: str) -> Figure:
    """Tables 4.3/4.4 as grouped bars: ours (solid, ± sd over seeds where the table has ``(ours) sd`` columns)
    beside the thesis (hatched, where the table has ``(thesis)`` columns), percent of all pairs."""
    classes = list(_STYLE)
    values = table[swept].to_numpy()
    thesis = all(f"{c} (thesis)" in table for c in classes)
    fig = _figure(figsize=(3.2 * len(values), 3.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(values), sharey=True))
    x = np.arange(len(classes))
    width = 0.4 if thesis else 0.6
    for ax, (_, row) in zip(axes, table.iterrows(), strict=True):
        ours = [row[f"{c} (ours)"] for c in classes]
        err = [row.get(f"{c} (ours) sd", 0.0) for c in classes]
        colors = [_STYLE[c][0] for c in classes]
        ax.bar(x - (0.2 if thesis else 0.0), ours, width, yerr=err, capsize=3, color=colors, label="ours")
        if thesis:
            ax.bar(
                x + 0.2,
                [row[f"{c} (thesis)"] for c in classes],
                0.4,
                color=colors,
                alpha=0.35,
                hatch="//",
                label="thesis",
            )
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
    axis_labels: tuple[str, str] = ("x1", "x2"),
) -> Figure:
    """The verification set in the state plane, each pair coloured by its outcome (figure 4.5), with the unsafe
    region {h < 0} shaded. ``h`` is the barrier on the meshgrid ``grid`` (two (g1, g2) arrays)."""
    fig = _figure(figsize=(6.4, 4.4), layout="constrained")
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
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    ax.set_title(title)
    ax.legend(fontsize="small", loc="best")
    ax.grid(alpha=0.3)
    return fig


def return_curves(curves: dict[str, list[pd.DataFrame]], metric: str, title: str) -> Figure:
    """Figures 4.7/4.9/4.11/4.13/4.15: ``metric`` per episode, mean over the frames (seeds) of each group with a
    min–max band and the individual seeds faint. Each frame has columns ``episode`` and ``metric``."""
    fig = _figure(figsize=(7.5, 4.0), layout="constrained")
    ax = fig.subplots()
    for i, (label, frames) in enumerate(sorted(curves.items())):
        color = f"C{i}"
        stacked = pd.concat([f[["episode", metric]] for f in frames if metric in f])
        if stacked.empty:
            continue
        grouped = stacked.groupby("episode")[metric]
        mean, low, high = grouped.mean(), grouped.min(), grouped.max()
        for f in frames:
            ax.plot(f["episode"], f[metric], color=color, alpha=0.25, lw=0.8)
        ax.plot(mean.index, mean.to_numpy(), color=color, marker="o", label=f"{label} ({len(frames)} seeds)")
        ax.fill_between(mean.index, low.to_numpy(), high.to_numpy(), color=color, alpha=0.15, lw=0)
    ax.set_xlabel("episode")
    ax.set_ylabel(metric.replace("/", " ") + " (mean, min–max band, seeds faint)")
    _integer_ticks(ax.xaxis)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def trajectories(
    series: dict[str, list[pd.DataFrame]], env: Any, index: int, geometry: dict[str, Any], title: str
) -> Figure:
    """Figures 4.8/4.10/4.12/4.14/4.16: the plotted state coordinate over time of each trajectory (frames with
    columns ``start``, ``time``, ``state``), with the unsafe values of that coordinate shaded (some h_j < 0 with
    the other coordinates at the start box's centre) and the goal line where the system has one; ``geometry`` may
    give ``label``, ``goal`` and ``range`` (the values the axis shows at least). A system with more states may
    list further ``panels`` (each with ``index`` and optional ``label``, ``goal``, ``range``), drawn below from
    the frames' columns ``x<index>``: the cart-pole shows its position and its pole angle, each with both limits
    shaded. ``inputs`` (optional ``label``, ``range``) adds a last panel of the applied inputs, the frames'
    columns ``u<j>`` (one line style per input, the action box dotted): the quadrotor shows both thrusts."""
    own = {k: v for k, v in geometry.items() if k not in ("panels", "inputs")}
    panels = [{"index": index, "column": "state", **own}]
    panels += [{"column": f"x{int(p['index'])}", **p} for p in geometry.get("panels") or []]
    if geometry.get("inputs") is not None:
        panels.append({**geometry["inputs"], "inputs": env.m})
    fig = _figure(figsize=(7.5, 4.0 if len(panels) == 1 else 2.6 * len(panels) + 0.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(panels), 1, sharex=True))
    for k, (ax, panel) in enumerate(zip(axes, panels, strict=True)):
        if "inputs" in panel:
            _input_panel(ax, series, env, panel)
        else:
            _trajectory_panel(ax, series, env, panel, legend=k == 0)
    axes[-1].set_xlabel("time (steps × dt)")
    axes[0].set_title(title)
    return fig


def _trajectory_panel(
    ax: Any, series: dict[str, list[pd.DataFrame]], env: Any, panel: dict, legend: bool
) -> None:
    """One coordinate's trajectories on ``ax`` (see `trajectories`)."""
    column, index = panel["column"], int(panel["index"])
    frames = [f for group in series.values() for f in group if not f.empty and column in f]
    values = pd.concat([f[column] for f in frames]) if frames else pd.Series(dtype=float)
    lo, hi = (float(values.min()), float(values.max())) if len(values) else (-1.0, 1.0)
    if panel.get("range") is not None:  # the system's whole range, so the unsafe region and goal show
        lo, hi = min(lo, panel["range"][0]), max(hi, panel["range"][1])
    pad = 0.05 * (hi - lo + 1e-9)
    grid = np.linspace(lo - pad, hi + pad, 2000)
    x = np.tile(0.5 * (np.asarray(env.start_low) + np.asarray(env.start_high)), (grid.size, 1))
    x[:, index] = grid
    h = env.barriers.min_h(torch.as_tensor(x)).numpy()
    unsafe = h < 0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], unsafe.astype(int), [0]])))
    for i, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axhspan(
            grid[a], grid[b - 1], color="tab:red", alpha=0.15, label="unsafe (h < 0)" if i == 0 else None
        )
    goal = panel.get("goal")
    if goal is not None:
        ax.axhline(goal, color="tab:green", ls="--", lw=1.2, label="goal")
    for i, (label, group) in enumerate(sorted(series.items())):
        for frame in group:
            if frame.empty or column not in frame:
                continue
            for j, (_, path) in enumerate(frame.groupby("start")):
                ax.plot(
                    path["time"],
                    path[column],
                    color=f"C{i}",
                    lw=1.0,
                    alpha=0.9 if j == 0 else 0.35,
                    label=label if j == 0 else None,
                )
    ax.set_ylim(lo - pad, hi + pad)
    ax.set_ylabel(panel.get("label", f"x{index + 1}"))
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))


def _input_panel(ax: Any, series: dict[str, list[pd.DataFrame]], env: Any, panel: dict) -> None:
    """The applied inputs u_1..u_m over time on ``ax`` (columns ``u0``, ...; see `trajectories`), the action box
    dotted."""
    styles = ("-", "--", ":", "-.")
    for bound in (*np.asarray(env.action_low).tolist(), *np.asarray(env.action_high).tolist()):
        ax.axhline(bound, color="0.4", ls=":", lw=1.0)
    for i, (_, group) in enumerate(sorted(series.items())):
        for frame in group:
            for j in range(int(panel["inputs"])):
                if frame.empty or f"u{j}" not in frame:
                    continue
                for k, (_, path) in enumerate(frame.groupby("start")):
                    first = k == 0 and i == 0
                    ax.plot(
                        path["time"],
                        path[f"u{j}"],
                        styles[j % len(styles)],
                        color=f"C{i}",
                        lw=1.0,
                        alpha=0.9 if k == 0 else 0.3,
                        label=f"u{j + 1}" if first else None,
                    )
    if panel.get("range") is not None:
        low, high = panel["range"]
        pad = 0.05 * (high - low)
        ax.set_ylim(low - pad, high + pad)
    ax.set_ylabel(panel.get("label", "u"))
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
