"""safelearn runner: ``python run.py +experiment=exp1 zeta=0.1``, ``python run.py -m +experiment=exp1``.

Before Hydra launches anything, the command line is checked in two steps. First, before torch and MLflow are
imported (a second, not the imports' five to ten): every job's config is composed and its knobs, keys, groups and
interpolations are checked (`check_command_line` with ``typed=False``, the task schemas left out); ``--help``
answers from this step too, and ``--cfg`` and ``--info`` after its check. Then, with the libraries loaded, the
task schemas, the objects built once, the output directories and the tracking store (`preflight.check`, which
creates and migrates a new store). A bad key, value, directory or store exits 2 with one line and no MLflow run.
A multirun (``-m``) gets one parent run with one child run per job (`experiments.app.sweep`); afterwards the
task's ``assemble`` step writes the sweep's tables into the parent. SIGINT and SIGTERM end every run KILLED and
exit 128 + the signal number (`experiments.app.signals`).
"""

from __future__ import annotations

import os
import sys
from typing import NoReturn

from experiments.app import numerics

os.environ.update(numerics.pinned(os.environ))  # before torch loads: threads, MKL and ATen kernels

import hydra
from omegaconf import DictConfig

from experiments.app import signals, warning_lines
from experiments.app.config import check_command_line, sweep_overrides
from experiments.app.schema import CONF_DIR, register_schema
from experiments.errors import ConfigError

HYDRA_FLAGS = ("-h", "--help", "--hydra-help", "--info", "-c", "--cfg", "--resolve")
HELP_FLAGS = ("-h", "--help", "--hydra-help")
# Hydra's flags that take a value (--info only one of these), which is not an override.
VALUE_FLAGS = ("-c", "--cfg", "-p", "--package")
INFO_VALUES = ("all", "config", "defaults", "defaults-tree", "plugins", "searchpath")


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from experiments.app import runner  # torch and MLflow: only once a run starts

    return runner.run(cfg)


def _user_overrides(argv: list[str]) -> tuple[list[str], bool]:
    """The overrides of a command line (flags and their values left out) and whether it is a multirun."""
    multirun = any(a in ("-m", "--multirun") for a in argv)
    values = {
        i + 1
        for i, a in enumerate(argv[:-1])
        if a in VALUE_FLAGS or (a == "--info" and argv[i + 1] in INFO_VALUES)
    }
    overrides = [a for i, a in enumerate(argv) if not a.startswith("-") and i not in values]
    return overrides, multirun


def _refuse(error: Exception) -> NoReturn:
    print(f"error: {error}", file=sys.stderr)
    raise SystemExit(2) from None


def cli(argv: list[str]) -> None:
    register_schema(typed=False)  # the command line is read before torch and MLflow load
    overrides, multirun = _user_overrides(argv)
    if any(a in HYDRA_FLAGS for a in argv):
        if not any(a in HELP_FLAGS for a in argv):  # --cfg, --info: of a command line that composes
            if multirun:
                _refuse(
                    ConfigError("-m", ..., "Hydra takes one of -m/--multirun, --cfg and --info at a time")
                )
            try:
                check_command_line(sweep_overrides(overrides) if multirun else overrides, typed=False)
            except ConfigError as error:
                _refuse(error)
        main()
        return
    signals.raise_on_signals()
    warning_lines.install()
    command = " ".join(o for o in overrides if not o.startswith("hydra"))  # what the report selects sweeps by
    try:
        if multirun:
            overrides = sweep_overrides(overrides)
        check_command_line(overrides, typed=False)  # the knobs, keys and groups of every job
    except ConfigError as error:
        _refuse(error)
    except KeyboardInterrupt as stop:
        raise SystemExit(signals.exit_code(stop)) from None
    from experiments.app import preflight, runner, sweep  # torch and MLflow load here
    from experiments.app.store import StoreError

    try:
        configs = check_command_line(overrides)
        for cfg in configs:
            runner.build(cfg)  # constructor arguments of env, model and explorer, before any run exists
            runner.build_task(cfg.task)
        preflight.check(configs[0], overrides, multirun)
    except (ConfigError, StoreError) as error:
        _refuse(error)
    except KeyboardInterrupt as stop:
        raise SystemExit(signals.exit_code(stop)) from None
    try:
        if multirun:
            sweep.launch(main, configs, overrides, command)
        else:
            main()
    except KeyboardInterrupt as stop:
        raise SystemExit(signals.exit_code(stop)) from None


if __name__ == "__main__":
    cli(sys.argv[1:])
