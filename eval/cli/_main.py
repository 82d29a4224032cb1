"""The ``starbench`` command line: ``main(argv=None) -> int``.

Exit status: 0 done; 2 bad input (an option, a scene key, a sweep: the message names it, the
rule, the unit and the value); 1 a failure that is not the input's fault in that sense (a file
that cannot be read or written, a folder locked by another run, a lost cluster, too little
memory); 130 interrupted. Errors are one line on stderr, never a traceback (``--debug`` shows
it). ``--json`` prints exactly one JSON object on stdout: while the command runs, everything
else written to stdout, by Python or by a C library (OpenEXR's warnings), goes to stderr.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from starbench.eval._errors import UsageError
from starbench.eval.cli._json import json_stdout
from starbench.eval.cli._malloc import tune_malloc

log = logging.getLogger("starbench")


#: the modules under eval/cli/ that register top-level commands, in --help order; each has
#: ``register(subparsers)`` and imports nothing heavy at module level (tests/test_startup.py)
COMMAND_MODULES = ("_catalog", "_sim", "_eval", "_dataset", "_view", "_solve")
#: each top-level command: the module that registers it and its one-line help (the same text
#: as the module's own registration, tests/test_startup.py). A command line loads only the
#: module of the command it runs; the others stand in the parser as their name and help
COMMANDS = {
    "catalog": ("_catalog", "Tycho-2 catalogue: info, query, fetch, build-subset"),
    "render": ("_sim", "render one frame to EXR + labels Parquet"),
    "scene": ("_sim", "scene facts: field of view, radiometry, peak SNR"),
    "bench": ("_sim", "speed benchmarks (ratios against a library floor)"),
    "eval": ("_eval", "sweeps, the paper's tables and figure, comparisons"),
    "dataset": ("_dataset", "labelled datasets"),
    "view": ("_view", "open a frame, dataset or results folder in rerun"),
    "solve": ("_solve", "identify the stars of an image and give its attitude"),
}


def _command_of(argv) -> str | None:
    """The command a command line runs: its first word that is not an option (the top-level
    options take no value)."""
    for tok in argv:
        if tok == "--":
            return None
        if not tok.startswith("-"):
            return tok
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``starbench`` parser: every command registered in full, or only the one a command
    line runs.

    Given ``argv``, only the module of the command it runs is imported and registered; the
    other commands stand in the parser as their name and help (``starbench solve`` loads no
    other command's module, so registration costs a ``solve`` process nothing).

    Parameters
    ----------
    argv : list of str, optional
        The command line (after ``starbench``); None registers every command in full.

    Returns
    -------
    argparse.ArgumentParser
    """
    parser = argparse.ArgumentParser(
        prog="starbench", description="Star-sensor image simulator and evaluation bench."
    )
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of one line")
    parser.add_argument("--version", action=_VersionAction, nargs=0,
                        help="show the version and exit")
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = None if argv is None else _command_of(argv)
    if argv is None or chosen not in COMMANDS:
        if argv is None:
            for name in COMMAND_MODULES:  # one registration style: each module's register(sub)
                importlib.import_module(f"starbench.eval.cli.{name}").register(sub)
        else:  # --help, no command or an unknown one: the names and their help suffice
            for name, (_, helptext) in COMMANDS.items():
                sub.add_parser(name, help=helptext)
        return parser
    importlib.import_module(f"starbench.eval.cli.{COMMANDS[chosen][0]}").register(sub)
    for name, (_, helptext) in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=helptext)
    return parser


class _VersionAction(argparse.Action):
    """``--version``: looked up only when asked (importlib.metadata costs every command 30 ms
    of start-up when the string is built with the parser)."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"starbench {_version()}")
        parser.exit()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("starbench")
    except PackageNotFoundError:
        return "0+unknown"


class _StderrHandler(logging.StreamHandler):
    """Logs to whatever ``sys.stderr`` is when a record is written (not the stream of the
    first call: several main() calls in one process, as in tests, each see their own)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def exit_status(exc: BaseException) -> int | None:
    """The exit status an exception stands for.

    Parameters
    ----------
    exc : BaseException
        What a command raised.

    Returns
    -------
    int or None
        2 for bad input (a usage error, or a ValueError naming the parameter), 1 for other
        expected failures (a bad catalogue, an unreadable path, too little memory, an optional
        back end that cannot run, a locked output folder, an unreachable scheduler), None for
        a bug (the traceback is shown).
    """
    # Imported here, after the error: these modules load only for commands that use them.
    from starbench.catalog import CatalogError

    if isinstance(exc, UsageError):
        return 2
    if isinstance(exc, CatalogError | OSError | MemoryError):
        return 1  # a bad catalogue file, an unreadable/unwritable path, too little memory
    if isinstance(exc, ImportError) and not isinstance(exc, ModuleNotFoundError):
        return 1  # an optional back end that cannot run here (a Mitsuba variant, no LLVM)
    if isinstance(exc, ValueError):
        # an option, a scene key or a sweep out of its rule (ConfigError, SweepError, ...):
        # starbench states its input rules as ValueErrors naming the parameter. A TypeError
        # or any other exception is a bug and shows its traceback.
        return 2
    from starbench.eval.sweep._cluster import SchedulerError
    from starbench.eval.sweep._outdir import OutputLockedError

    if isinstance(exc, OutputLockedError | SchedulerError):
        return 1
    return None


def main(argv: list[str] | None = None) -> int:
    """The console script: parse ``argv``, run the command, and return its exit status.

    Errors print as one line on stderr (``--debug``: the traceback); with ``--json`` stdout holds
    exactly one JSON object.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after ``starbench``; None: ``sys.argv[1:]``.

    Returns
    -------
    int
        0 on success, 1 for an expected failure, 2 for bad input (:func:`exit_status`).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: 2 for usage errors, 0 for --help
        return int(exc.code or 0)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s",
                        handlers=[_StderrHandler()])
    log.setLevel(logging.DEBUG if args.verbose else logging.INFO)
    tune_malloc()  # frame-sized arrays reused, not page-faulted afresh (_malloc's notes)
    with json_stdout(bool(getattr(args, "json", False))):
        try:
            return int(args.func(args) or 0)
        except KeyboardInterrupt:
            print("starbench: interrupted", file=sys.stderr)
            return 130
        except Exception as exc:
            status = exit_status(exc)
            if status is None or args.debug:
                raise
            full = str(exc)
            if isinstance(exc, OSError) and exc.strerror and exc.filename is None:
                full = exc.strerror  # our own OSError(errno, message): no "[Errno N]"
            text = full.split("\n")[0] or type(exc).__name__
            rest = full.split("\n")[1:]
            print(f"starbench: error: {text}", file=sys.stderr)
            for line in rest:  # e.g. the sweep grammar, indented under the error
                print(line, file=sys.stderr)
            return status
