"""Stopping a long job on request, in the main process and in pool workers.

* inside :func:`stop_on_signals` SIGINT/SIGTERM set :data:`STOP`; the loops that poll it save what
  they have and raise :class:`Interrupted` (a second signal raises ``KeyboardInterrupt`` at once);
* pool workers (:func:`init_worker_process`, :func:`worker_job`): a worker gets SIGTERM when its
  parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``, elsewhere a watchdog thread polling
  ``os.getppid()``); an idle worker then exits at once, a busy one stops its job like on a signal and
  exits when the job has stopped; the parent asks its workers to stop through a shared event.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager

from mbb_suite.io.console import quiet_mujoco_log


STOP = threading.Event()   # set by a signal (or a worker's parent): long loops save and stop
_state = {"reason": None, "depth": 0, "old": {}, "worker": False, "parent": None, "busy": False}


class Interrupted(KeyboardInterrupt):
    """A long job stopped on request after saving what it had; the same command resumes it."""


def request_stop(reason: str) -> None:
    if not STOP.is_set():
        _state["reason"] = reason
    STOP.set()


def stop_reason() -> str | None:
    return _state["reason"] if STOP.is_set() else None


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _on_signal(signum, frame) -> None:
    if STOP.is_set():   # the second one: stop now, without saving
        raise KeyboardInterrupt(f"{_signal_name(signum)} again")
    request_stop(_signal_name(signum))


@contextmanager
def stop_on_signals():
    """While inside, SIGINT and SIGTERM set :data:`STOP` instead of killing the process; a second
    signal raises ``KeyboardInterrupt``. Nested uses share the handlers; the outermost one restores
    the previous handlers and clears :data:`STOP` on exit. Outside the main thread, or in a worker
    process (:func:`init_worker_process` installs its own handlers for good), it only yields."""
    if _state["worker"] or threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] == 0:
        _state["old"] = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if _state["depth"] == 0:
            for s, handler in _state["old"].items():
                signal.signal(s, handler)
            STOP.clear()
            _state["reason"] = None


# --- pool workers -----------------------------------------------------------------------------------
def _set_parent_death_signal(signum: int) -> bool:
    """Linux: have the kernel send ``signum`` to this process when its parent dies."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(1, int(signum), 0, 0, 0) == 0   # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return False


def parent_gone() -> bool:
    """In a worker: has the process that started it died?"""
    return _state["parent"] is not None and os.getppid() != _state["parent"]


def _worker_signal(signum, frame) -> None:
    """SIGINT/SIGTERM in a pool worker. The death signal comes once per exiting thread of the parent:
    the first ones while a sibling thread still stands in for it (``getppid`` unchanged), the last one
    when the whole process has gone. So a job may already have stopped, and the worker gone idle,
    before the worker can see that it is orphaned: an idle orphan exits here, at once."""
    orphaned = parent_gone()
    request_stop("parent process died" if orphaned else _signal_name(signum))
    if orphaned and not _state["busy"]:   # no job to stop, nobody to take a result
        os._exit(1)
    if orphaned:   # nobody waits for this worker: exit even if its job does not stop
        timer = threading.Timer(120.0, os._exit, args=(1,))
        timer.daemon = True
        timer.start()


def _watch_parent() -> None:
    while not parent_gone():
        time.sleep(1.0)
    os.kill(os.getpid(), signal.SIGTERM)


def _wait_for(event) -> None:
    event.wait()
    request_stop("stop requested by the parent process")


def init_worker_process(parent_pid: int, stop_event=None) -> None:
    """Initializer of a spawned pool worker: it stops (:data:`STOP`) on SIGINT/SIGTERM, when
    ``stop_event`` (a ``multiprocessing`` event of the parent) is set, and when its parent dies, and
    exits once its job has stopped (:func:`exit_if_orphaned`)."""
    _state["worker"], _state["parent"] = True, parent_pid
    signal.signal(signal.SIGINT, _worker_signal)
    signal.signal(signal.SIGTERM, _worker_signal)
    if not _set_parent_death_signal(signal.SIGTERM):
        threading.Thread(target=_watch_parent, name="parent-watchdog", daemon=True).start()
    if parent_gone():   # it died before the death signal was armed
        _worker_signal(signal.SIGTERM, None)
    if stop_event is not None:
        threading.Thread(target=_wait_for, args=(stop_event,), name="stop-event", daemon=True).start()
    quiet_mujoco_log()


def exit_if_orphaned() -> None:
    """In a worker whose parent died: exit now (nobody can receive its result)."""
    if parent_gone():
        os._exit(1)


@contextmanager
def worker_job():
    """Around one job of a pool worker: while inside, the parent's death stops the job
    (:data:`STOP`), and the worker exits when the job has ended; outside, it exits at once."""
    _state["busy"] = True
    try:
        yield
    finally:
        _state["busy"] = False
        exit_if_orphaned()
