"""REPORT.md's sentences are computed from the right columns of the tables printed beside them."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest

from experiments.app import store, tracking
from experiments.app.sweep import EXPERIMENT_TAG
from experiments.report import comparison as report_comparison
from experiments.report import exp1 as report_exp1
from experiments.report import rl as report_rl
from experiments.report import write as report
from experiments.report.comparison import COMPARISON, comparison_rows
from experiments.report.source import extra_overrides, find_parent
from experiments.report.write import sections
from safelearn.metrics import CLASSES


def _table() -> pd.DataFrame:
    """A Table 4.3 in which every column that a sentence could read has a different value."""
    row: dict[str, float] = {"zeta": 0.1, "n_seeds": 5}
    value = 1.0
    for suffix in ("(ours)", "(oracle label)", "(thesis)"):
        for cls in CLASSES:
            row[f"{cls} {suffix}"] = value
            row[f"{cls} {suffix} sd"] = value / 10
            value += 1.0
    for name in ("safe admitted % (ours)", "safe admitted % (oracle label)", "safe admitted % (thesis)"):
        row[name], row[f"{name} sd"] = value, value / 10
        value += 1.0
    row |= {"calibration rate": 0.0123, "calibration rate sd": 0.0045, "1 - p": 0.05}
    other = dict(row, zeta=1.0) | {k: -1.0 for k in row if k not in ("zeta", "n_seeds")}
    return pd.DataFrame([other, row])


def test_operating_point_sentence_reads_the_right_columns():
    (text, _) = report_exp1.operating_point(_table(), "mvgp")
    assert "(mvgp, 5 seeds)" in text
    assert "admitted unsafe pairs 3.0 ± 0.3 % of all pairs by the next-state label" in text
    assert "and 7.0 ± 0.7 % by the oracle label" in text
    assert "13.0 ± 1.3 % are admitted by the next-state label (thesis 15.0 %)" in text
    assert "and 14.0 ± 1.4 % by the oracle label" in text
    assert "calibration violation rate among admitted pairs 0.012 ± 0.004 (allowed 0.05)" in text


def test_a_one_seed_operating_point_sentence_has_no_spread():
    """A one-seed table's sd is 0.0 (`aggregate.summarise`): the sentence gives the values alone."""
    table = _table()
    table["n_seeds"] = 1
    (text, _) = report_exp1.operating_point(table, "mvgp")
    assert "±" not in text
    assert "admitted unsafe pairs 3.0 % of all pairs by the next-state label" in text


def test_explorer_sentence_reads_the_right_columns():
    table = pd.DataFrame(
        [
            {
                "explorer": "qp_filter",
                "n_seeds": 5,
                "unsafe_visits": 0.4,
                "admit_safe": 0.71,
                "admit_safe sd": 0.05,
                "admit_safe_oracle_label": 0.93,
                "qp_repairs": 2.2,
            },
        ]
    )
    (text, _) = report_exp1.explorer_sentence(table)
    assert "qp_filter: 2 unsafe visits in 5 seeds, 71.0 ± 5.0 % of the next-state-safe pairs admitted" in text
    assert "(93.0 % of the oracle-safe ones), 2.2 QP repairs per run" in text


def _parent(uri: str, experiment: str, sweep: str, command: str, artifact: str | None = "exp2.csv") -> str:
    """A finished parent run tagged with its experiment file, holding ``artifact``; returns its id."""
    time.sleep(0.01)  # the runs are told apart by their start times (milliseconds)
    with tracking.Tracker(uri, experiment, tags={EXPERIMENT_TAG: sweep}) as run:
        run.log_params({"command": command})
        if artifact:
            run.log_text("table", artifact)
    return run.run_id


