"""One process at a time holds a folder: :class:`FileLock` (``fcntl.flock`` on a lock file naming the
holder's pid and host; the kernel drops the lock of a dead process, so a stale lock file is taken over)."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from mbb_suite.io.checks import UserError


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
