"""Output folders a run writes into: one run at a time, checked before anything is created.

``OutputLock(out)`` holds ``out/.starbench.lock`` (the owner's pid, host and start time) for the
length of a run: a second run into the same folder fails at once, naming the owner, instead of
both writing the same files and deleting each other's temporary files. A lock whose owner is a
process of this host that no longer exists is stale and taken over; a lock from another host is
never guessed about (the message says how to remove it).

Folders a run owns: starbench writes only into a folder that is new, empty, or marked as a
starbench folder of the same kind by its marker file ``DIR/.starbench-folder.json`` (``{"kind":
"eval-run"}``, ``"dataset"``, ``"eval-table2"`` ...), written when the folder is first used.
``eval run --out notes/`` with the user's own files in ``notes/`` is refused before anything is
written, and a dataset folder is never taken for a run folder. Temporary files are named by
the run (:func:`starbench.sim.temporary_path`: ``.NAME.starbench-tmp.PID``) and only those, in
the folders the run writes, are cleaned (:func:`clean_temporary_files`).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from pathlib import Path

__all__ = ["LOCK_NAME", "MARKER_NAME", "ForeignFolderError", "OutputLock", "OutputLockedError",
           "check_writable_parent", "check_folder", "claim_folder", "clean_temporary_files"]

LOCK_NAME = ".starbench.lock"
#: seconds after which a lock file that names no owner (empty: its run died while writing
#: it) is taken over
OWNERLESS_LOCK_S = 10.0
#: the file that marks a folder as starbench's, with the kind of output it holds
MARKER_NAME = ".starbench-folder.json"
#: folders with no marker but starbench's index file (JSON with a "key") are taken as that
#: kind, and the marker is added
LEGACY_INDEX = {"eval-run": "run.json", "dataset": "dataset.json"}


log = logging.getLogger("starbench")


class ForeignFolderError(ValueError):
    """The output folder holds files that are not this kind of starbench output (exit 2)."""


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
    """Fail before anything is created when ``out`` cannot be made or written.

    The nearest existing folder on the way to ``out`` (``out`` itself when it exists) must be
    a folder this process may write into.

    Parameters
    ----------
    out : pathlib.Path
        The output folder, existing or not.
    option : str
        The option that named it, for the message.

    Raises
    ------
    NotADirectoryError
        ``out``, or the nearest existing path above it, is a file.
    PermissionError
        That folder is not writable.
    """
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


def _marker_kind(out: Path) -> str | None:
    """The kind the folder's marker (or, without one, its index file) names; None otherwise."""
    try:
        doc = json.loads((out / MARKER_NAME).read_text(encoding="utf-8"))
    except FileNotFoundError:
        doc = None
    except (OSError, ValueError):
        doc = {}
    if doc is not None:
        kind = doc.get("kind") if isinstance(doc, dict) else None
        return kind if isinstance(kind, str) else "(an unreadable marker)"
    for kind, name in LEGACY_INDEX.items():
        try:
            old = json.loads((out / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(old, dict) and "key" in old:
            return kind
    return None


def check_folder(out: str | os.PathLike[str], kind: str, *, option: str = "--out") -> None:
    """Fail before anything is written unless ``out`` is new, empty or a ``kind`` folder.

    Parameters
    ----------
    out : path
        The output folder.
    kind : str
        What the command writes there (``"eval-run"``, ``"dataset"``, ``"eval-table2"`` ...).
    option : str
        The option that named it, for the message.

    Raises
    ------
    ForeignFolderError
        ``out`` holds other files and no marker of this kind (exit 2).
    NotADirectoryError, PermissionError
        ``out`` (or the folder it would be made in) is a file or is not writable.
    """
    out = Path(out)
    check_writable_parent(out, option=option)
    if not out.exists():
        return
    have = _marker_kind(out)
    if have == kind:
        return
    if have is not None:
        msg = (f"{option} {out} is a starbench {have} folder ({MARKER_NAME}), not a {kind} "
               f"folder; choose another {option}")
        raise ForeignFolderError(msg)
    entries = sorted(e for e in os.listdir(out) if e != LOCK_NAME)
    if entries:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        msg = (f"{option} {out} is not empty ({shown}) and not a starbench {kind} folder (no "
               f"{MARKER_NAME}); starbench writes only into a new or empty folder or one of "
               f"its own: choose another {option}")
        raise ForeignFolderError(msg)


def claim_folder(out: str | os.PathLike[str], kind: str, *, option: str = "--out") -> Path:
    """Check ``out`` (:func:`check_folder`), create it and write its marker (once), so later runs
    of the same kind may write into it and runs of other kinds are refused.

    Parameters
    ----------
    out : str or os.PathLike
        The output folder.
    kind : str
        What the command writes there (``"eval-run"``, ``"dataset"``, ``"eval-table2"`` ...).
    option : str
        The option that named it, for the messages.

    Returns
    -------
    pathlib.Path
        ``out``, now an existing folder marked as ``kind``.

    Raises
    ------
    ForeignFolderError
        ``out`` holds other files and no marker of this kind.
    NotADirectoryError, PermissionError
        ``out`` (or the folder it would be made in) is a file or is not writable.
    """
    out = Path(out)
    check_folder(out, kind, option=option)
    out.mkdir(parents=True, exist_ok=True)
    marker = out / MARKER_NAME
    if not marker.exists():
        from starbench.eval.sweep._io import atomic_write_text

        atomic_write_text(json.dumps({"kind": kind, "written_by": "starbench"}) + "\n",
                          marker)
    return out


def clean_temporary_files(*folders: Path) -> None:
    """Remove starbench's own temporary files (``.NAME.starbench-tmp.PID``) left in
    ``folders`` by a run that died; nothing else, and not in sub-folders.

    Parameters
    ----------
    *folders : pathlib.Path
        The folders a run writes into; those that do not exist are skipped.
    """
    from starbench.sim import TEMPORARY_GLOB

    for folder in folders:
        if folder.is_dir():
            for stale in folder.glob(TEMPORARY_GLOB):
                if stale.is_file():
                    stale.unlink(missing_ok=True)


class OutputLock:
    """``with OutputLock(out, kind=...):`` -- check ``out`` is new, empty or a ``kind`` folder
    (:func:`check_folder`), create it, hold its lock file until the block ends, and mark it."""

    def __init__(self, out: str | os.PathLike[str], *, option: str = "--out",
                 kind: str | None = None):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self.option = option
        self.kind = kind
        self._held = False

    def _owner(self) -> dict:
        try:
            doc = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    def _ownerless_for_s(self) -> float:
        """Seconds since the lock file was last written (0 when it is gone)."""
        try:
            return time.time() - self.path.stat().st_mtime
        except OSError:
            return 0.0

    def acquire(self) -> None:
        """Take the folder's lock: check the folder (with ``kind``), create it, write the lock file
        (this process's pid, host and start time) and, under the lock, claim the folder.

        A lock left by a process of this host that no longer exists is taken over, as is one
        that has named no owner for ``OWNERLESS_LOCK_S`` seconds (its run died while writing it);
        a lock from another host is never guessed about.

        Raises
        ------
        OutputLockedError
            Another live run (or another host's) holds the lock; the message names it and says
            how to remove a stale one.
        ForeignFolderError, NotADirectoryError, PermissionError
            As :func:`check_folder`.
        """
        check_writable_parent(self.out, option=self.option)
        if self.kind is not None and not self.path.exists():
            # (with a lock there, the lock decides first: a live run is reported as such, and
            # the folder is checked again under the lock)
            check_folder(self.out, self.kind, option=self.option)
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
                    if not owner and self._ownerless_for_s() > OWNERLESS_LOCK_S:
                        # a run writes its lock in microseconds: one that has named no owner
                        # for this long was left by a run that died while writing it
                        log.warning("%s names no owner (empty or unreadable) and is %.0f s "
                                    "old; taking it over", self.path, self._ownerless_for_s())
                        self.path.unlink(missing_ok=True)
                        continue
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
            if self.kind is not None:
                try:  # again, under the lock: another run may have filled it meanwhile
                    claim_folder(self.out, self.kind, option=self.option)
                except BaseException:
                    self.release()
                    raise
            return
        msg = (f"{self.option} {self.out}: {self.path} exists but names no owner (empty or "
               f"unreadable, written {self._ownerless_for_s():.1f} s ago; one older than "
               f"{OWNERLESS_LOCK_S:g} s is taken over); if no starbench run is using "
               f"{self.out}, delete it")
        raise OutputLockedError(msg)

    def release(self) -> None:
        """Remove the lock file if this object holds it (calling it again does nothing).
        """
        if self._held:
            self.path.unlink(missing_ok=True)
            self._held = False

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
