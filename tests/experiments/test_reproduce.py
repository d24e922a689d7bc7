"""experiments/reproduce.sh (`make reproduce`): its two lanes, SEEDS, and how a failure or an interrupt ends it.

The sweeps are stood in for by a fake interpreter (PY) that logs its arguments, so these take seconds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "experiments" / "reproduce.sh"
RL = ("+experiment=exp2 ", "+experiment=exp2_pendulum", "+experiment=exp3")


def fake_python(tmp_path: Path, body: str) -> Path:
    """A PY that appends its arguments (one call per line) and its pid to calls.log, then runs ``body``."""
    py = tmp_path / "py"
    py.write_text(f'#!/usr/bin/env bash\necho "$$ $*" >> {tmp_path}/calls.log\n{body}\n')
    py.chmod(0o755)
    return py


def run(tmp_path: Path, py: Path, **env: str) -> subprocess.Popen:
    full = {**os.environ, "SAFELEARN_ROOT": str(tmp_path), "PY": str(py), **env}
    return subprocess.Popen(
        ["bash", str(SCRIPT)], env=full, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def calls(tmp_path: Path) -> list[str]:
    log = tmp_path / "calls.log"
    return [line.split(" ", 1)[1] for line in log.read_text().splitlines()] if log.exists() else []


def test_every_sweep_runs_then_the_report_with_the_seeds_given(tmp_path):
    proc = run(tmp_path, fake_python(tmp_path, "exit 0"), SEEDS="0,1,2,3,4")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    made = calls(tmp_path)
    from experiments.report.write import sections

    expected = {f"+experiment={section.sweep}" for section in sections() if not section.combined}
    sweeps = made[:-1]
    assert made[-1] == "-m experiments.report" and {line.split()[2] for line in sweeps} == expected
    for line in sweeps:
        if line.startswith(tuple(f"run.py -m {p}" for p in RL)):
            assert line.endswith("seed=0,1,2,3,4"), line
        else:  # Experiment 1 keeps its own seeds 0-4, the shielded sweep its 0-2 (conf/experiment/exp2_shield.yaml)
            assert "seed=" not in line, line
    assert "run.py -m +experiment=exp2_shield" in sweeps
    assert sum(" took " in line for line in out.splitlines()) == len(expected) == len(sweeps)
    assert "s of wall time" in out.splitlines()[-1]


def test_the_default_is_the_five_seed_protocol_and_says_so(tmp_path):
    proc = run(tmp_path, fake_python(tmp_path, "exit 0"))
    out, _ = proc.communicate(timeout=60)
    assert "run.py -m +experiment=exp3 seed=0,1,2,3,4" in calls(tmp_path)
    assert "Experiments 2-3 over seeds 0,1,2,3,4" in out.splitlines()[0]


def test_bad_seeds_are_refused_before_any_sweep(tmp_path):
    proc = run(tmp_path, fake_python(tmp_path, "exit 0"), SEEDS="0 1")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and calls(tmp_path) == []
    assert err.splitlines() == ["error: SEEDS must be a comma-separated list of seeds, e.g. 0,1,2; got '0 1'"]


def test_a_failed_sweep_stops_the_other_lane_and_writes_no_report(tmp_path):
    # lane b's first sweep fails once lane a's first one is running (both have logged their call)
    wait = f'while [ "$(wc -l < {tmp_path}/calls.log)" -lt 2 ]; do sleep 0.05; done'
    body = f'case "$*" in *exp3_pendulum_cma*) sleep 5;; *exp3*) {wait}; exit 1;; *) sleep 5;; esac'
    proc = run(tmp_path, fake_python(tmp_path, body))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "make reproduce: a sweep failed; results/ left as it was" in err
    made = calls(tmp_path)
    assert len(made) == 2 and not any("experiments.report" in c for c in made)  # lane a went no further


def test_sigterm_ends_both_lanes(tmp_path):
    proc = run(tmp_path, fake_python(tmp_path, "sleep 30"))
    deadline = time.monotonic() + 20
    while len(calls(tmp_path)) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 130 and "interrupted; stopping both lanes" in err
    pids = [int(line.split()[0]) for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert len(pids) == 2
    for pid in pids:  # both stand-in sweeps are gone, not left running
        assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text().split()[2]
