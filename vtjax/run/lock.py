"""A run directory's lock: one process at a time trains or converts into a workdir `DIR`.

The holder keeps an exclusive `flock` on `DIR/.vtjax.run.lock`, a JSON file naming it
(`{"pid", "host", "started", "command"}`). The kernel drops a flock when its process ends,
however it ends (`kill -9` included), so the flock, not the file, says whether the lock is held:

- the flock is taken: a second process gets `LockHeld` (a `LockError`) naming the holder's pid
  and host, and what to do. A holder on another host (a run directory on a shared file system)
  cannot be checked for life: its lock is held for as long as its flock is, whatever pid the
  file names, and is taken over only once the file system has dropped that flock (when its
  process ends; for a crashed host, when the file server lets its locks go);
- the file is there but its flock is free: its holder died; the lock is taken over, with a
  warning on stderr naming the old pid;
- the flock is taken but the pid in the file is dead on this host: a process the holder forked
  (which inherits the open file) keeps the flock alive; the file is replaced and the lock taken
  over, with the same warning.

Within one process the lock is re-entrant: `WorkdirLock` objects of the same process on the
same directory share one hold (so training can evaluate its workdir with the lock held), and the
last release frees it. A forked child is another process. Releasing deletes the lock file (if it
is still the one this process locked) and the directory if `acquire` created it and it is
still empty; nothing else.

`exclusive(path)` is a different, blocking lock for the short updates that several processes
make to one shared file (the experiment suite's settings and report, `vtjax.suite`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import errno
import fcntl
import json
import os
import pathlib
import socket
import sys
import threading
from collections.abc import Iterator

from vtjax.errors import VtjaxError

LOCK_FILE = ".vtjax.run.lock"
# Bound on how often acquire retries when the lock file is replaced under it (by a releasing
# holder or a takeover in another process).
_ATTEMPTS = 20


class LockError(VtjaxError, RuntimeError):
    """The workdir is held by another process, or its lock file cannot be made; the message
    names the holder (pid, host, start) and what to do."""


class LockHeld(LockError):
    """The workdir is held by another live process (or one on another host); `holder` is its
    lock file's JSON (`{}` when it has not written it yet)."""

    def __init__(self, message: str, holder: dict):
        super().__init__(message)
        self.holder = holder


@dataclasses.dataclass
class _Hold:
    pid: int
    fd: int
    count: int
    created_dir: bool


_held: dict[pathlib.Path, _Hold] = {}  # resolved workdir -> this process's hold
_guard = threading.Lock()


