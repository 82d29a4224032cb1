"""``--rerun MODE``: parsing and the argparse option, without importing numpy or rerun.

Split from :mod:`starbench.eval.viz._rerun` so that building the command-line parser stays light
(``starbench --help`` imports neither numpy nor rerun-sdk).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

__all__ = ["DEFAULT_VIEWER_URL", "INSTALL_HINT", "RERUN_MODES", "RerunMode",
           "add_rerun_argument", "parse_rerun_mode"]

RERUN_MODES = ("connect[:ADDRESS]", "save:PATH.rrd", "spawn")
# rerun's default gRPC address: where `rr.spawn` starts the viewer and `connect` with no ADDRESS
# goes.
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
INSTALL_HINT = "pip install 'starbench[rerun]' (the rerun-sdk package)"
_DEFAULT_GRPC_PORT = 9876
_MAX_PORT = 65535  # TCP ports


@dataclass(frozen=True)
class RerunMode:
    """A parsed ``--rerun MODE``.

    Attributes
    ----------
    kind : {'connect', 'save', 'spawn'}
    target : str or None
        The .rrd path for 'save', the gRPC URL for 'connect' (None: rerun's default
        ``rerun+http://127.0.0.1:9876/proxy``), None for 'spawn'.
    """

    kind: str
    target: str | None = None


def parse_rerun_mode(text: str) -> RerunMode:
    """Parse ``spawn``, ``save:PATH.rrd`` or ``connect[:ADDRESS]``.

    ``ADDRESS`` is ``HOST:PORT`` (turned into ``rerun+http://HOST:PORT/proxy``; a bare host
    gets port 9876) or a full rerun URL (anything containing ``://``), passed on unchanged.

    Parameters
    ----------
    text : str
        The value of ``--rerun``.

    Returns
    -------
    RerunMode
        The mode's kind and target (the .rrd path, the viewer URL, or None).

    Raises
    ------
    ValueError
        For any other text (a save path not ending in .rrd, a port outside 1 .. 65535),
        listing the valid modes or naming the rule.
    """
    text = str(text).strip()
    kind, sep, rest = text.partition(":")
    rest = rest.strip()
    if kind == "spawn" and not sep:
        return RerunMode("spawn")
    if kind == "save":
        if not rest:
            msg = f"--rerun save needs a path, as in save:OUT.rrd, got {text!r}"
            raise ValueError(msg)
        if not rest.lower().endswith(".rrd"):
            msg = f"--rerun save path must end in .rrd, got {rest!r}"
            raise ValueError(msg)
        return RerunMode("save", rest)
    if kind == "connect":
        if not sep or not rest:
            return RerunMode("connect")
        if "://" in rest:
            return RerunMode("connect", rest)
        host, _, port = rest.rpartition(":")
        if not host:  # a bare host name
            host, port = rest, str(_DEFAULT_GRPC_PORT)
        if not port.isdigit():
            msg = f"--rerun connect address must be HOST:PORT or a rerun URL, got {rest!r}"
            raise ValueError(msg)
        if not 1 <= int(port) <= _MAX_PORT:
            msg = (f"--rerun connect port must be a whole number within 1 <= port <= "
                   f"{_MAX_PORT}, got {port}")
            raise ValueError(msg)
        return RerunMode("connect", f"rerun+http://{host}:{port}/proxy")
    msg = f"--rerun MODE only takes values from: {', '.join(RERUN_MODES)}; got {text!r}"
    raise ValueError(msg)


def _mode_type(text: str) -> str:
    try:
        parse_rerun_mode(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_rerun_argument(parser: argparse.ArgumentParser, *, dest: str = "rerun") -> None:
    """Add ``--rerun MODE`` to ``parser``, validated at parse time by
    :func:`parse_rerun_mode` (which needs no rerun installed).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    dest : str
        Attribute of the parsed namespace that holds the mode's text (None when not given).
    """
    parser.add_argument(
        "--rerun", dest=dest, metavar="MODE", type=_mode_type, default=None,
        help="log to the rerun viewer: spawn (start the viewer), save:PATH.rrd, "
             "connect[:HOST:PORT] (a running viewer); needs " + INSTALL_HINT)
