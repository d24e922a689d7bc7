"""Tiny versions of every Experiment 1 entry point (seconds each), through the real config composition."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from experiments import exp1, runner
from experiments.config import check_command_line
from safelearn.tracking import MemoryTracker

TINY = [
    "task.n_pairs=60",
    "task.n_init=30",
    "task.segment=20",
    "model.iterations=5",
]


def context(*overrides: str) -> runner.Context:
    (cfg,) = check_command_line(list(overrides))
    return runner.build(cfg)


def test_pair_set_is_seeded_and_crosses_the_boundary():
    ctx = context("+experiment=exp1")
    params = ctx.config["task"]
    a, b = exp1.pair_set(ctx.env, params, 0), exp1.pair_set(ctx.env, params, 0)
    assert torch.equal(a.X, b.X) and torch.equal(a.U, b.U)
    assert a.X.shape == (500, 2)
    unsafe = float((~ctx.env.is_safe(a.Xnext)).double().mean())
    assert 0.4 < unsafe < 0.8  # the thesis had 57 % unsafe pairs
    assert not torch.equal(a.X, exp1.pair_set(ctx.env, params, 1).X)


def test_seed_data_is_safe_and_exact():
    ctx = context("+experiment=exp1")
    data = exp1.seed_data(ctx.env, ctx.config["task"], 0)
    assert len(data) == 100 and bool(ctx.env.is_safe(data.X).all())
    ubar = torch.cat([torch.ones(len(data), 1, dtype=torch.float64), data.U], dim=1)
    assert torch.allclose(data.Xdot, (ctx.env.dynamics(data.X) @ ubar[..., None])[..., 0], atol=1e-12)


@pytest.mark.parametrize("model", ["mvgp", "oracle"])
def test_table_row_counts_every_pair_once(model):
    ctx = context("+experiment=exp1", f"model={model}", *(TINY if model == "mvgp" else TINY[:3]))
    tracker = MemoryTracker()
    metrics = exp1.table_row(ctx, tracker, **runner._args(ctx.config["task"]))
    pct = [metrics[f"next/pct/{c}"] for c in exp1.CLASSES]
    assert sum(pct) == pytest.approx(100.0)
    assert sum(metrics[f"cbc/count/{c}"] for c in exp1.CLASSES) == 60
    assert metrics["cbc/pct/admit_unsafe"] == 0.0  # zeta = 0.1 admits no pair whose true CBC <= zeta
    assert {"pairs.csv", "pairs.png"} <= set(tracker.artifacts)
    if model == "oracle":
        assert metrics["verify/failures"] == 0 and metrics["model/rmse"] == 0.0


@pytest.mark.parametrize("explorer", ["random", "ucb", "qp_filter"])
def test_episodic_runs_each_explorer(explorer):
    ctx = context("+experiment=exp1_episodic", f"explorer={explorer}", "episodes=1", "horizon=15", *TINY)
    tracker = MemoryTracker()
    summary = exp1.episodic(ctx, tracker, **runner._args(ctx.config["task"]))
    assert summary["summary/unsafe_visits"] == 0
    assert summary["summary/admit_unsafe_oracle_label"] == 0.0  # nothing whose true CBC <= zeta is admitted
    assert summary["summary/data_points"] >= 30
    assert {"episodes.csv", "fig4_6.png", "pairs.csv"} <= set(tracker.artifacts)
    assert [s for s, _ in tracker.metrics["next/ratio/admit_safe"]] == [0, 1]


def _child(zeta: float, p: float, shift: float, status: str = "FINISHED") -> SimpleNamespace:
    metrics = {
        f"{label}/pct/{c}": 25.0 + shift * (i - 1.5)
        for label in ("next", "cbc")
        for i, c in enumerate(exp1.CLASSES)
    }
    metrics.update({"calibration/rate": 0.0, "calibration/allowed": 1 - p})
    return SimpleNamespace(
        data=SimpleNamespace(params={"zeta": str(zeta), "p": str(p)}, metrics=metrics),
        info=SimpleNamespace(status=status),
    )


def test_assemble_table_puts_the_thesis_row_beside_ours():
    parent = MemoryTracker()
    children = [_child(z, 0.95, i) for i, z in enumerate([10, 0.01, 1, 0.1])] + [_child(5, 0.95, 0, "FAILED")]
    table = exp1.assemble_table(parent, children, {})
    assert list(table["zeta"]) == [0.01, 0.1, 1.0, 10.0]
    assert list(table["admit_unsafe (thesis)"]) == [47.2, 0.0, 0.0, 0.0]
    assert {"table4_3.csv", "table4_3.md"} <= set(parent.artifacts)
    p_table = exp1.assemble_table(MemoryTracker(), [_child(0.1, p, 0) for p in (0.99, 0.8)], {})
    assert list(p_table["p"]) == [0.8, 0.99] and list(p_table["admit_safe (thesis)"]) == [33.0, 33.0]


def test_rollouts_that_never_yield_usable_transitions_fail_clearly():
    ctx = context("+experiment=exp1")
    with pytest.raises(RuntimeError, match="usable transitions"):  # pinned at the right wall: always clipped
        exp1.randomized_rollouts(ctx.env, 10, [0.6, 0.07], [0.6, 0.07], 5, 1, 0, [1.0], [1.0])