def test_a_sweep_is_selected_by_its_experiment_file_without_other_overrides(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    store.open_store(uri)
    older = _parent(uri, "exp2", "exp2", "+experiment=exp2")
    newest = _parent(uri, "exp2", "exp2", "+experiment=exp2 seed=0,1,2 hydra/launcher=joblib")  # seeds aside
    _parent(uri, "exp2", "exp2", "+experiment=exp2 lam=0.05")  # another sweep of the same file
    _parent(uri, "exp2", "exp2", "+experiment=exp2", artifact=None)  # without the table
    with tracking.Tracker(uri, "exp2", tags={EXPERIMENT_TAG: "exp2"}) as failed:
        failed.log_params({"command": "+experiment=exp2"})
        failed.log_text("table", "exp2.csv")
        failed.end("FAILED")  # a sweep that did not finish, its table written
    shield = _parent(uri, "exp2", "exp2_shield", "+experiment=exp2_shield")
    with tracking.Tracker(uri, "exp2", parent_run_id=shield, tags={EXPERIMENT_TAG: "exp2"}) as child:
        child.log_params({"command": "+experiment=exp2"})
        child.log_text("table", "exp2.csv")  # a child run is never a sweep, whatever it holds
    assert older != newest and child.status == "FINISHED"
    assert find_parent(uri, "exp2", "exp2", "exp2.csv").info.run_id == newest
    assert find_parent(uri, "exp2", "exp2_shield", "exp2.csv").info.run_id == shield
    assert find_parent(uri, "exp2", "exp3", "exp2.csv") is None
    assert find_parent(uri, "exp3", "exp2", "exp2.csv") is None
    assert extra_overrides("model=oracle +experiment=exp1 seed=0,1 hydra.launcher.n_jobs=2") == (
        "model=oracle",
    )


def test_a_sources_provenance_counts_its_finished_children_and_fetch_writes_where_the_section_says(
    tmp_path, migrated_store
):
    """The line under a section's table: the parent run, its commit, a dirty tree said so, and the finished
    children and their seeds (a failed job's seed is not among them)."""
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tags = {"git_commit": "0123456789abcdef", "git_dirty": "True"}
    with tracking.Tracker(uri, "exp2", tags=tags) as parent:
        parent.log_text("zeta,admit\n0.1,3\n", "exp2.csv")
    for seed, status in ((1, "FINISHED"), (0, "FINISHED"), (2, "FAILED")):
        with tracking.Tracker(uri, "exp2", parent_run_id=parent.run_id) as child:
            child.log_params({"seed": seed})
            child.end(status)
    (run,) = store.iter_runs(uri, "exp2", f"attributes.run_id = '{parent.run_id}'")
    out = tmp_path / "results"
    out.mkdir()
    source = report.Source(uri, run, out, "exp2", "exp2.csv")
    assert sorted(c.data.params["seed"] for c in source.children()) == ["0", "1"]
    assert source.provenance() == (
        f"MLflow parent run `{parent.run_id}`, commit `0123456789` (work tree dirty: uncommitted changes), "
        "2 finished child runs, seeds 0, 1."
    )
    assert source.fetch("exp2.csv", target="table.csv") == out / "table.csv"
    assert (out / "table.csv").read_text() == "zeta,admit\n0.1,3\n" and not (out / "exp2.csv").exists()
    tags = {"git_commit": "fedcba9876543210", "git_dirty": "False"}
    with tracking.Tracker(uri, "exp2", tags=tags) as clean:
        pass
    (run,) = store.iter_runs(uri, "exp2", f"attributes.run_id = '{clean.run_id}'")
    line = report.Source(uri, run, out, "exp2", "exp2.csv").provenance()
    assert line.startswith(f"MLflow parent run `{clean.run_id}`, commit `fedcba9876`, 0 finished child runs")


def test_outcome_sentence_reads_the_right_columns():
    row = {
        "optimizer": "ActorCriticOptimizer",
        "lam": 0.05,
        "n_seeds": 5,
        "seeds reaching the goal from every start": 4.0,
        "seeds reaching the goal from every start sd": float("nan"),
        "seeds reaching it safely": 1.0,
        "eval return": 61.25,
        "eval return sd": 3.5,
        "worst start's return min": -12.5,
        "eval min state min": -0.912,
        "eval unsafe visits": 2.0,
        "oracle c ≥ 0 steps in eval": 0.6,
        "training unsafe visits": 30.0,
        "exploration unsafe visits": 0.0,
        "final λ": 0.05,
    }
    (text, _) = report_rl.outcome_sentence(pd.DataFrame([row]), "exp2")
    assert (
        "actor-critic, λ = 0.05: 4/5 seeds reach the goal from every start in the final evaluation, 1/5 without an "
        "unsafe state" in text
    )
    assert "eval return 61.2 ± 3.5 (worst start -12.5), lowest state -0.912" in text
    assert "unsafe states in evaluation 10, during training 150 and during exploration 0" in text
    assert "evaluated steps breaking the chance constraint under the oracle 3 (all seeds)" in text
    assert "CBF-QP" not in text  # no shield, no shielded clause
    row |= {
        "shielded: seeds without an unsafe state": 3.0,
        "shielded eval return": 42.25,
        "shielded eval return sd": 1.5,
        "shielded eval unsafe visits": 0.4,
        "shield repairs": 7.0,
        "shield fallbacks": 0.2,
    }
    (text, _) = report_rl.outcome_sentence(pd.DataFrame([row]), "exp2")
    assert (
        "deployed behind the CBF-QP filter, 3/5 seeds without an unsafe state (unsafe states 2), eval return "
        "42.2 ± 1.5, 35 repairs and 1 fallbacks (all seeds)" in text
    )


RESULTS = Path(__file__).resolve().parents[2] / "results"


def _sentences(stem: str, table: pd.DataFrame) -> list[str]:
    """The sentence the report computes from a committed table (the comparison section has none)."""
    if stem.startswith("table4_"):
        return report_exp1.operating_point(table, "oracle" if stem.endswith("oracle") else "mvgp")
    if stem.startswith("explorers"):
        return report_exp1.explorer_sentence(table)
    return report_rl.outcome_sentence(table, stem)


@pytest.mark.parametrize(  # the baselines section has its own check (tests/experiments/test_baselines.py)
    "section", [s for s in sections() if s.stem not in ("comparison", "baselines")], ids=lambda s: s.stem
)
def test_committed_report_agrees_with_its_tables(section):
    """results/REPORT.md says what its committed tables say: each sentence recomputed from results/<stem>.csv."""
    table = pd.read_csv(RESULTS / f"{section.stem}.csv")
    (sentence, _) = _sentences(section.stem, table)
    assert sentence in (RESULTS / "REPORT.md").read_text()


def _run(run_id: str, lam: float, to_safe_success: float, to_success: float, true_steps: float):
    """A finished actor-critic child run (a multiplier: ``summary/lam`` is a number)."""
    return SimpleNamespace(
        info=SimpleNamespace(run_id=run_id),
        data=SimpleNamespace(
            params={"lam": str(lam), "optimizer._target_": "x.ActorCriticOptimizer"},
            metrics={
                "summary/lam": lam,
                "summary/true_steps_to_safe_success": to_safe_success,
                "summary/true_steps_to_success": to_success,
                "summary/true_steps": true_steps,
                "summary/explore_unsafe_visits": 1.0,
            },
        ),
    )


def test_comparison_rows_average_the_first_success_over_the_seeds_that_succeed():
    children = [
        _run("a", 0.05, 400.0, 300.0, 1000.0),
        _run("b", 0.0, math.nan, 900.0, 3000.0),
        _run("c", 0.05, math.nan, math.nan, 2000.0),
        _run("d", 0.05, 600.0, 500.0, 1500.0),
    ]
    rows = comparison_rows(children, "Mountain Car", "model-based")
    assert [label for label, _, _ in rows] == [
        "Mountain Car, model-based, actor-critic, λ = 0",
        "Mountain Car, model-based, actor-critic, λ = 0.05",
    ]
    (_, _, row0), (_, runs1, row1) = rows
    assert [r.info.run_id for r in runs1] == ["a", "c", "d"] and row1["seeds"] == 3
    assert row1["seeds with a safe success"] == 2 and row1["seeds with a success"] == 2
    assert row1["true steps to the first safe success (mean over those)"] == 500.0  # c never succeeded ...
    assert row1["true steps to the first success (mean over those)"] == 400.0
    assert row1["true steps in all"] == 1500.0  # ... but its steps count
    assert row1["exploration unsafe visits"] == 3.0
    assert row0["seeds with a safe success"] == 0 and row0["seeds with a success"] == 1
    assert math.isnan(row0["true steps to the first safe success (mean over those)"])
    assert row0["optimiser"] == "actor-critic, λ = 0"


def _sweeps(monkeypatch, children: dict[str, list], out: Path) -> report.Source:
    """The comparison section's sources: a finished parent per sweep in ``children`` (its child runs), none for
    the others; each child's episodes a two-row curve. Returns the section's own Source, writing into ``out``."""
    parents = {
        sweep: SimpleNamespace(
            info=SimpleNamespace(run_id=sweep),
            data=SimpleNamespace(params={"command": f"+experiment={sweep}"}, tags={}),
        )
        for sweep in children
    }
    monkeypatch.setattr(
        report_comparison, "find_parent", lambda uri, experiment, sweep, table: parents.get(sweep)
    )
    monkeypatch.setattr(report.Source, "children", lambda self: children[self.parent.info.run_id])
    monkeypatch.setattr(report.Source, "provenance", lambda self: f"PROVENANCE {self.parent.info.run_id}")
    curve = pd.DataFrame({"true_steps": [100.0, 200.0], "eval/return": [-1.0, 1.0]})
    monkeypatch.setattr(
        report_comparison, "_episodes", lambda source, runs: {c.info.run_id: curve for c in runs}
    )
    return report.Source("sqlite:///unused.db", parents.get("exp3"), out, "comparison", "exp3.csv")


def _markdown_rows(lines: list[str]) -> list[dict[str, str]]:
    """The rows of the one markdown table in ``lines``, as header -> cell."""
    table = [line for line in "\n".join(lines).splitlines() if line.startswith("|")]
    cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table]
    return [dict(zip(cells[0], row, strict=True)) for row in cells[2:]]


