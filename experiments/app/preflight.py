"""Checks before any work that the config values cannot tell: every output directory can be written and the
tracking store answers (and is created and migrated here, once, before any job writes to it).

Each failure is one line naming the key or the path; run.py exits 2 and no run exists.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from omegaconf import DictConfig

from experiments.app import store
from experiments.app.config import output_dir
from experiments.errors import ConfigError


def unwritable(path: str | Path) -> str | None:
    """Why nothing can be written at ``path`` (or, when it does not exist yet, in its nearest existing ancestor,
    where it would be created), or None if it can."""
    target = Path(path).resolve()
    existing = next(p for p in (target, *target.parents) if p.exists())
    if not existing.is_dir():
        return f"{existing} is not a directory"
    try:
        tempfile.TemporaryFile(dir=existing).close()
    except OSError as error:
        return f"cannot write in {existing} ({error.strerror})"
    return None


def check(cfg: DictConfig, overrides: list[str], multirun: bool) -> str:
    """Check the output directories and open the store of the run(s) the command line describes.

    Returns:
        The tracking URI.

    Raises:
        ConfigError: an output directory that cannot be written, named by its key.
        store.StoreError: the store cannot be used (one line naming the URI or the file).
    """
    uri = store.resolve_tracking_uri(cfg.tracking.uri, cfg.paths.mlflow_db)
    dirs = [("paths.root", cfg.paths.root), output_dir(overrides, multirun)]
    artifacts = store.artifact_root(uri, cfg.paths.artifacts)  # of experiments created in this store
    if artifacts is not None:
        dirs.append(("paths.artifacts", artifacts))
    for key, path in dirs:
        problem = unwritable(path)
        if problem:
            raise ConfigError(key, path, problem)
    store.open_store(uri)
    return uri
