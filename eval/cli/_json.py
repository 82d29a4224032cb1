"""The one JSON emitter of the CLI: ``--json`` prints exactly one object on stdout.

While a ``--json`` command runs, stdout (file descriptor 1 too) points at stderr, so logs,
progress bars and C-level prints cannot corrupt the object; :func:`emit_json` alone writes to
the original stdout. NaN and infinities become null (JSON has no such numbers).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys

__all__ = ["emit_json", "json_stdout"]

# Where --json's one object goes: stdout as it was when the command started (set by
# json_stdout while stdout itself points at stderr).
_JSON_STREAM = None


def _finite(obj):
    """NaN and infinities -> None: JSON has no such numbers (json.dumps would write NaN)."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def emit_json(obj) -> None:
    """Write ``obj`` as the command's one JSON object, on one line, to the original stdout.

    Inside :func:`json_stdout` this is the only way to the real stdout (everything else
    printed goes to stderr). Values json cannot write (numpy numbers and arrays, paths,
    dataclasses) go through ``starbench.sim.jsonable``; NaN and infinities become null.

    Parameters
    ----------
    obj : object
        The result: a dict, usually.

    Raises
    ------
    OSError
        The object cannot be written (a full disk, a closed pipe), with a one-line message.
    """
    out = _JSON_STREAM if _JSON_STREAM is not None else sys.stdout
    text = json.dumps(_finite(json.loads(json.dumps(obj, default=_json_default))),
                      allow_nan=False)
    try:
        out.write(text + "\n")
        out.flush()
    except OSError as exc:  # a full disk, a closed pipe: a message, not a traceback
        msg = f"cannot write the --json object to stdout: {exc.strerror or exc}"
        raise OSError(exc.errno, msg) from None


@contextlib.contextmanager
def json_stdout(active: bool):
    """Route stdout to stderr while a ``--json`` command runs, keeping the original stdout for
    :func:`emit_json` alone.

    When stdout is the process's own (file descriptor 1), the descriptor is redirected too, so
    prints from C extensions and subprocesses land on stderr; a capture object (pytest's) is
    swapped at the Python level only. Everything is restored on leaving.

    Parameters
    ----------
    active : bool
        Whether the command was given ``--json``; False changes nothing.

    Yields
    ------
    None
        Control to the command's body, with stdout rerouted.
    """
    global _JSON_STREAM
    if not active:
        yield
        return
    stream, saved_fd, py_stdout = sys.stdout, None, sys.stdout
    try:
        is_fd1 = stream.fileno() == 1
    except (AttributeError, OSError, ValueError):  # a capture object (pytest's capsys)
        is_fd1 = False
    sys.stdout.flush()
    if is_fd1:
        saved_fd = os.dup(1)
        stream = os.fdopen(os.dup(saved_fd), "w", encoding="utf-8")
        os.dup2(2, 1)  # C-level writes to fd 1 now reach stderr
    _JSON_STREAM = stream
    sys.stdout = sys.stderr
    try:
        yield
    finally:
        sys.stdout = py_stdout
        _JSON_STREAM = None
        if saved_fd is not None:
            with contextlib.suppress(OSError):  # a failed write was reported by emit_json
                stream.flush()
            with contextlib.suppress(OSError):
                stream.close()
            os.dup2(saved_fd, 1)
            os.close(saved_fd)


def _json_default(o):
    from starbench.sim import jsonable

    return jsonable(o)
