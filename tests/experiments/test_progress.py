"""Long work shows its progress on stderr, with an ETA only where it holds: a CMA-ES search a bar over its
generations (they cost alike), the Algorithm-3 loop a bar over its iterations without one (they do not: the first
search is the longest), a row of Table 4.3 a bar over its stages."""

from __future__ import annotations

import functools
import re

import pytest
import tqdm

from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.tracking import MemoryTracker
from experiments.tasks import exp1, safe_rl
from safelearn.agents.optimizers import cma

CMA = [
    "+experiment=exp3_cma",
    "episodes=2",
    "horizon=40",
    "task.n_init=30",
    "task.explore_horizon=10",
    "optimizer.generations=3",
    "optimizer.warm_generations=1",
    "optimizer.warm_every=1",
    "optimizer.popsize=4",
    "optimizer.starts=2",
    "optimizer.horizon=30",
]


def run_task(overrides: list[str]) -> dict[str, float]:
    (cfg,) = check_command_line(overrides)
    return runner.build_task(cfg.task)(runner.build(cfg), MemoryTracker())


def frames(text: str) -> list[str]:
    """The states a tqdm bar was drawn in (it redraws in place with carriage returns)."""
    return [f.strip() for f in re.split(r"[\r\n]", text) if f.strip()]


@pytest.fixture(autouse=True)
def every_update(monkeypatch):
    """Draw every update of a bar (tqdm otherwise skips those within 0.1 s of the last)."""
    for module in (cma, exp1, safe_rl):
        monkeypatch.setattr(module, "tqdm", functools.partial(tqdm.tqdm, mininterval=0, miniters=1))


def test_a_cma_es_search_shows_its_generations_with_an_eta_and_the_loop_its_iterations_without(capsys):
    run_task(CMA)
    drawn = frames(capsys.readouterr().err)
    first = [f for f in drawn if f.startswith("CMA-ES, iteration 1:")]
    assert any(" 1/3 [" in f and "<" in f and "generation" in f for f in first), first  # elapsed<remaining
    assert any(f.startswith("CMA-ES, iteration 2:") and "/1 [" in f for f in drawn)  # the warm start's one
    outer = [f for f in drawn if f.startswith("exp3 MountainCarEnv:")]
    assert any("2/2 iterations [" in f for f in outer), outer
    assert not any("<" in f for f in outer), outer  # no ETA: iterations differ in cost


def test_a_row_of_table_4_3_shows_its_stages(capsys):
    run_task(["+experiment=exp1", "task.n_pairs=40", "task.n_init=30"])
    drawn = frames(capsys.readouterr().err)
    stages = [f for f in drawn if f.startswith("exp1 MountainCarEnv:")]
    for stage in ("pair set and its labels", "GP fit", "verification", "figure"):
        assert any(f.endswith(stage) for f in stages), (stage, stages)
    assert any(" 4/4 stages " in f for f in stages), stages
