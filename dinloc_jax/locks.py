"""Run-level locks: one writer per output (a results file, a map folder, a dataset folder); and
`write_text_atomic`, so that no reader ever sees half of an output file.

`run_lock(target)` holds `<target>.lock` (beside the target; it holds the owner's process id and
host) for the duration of a run. A second run on the same output stops at once with a `LockError`
naming the lock and the first run's process id. A lock left by a process that no longer exists
(killed, machine restarted) is stale and is taken over: it is first renamed to a name of this
process's own, so two runs that find the same stale lock cannot both take it.

`shared_file(path, mode)` opens a cache file (HDF5) that several processes read and write at once
(two `dinloc localize` runs on one map, Ray workers beside their driver): they wait on an OS lock of
`<path>.flock`, shared between readers, exclusive for a writer, instead of failing on HDF5's own
lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class LockError(RuntimeError):
    """Another live run holds the output's lock; the message names the lock and its process id."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:           # it exists, owned by someone else
        return True
    return True


def _owner(lock: Path) -> dict | None:
    try:
        return json.loads(lock.read_text())
    except (OSError, ValueError):
        return None


def _try_create(lock: Path, what: str) -> bool:
    """Creates the lock with its content in one step (a hard link of a written temp file: no other
    run can ever read a half-written lock)."""
    tmp = lock.with_name(f"{lock.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "what": what}))
    try:
        os.link(tmp, lock)
        return True
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)


def lock_path(target: str | Path) -> Path:
    target = Path(target)
    return target.with_name(target.name + ".lock")


@contextlib.contextmanager
def run_lock(target: str | Path, what: str = "run") -> Iterator[Path]:
    """Holds the lock of `target` (a file or folder that this run writes) while the block runs."""
    lock = lock_path(target)
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LockError(f"{lock.parent}: cannot create the folder of {target} ({e.strerror})") from None
    for _ in range(3):
        if _try_create(lock, what):
            break
        owner = _owner(lock)
        same_host = owner is not None and owner.get("host") == socket.gethostname()
        if owner is not None and not (same_host and not _alive(int(owner.get("pid", -1)))):
            where = "" if same_host else f" on {owner.get('host')}"
            holder = f"{owner.get('what', 'run')} (process {owner.get('pid')}{where})"
            raise LockError(f"{lock}: another {holder} is writing {target}; wait for it to finish, or delete the "
                            f"lock if that process is gone")
        # stale (its process is dead) or unreadable (a lock cut by a crash): take it over
        aside = lock.with_name(f"{lock.name}.stale-{os.getpid()}")
        with contextlib.suppress(FileNotFoundError):
            os.replace(lock, aside)
            aside.unlink()
    else:
        raise LockError(f"{lock}: could not be taken (other runs keep taking it)")
    try:
        yield lock
    finally:
        if (_owner(lock) or {}).get("pid") == os.getpid():
            lock.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Writes `path` through a temp file beside it and a rename: a kill leaves the old file or the
    new one, never a part."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class FileBusyError(LockError):
    """An HDF5 file stayed locked by a process outside this library's locking (an `h5py` session,
    an older version) for longer than the wait. Not an OSError, so that no caller takes it for a
    damaged file; the command line prints it as one line, as any `LockError`."""


@contextlib.contextmanager
def _os_lock(path: Path, shared: bool) -> Iterator[None]:
    """Holds flock on `<path>.flock` (blocking). A folder where the lock cannot be created (read-only
    media) is read without one."""
    try:
        fd = os.open(path.with_name(path.name + ".flock"), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        if not shared:
            raise
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)                                  # releases the lock


@contextlib.contextmanager
def shared_file(path: str | Path, mode: str = "r", wait_s: float = 60.0) -> Iterator[Any]:
    """An `h5py.File(path, mode)` opened under the file's inter-process lock (shared for mode "r",
    exclusive otherwise). Raises `FileBusyError` (naming the file) when a process that does not take
    the lock keeps it open past `wait_s` seconds; any other OSError (a damaged file) passes through."""
    import h5py

    path = Path(path)
    with _os_lock(path, shared=mode == "r"):
        deadline = time.monotonic() + wait_s
        while True:
            try:
                f = h5py.File(path, mode)
                break
            except OSError as e:
                if e.errno not in (errno.EAGAIN, errno.EWOULDBLOCK):
                    raise
                if time.monotonic() > deadline:
                    raise FileBusyError(f"{path}: held open by another process for over {wait_s:.0f} s "
                                        "(close it and rerun)") from None
                time.sleep(0.05)
        with f:
            yield f
