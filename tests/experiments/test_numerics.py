"""The pinned numerics (`experiments.app.numerics`): run.py sets them before torch loads, an override is kept."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from harness import ROOT, job_env

from experiments.app import numerics

pytestmark = pytest.mark.e2e  # run.py imported in a subprocess

PROBE = (
    "import json, run, torch; from experiments.app import numerics; "
    "print(json.dumps({**numerics.settings(), 'startup_threads': torch.get_num_threads()}))"
)
LATE = "import torch, os; os.environ['OMP_NUM_THREADS'] = '1'; print(torch.get_num_threads())"


def probe(tmp_path, code: str = PROBE, **extra: str) -> str:
    env = job_env(tmp_path, **extra)  # without the pinned variables
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_importing_run_py_pins_the_numerics_before_torch_loads(tmp_path):
    tags = json.loads(probe(tmp_path))
    # torch's OpenMP reads OMP_NUM_THREADS when torch loads: set later, it has no effect (on 2+ cores)
    assert tags["startup_threads"] == 1 and tags["torch.num_threads"] == "1"
    assert tags["env.MKL_CBWR"] == "AUTO,STRICT" and tags["env.MKL_NUM_THREADS"] == "1"
    if "avx2" in numerics.cpu_info("flags").split():  # else left unset: the AVX2 kernels would be SIGILL
        assert tags["env.ATEN_CPU_CAPABILITY"] == "avx2" and tags["torch.cpu_capability"] == "AVX2"
        assert tags["env.OPENBLAS_CORETYPE"] == "Haswell" and tags["numpy.openblas"].endswith(" Haswell")
    assert tags["env.OPENBLAS_NUM_THREADS"] == "1"


def test_a_variable_set_before_is_kept_and_recorded(tmp_path):
    tags = json.loads(
        probe(tmp_path, ATEN_CPU_CAPABILITY="default", MKL_CBWR="AUTO", OPENBLAS_CORETYPE="Sandybridge")
    )
    assert tags["env.ATEN_CPU_CAPABILITY"] == "default" and tags["torch.cpu_capability"] == "DEFAULT"
    assert tags["numpy.openblas"].endswith(" Sandybridge")  # OpenBLAS runs the kernel set it is told
    assert tags["env.MKL_CBWR"] == "AUTO" and tags["env.OMP_NUM_THREADS"] == "1"


def test_the_thread_count_must_be_set_before_torch_loads(tmp_path):
    if (os.cpu_count() or 1) > 1:  # so the first test's startup_threads would see a late pin
        assert probe(tmp_path, LATE) != "1"