def test_the_comparison_table_counts_the_seeds_with_a_safe_success_and_shows_never_as_a_dash(
    tmp_path, monkeypatch
):
    """Model-free (exp2) and model-based (exp3) on Mountain Car from their sweeps' children: per group the seeds
    with a (safe) success and the mean true steps over those seeds; a group no seed got there shows "–" (never
    0), and comparison.csv keeps it NaN."""
    source = _sweeps(
        monkeypatch,
        {
            "exp2": [_run("a", 0.05, 400.0, 300.0, 1000.0), _run("b", 0.05, math.nan, math.nan, 3000.0)],
            "exp3": [_run("c", 0.0, math.nan, 900.0, 500.0)],
        },
        tmp_path,
    )
    lines = report_comparison.comparison_section(source)
    rows = {(r["approach"], r["optimiser"]): r for r in _markdown_rows(lines)}
    safe, safe_steps = "seeds with a safe success", "true steps to the first safe success (mean over those)"
    reached, steps = "seeds with a success", "true steps to the first success (mean over those)"
    free, based = rows["model-free", "actor-critic, λ = 0.05"], rows["model-based", "actor-critic, λ = 0"]
    assert [free[k] for k in ("seeds", safe, safe_steps, reached, steps)] == ["2", "1", "400", "1", "300"]
    assert [based[k] for k in ("seeds", safe, safe_steps, reached, steps)] == ["1", "0", "–", "1", "900"]
    assert (free["true steps in all"], free["exploration unsafe visits"]) == ("2000", "2")
    assert len(rows) == 2
    assert "- Mountain Car, model-free: `python run.py -m +experiment=exp2`; PROVENANCE exp2" in lines
    table = pd.read_csv(tmp_path / "comparison.csv")
    assert table[safe_steps].isna().tolist() == [False, True]


