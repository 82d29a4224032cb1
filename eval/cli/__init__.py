"""starbench.eval.cli: the ``starbench`` command line (argument parsing, one registration
style, one JSON emitter). ``main(argv=None) -> int`` is the console script."""

from starbench.eval.cli._main import build_parser, exit_status, main

__all__ = ["build_parser", "exit_status", "main"]
