"""Whether the kernel choice changes the numbers: one run per variant of the pinned settings, metrics compared.

Each variant is a fresh process (the variables must be set before torch loads; `experiments.app.numerics`)
that runs the task of one run in memory, as benchmarks.iterations does, and prints every logged metric value.
Against the pinned settings, per variant: the cpu capability torch used, how many of the logged values differ
(of all steps), the largest relative difference of the task's returned (summary) metrics, and the task's CPU
time as a ratio to the pinned run's (what a setting costs; the processes run one after another).

    ATEN_CPU_CAPABILITY = default | avx512   ATen's scalar kernels | its AVX-512 ones (only on a CPU that has
                                             them: elsewhere the process dies of SIGILL)
    MKL_CBWR = COMPATIBLE                    MKL's one code path for every x86 CPU (the pin: AUTO,STRICT)
    OPENBLAS_CORETYPE = Sandybridge          numpy's OpenBLAS on its AVX kernels (the pin: Haswell, AVX2)
    OMP_NUM_THREADS = MKL_NUM_THREADS =      two threads
        OPENBLAS_NUM_THREADS = 2

Usage: python -m benchmarks.kernels [overrides ...]   (default: +experiment=exp3 episodes=2, Mountain Car)
"""

import json
import math
import os
import subprocess
import sys
import time

from experiments.app import numerics

VARIANTS = {
    "pinned": {},
    "ATEN_CPU_CAPABILITY=default": {"ATEN_CPU_CAPABILITY": "default"},
    "ATEN_CPU_CAPABILITY=avx512": {"ATEN_CPU_CAPABILITY": "avx512"},
    "MKL_CBWR=COMPATIBLE": {"MKL_CBWR": "COMPATIBLE"},
    "OPENBLAS_CORETYPE=Sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "2 threads": {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2"},
}
DEFAULT = ["+experiment=exp3", "episodes=2"]


def child(overrides: list[str]) -> None:
    """Run the task of `overrides` and print its metrics and the settings as one JSON line."""
    from experiments.app import runner
    from experiments.app.config import check_command_line
    from experiments.app.tracking import MemoryTracker

    numerics.pin_threads()
    (cfg,) = check_command_line(overrides)
    tracker = MemoryTracker()
    cpu = time.process_time()
    summary = runner.build_task(cfg.task)(runner.build(cfg), tracker)
    cpu = time.process_time() - cpu
    logged = {key: [v for _, v in values] for key, values in tracker.metrics.items()}
    print(json.dumps({"summary": summary, "logged": logged, "settings": numerics.settings(), "cpu": cpu}))


def variant(overrides: list[str], extra: dict[str, str]) -> dict:
    env = {**os.environ, **extra, "TQDM_DISABLE": "1"}
    command = [sys.executable, "-m", "benchmarks.kernels", "--child", *overrides]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def differences(ref: dict, other: dict) -> tuple[int, int, float]:
    """(logged values that differ, logged values, largest relative difference of the summary metrics)."""
    pairs = [
        (a, b) for key in ref["logged"] for a, b in zip(ref["logged"][key], other["logged"][key], strict=True)
    ]
    differ = sum(not (a == b or (math.isnan(a) and math.isnan(b))) for a, b in pairs)
    summary = [(ref["summary"][key], other["summary"][key]) for key in ref["summary"]]
    rel = [abs(a - b) / max(abs(a), 1e-300) for a, b in summary]
    return differ, len(pairs), max((r for r in rel if not math.isnan(r)), default=0.0)


def main(argv: list[str]) -> None:
    overrides = argv or DEFAULT
    flags = numerics.cpu_info("flags").split()
    names = [n for n in VARIANTS if "avx512" not in n or "avx512f" in flags]  # else SIGILL
    runs = {name: variant(overrides, VARIANTS[name]) for name in names}
    ref = runs["pinned"]
    print(f"run: {' '.join(overrides)}; CPU: {ref['settings']['cpu']}, AVX-512: {'avx512f' in flags}")
    for name, result in runs.items():
        differ, total, rel = differences(ref, result)
        capability = result["settings"]["torch.cpu_capability"]
        print(
            f"{name:30s} capability {capability:8s} {differ:5d} of {total} logged values differ, "
            f"summary max rel. diff {rel:.1e}, task CPU {result['cpu'] / ref['cpu']:.2f}x pinned"
        )


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        child(sys.argv[2:])
    else:
        main(sys.argv[1:])
