"""One writer per results folder: a lock file naming its owner (pid, host, start time).

Two runs on the same folder (``brainmesh run`` twice, two cohort workers given the same
subject, a retried task beside its orphaned first attempt) would interleave their stage
records and outputs; the second waits for the first or stops with a line naming the owner.
The lock (``.brainmesh/lock``) is a file created exclusively (``O_CREAT | O_EXCL``, atomic on
local and NFS file systems); a lock left by a process that died on this host is taken over, one
of another host never is (its pid cannot be checked from here). It is re-entrant in a process.
"""

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Dict, Iterator, Optional

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.run_paths import RunPaths

#: an owner record this old that is still empty (its writer died mid-write) counts as stale, s
EMPTY_STALE_S = 60.0

_held: Dict[str, int] = {}   # lock path -> depth, in this process


class FolderLocked(InputError):
    """Another live run holds the folder's lock (exit 2 on the command line: nothing was written)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:     # alive, another user's
        return True
    return True


def read_owner(lock: Path) -> Optional[dict]:
    """The owner record of *lock* ({"pid", "host", "started", "what"}), None when there is none."""
    try:
        return json.loads(Path(lock).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}                # being written, or garbage: treated as held, never as stale


def is_stale(lock: Path, owner: Optional[dict]) -> bool:
    """Whether *owner* is a process of this host that no longer runs (or an old empty record)."""
    if owner == {}:
        try:
            return time.time() - lock.stat().st_mtime > EMPTY_STALE_S
        except OSError:
            return False
    return bool(owner) and owner.get("host") == socket.gethostname() and not _alive(int(owner.get("pid", -1)))


def _try_create(lock: Path, what: str) -> bool:
    record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                         "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "what": what})
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(record + "\n")
    return True


def _take_over_stale(lock: Path, owner: dict) -> None:
    """Remove *lock* if it still holds the dead *owner*; serialised on this host so that two
    processes finding the same stale lock never remove each other's fresh one (the guard is an
    advisory lock on the folder itself, which the kernel drops with its holder)."""
    guard = os.open(lock.parent, os.O_RDONLY)
    try:
        fcntl.flock(guard, fcntl.LOCK_EX)
        if read_owner(lock) == owner:
            lock.unlink(missing_ok=True)
    finally:
        os.close(guard)


def describe(owner: Optional[dict]) -> str:
    if not owner:
        return "another run (owner unknown)"
    return (f"{owner.get('what') or 'a run'} (pid {owner.get('pid')} on {owner.get('host')}, "
            f"since {owner.get('started')})")


@contextlib.contextmanager
def folder_lock(folder: Path, what: str = "brainmesh", wait_s: float = 0.0,
                poll_s: float = 0.25) -> Iterator[Path]:
    """Hold the results folder *folder*'s lock (RunPaths.lock) for the block; wait up to *wait_s*
    seconds for a live owner. *what* names the holder in the other runs' message.

    Raises :class:`FolderLocked` (one line: who holds it, and what to do) when it stays held.
    """
    folder = Path(folder)
    lock = Path(RunPaths(folder).lock)
    lock.parent.mkdir(parents=True, exist_ok=True)
    key = str(lock.resolve())
    if _held.get(key):
        _held[key] += 1
        try:
            yield lock
        finally:
            _held[key] -= 1
        return
    deadline = time.monotonic() + max(0.0, wait_s)
    while not _try_create(lock, what):
        owner = read_owner(lock)
        if owner is None:
            continue                            # released meanwhile: try again at once
        if is_stale(lock, owner):
            _take_over_stale(lock, owner)
            continue
        if time.monotonic() >= deadline:
            raise FolderLocked(f"{folder}: in use by {describe(owner)}; wait for it to finish"
                               + (f", or remove {lock} if that run is gone" if owner.get("host") != socket.gethostname()
                                  else ""))
        time.sleep(poll_s)
    _held[key] = 1
    try:
        yield lock
    finally:
        _held.pop(key, None)
        if (read_owner(lock) or {}).get("pid") == os.getpid():
            lock.unlink(missing_ok=True)
            try:                        # a run refused before it wrote anything leaves no folder behind
                lock.parent.rmdir()
            except OSError:
                pass
