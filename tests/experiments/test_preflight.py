"""A bad command line, directory or store fails before any work: exit 2, one line naming the key, URI or path,
and no MLflow run (run.py's `cli` in this process: everything here happens before Hydra starts)."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from harness import job_env, run_command

from experiments.app.schema import group_options

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (["p=1.5"], "error: p=1.5: must be in the open interval (0, 1)"),
        (["zeta=-1"], "error: zeta=-1.0: must be a finite number >= 0"),
        (["env=nope"], f"error: env=nope: unknown env; allowed: {', '.join(group_options('env'))}"),
        (["+typo_key=1"], "error: typo_key=1: no such config key; top-level keys: seed, p,"),
        (["+tracking.resum=false"], "error: tracking.resum=False: no such config key; tracking keys:"),
        (["env.alpha=abc"], "error: env: alpha must be a number, got 'abc'"),  # the constructor's own check
        (["env.k_alpha=[a,b]"], "error: env: k_alpha must be a sequence of numbers, got ['a', 'b']"),
        (
            ["+env.colour=red"],
            "error: env.colour=red: no such argument of MountainCarEnv; allowed: alpha, beta,",
        ),
        (["+model.lr=-1"], "error: model: lr must be positive and finite; got -1"),
        (["bound=gaussian", "p=0.3"], "error: p=0.3: with bound=gaussian must be > 0.5"),
        (["tracking.experiment=''"], "error: tracking.experiment='': must be a non-empty name"),
        (
            ["zeta=${nope}"],
            "error: zeta: its interpolation does not resolve (Interpolation key 'nope' not found)",
        ),
        (["hydra.run.dir=/proc/forbidden"], "error: hydra.run.dir=/proc/forbidden: cannot write in /proc ("),
        (
            ["-m", "seed=0,1", "hydra.sweep.dir=/proc/forbidden"],
            "error: hydra.sweep.dir=/proc/forbidden: cannot",
        ),
        (["paths.root=/proc/nope"], "error: paths.root=/proc/nope: cannot write in /proc ("),
        (["paths.artifacts=/proc/art"], "error: paths.artifacts=/proc/art: cannot write in /proc ("),
        (
            ["tracking.uri=sqlite:////nonexistent/dir/x.db"],
            "error: tracking store sqlite:////nonexistent/dir/x.db: directory /nonexistent/dir does not exist",
        ),
    ],
)
def test_bad_input_is_one_line_and_no_run(cli, tmp_path, args, line):
    code, lines = cli(*args)
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith(line), lines
    assert not (tmp_path / "mlflow.db").exists()  # no store, so no run either
    assert not Path("/nonexistent").exists()  # a store directory is never created


def slope(damping: float = 0.1, k_alpha: tuple[float, ...] = (1.0, 2.0)) -> float:
    """A new system's constructor with no argument checks of its own (its float() raises the ValueError)."""
    return float(damping) + sum(float(k) for k in k_alpha)


def test_a_value_a_new_systems_constructor_trips_over_is_one_line(cli, tmp_path, monkeypatch):
    from experiments.app import config

    conf = tmp_path / "conf"
    shutil.copytree(config.CONF_DIR, conf)
    (conf / "env" / "slope.yaml").write_text(f"_target_: {__name__}.slope\ndamping: 0.1\n")
    monkeypatch.setattr(config, "CONF_DIR", conf)
    code, lines = cli("env=slope", "env.damping=abc")
    assert code == 2 and lines == [
        "error: env.damping=abc: must be a number (slope: could not convert string to float: 'abc')"
    ]
    code, lines = cli("env=slope", "+env.k_alpha=[1,b]")
    assert code == 2 and lines[0].startswith("error: env.k_alpha=[1, 'b']: must be a list of numbers (slope:")
    assert not (tmp_path / "mlflow.db").exists()


def test_an_output_directory_that_is_a_file_is_named(cli, tmp_path):
    file = tmp_path / "taken"
    file.write_text("not a folder\n")
    for key in ("paths.root", "hydra.run.dir"):
        code, lines = cli(f"{key}={file}")
        assert code == 2 and lines == [f"error: {key}={file}: {file} is not a directory"]
    code, lines = cli(f"hydra.run.dir={file}/run")  # its nearest existing ancestor is the file
    assert code == 2 and lines == [f"error: hydra.run.dir={file}/run: {file} is not a directory"]
    assert not (tmp_path / "mlflow.db").exists()


def test_a_task_target_that_cannot_be_imported_is_refused_before_any_store_exists(cli, tmp_path):
    code, lines = cli("task._target_=experiments.tasks.rollout.nope")
    assert code == 2 and lines == [
        "error: task._target_=experiments.tasks.rollout.nope: cannot be imported (ModuleNotFoundError: No "
        "module named 'experiments.tasks.rollout.nope'; 'experiments.tasks.rollout' is not a package)"
    ]
    assert not (tmp_path / "mlflow.db").exists()


def test_every_job_of_a_sweep_is_built_before_any_run(cli, tmp_path):
    """The second job's constructor refuses its value: nothing is launched and no store is created."""
    code, lines = cli("-m", "+model.lr=0.1,-1")
    assert code == 2 and lines == ["error: model: lr must be positive and finite; got -1"]
    assert not (tmp_path / "mlflow.db").exists()


