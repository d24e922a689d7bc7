"""How long run.py takes to answer without running anything, as a ratio to ``python -c "import torch"``.

Each command is a fresh process (its imports are what it costs), timed as a wall time, best of ``--repeats``
(the machine is shared), and interleaved with the baseline, so that load moves both alike:

    python -c "import torch"        the baseline: what every run pays before it does anything
    python run.py zeta=-1           a bad-input refusal (exit 2, one line)
    python run.py --help            Hydra's help
    python run.py --cfg job         the composed config
    python run.py +experiment=exp3 --cfg job

run.py checks the command line before torch and MLflow are imported, so each of them should stay below 1x.

Usage: python -m benchmarks.cli [--repeats N]      (default: best of 3)
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tabulate import tabulate

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ["-c", "import torch"]
COMMANDS = {
    "refusal": ["run.py", "zeta=-1"],
    "--help": ["run.py", "--help"],
    "--cfg job": ["run.py", "--cfg", "job"],
    "--cfg job, exp3": ["run.py", "+experiment=exp3", "--cfg", "job"],
}


def seconds(args: list[str], root: str) -> float:
    """Wall time of one ``python <args>`` process run from the project directory (its paths under ``root``)."""
    env = {**os.environ, "SAFELEARN_ROOT": root}
    start = time.perf_counter()
    subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, check=False, timeout=300)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="processes per command (the best one counts)")
    args = parser.parse_args(argv)
    best = {name: math.inf for name in ["import torch", *COMMANDS]}
    with tempfile.TemporaryDirectory() as root:
        for _ in range(args.repeats):
            for name, command in [("import torch", BASELINE), *COMMANDS.items()]:
                best[name] = min(best[name], seconds(command, root))
    base = best["import torch"]
    rows = [
        [name, f"{t:.2f}", f"{t / base:.2f}x", " ".join(COMMANDS.get(name, BASELINE))]
        for name, t in best.items()
    ]
    print(
        f'run.py\'s answers without a run, best of {args.repeats}; baseline: python -c "import torch", {base:.2f} s'
    )
    print(tabulate(rows, headers=["command", "s", "vs import torch", "python ..."], disable_numparse=True))
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
