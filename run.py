"""safelearn runner: ``python run.py +experiment=exp1 zeta=0.1``, ``python run.py -m +experiment=exp1``.

Before Hydra launches anything, the command line is composed and checked (`check_command_line`): a bad key or
value exits with one line and no MLflow run. A multirun (``-m``) gets one parent run, created here in the
launching process, with one child run per job; afterwards the task's ``assemble`` step writes the sweep's
tables into the parent.
"""

from __future__ import annotations

import os
import sys

# Before torch loads: busy-waiting OpenMP threads slow small matrix work 10-20x on a loaded machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra
from omegaconf import DictConfig

from experiments import runner
from experiments.config import CONF_DIR, ConfigError, check_command_line, register_schema, sweep_overrides
from safelearn import tracking

register_schema()


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return runner.run(cfg)


def _user_overrides(argv: list[str]) -> tuple[list[str], bool]:
    multirun = any(a in ("-m", "--multirun") for a in argv)
    overrides = [a for a in argv if not a.startswith("-")]
    return overrides, multirun


def cli(argv: list[str]) -> None:
    if any(a in ("-h", "--help", "--hydra-help", "--info", "-c", "--cfg", "--resolve") for a in argv):
        main()
        return
    overrides, multirun = _user_overrides(argv)
    command = " ".join(o for o in overrides if not o.startswith("hydra"))  # what the report selects sweeps by
    try:
        if multirun:
            overrides = sweep_overrides(overrides)
        configs = check_command_line(overrides)
        for cfg in configs:
            runner.build(cfg)  # constructor arguments of env, model and explorer, before any run exists
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    if not multirun:
        main()
        return
    cfg = configs[0]
    uri = tracking.resolve_tracking_uri(cfg.tracking.uri, cfg.paths.mlflow_db)
    commit, dirty = tracking.git_commit()
    swept = " ".join(o for o in overrides if "," in o or "range(" in o or o.startswith("hydra/"))
    parent = tracking.start_parent(
        uri,
        cfg.tracking.experiment,
        run_name=f"sweep {swept}".strip(),
        artifact_root=cfg.paths.artifacts,
        tags={**runner.run_tags(cfg), "git_commit": commit, "git_dirty": dirty, "sweep": swept},
    )
    with parent:
        parent.log_params({"overrides": " ".join(overrides), "command": command})
        try:
            main()
        except SystemExit as done:
            if done.code not in (0, None):
                raise
        finally:
            os.environ.pop(tracking.PARENT_ENV, None)
        runner.assemble(cfg, parent)


if __name__ == "__main__":
    cli(sys.argv[1:])
