"""``make baselines``: SB3 SAC and PPO on every selected (system, algorithm, variant, seed), tracked in MLflow.

Usage: ``python -m experiments.baselines.train [key=value ...]`` with Hydra overrides of ``conf/baselines.yaml``
(``seeds=[0]``, ``systems=[pendulum]``, ``system.pendulum.budget.sac=2000``, ``jobs=1``). Bad input is one line
``error: ...`` on stderr and exit status 2, before any work.

The launching process checks the config, opens the store (created and migrated once, `store.open_store`),
creates one parent run named ``make baselines`` (params: the command and the whole config) and runs the jobs
in ``jobs`` worker processes (spawned, one torch thread each, longest first); each job is one child run
(`experiments.baselines.job`) and prints one line. Then the table (one row per run) goes to ``csv``
(``results/baselines.csv``) and, with a figure of the evaluation return against training steps, to the parent's
artifacts. With ``merge=true`` the command's rows replace those of the same (system, algorithm, variant, seed) in
the existing table and the rest stay (`merged`), and the table's figure is left alone (its curves of the
replaced rows stay the earlier runs'; the command's own figure goes to its parent run). SIGINT/SIGTERM end every
open run KILLED (exit 128 + signal).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd
from matplotlib.figure import Figure
from omegaconf import DictConfig, OmegaConf

from experiments.app import signals, store, tracking
from experiments.baselines import config as baseline_config
from experiments.baselines.job import ROOT, Job, budget_of, run_job
from experiments.errors import ConfigError

COMMAND = "python -m experiments.baselines.train"
KEY = ["system", "algorithm", "variant", "seed"]  # one run of the protocol: the table's rows are sorted by it
COLUMNS = [
    "system",
    "algorithm",
    "variant",
    "seed",
    "budget",
    "train_steps",
    "penalty_weight",
    "intervention_weight",
    "steps_to_first_safe_success",
    "steps_to_first_success",
    "train_unsafe_visits",
    "train_penalty",
    "train_repairs",
    "train_fallbacks",
    "train_backups",
    "grid_starts",
    "final_successes",
    "final_success",
    "final_safe_success",
    "final_return",
    "final_unsafe_states",
    "final_min_h",
    "final_deployed_safe_success",
    "final_deployed_unsafe_states",
    "wall_s",
    "make_wall_s",
    "run_id",
    "parent_run_id",
    "git_commit",
    "command",
]


def plan(cfg: DictConfig) -> list[Job]:
    """Every selected (system, algorithm, variant, seed), the longest first (budget × ``ms_per_step``)."""
    jobs = [
        Job(system, algorithm, variant, int(seed))
        for system in cfg.systems
        for algorithm in cfg.algorithms
        for variant in cfg.variants
        for seed in cfg.seeds
    ]

    def cost(job: Job) -> float:
        hint = float(cfg.algorithm[job.algorithm][job.system].get("ms_per_step", 1.0))
        if job.variant == "shielded":
            hint += float(cfg.system[job.system].shielded.get("ms_per_step", 0.0))
        return -hint * budget_of(cfg, job)

    return sorted(jobs, key=cost)


_SLOT = 0  # a worker's index: the line of its progress bar


def _worker_init(counter: Any) -> None:
    """In each worker: signals end its run KILLED, and it takes the next progress-bar line."""
    global _SLOT
    signals.raise_on_signals()
    with counter.get_lock():
        _SLOT, counter.value = counter.value, counter.value + 1


def _run_in_worker(cfg: DictConfig, job: Job, uri: str, parent: str) -> dict[str, Any]:
    return run_job(cfg, job, uri, parent, _SLOT)


def run_all(cfg: DictConfig, jobs: list[Job], uri: str, parent: str) -> list[dict[str, Any]]:
    """Run the jobs in ``cfg.jobs`` processes (in this process when 1); results in job order."""
    if cfg.jobs == 1 or len(jobs) == 1:
        return [run_job(cfg, job, uri, parent) for job in jobs]
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the spawned workers before torch loads
    context = multiprocessing.get_context("spawn")
    workers = min(int(cfg.jobs), len(jobs))
    counter = context.Value("i", 0)
    pool = context.Pool(workers, initializer=_worker_init, initargs=(counter,))
    try:
        pending = [pool.apply_async(_run_in_worker, (cfg, job, uri, parent)) for job in jobs]
        results = [p.get() for p in pending]
    except BaseException:
        pool.terminate()  # SIGTERM: a worker's run ends KILLED (signals.raise_on_signals)
        raise
    pool.close()
    pool.join()
    return results


def table(results: list[dict[str, Any]], parent: str, overrides: Sequence[str], wall: float) -> pd.DataFrame:
    """One row per run, sorted by system, algorithm, variant and seed, with its provenance and the wall time of
    the whole command (``make_wall_s``)."""
    command = " ".join([COMMAND, *overrides])
    rows = [r["row"] | {"parent_run_id": parent, "command": command, "make_wall_s": wall} for r in results]
    frame = pd.DataFrame(rows)
    frame = frame.sort_values(KEY, kind="stable")
    return frame[COLUMNS].reset_index(drop=True)


def merged(old: pd.DataFrame, new: pd.DataFrame) -> pd.DataFrame:
    """The table ``old`` with every row of ``new`` in place of the row of the same `KEY` (appended where none),
    sorted as `table` sorts."""
    keep = ~old.set_index(KEY).index.isin(new.set_index(KEY).index)
    frame = pd.concat([old[keep], new], ignore_index=True)
    return frame.sort_values(KEY, kind="stable")[COLUMNS].reset_index(drop=True)


def existing_table(cfg: DictConfig) -> pd.DataFrame | None:
    """With ``merge``, the table at ``csv`` to merge into (None if there is none yet); raises `ConfigError` for
    a file that is not one (checked before any work)."""
    csv = Path(cfg.csv)
    if not cfg.merge or not csv.is_file():
        return None
    try:
        old = pd.read_csv(csv)
    except (OSError, ValueError) as error:
        raise ConfigError("csv", str(csv), f"merge=true needs a readable baselines table: {error}") from None
    if list(old.columns) != COLUMNS:
        raise ConfigError(
            "csv", str(csv), "merge=true needs a baselines table with the columns of train.COLUMNS"
        )
    return old


def figure(results: list[dict[str, Any]]) -> Figure:
    """Grid evaluation return against training steps, per system; a line per seed, dots at safe successes."""
    frame = pd.concat([r["history"] for r in results], ignore_index=True)
    systems = sorted(frame["system"].unique())
    fig = Figure(figsize=(5.5 * len(systems), 4.0), layout="constrained")
    axes = fig.subplots(1, len(systems), squeeze=False)[0]
    for ax, system in zip(axes, systems, strict=True):
        part = frame[frame["system"] == system]
        for i, ((algorithm, variant), runs) in enumerate(part.groupby(["algorithm", "variant"], sort=True)):
            for j, (_, run) in enumerate(runs.groupby("seed", sort=True)):
                label = f"{algorithm}, {variant}" if j == 0 else None
                ax.plot(run["steps"], run["eval/return"], color=f"C{i}", lw=1, alpha=0.7, label=label)
                safe = run[run["eval/safe_success"] > 0]
                ax.plot(safe["steps"], safe["eval/return"], "o", color=f"C{i}", ms=3)
        ax.set_title(f"{system} (dots: safe success from every grid start)")
        ax.set_xlabel("training steps (true system)")
        ax.set_ylabel("grid evaluation return (mean action)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    return fig


def launch(cfg: DictConfig, overrides: Sequence[str], old: pd.DataFrame | None = None) -> pd.DataFrame:
    """The parent run, its jobs, the table (merged into ``old``, the existing table, if given) and the figure;
    returns the table."""
    uri = store.resolve_tracking_uri(cfg.tracking.uri, cfg.paths.mlflow_db)
    store.open_store(uri)
    commit, dirty = tracking.git_commit(ROOT)
    start, jobs = time.perf_counter(), plan(cfg)
    parent = tracking.start_parent(
        uri,
        cfg.tracking.experiment,
        "make baselines",
        cfg.paths.artifacts,
        {"git_commit": commit, "git_dirty": dirty},
    )
    with parent:
        parent.log_params(
            {"command": " ".join(overrides), "config": OmegaConf.to_container(cfg, resolve=True)}
        )
        parent.log_text(OmegaConf.to_yaml(cfg, resolve=True), "config.yaml")
        try:
            results = run_all(cfg, jobs, uri, parent.run_id)
        except BaseException:
            store.end_children(uri, parent.run_id, "KILLED")
            raise
        frame = table(results, parent.run_id, overrides, time.perf_counter() - start)
        csv = Path(cfg.csv)
        csv.parent.mkdir(parents=True, exist_ok=True)
        png = csv.with_suffix(".png")
        with tempfile.TemporaryDirectory() as tmp:
            if old is not None:
                frame, png = merged(old, frame), Path(tmp) / png.name
            frame.to_csv(csv, index=False)
            figure(results).savefig(png, dpi=120)
            parent.log_artifact(csv)
            parent.log_artifact(png)
        parent.log_metrics({"summary/wall_s": time.perf_counter() - start, "summary/runs": len(jobs)})
    wrote = f"merged into {csv}" if old is not None else f"table {csv} (+ {png.name})"
    print(
        f"parent run {parent.run_id} (make baselines) {parent.status} [{time.perf_counter() - start:.0f} s]: "
        f"{len(jobs)} runs, {wrote} | store {uri}, experiment {cfg.tracking.experiment}",
        flush=True,
    )
    return frame


def main(argv: Sequence[str] | None = None) -> None:
    overrides = list(sys.argv[1:] if argv is None else argv)
    signals.raise_on_signals()
    try:
        cfg = baseline_config.load(overrides)
        baseline_config.validate(cfg)
        old = existing_table(cfg)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    try:
        launch(cfg, overrides, old)
    except store.StoreError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt as stop:
        print(f"make baselines ended KILLED by {stop}", file=sys.stderr, flush=True)
        raise SystemExit(signals.exit_code(stop)) from None


if __name__ == "__main__":
    main()
