"""``starbench eval ...``: the group; each sub-command lives in its own module under eval/cli/
with a ``register(subparsers)`` function, so commands are added without touching one shared
file."""

from __future__ import annotations

import importlib

__all__ = ["register"]

#: modules that register sub-commands of `starbench eval` (run, table2, table3, fig10, crlb,
#: compare-renderers, identify, rolling, diffraction, limit)
EVAL_MODULES = ("_run", "_table2", "_table3", "_compare", "_identify", "_rolling",
                "_diffraction", "_limit")


def register(sub) -> None:
    """Add the ``starbench eval`` group and register each of its sub-commands, one
    module of :data:`EVAL_MODULES` each.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's sub-commands.
    """
    p = sub.add_parser("eval", help="sweeps, the paper's tables and figure, comparisons")
    esub = p.add_subparsers(dest="eval_cmd", required=True)
    for name in EVAL_MODULES:
        importlib.import_module(f"starbench.eval.cli.{name}").register(esub)