def test_a_multirun_launches_the_experiment_files_sweep_and_records_the_command_without_launcher_settings(
    cli, store, monkeypatch
):
    """What the parent run is named and tagged by: every job of the experiment file's sweep (its
    ``hydra.sweeper.params`` beside the command line's), and the command the report selects sweeps by."""
    from experiments.app import sweep

    launched = []

    def launch(main, configs, overrides, command):
        launched.append(([c.zeta for c in configs], overrides, command))
        raise SystemExit(0)

    monkeypatch.setattr(sweep, "launch", launch)
    code, lines = cli("-m", "+experiment=exp1", "seed=0", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    assert code == 0 and lines == []
    assert launched == [
        (
            [0.01, 0.1, 1.0, 10.0],
            [
                "+experiment=exp1",
                "seed=0",
                "hydra/launcher=joblib",
                "hydra.launcher.n_jobs=2",
                "zeta=0.01,0.1,1,10",
            ],
            "+experiment=exp1 seed=0",
        )
    ]


@pytest.mark.parametrize("bad", ["lam=-1", "optimizer=nope", "optimizer.gamma=2"])
def test_bad_policy_optimisation_input_is_one_line_and_no_run(cli, tmp_path, bad):
    code, lines = cli("+experiment=exp2", bad)
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"error: {bad.split('.')[0].split('=')[0]}")
    assert not (tmp_path / "mlflow.db").exists()


def test_an_unreachable_server_fails_within_seconds(cli, tmp_path):
    start = time.perf_counter()
    code, lines = cli("tracking.uri=http://127.0.0.1:9")  # nothing listens on the discard port
    assert time.perf_counter() - start < 20
    assert code == 2
    assert lines == [
        "error: tracking server http://127.0.0.1:9 is not usable: [Errno 111] Connection refused"
    ]
    assert "MLFLOW_HTTP_REQUEST_MAX_RETRIES" not in os.environ  # the quick check does not leak into the jobs


@pytest.mark.parametrize(
    "content",
    [b"not a database\n" * 50, b"SQLite format 3\x00" + b"\x13garbage" * 200],
    ids=["text", "header"],
)
def test_a_corrupt_store_is_named(cli, tmp_path, content):
    db = tmp_path / "mlflow.db"
    db.write_bytes(content)
    code, lines = cli("episodes=1")
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"error: tracking store sqlite:///{db}") and str(db) in lines[0]
    assert db.read_bytes() == content  # left as it was


def test_reproduce_checks_that_results_can_be_written_before_any_sweep():
    # PY=false: were the check missing, the first sweep would fail with exit 1 instead (and run nothing)
    env = {**os.environ, "SAFELEARN_ROOT": "/proc/nope", "PY": "false"}
    out = subprocess.run(
        ["bash", str(ROOT / "experiments" / "reproduce.sh")],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.splitlines() == [
        "error: /proc/nope/results is not writable (make reproduce writes its tables and figures there)"
    ]


HEAVY = (
    "torch",
    "gpytorch",
    "mlflow",
    "sqlalchemy",
    "pandas",
    "matplotlib",
    "safelearn",
)  # seconds of imports


@pytest.mark.e2e
@pytest.mark.parametrize(
    ("args", "code", "first"),
    [
        (["zeta=-1"], 2, "error: zeta=-1.0: must be a finite number >= 0"),
        (["p=1.5", "seed=-3"], 2, "error: p=1.5: must be in the open interval (0, 1)"),
        (["env=nope"], 2, "error: env=nope: unknown env; allowed: "),
        (
            ["+experiment=exp3_cma", "optimizer.popsiz=10"],
            2,
            "error: optimizer.popsiz=10: no such config key;",
        ),
        (["-m", "+experiment=exp1", "zeta=0.1,-1"], 2, "error: zeta=-1.0: must be a finite number >= 0"),
        (["--help"], 0, None),
        (["--cfg", "job"], 0, None),
        (["+experiment=exp3", "--cfg", "job"], 0, None),
        (
            ["+experiment=exp3_cma", "env.geometry.polcy=3", "--cfg", "job"],
            2,
            "error: env.geometry.polcy=3: no such config key; env.geometry keys: pairs,",
        ),
        (["--info", "defaults", "+experiment=exp1", "zeta=-1"], 2, "error: zeta=-1.0: must be a finite"),
        (["--info", "defaults", "+experiment=exp1"], 0, None),
        (["-m", "+experiment=exp1", "--cfg", "job"], 2, "error: -m: Hydra takes one of -m/--multirun, --cfg"),
    ],
)
def test_the_command_line_is_checked_and_answered_before_torch_and_mlflow_load(tmp_path, args, code, first):
    """A refusal, --help and --cfg come from Hydra and the schema alone: none of the libraries that take seconds
    to import is imported (python -X importtime lists every module a process imports). --cfg and --info check
    the command line first (a flag's value, such as --info's ``defaults``, is not an override)."""
    command = run_command(*args)
    out = subprocess.run(
        [command[0], "-X", "importtime", *command[1:]],
        cwd=ROOT,
        env=job_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = out.stderr.splitlines()
    imported = {ln.rsplit("|", 1)[-1].strip() for ln in lines if ln.startswith("import time:")}
    assert out.returncode == code, out.stderr[-2000:]
    assert sorted(m for m in imported if m.split(".")[0] in HEAVY) == []
    errors = [ln for ln in lines if not ln.startswith("import time:") and ln.strip()]
    assert errors == [] if first is None else (len(errors) == 1 and errors[0].startswith(first)), errors
    assert not (tmp_path / "mlflow.db").exists()