def test_a_comparison_sweep_the_store_lacks_keeps_its_committed_rows(tmp_path, monkeypatch):
    """A store with the exp3 sweep (which selects the section) but none of the model-free sweeps: the report
    rewrites the comparison, and the committed rows of the sweeps it lacks stay (write.py: "a store with part of
    the sweeps never deletes the rest"), in comparison.csv and in REPORT.md."""
    results = _committed_results(tmp_path)
    committed = pd.read_csv(results / "comparison.csv")
    source = _sweeps(monkeypatch, {"exp3": [_run("c", 0.0, math.nan, 900.0, 500.0)]}, results)
    lines = report_comparison.comparison_section(source)
    table = pd.read_csv(results / "comparison.csv")
    fresh = (table["approach"] == "model-based") & table["optimiser"].str.startswith("actor-critic")
    mountain = table["system"] == "Mountain Car"
    assert table[fresh & mountain]["true steps in all"].tolist() == [500.0]  # exp3's row from the store
    kept = ~(fresh & mountain)
    gone = (committed["system"] == "Mountain Car") & (committed["approach"] == "model-based")
    gone &= committed["optimiser"].str.startswith("actor-critic")
    assert (committed["approach"] == "model-free").sum() > 0 and (~gone).sum() == kept.sum()
    pd.testing.assert_frame_equal(
        table[kept].reset_index(drop=True), committed[~gone].reset_index(drop=True), check_dtype=False
    )
    rows = _markdown_rows(lines)
    assert [r["approach"] for r in rows].count("model-free") == (committed["approach"] == "model-free").sum()
    assert (
        "- pendulum, model-free: as committed (no finished sweep of `python run.py -m +experiment=exp2_pendulum`"
        in ("\n".join(lines))
    )


