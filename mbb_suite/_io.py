"""Reliability helpers of the long jobs (training cells, sweeps, the MPC dataset).

* atomic writes (:func:`atomic_path`, :func:`write_text`): a long job never leaves a half-written
  artifact behind;
* :class:`UserError` and the up-front checks :func:`check_int`, :func:`check_number`,
  :func:`check_choice`: a bad argument is refused before any work, naming it
  (``--lam must be in [0, 1], got 1.5``); ``mbb-suite`` prints such errors as one line and exits 2;
* stopping on a signal: inside :func:`stop_on_signals` SIGINT/SIGTERM set :data:`STOP`; the loops
  that poll it save what they have and raise :class:`Interrupted` (a second signal raises
  ``KeyboardInterrupt`` at once);
* pool workers (:func:`init_worker_process`, :func:`worker_job`): a worker gets SIGTERM when its
  parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``, elsewhere a watchdog thread polling
  ``os.getppid()``); an idle worker then exits at once, a busy one stops its job like on a signal and
  exits when the job has stopped; the parent asks its workers to stop through a shared event;
* :class:`FileLock`: one process at a time holds a folder (``fcntl.flock`` on a lock file naming the
  holder's pid and host; the kernel drops the lock of a dead process, so a stale lock file is taken over);
* :func:`quiet_mujoco_log`: MuJoCo warnings go to the console only, not to ``MUJOCO_LOG.TXT`` in the
  working directory.
"""

from __future__ import annotations

import ctypes
import json
import math
import numbers
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path


# --- atomic writes --------------------------------------------------------------------------------
@contextmanager
def atomic_path(path: "str | Path", fsync: bool = False):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one ``os.replace``.

    On any exception the temporary file is removed and an existing ``path`` is left untouched.
    ``fsync=True`` flushes the temporary file to disk before the replace (checkpoints: the new file
    is complete on disk before the old one goes).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)   # mkstemp's 0600 would make artifacts private
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path: "str | Path", text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


# --- user errors and argument checks ----------------------------------------------------------------
class UserError(ValueError):
    """A bad argument, input file or artifact (not a bug): ``mbb-suite`` prints ``error: <message>``
    and exits 2. A ``ValueError``, so callers that catch those keep working."""


def _number(v) -> str:
    return str(v) if isinstance(v, numbers.Integral) else f"{v:g}"


def _interval(low, high, low_open: bool, high_open: bool) -> str:
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{_number(low)}, {_number(high)}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {_number(low)}"
    return f"{'<' if high_open else '<='} {_number(high)}"


def check_int(name: str, value, low: int | None = None, high: int | None = None, *, optional: bool = False):
    """``value`` as an int in ``[low, high]`` (either bound may be None); ``None`` passes if ``optional``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise UserError(f"{name} must be an integer, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise UserError(f"{name} must be {_interval(low, high, False, False)}, got {value}")
    return int(value)


def check_number(name: str, value, low: float | None = None, high: float | None = None, *,
                 low_open: bool = False, high_open: bool = False, optional: bool = False):
    """``value`` as a finite float in the interval (``low_open``/``high_open``: bound excluded)."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise UserError(f"{name} must be a finite number, got {value!r}")
    bad_low = low is not None and (value <= low if low_open else value < low)
    bad_high = high is not None and (value >= high if high_open else value > high)
    if bad_low or bad_high:
        raise UserError(f"{name} must be {_interval(low, high, low_open, high_open)}, got {value:g}")
    return float(value)


def check_choice(name: str, value, choices) -> str:
    if value not in tuple(choices):
        raise UserError(f"{name} must be one of {', '.join(map(str, choices))}, got {value!r}")
    return value


# --- stopping on a signal ---------------------------------------------------------------------------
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


