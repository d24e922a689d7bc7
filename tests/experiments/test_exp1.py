"""Tiny versions of every Experiment 1 entry point (seconds each), through the real config composition."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch

from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.tracking import MemoryTracker
from experiments.errors import ConfigError
from experiments.tasks import aggregate, checks, exp1, exp1_tables
from safelearn.data import randomized_rollouts
from safelearn.ecbf import ecbf_invariant, true_cbc
from safelearn.metrics import CLASSES

TINY = [
    "task.n_pairs=60",
    "task.n_init=30",
    "task.segment=20",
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
    params = ctx.config["task"]
    data = exp1.prior_data(ctx.env, params, 0)
    assert len(data) == 100 and bool(ctx.env.is_safe(data.X).all())
    ubar = torch.cat([torch.ones(len(data), 1, dtype=torch.float64), data.U], dim=1)
    assert torch.allclose(data.Xdot, (ctx.env.dynamics(data.X) @ ubar[..., None])[..., 0], atol=1e-12)


@pytest.mark.parametrize("model", ["mvgp", "oracle"])
def test_table_row_counts_every_pair_once(model):
    ctx = context("+experiment=exp1", f"model={model}", *(TINY if model == "mvgp" else TINY[:3]))
    tracker = MemoryTracker()
    metrics = exp1.table_row(ctx, tracker, **runner._args(ctx.config["task"]))
    pct = [metrics[f"next/pct/{c}"] for c in CLASSES]
    assert sum(pct) == pytest.approx(100.0)
    assert sum(metrics[f"cbc/count/{c}"] for c in CLASSES) == 60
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
    episodes = _csv(tracker, "episodes.csv")  # ucb rejects some proposals: the rate is rejected per attempt
    rejected, attempts = episodes["explore/rejected"].sum(), episodes["explore/attempts"].sum()
    assert summary["summary/rejection_rate"] == pytest.approx(rejected / attempts)


def _child(zeta: float, p: float, seed: int, shift: float, status: str = "FINISHED") -> SimpleNamespace:
    """A fake child run whose two labels have different numbers, so a column read from the wrong label shows."""
    metrics = {f"next/pct/{c}": 10.0 + i + shift for i, c in enumerate(CLASSES)}
    metrics |= {f"cbc/pct/{c}": 50.0 + i + shift for i, c in enumerate(CLASSES)}
    metrics |= {"next/ratio/admit_safe": 0.3 + shift / 100, "cbc/ratio/admit_safe": 0.9}
    metrics |= {"calibration/rate": 0.0, "calibration/allowed": 1 - p, "pairs/unsafe_share": 0.6}
    params = {"zeta": str(zeta), "p": str(p), "seed": str(seed), "env._target_": "x.MountainCarEnv"}
    return SimpleNamespace(
        data=SimpleNamespace(params=params, metrics=metrics), info=SimpleNamespace(status=status)
    )


def test_assemble_table_is_over_seeds_with_each_label_in_its_own_columns():
    parent = MemoryTracker()
    children = [_child(z, 0.95, seed, shift=seed) for z in (10, 0.01, 1, 0.1) for seed in (0, 1, 2)]
    children.append(_child(5, 0.95, 0, 0, "FAILED"))
    table = exp1_tables.assemble_table(parent, children, None)
    assert list(table["zeta"]) == [0.01, 0.1, 1.0, 10.0] and set(table["n_seeds"]) == {3}
    row = table[table["zeta"] == 0.1].iloc[0]
    for i, cls in enumerate(CLASSES):
        assert row[f"{cls} (ours)"] == pytest.approx(10.0 + i + 1.0)  # mean of shifts 0, 1, 2
        assert row[f"{cls} (ours) sd"] == pytest.approx(1.0)
        assert row[f"{cls} (oracle label)"] == pytest.approx(50.0 + i + 1.0)
    assert row["safe admitted % (ours)"] == pytest.approx(31.0)
    assert row["safe admitted % (oracle label)"] == pytest.approx(90.0)
    assert list(table["admit_unsafe (thesis)"]) == [47.2, 0.0, 0.0, 0.0]
    assert row["safe admitted % (thesis)"] == pytest.approx(100 * 33 / 43)
    assert {"table4_3.csv", "table4_3.md"} <= set(parent.artifacts)
    assert "11.0 ± 1.0" in parent.artifacts["table4_3.md"]
    p_table = exp1_tables.assemble_table(MemoryTracker(), [_child(0.1, p, 0, 0) for p in (0.99, 0.8)], None)
    assert list(p_table["p"]) == [0.8, 0.99] and list(p_table["admit_safe (thesis)"]) == [33.0, 33.0]


def test_thesis_columns_appear_only_for_a_system_the_thesis_has_numbers_for():
    children = [_child(z, 0.95, 0, 0) for z in (0.1, 1)]
    for child in children:
        child.data.params["env._target_"] = "x.PendulumEnv"
    table = exp1_tables.assemble_table(MemoryTracker(), children, None)
    assert not [c for c in table.columns if "thesis" in c]


def test_rollouts_that_never_yield_usable_transitions_fail_clearly():
    ctx = context("+experiment=exp1")
    with pytest.raises(RuntimeError, match="usable transitions"):  # pinned at the right wall: always clipped
        randomized_rollouts(ctx.env, 10, [0.6, 0.07], [0.6, 0.07], 5, 1, 0, [1.0], [1.0])


def _recount(env, frame: pd.DataFrame, zeta: float) -> dict[str, dict[str, int]]:
    """The confusion of a pairs.csv recomputed from the environment: next-state label h(x') >= 0 from the
    next-state columns, oracle label from the exact CBC of (x, u)."""
    X = torch.tensor(frame[["x1", "x2"]].to_numpy())
    U = torch.tensor(frame[["u1"]].to_numpy())
    Xn = torch.tensor(frame[["next_x1", "next_x2"]].to_numpy())
    admit = torch.tensor(frame["admit"].to_numpy(), dtype=torch.bool)
    labels = {"next": env.is_safe(Xn), "cbc": true_cbc(env.barriers[0], env.drift, env.gain, X, U) > zeta}
    assert bool((env.is_safe(X) != labels["next"]).any())  # the labels at x and at x' differ somewhere
    return {
        name: {
            "reject_safe": int((~admit & safe).sum()),
            "reject_unsafe": int((~admit & ~safe).sum()),
            "admit_unsafe": int((admit & ~safe).sum()),
            "admit_safe": int((admit & safe).sum()),
        }
        for name, safe in labels.items()
    }


def _csv(tracker: MemoryTracker, name: str) -> pd.DataFrame:
    return pd.read_csv(io.StringIO(tracker.artifacts[name]))


def test_table_row_confusion_recomputed_from_its_pairs():
    ctx = context("+experiment=exp1", "zeta=0.01", *TINY)
    tracker = MemoryTracker()
    metrics = exp1.table_row(ctx, tracker, **runner._args(ctx.config["task"]))
    counts = _recount(ctx.env, _csv(tracker, "pairs.csv"), 0.01)
    for label in ("next", "cbc"):
        for cls, count in counts[label].items():
            assert metrics[f"{label}/count/{cls}"] == count, (label, cls)
            assert metrics[f"{label}/pct/{cls}"] == pytest.approx(100 * count / 60)


def test_episodic_summary_recomputed_from_its_pairs():
    # The oracle at zeta = 0.01 admits pairs inside the unsafe set that leave it (next-state label unsafe,
    # oracle label safe), so the two labels' admit_unsafe differ and a summary read from the wrong one shows.
    ctx = context("+experiment=exp1_episodic", "model=oracle", "zeta=0.01", "episodes=1", "horizon=15")
    tracker = MemoryTracker()
    summary = exp1.episodic(ctx, tracker, **runner._args(ctx.config["task"]))
    counts = _recount(ctx.env, _csv(tracker, "pairs.csv"), 0.01)
    nxt, cbc = counts["next"], counts["cbc"]
    assert nxt["admit_unsafe"] > 0 and cbc["admit_unsafe"] == 0
    ratio = lambda c, cls, other: c[cls] / (c[cls] + c[other])  # noqa: E731
    assert summary["summary/admit_unsafe"] == pytest.approx(ratio(nxt, "admit_unsafe", "reject_unsafe"))
    assert summary["summary/admit_safe"] == pytest.approx(ratio(nxt, "admit_safe", "reject_safe"))
    assert summary["summary/admit_unsafe_oracle_label"] == pytest.approx(
        ratio(cbc, "admit_unsafe", "reject_unsafe")
    )
    assert summary["summary/admit_safe_oracle_label"] == pytest.approx(
        ratio(cbc, "admit_safe", "reject_safe")
    )


def test_the_episodic_gp_is_refit_on_the_gathered_data():
    ctx = context("+experiment=exp1_episodic", "episodes=2", "horizon=15", *TINY)
    tracker = MemoryTracker()
    exp1.episodic(ctx, tracker, **runner._args(ctx.config["task"]))
    points = [v for _, v in tracker.metrics["model/num_points"]]
    gathered = [v for _, v in tracker.metrics["data/points"]]
    assert points == gathered and points[0] == 30 and points[2] > points[1] > points[0]


def test_a_four_state_system_with_four_barriers_runs_a_table_row_and_labels_a_pair_unsafe_if_any_barrier_is():
    """The cart-pole: the pair figure shows the barriers' plane (x, θ) at bounded size, the labels are each
    barrier's own, and the rejections name the barrier that decided them."""
    ctx = context("+experiment=exp1", "env=cartpole", "model=oracle", *TINY)
    tracker = MemoryTracker()
    metrics = exp1.table_row(ctx, tracker, **runner._args(ctx.config["task"]))
    pairs = pd.read_csv(io.StringIO(tracker.artifacts["pairs.csv"]))
    X = torch.tensor(pairs[[c for c in pairs.columns if c.startswith("x") and c[1:].isdigit()]].to_numpy())
    U = torch.tensor(pairs[[c for c in pairs.columns if c.startswith("u")]].to_numpy())
    env = ctx.env
    each = torch.stack([true_cbc(b, env.drift, env.gain, X, U) for b in env.barriers], dim=-1)
    assert torch.allclose(torch.tensor(pairs["cbc_true"].to_numpy()), each.min(-1).values)
    assert exp1.plane(env, X) == (0, 2)  # the track's and the pole's coordinates
    assert (
        metrics["cbc/pct/admit_unsafe"] == 0.0 and metrics["calibration/rate"] == 0.0
    )  # the oracle is exact
    rejected = sum(metrics[f"verify/binding/{name}"] for name in env.barriers.names)
    assert rejected == metrics["cbc/count/reject_safe"] + metrics["cbc/count/reject_unsafe"] > 0
    assert exp1.grid_error(ctx, ctx.model, ctx.config["task"]) == 0.0


def test_labels_of_a_hand_made_pair_set_are_unsafe_if_any_barrier_is_and_safe_only_strictly_above_zeta(
    monkeypatch,
):
    """Two barriers with known true CBCs per pair: the oracle label takes the smallest, a CBC equal to ζ is unsafe,
    and the next-state label is h(x') >= 0, not h(x)."""
    cbcs = {"a": torch.tensor([0.5, 0.1, 0.3, -1.0]), "b": torch.tensor([0.2, 0.4, 0.05, 2.0])}
    monkeypatch.setattr(exp1, "true_cbc", lambda barrier, drift, gain, X, U: cbcs[barrier])
    env = SimpleNamespace(barriers=["a", "b"], drift=None, gain=None, is_safe=lambda X: X[:, 0] >= 0)
    X = torch.tensor([[1.0], [1.0], [-1.0], [-1.0]])
    pairs = SimpleNamespace(X=X, U=torch.zeros(4, 1), Xnext=torch.tensor([[1.0], [-1.0], [1.0], [-1.0]]))
    truth = exp1.labels(env, pairs, zeta=0.1)
    assert torch.equal(truth.cbc, torch.tensor([0.2, 0.1, 0.05, -1.0]))
    assert truth.cbc_safe.tolist() == [True, False, False, False]
    assert truth.next_safe.tolist() == [True, False, True, False]


def test_table_row_calibration_unsafe_share_and_oracle_columns_recomputed_from_its_pairs():
    """Calibration is the share of *admitted* pairs whose true CBC <= ζ, beside 1 - p; the unsafe share is the
    next-state label's; the oracle's outcome columns come for both labels."""
    ctx = context("+experiment=exp1", "zeta=0.01", "p=0.6", *TINY)
    metrics = exp1.table_row(ctx, tracker := MemoryTracker(), **runner._args(ctx.config["task"]))
    frame = _csv(tracker, "pairs.csv")
    admitted = frame.loc[frame["admit"], "cbc_true"]
    violations = int((admitted <= 0.01).sum())
    assert 0 < violations and len(admitted) < len(frame)  # so a rate over all pairs would differ
    assert metrics["calibration/rate"] == pytest.approx(violations / len(admitted))
    assert ctx.constraint.p == 0.6  # 1 - p != p
    assert metrics["calibration/allowed"] == pytest.approx(1 - ctx.constraint.p)
    assert metrics["pairs/unsafe_share"] == pytest.approx(float((~frame["next_safe"]).mean()))
    for label in ("next", "cbc"):
        assert sum(metrics[f"oracle/{label}/pct/{c}"] for c in CLASSES) == pytest.approx(100.0)
    assert metrics["oracle/cbc/pct/admit_unsafe"] == 0.0


def test_episodic_summary_is_the_final_evaluation_and_the_totals_of_every_episode():
    """Exploration started outside the invariant set with the fallback applied enters the unsafe set in both
    episodes, and the GP's verification changes between episodes: each summary number is the last evaluation's
    row or the sum over the episodes' rows of episodes.csv."""
    with pytest.warns(UserWarning, match="invariant"):
        ctx = context(
            "+experiment=exp1_episodic",
            "explorer=qp_filter",
            "zeta=0.01",
            "p=0.5",
            "episodes=2",
            "horizon=30",
            "task.on_infeasible=apply",
            "task.start_check=warn",
            "task.explore_low=[-0.79,-0.07]",
            "task.explore_high=[-0.78,-0.06]",
            *TINY,
        )
    tracker = MemoryTracker()
    summary = exp1.episodic(ctx, tracker, **runner._args(ctx.config["task"]))
    episodes = _csv(tracker, "episodes.csv")
    first, final = episodes.iloc[0], episodes.iloc[-1]
    for name, column in [
        ("admit_safe", "next/ratio/admit_safe"),
        ("calibration_rate", "calibration/rate"),
        ("model_rmse", "model/rmse"),
        ("data_points", "data/points"),
    ]:
        assert first[column] != final[column], column  # a summary read from the first row would show
        assert summary[f"summary/{name}"] == pytest.approx(final[column]), name
    for name, column in [
        ("unsafe_visits", "explore/unsafe_visits"),
        ("qp_fallbacks", "explore/infeasible"),
        ("qp_repairs", "explore/filtered"),
        ("restarts", "explore/restarts"),
    ]:
        assert summary[f"summary/{name}"] == episodes[column].sum(), name
    assert (episodes["explore/unsafe_visits"].iloc[1:] > 0).all()
    assert episodes["explore/infeasible"].sum() != episodes["explore/filtered"].sum()
    assert summary["summary/failures"] == 0 < summary["summary/unsafe_visits"]
    rejected, attempts = episodes["explore/rejected"].sum(), episodes["explore/attempts"].sum()
    assert summary["summary/rejection_rate"] == pytest.approx(rejected / attempts)


def test_assemble_table_gives_the_unsafe_pairs_in_percent_and_the_allowed_rate_beside_calibration():
    children = [_child(0.1, 0.95, seed, shift=seed) for seed in (0, 1)]
    for seed, child in enumerate(children):
        child.data.metrics["calibration/rate"] = 0.01 * (seed + 1)
    row = exp1_tables.assemble_table(MemoryTracker(), children, None).iloc[0]
    assert row["unsafe pairs %"] == pytest.approx(60.0)
    assert row["calibration rate"] == pytest.approx(0.015)
    assert row["1 - p"] == pytest.approx(0.05)


def test_a_table_of_one_zeta_and_one_p_is_table_4_3():
    parent = MemoryTracker()
    table = exp1_tables.assemble_table(parent, [_child(0.1, 0.95, s, 0) for s in (0, 1)], None)
    assert "zeta" in table and "table4_3.csv" in parent.artifacts and "table4_4.csv" not in parent.artifacts


def test_the_explorer_comparison_is_every_summary_metric_over_seeds_per_explorer():
    def child(explorer: str, seed: int) -> SimpleNamespace:
        metrics = {f"summary/{name}": 10.0 * i + seed for i, name in enumerate(exp1.SUMMARY)}
        params = {"explorer._target_": f"safelearn.exploration.{explorer}", "seed": str(seed)}
        params["env._target_"] = "x.MountainCarEnv"
        return SimpleNamespace(
            data=SimpleNamespace(params=params, metrics=metrics), info=SimpleNamespace(status="FINISHED")
        )

    children = [child(e, s) for e in ("ucb.UCB", "qp_filter.QPFilter") for s in (0, 2)]
    parent = MemoryTracker()
    table = exp1_tables.assemble_comparison(parent, children, None)
    assert list(table["explorer"]) == ["QPFilter", "UCB"] and set(table["n_seeds"]) == {2}
    for i, name in enumerate(exp1.SUMMARY):
        assert list(table[name]) == [10.0 * i + 1] * 2, name
        assert list(table[f"{name} sd"]) == pytest.approx([np.sqrt(2)] * 2), name
    assert {"explorers.csv", "explorers.md"} <= set(parent.artifacts)


def test_over_seeds_min_and_max_are_the_extremes_and_one_seed_shows_no_spread():
    frame = pd.DataFrame({"k": ["a", "a", "a", "b"], "seed": [0, 1, 2, 0], "m": [1.0, 3.0, 2.0, 5.0]})
    table = aggregate.over_seeds(frame, ["k"], {"v": "m"})
    assert list(table["v min"]) == [1.0, 5.0] and list(table["v max"]) == [3.0, 5.0]
    assert list(table["v sd"]) == [1.0, 0.0]
    text = aggregate.markdown(table)
    assert "2 ± 1" in text and "5 ±" not in text
    assert "2 (1–3)" in aggregate.markdown(table, spread="range")


def test_box_grid_has_nine_points_per_axis_up_to_four_states_and_five_above_with_corners_and_centre():
    for n, per_dim in ((2, 9), (4, 9), (5, 5), (6, 5)):
        grid = checks.box_grid(-np.ones(n), np.ones(n))
        assert grid.shape == (per_dim**n, n), n
        rows = {tuple(r) for r in grid.tolist()}
        assert tuple([1.0] * n) in rows and tuple([-1.0] * n) in rows and tuple([0.0] * n) in rows


def test_a_point_box_is_accepted_and_a_reversed_one_refused():
    low, high = checks.box({"lo": [0.5, 1.0], "hi": [0.5, 1.0]}, "lo", "hi", 2)
    assert np.array_equal(low, high)
    with pytest.raises(ConfigError, match=r"^task\.lo"):
        checks.box({"lo": [0.6, 1.0], "hi": [0.5, 1.0]}, "lo", "hi", 2)


def test_a_box_partly_outside_the_safe_set_or_the_invariant_set_is_refused():
    env = context("+experiment=exp1").env
    params = {"lo": [-0.85, -0.01], "hi": [-0.5, 0.01], "check": "refuse"}  # straddles x1 = -0.8
    with pytest.raises(ConfigError, match="unsafe state"):
        checks.safe_box(env, params, "lo", "hi")
    params = {"lo": [-0.79, -0.07], "hi": [-0.5, 0.0], "check": "refuse"}
    inside = ecbf_invariant(env.barriers[0], env.drift, checks.box_grid(*checks.box(params, "lo", "hi", 2)))
    assert bool(inside.inside.any()) and not bool(inside.inside.all())  # partly inside
    with pytest.raises(ConfigError, match="invariant set"):
        checks.invariant_box(env, params, "lo", "hi", "check")


def test_memory_refuses_only_above_the_limit():
    checks.memory("task.grid", 1, checks.MEMORY_LIMIT, "a grid")  # exactly at the limit: allowed
    with pytest.raises(ConfigError, match=r"task\.grid=1: a grid would need 4\.0 GiB \(limit 4 GiB\)"):
        checks.memory("task.grid", 1, checks.MEMORY_LIMIT + 1, "a grid")


def test_the_model_error_grid_has_625_points_on_two_states_spanning_the_pair_set_box():
    """⌊625^(1/n)⌋ points per axis: 25 × 25 at n = 2, from corner to corner of [start_low, start_high]."""
    env = context("+experiment=exp1").env
    seen = []

    class Exact:
        def posterior(self, grid):
            seen.append(grid)
            return SimpleNamespace(M=env.dynamics(grid) + 1.0)  # off by one everywhere: RMSE 1

    params = {"start_low": [-1.0, -0.05], "start_high": [0.5, 0.05]}
    assert exp1.grid_error(SimpleNamespace(env=env), Exact(), params) == pytest.approx(1.0)
    (grid,) = seen
    assert grid.shape == (625, 2)
    assert grid.min(0).values.tolist() == [-1.0, -0.05] and grid.max(0).values.tolist() == [0.5, 0.05]
    assert len(grid[:, 0].unique()) == len(grid[:, 1].unique()) == 25


class FigureFails(MemoryTracker):
    """A tracker whose figures fail to draw: what a task logged before its first figure is all it keeps."""

    def log_figure(self, figure, artifact_file):
        raise RuntimeError(f"cannot draw {artifact_file}")


def test_table_row_logs_every_metric_before_it_draws_the_pair_figure():
    ctx = context("+experiment=exp1", "model=oracle", *TINY)
    tracker = FigureFails()
    with pytest.raises(RuntimeError, match=r"pairs\.png"):
        exp1.table_row(ctx, tracker, **runner._args(ctx.config["task"]))
    for key in ("next/pct/admit_safe", "cbc/pct/reject_unsafe", "calibration/rate", "pairs/unsafe_share"):
        assert key in tracker.metrics, key


def test_episodic_logs_its_summary_before_it_draws_figure_4_6():
    ctx = context("+experiment=exp1_episodic", "model=oracle", "episodes=1", "horizon=15", *TINY)
    tracker = FigureFails()
    with pytest.raises(RuntimeError, match=r"fig4_6\.png"):
        exp1.episodic(ctx, tracker, **runner._args(ctx.config["task"]))
    assert "summary/admit_safe" in tracker.metrics