def _searched(constraint: str, cpu: float, fit: float):
    """A CMA-ES child run: its search CPU and the time of its last iteration's fit."""
    return SimpleNamespace(
        data=SimpleNamespace(
            params={"optimizer._target_": "x.CMAPolicySearch", "optimizer.constraint": constraint},
            metrics={"summary/search_cpu": cpu, "time/fit": fit},
        )
    )


def test_the_timing_line_gives_the_search_cpu_per_group():
    children = [_searched("chance", 60.0, 1.0), _searched("chance", 62.0, 3.0), _searched("state", 23.0, 2.0)]
    (line, _) = report_rl.timing(children)
    assert line.startswith("Time of the last iteration, mean over 3 runs: fit 2.00 s (total 2.00 s).")
    assert "policy searches (constraint = chance): 61.0 ± 1.4 s over 2 runs." in line
    assert line.endswith("policy searches (constraint = state): 23.0 s over 1 runs.")
    assert "searches" not in report_rl.timing([_searched("chance", 0.0, 1.0)])[0]  # no search ran


def test_the_last_iterations_total_adds_its_wall_times_not_the_search_cpu():
    """time/search_cpu is the CPU of time/search's wall time: the total adds the parts, the CPU shows beside it."""
    run = _searched("chance", 60.0, 1.0)
    run.data.metrics |= {"time/search": 10.0, "time/search_cpu": 9.5, "time/explore": 0.5}
    (line, _) = report_rl.timing([run])
    assert line.startswith(
        "Time of the last iteration, mean over 1 runs: fit 1.00 s, search 10.00 s, explore 0.50 s "
        "(total 11.50 s; search_cpu 9.50 s)."
    )


