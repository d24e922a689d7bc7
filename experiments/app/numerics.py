"""The process settings that a job's floating-point results depend on, pinned before torch is imported.

torch's CPU build does its BLAS and LAPACK in a bundled oneMKL and its elementwise kernels in ATen, numpy (the
actor-critic steps, CMA-ES) in a bundled OpenBLAS, each vectorised for the CPU it finds; all choose code paths,
and the thread count changes the order of reductions:

    OMP_NUM_THREADS, MKL_NUM_THREADS,      one thread per job (and `torch.set_num_threads` in every job)
    OPENBLAS_NUM_THREADS = 1
    MKL_CBWR = AUTO,STRICT                 MKL's conditional numerical reproducibility: the kernels MKL picks for
                                           this kind of CPU, the same bits whatever the arrays' alignment
                                           (COMPATIBLE would fix one code path on every x86 CPU, at
                                           2.2x the CPU of the CMA-ES searches)
    ATEN_CPU_CAPABILITY = avx2             ATen's AVX2 kernels also on an AVX-512 machine (left unset on a CPU
                                           without AVX2, where they stop the process with SIGILL)
    OPENBLAS_CORETYPE = Haswell            OpenBLAS's AVX2 kernels (what it picks on AVX2 CPUs, Intel and AMD)
                                           also on an AVX-512 machine (left unset without AVX2, as ATen's)
    OMP_WAIT_POLICY = PASSIVE              speed only: busy-waiting threads slow small matrix work on a loaded machine

`pinned` keeps a variable that is already set, so a deliberate override shows in the run's tags (`settings`).
Entry points apply it before their first torch import: run.py, the tests, the benchmarks, the report.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

PINNED = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MKL_CBWR": "AUTO,STRICT",
    "ATEN_CPU_CAPABILITY": "avx2",
    "OPENBLAS_NUM_THREADS": "1",
    "OPENBLAS_CORETYPE": "Haswell",
    "OMP_WAIT_POLICY": "PASSIVE",
}
AVX2_ONLY = ("ATEN_CPU_CAPABILITY", "OPENBLAS_CORETYPE")  # pinned only on a CPU with AVX2


def pinned(environ: Mapping[str, str]) -> dict[str, str]:
    """`PINNED` with the values `environ` already sets; ``os.environ.update(pinned(os.environ))`` before torch."""
    pins = {key: environ.get(key, value) for key, value in PINNED.items()}
    if "avx2" not in cpu_info("flags").split():
        for key in AVX2_ONLY:
            if key not in environ:
                del pins[key]
    return pins


def pin_threads() -> None:
    """torch's intra-op threads to OMP_NUM_THREADS (1 when pinned), whatever changed them since start-up."""
    import torch  # here, not at the top: importing this module must not load torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", PINNED["OMP_NUM_THREADS"])))


def _openblas() -> str:
    """numpy's OpenBLAS: its version and the kernel set it runs (``0.3.31 Haswell``); "unknown" without it."""
    from threadpoolctl import threadpool_info

    found = [i for i in threadpool_info() if i.get("internal_api") == "openblas"]
    return f"{found[0].get('version')} {found[0].get('architecture')}" if found else "unknown"


def cpu_info(field: str) -> str:
    """A field of the first CPU in /proc/cpuinfo (``model name``, ``flags``); empty where there is none."""
    try:
        with open("/proc/cpuinfo") as info:
            return next((ln.split(":", 1)[1].strip() for ln in info if ln.split(":")[0].strip() == field), "")
    except OSError:
        return ""


def settings() -> dict[str, str]:
    """Tags of what the numbers depended on: the pinned variables as set, torch's threads, kernels and CPU."""
    import torch

    tags = {f"env.{key}": os.environ.get(key, "unset") for key in PINNED}
    tags.update(
        {
            "torch.version": torch.__version__,
            "torch.num_threads": str(torch.get_num_threads()),
            "torch.cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch.mkl": str(torch.backends.mkl.is_available()),
            "numpy.openblas": _openblas(),
            "cpu": cpu_info("model name"),
        }
    )
    return tags