# --- locks --------------------------------------------------------------------------------------------
class LockedError(UserError):
    """Another live process holds the lock."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FileLock:
    """An exclusive lock on ``path`` (``fcntl.flock``, non-blocking) whose file names the holder
    (``{"pid", "host", "since"}``). A second process refuses with :class:`LockedError` naming the
    holder; the lock of a dead process is released by the kernel, so its leftover file is taken over
    (``taken_over`` says whose it was). Where ``flock`` is unsupported, the holder's pid is checked
    instead (same host). The file is removed on release."""

    def __init__(self, path: "str | Path", what: str = ""):
        self.path, self.what = Path(path), what or str(Path(path).parent)
        self.fd: int | None = None
        self.taken_over: dict | None = None

    @staticmethod
    def _read(fd: int) -> dict:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            return json.loads(os.read(fd, 4096).decode() or "{}")
        except (OSError, ValueError):
            return {}

    @staticmethod
    def describe(holder: dict) -> str:
        if not holder:
            return "another process"
        return f"pid {holder.get('pid')} on {holder.get('host')} (since {holder.get('since')})"

    def acquire(self) -> "FileLock":
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._read(fd)
                os.close(fd)
                raise LockedError(f"{self.what} is locked by {self.describe(holder)} ({self.path}): another "
                                  f"process is working on it; wait for it to finish or stop it") from None
            except OSError:   # no flock here (some network file systems): trust a live pid on this host
                holder = self._read(fd)
                if (holder.get("host") == socket.gethostname() and isinstance(holder.get("pid"), int)
                        and holder["pid"] != os.getpid() and _pid_alive(holder["pid"])):
                    os.close(fd)
                    raise LockedError(f"{self.what} is locked by {self.describe(holder)} ({self.path})") from None
            try:   # the holder may have removed the file between our open and our flock
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = self._read(fd)
        if previous and previous.get("pid") != os.getpid():
            self.taken_over = previous
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(me) + "\n").encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.fstat(self.fd).st_ino == os.stat(self.path).st_ino:
                self.path.unlink()
        except FileNotFoundError:
            pass
        os.close(self.fd)   # drops the flock
        self.fd = None

    def __enter__(self) -> "FileLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# --- MuJoCo's log file --------------------------------------------------------------------------------
def quiet_mujoco_log() -> None:
    """MuJoCo's default log handler appends every warning to ``MUJOCO_LOG.TXT`` in the current working
    directory; turn the file off (the warnings still reach the console). Harmless to call repeatedly;
    a MuJoCo without ``MjLogConfig`` is left alone."""
    try:
        import mujoco

        config = mujoco.MjLogConfig.get()
        if config.logto_file:
            config.logto_file = False
            config.set()
    except (ImportError, AttributeError):
        pass


class _LineBar:
    """The part of tqdm's interface the suite uses, printing one plain line per update (for logs)."""

    def __init__(self, iterable, desc: str, total, unit: str, initial: int = 0):
        self.iterable, self.desc, self.unit, self.n = iterable, desc, unit, initial
        self.total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
        self.postfix = ""

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n: int = 1) -> None:
        self.n += n
        total = f"/{self.total}" if self.total is not None else ""
        print(f"{self.desc}: {self.n}{total} {self.unit}{self.postfix}", file=sys.stderr, flush=True)

    def set_postfix(self, **values) -> None:
        self.postfix = "  " + " ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        pass


def progress_bar(iterable=None, *, desc: str, total=None, unit: str = "it", enabled: bool = True,
                 initial: int = 0, **tqdm_kwargs):
    """A tqdm bar on a terminal; in a log (stderr not a terminal) one plain line per update instead of
    a stream of carriage returns; nothing when not ``enabled``."""
    from tqdm import tqdm

    if not enabled:
        return tqdm(iterable, total=total, disable=True)
    if sys.stderr.isatty():
        return tqdm(iterable, desc=desc, total=total, unit=unit, initial=initial, **tqdm_kwargs)
    return _LineBar(iterable if iterable is not None else (), desc, total, unit, initial)


def interactive() -> bool:
    """Whether progress goes to a terminal (inner, fine-grained bars are shown only there)."""
    return sys.stderr.isatty()
