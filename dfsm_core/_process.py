"""Starting and waiting for an external program (OpenFAST, TurbSim): :func:`run_process`.

Its own process group, a wall-clock limit, cooperative cancellation (:mod:`dfsm_core.cancel`),
and never a process left running when the caller stops.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time as _time
from typing import Callable, Mapping

from .cancel import checkpoint, current_check

__all__ = ["run_process"]


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the process group started for ``proc`` (OpenFAST and whatever it started), then reap it."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(Exception):
        proc.wait(timeout=10)


def _wait(proc: subprocess.Popen, time_limit_s: float, stop: Callable[[], bool] | None) -> int:
    """``proc``'s return code; :class:`subprocess.TimeoutExpired` beyond ``time_limit_s``,
    :class:`~dfsm_core.cancel.Cancelled` when ``stop`` says so (asked every 0.5 s)."""
    if stop is None:
        return proc.wait(timeout=time_limit_s)
    deadline = _time.monotonic() + time_limit_s
    while True:
        left = deadline - _time.monotonic()
        if left <= 0:
            raise subprocess.TimeoutExpired(proc.args, time_limit_s)
        try:
            return proc.wait(timeout=min(0.5, left))
        except subprocess.TimeoutExpired:
            checkpoint(stop, "the OpenFAST run")


def run_process(argv: list[str], cwd: str | os.PathLike, log_path: str | os.PathLike, time_limit_s: float, *,
                env: Mapping[str, str] | None = None,
                should_stop: Callable[[], bool] | None = None) -> tuple[int | None, float, bool]:
    """Start ``argv`` in ``cwd`` (console output to ``log_path``) and wait at most ``time_limit_s``.

    The one place where OpenFAST and TurbSim processes are started and waited for. The
    process runs in its own session; its whole process group is killed on the time limit,
    when ``should_stop`` (else the current cancellation check) says stop
    (:class:`~dfsm_core.cancel.Cancelled` is raised), or when the caller is interrupted (a task's time limit, Ctrl-C).

    Returns
    -------
    returncode : int or None
        Exit status (None when killed on the time limit).
    wall_s : float
        Wall time [s].
    timed_out : bool

    Raises
    ------
    OSError
        The process cannot be started.
    """
    t0 = _time.perf_counter()
    with open(log_path, "wb") as log_fh:
        proc = subprocess.Popen(list(argv), cwd=cwd, stdout=log_fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=dict(env) if env is not None else None,
                                start_new_session=True)
        stop = current_check(should_stop)
        try:
            rc = _wait(proc, time_limit_s, stop)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            return None, _time.perf_counter() - t0, True
        except BaseException:  # cancelled, or the caller interrupted: never leave it running
            _kill_group(proc)
            raise
    return rc, _time.perf_counter() - t0, False
