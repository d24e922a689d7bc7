"""SIGINT and SIGTERM end every open run KILLED: in every process of a run both raise `Interrupted`.

Python turns SIGINT (Ctrl-C) into KeyboardInterrupt, but SIGTERM (what ``kill``, Slurm and ``docker stop`` send)
ends the process at once: no ``finally`` runs, and its MLflow runs stay RUNNING for good. `raise_on_signals`
makes both raise `Interrupted`, a KeyboardInterrupt, so the tracker's context manager ends the run KILLED. The
runner installs it in the launching process and in every job (joblib/loky workers, submitit jobs); the launching
process then stops the workers and ends what they left RUNNING (`experiments.app.sweep`). This holds for a process
started in the background of a script too, which inherits SIGINT ignored: ``kill -INT`` still stops it.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; ``exit_code`` is the shell's 128 + signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


def raise_on_signals() -> None:
    """Make SIGINT and SIGTERM raise `Interrupted` in this process (a no-op outside the main thread, where
    Python cannot install handlers)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for signum in SIGNALS:
        signal.signal(signum, _raise)


def exit_code(stop: KeyboardInterrupt) -> int:
    """128 + the signal number (SIGINT for a plain KeyboardInterrupt), as a shell reports a killed command."""
    return 128 + int(getattr(stop, "signum", signal.SIGINT))
