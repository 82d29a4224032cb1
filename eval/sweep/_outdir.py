"""Output folders a run writes into: one run at a time, checked before anything is created.

``OutputLock(out)`` holds ``out/.starbench.lock`` (the owner's pid, host and start time) for the
length of a run: a second run into the same folder fails at once, naming the owner, instead of
both writing the same files and deleting each other's temporary files. A lock whose owner is a
process of this host that no longer exists is stale and taken over; a lock from another host is
never guessed about (the message says how to remove it).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

__all__ = ["LOCK_NAME", "OutputLock", "OutputLockedError", "check_writable_parent"]

LOCK_NAME = ".starbench.lock"


class OutputLockedError(RuntimeError):
    """Another run holds the output folder."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def check_writable_parent(out: Path, *, option: str = "--out") -> None:
    """Fail before anything is created when ``out`` cannot be made or written."""
    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        msg = f"{option} {out}: {probe} exists and is not a folder"
        raise NotADirectoryError(msg)
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        msg = f"{option} {out}: the folder {probe} is not writable"
        raise PermissionError(msg)


class OutputLock:
    """``with OutputLock(out):`` -- create ``out`` and hold its lock file until the block ends."""

    def __init__(self, out: str | os.PathLike[str], *, option: str = "--out"):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self.option = option
        self._held = False

    def _owner(self) -> dict:
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}

    def acquire(self) -> None:
        check_writable_parent(self.out, option=self.option)
        self.out.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                pid, host = owner.get("pid"), owner.get("host")
                if host == me["host"] and isinstance(pid, int) and not _alive(pid):
                    self.path.unlink(missing_ok=True)  # stale: its process is gone
                    continue
                if not owner:  # being written this instant, or unreadable: look again
                    time.sleep(0.05)
                    owner = self._owner()
                    if not owner:
                        continue
                msg = (f"{self.option} {self.out} is in use by another starbench run (pid "
                       f"{owner.get('pid')} on {owner.get('host')}, since "
                       f"{owner.get('started')}); wait for it to finish, or if that run is "
                       f"gone, delete {self.path}")
                raise OutputLockedError(msg) from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            self._held = True
            return
        msg = f"{self.option} {self.out}: could not take {self.path}"
        raise OutputLockedError(msg)

    def release(self) -> None:
        if self._held:
            self.path.unlink(missing_ok=True)
            self._held = False

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