class WorkdirLock:
    """Holds `DIR/.vtjax.run.lock` (see the module doc). Use as a context manager, or call
    `acquire()` and `release()`; both are idempotent on one object."""

    def __init__(self, workdir: str | os.PathLike):
        self.workdir = pathlib.Path(workdir).resolve()
        self.path = self.workdir / LOCK_FILE
        self._holding = False

    def acquire(self) -> None:
        """Takes the lock or raises LockError; creates the workdir if it does not exist."""
        if self._holding:
            return
        with _guard:
            hold = _held.get(self.workdir)
            if hold is not None and hold.pid == os.getpid():
                hold.count += 1
            else:
                _held[self.workdir] = _take(self.workdir, self.path)
        self._holding = True

    def release(self) -> None:
        """Gives the lock up (the last holder in this process removes the lock file)."""
        if not self._holding:
            return
        with _guard:
            hold = _held[self.workdir]
            hold.count -= 1
            if hold.count == 0:
                del _held[self.workdir]
                _free(hold, self.workdir, self.path)
        self._holding = False

    def __enter__(self) -> WorkdirLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def exclusive(path: str | os.PathLike) -> Iterator[None]:
    """Holds an exclusive flock on `path` (created if missing) for the duration, waiting for
    any other holder: for a short read-modify-write of files that several processes share.
    The file stays, empty: deleting it would let a waiter lock a file no newcomer sees."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as err:
        raise LockError(f"cannot write the lock file {path} ({err.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as err:  # a file system without locks
            raise LockError(f"cannot lock {path} ({err.strerror})") from None
        yield
    finally:
        os.close(fd)


def holder(workdir: str | os.PathLike) -> dict:
    """The JSON of `DIR/.vtjax.run.lock` (`{}` when there is none or it cannot be read), whether
    or not its holder still runs."""
    try:
        return _parse((pathlib.Path(workdir) / LOCK_FILE).read_bytes())
    except OSError:
        return {}


def _take(workdir: pathlib.Path, path: pathlib.Path) -> _Hold:
    created = not workdir.exists()
    try:
        workdir.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise LockError(
            f"{workdir} (or a folder above it) is a file: choose another --workdir"
        ) from None
    except OSError as err:
        raise LockError(
            f"cannot create {workdir} ({err.strerror}): choose a --workdir you can write to"
        ) from None
    for _ in range(_ATTEMPTS):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as err:
            raise LockError(
                f"cannot write the lock file {path} ({err.strerror}): make {workdir} writable "
                "or choose another --workdir"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                os.close(fd)
                raise LockError(f"cannot lock {path} ({err.strerror})") from None
            previous = _read(fd)
            os.close(fd)
            if not _dead_here(previous):
                raise LockHeld(_refusal(workdir, path, previous), previous) from None
            _warn_takeover(path, previous, "a process it started still held the file")
            path.unlink(missing_ok=True)
            continue
        if not _same_file(fd, path):  # released or replaced between our open and our flock
            os.close(fd)
            continue
        previous = _read(fd)
        if previous:
            _warn_takeover(path, previous, "it ended without releasing it")
        _write(fd, _describe_self())
        return _Hold(os.getpid(), fd, 1, created)
    raise LockHeld(
        f"{path} kept changing while taking it: another process is starting in {workdir}", {}
    )


def _free(hold: _Hold, workdir: pathlib.Path, path: pathlib.Path) -> None:
    # Unlink before closing: once the flock is dropped, a newcomer may lock a fresh file.
    if _same_file(hold.fd, path):
        path.unlink(missing_ok=True)
    os.close(hold.fd)
    if hold.created_dir:
        try:
            workdir.rmdir()
        except OSError:  # not empty: the run wrote something, which stays
            pass


def _describe_self() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
    }


def _parse(raw: bytes) -> dict:
    try:
        value = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return value if isinstance(value, dict) else {}


def _read(fd: int) -> dict:
    return _parse(os.pread(fd, 1 << 16, 0))


def _write(fd: int, content: dict) -> None:
    data = (json.dumps(content) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)
    os.fsync(fd)


def _same_file(fd: int, path: pathlib.Path) -> bool:
    try:
        on_disk = os.stat(path)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (held.st_dev, held.st_ino) == (on_disk.st_dev, on_disk.st_ino)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _dead_here(previous: dict) -> bool:
    """Whether the holder named in the lock file ran on this host and has ended."""
    pid = previous.get("pid")
    return (
        previous.get("host") == socket.gethostname()
        and isinstance(pid, int)
        and pid != os.getpid()
        and not _alive(pid)
    )


def describe(previous: dict) -> str:
    """The holder named by a lock file's JSON, in words."""
    if not previous:
        return "a process that has not written its name yet"
    return (
        f"pid {previous.get('pid')} on host {previous.get('host')}, started "
        f"{previous.get('started')} ({previous.get('command')})"
    )


def _refusal(workdir: pathlib.Path, path: pathlib.Path, previous: dict) -> str:
    pid, host = previous.get("pid", "PID"), previous.get("host", "its host")
    return (
        f"{workdir} is in use by {describe(previous)}. Wait for it to finish, stop it (kill {pid} "
        f"on {host}; rerunning the same command then resumes the run), or use another "
        f"--workdir. The lock is {path}; it frees itself when its process ends"
    )


def _warn_takeover(path: pathlib.Path, previous: dict, why: str) -> None:
    print(
        f"warning: taking over the stale lock {path} of {describe(previous)}: that process is "
        f"gone ({why})",
        file=sys.stderr,
    )
