"""`python -m experiments.filter_check`: random actions behind SafetyFilter, counted against the system's own
unsafe set; the pendulum's sector checked by its geometry, independently of the system's barriers."""

from __future__ import annotations

import math
import re

import pytest

from experiments import filter_check


def test_random_actions_behind_the_default_filter_stay_out_of_the_pendulums_sector(capsys, monkeypatch):
    """One episode: the printed line counts 0 unsafe states, and no visited angle lies within π/8 of π/4."""
    angles = []
    step = filter_check.SafetyFilter.step

    def spy(self, action):
        out = step(self, action)
        angles.append(float(self.unwrapped.state[0]))
        return out

    monkeypatch.setattr(filter_check.SafetyFilter, "step", spy)
    line = filter_check.main(["safelearn/Pendulum-v0", "--episodes", "1"])
    steps = int(re.search(r"(\d+) steps", line).group(1))
    assert (
        steps == len(angles) > 0 and ", 0 unsafe states" in line and "(backup the default extremes)" in line
    )
    assert all(abs((a - math.pi / 4 + math.pi) % (2 * math.pi) - math.pi) >= math.pi / 8 for a in angles)
    assert capsys.readouterr().out.strip() == line


def test_an_lqr_r_for_a_system_without_an_lqr_backup_is_refused(capsys):
    with pytest.raises(SystemExit) as stop:
        filter_check.main(["safelearn/Pendulum-v0", "--lqr-r", "2"])
    assert stop.value.code == 2 and "has no LQR backup" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["safelearn/Pendulum-v0", "--hold", "0"], "argument --hold: must be an integer >= 1, got 0"),
        (["safelearn/Pendulum-v0", "--episodes", "0"], "argument --episodes: must be an integer >= 1, got 0"),
        (["safelearn/Pendulum-v0", "--seed", "-1"], "argument --seed: must be an integer >= 0, got -1"),
        (["safelearn/Nope-v0"], "gym_id=safelearn/Nope-v0: Environment `Nope` doesn't exist"),
        (["Pendulum-v1"], "gym_id=Pendulum-v1: env=Pendulum-v1: SafetyFilter needs a safelearn system"),
        (["safelearn/Quadrotor2D-v0", "--lqr-r", "0"], "--lqr-r=0: must be a finite number > 0"),
    ],
)
def test_a_bad_argument_is_one_line_and_exit_2_before_any_step(capsys, args, message):
    with pytest.raises(SystemExit) as stop:
        filter_check.main(args)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert stop.value.code == 2 and message in lines[-1]
    assert lines[-1].startswith("python -m experiments.filter_check: error: ")


def test_the_line_names_no_backup_where_the_system_has_none(capsys, monkeypatch):
    """A system without a `DEFAULTS` entry runs behind the filter alone, and the line says so."""
    monkeypatch.delitem(filter_check.DEFAULTS, "pendulum")
    line = filter_check.main(["safelearn/Pendulum-v0", "--episodes", "1"])
    assert line.endswith("(backup none)") and "backups=0" in line