@pytest.mark.parametrize(  # baselines.csv is `make baselines`'s log of its runs: their ids and wall times
    "table", sorted(p for p in RESULTS.glob("*.csv") if p.stem != "baselines"), ids=lambda p: p.stem
)
def test_no_table_of_make_reproduce_holds_a_time(table):
    """A rerun must write the same bytes: times are in REPORT.md's timing lines, never in a table."""
    header = table.read_text().splitlines()[0].lower()
    assert not any(word in header for word in ("cpu", "time", "seconds", "wall")), header


def test_a_combined_section_names_its_own_sources(tmp_path, monkeypatch):
    """The comparison draws on four sweeps: the report prints neither its selecting command nor that one parent.
    A single section prints the command its sweep was run with, seed list included."""
    run = SimpleNamespace(
        info=SimpleNamespace(run_id="P"),
        data=SimpleNamespace(params={"command": "+experiment=exp2 seed=0,1,2"}),
    )
    monkeypatch.setattr(report, "find_parent", lambda *args: run)
    monkeypatch.setattr(report.Source, "provenance", lambda self: "PROVENANCE")
    single = report.Section("exp2", "exp2", "exp2.csv", "a", "Single", lambda s: ["body a"])
    combined = report.Section(
        "exp3", "exp3", "exp3.csv", "b", "Combined", lambda s: ["body b"], combined=True
    )
    monkeypatch.setattr(report, "sections", lambda: [single, combined])
    text = report.write_report("sqlite:///unused.db", tmp_path).report.read_text()
    first, second = text.split("## Combined")
    assert "`python run.py -m +experiment=exp2 seed=0,1,2`" in first and "PROVENANCE" in first
    assert "body b" in second and "python run.py" not in second and "PROVENANCE" not in second


def test_make_reproduce_runs_every_sweep_the_report_selects():
    """The report finds each sweep by its experiment file, run without other overrides: a section whose sweep
    reproduce.sh does not run would print "no finished sweep" after hours of sweeps."""
    script = [
        line.strip() for line in (RESULTS.parent / "experiments" / "reproduce.sh").read_text().splitlines()
    ]
    commands = [line.split("#")[0].strip().strip('"') for line in script if line.startswith('"+experiment=')]
    assert len(commands) == len(set(commands)) and not any(extra_overrides(c) for c in commands)
    run = {c.split()[0].removeprefix("+experiment=") for c in commands}
    assert {s.sweep for s in sections()} | {
        sweep for _, _, sweep, _, _ in COMPARISON
    } == run  # and nothing else


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _committed_results(tmp_path: Path) -> Path:
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results)
    return results


def test_the_report_on_an_empty_store_leaves_the_results_as_they_were(tmp_path, migrated_store):
    results = _committed_results(tmp_path)
    before = _files(results)
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    written = report.write_report(f"sqlite:///{tmp_path / 'mlflow.db'}", results)
    assert written.report is None and written.wrote == {}
    assert list(written.kept) == [s.title for s in sections()]
    assert _files(results) == before


def _only_parent(monkeypatch, sweep: str) -> None:
    """The store holds one finished sweep, ``sweep`` (its parent run "RUN", provenance "PROVENANCE")."""
    run = SimpleNamespace(
        info=SimpleNamespace(run_id="RUN"), data=SimpleNamespace(params={"command": f"+experiment={sweep}"})
    )
    monkeypatch.setattr(
        report, "find_parent", lambda uri, experiment, name, artifact: run if name == sweep else None
    )
    monkeypatch.setattr(report.Source, "provenance", lambda self: "PROVENANCE")


def test_a_section_whose_sweep_the_store_lacks_keeps_its_committed_text(tmp_path, monkeypatch):
    results = _committed_results(tmp_path)
    committed = report.committed_sections(results / "REPORT.md")
    every = sections()
    (one,) = [s for s in every if s.sweep == "exp1_p"]
    _only_parent(monkeypatch, "exp1_p")
    monkeypatch.setattr(
        report,
        "sections",
        lambda: [s._replace(write=lambda _: ["NEW", ""]) if s is one else s for s in every],
    )
    written = report.write_report("sqlite:///unused.db", results)
    assert written.report == results / "REPORT.md" and written.wrote == {one.title: "RUN"}
    assert set(written.kept) == {s.title for s in every} - {one.title}
    after = report.committed_sections(results / "REPORT.md")
    assert after.pop(one.title) == [
        f"## {one.title}",
        "",
        "`python run.py -m +experiment=exp1_p`",
        "",
        "NEW",
        "",
        "PROVENANCE",
        "",
    ]
    assert after == {title: block for title, block in committed.items() if title != one.title}


def test_a_kept_section_keeps_every_line_to_the_next_section_and_a_new_folder_is_created(
    tmp_path, monkeypatch
):
    """A committed section's sub-headings and lines starting with # are its text: kept whole, in order. A results
    folder that does not exist yet is created for the sections written."""
    kept = ["## Kept", "", "### Its details", "", "#1 of 3 seeds", "| a |", ""]
    committed = tmp_path / "committed"
    committed.mkdir()
    (committed / "REPORT.md").write_text(
        "\n".join(["# Results", "", "old header", "", *kept, "## Last", "x", ""])
    )
    _only_parent(monkeypatch, "a")
    monkeypatch.setattr(
        report,
        "sections",
        lambda: [
            report.Section("e", "a", "a.csv", "a", "New", lambda source: ["NEW", ""]),
            report.Section("e", "b", "b.csv", "b", "Kept", lambda source: ["never written"]),
        ],
    )
    written = report.write_report("sqlite:///unused.db", committed)
    assert written.wrote == {"New": "RUN"} and written.kept == {"Kept": "b"}
    text = (committed / "REPORT.md").read_text().split("\n")
    assert text[len(report.HEADER) :] == [
        "## New",
        "",
        "`python run.py -m +experiment=a`",
        "",
        "NEW",
        "",
        "PROVENANCE",
        "",
        *kept,
    ]
    fresh = tmp_path / "new" / "results"
    assert report.write_report("sqlite:///unused.db", fresh).report == fresh / "REPORT.md"
    assert (
        "(no finished sweep of `python run.py -m +experiment=b` found in the store)"
        in (fresh / "REPORT.md").read_text()
    )


@pytest.mark.e2e
def test_python_m_experiments_report_says_what_it_kept_and_writes_nothing_from_an_empty_store(
    tmp_path, migrated_store
):
    results = _committed_results(tmp_path)
    before = _files(results)
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    nowhere = tmp_path / "none" / "mlflow.db"

    def report_on(uri: str) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-m", "experiments.report", "--uri", uri, "--out", str(results)]
        return subprocess.run(command, cwd=RESULTS.parent, capture_output=True, text=True, timeout=300)

    out = report_on(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert out.returncode == 1 and "nothing written: " in out.stderr, out.stderr
    assert "holds none of the report's sweeps" in out.stderr
    kept = [ln for ln in out.stdout.splitlines() if ln.startswith("kept ")]
    assert len(kept) == len(sections()) and "+experiment=exp1_p in the store" in out.stdout
    out = report_on(f"sqlite:///{nowhere}")
    assert out.returncode == 1 and f"nothing written: there is no store at {nowhere}" in out.stderr, (
        out.stderr
    )
    assert _files(results) == before and not nowhere.parent.exists()


def test_every_section_looks_for_its_sweep_in_the_mlflow_experiment_the_sweep_is_filed_under():
    from experiments.app.config import check_command_line

    for sweep, experiment in [(s.sweep, s.experiment) for s in sections()] + [
        (c[2], c[2]) for c in COMPARISON
    ]:
        (cfg,) = check_command_line([f"+experiment={sweep}"])
        assert cfg.tracking.experiment == experiment, sweep
