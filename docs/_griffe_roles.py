"""Griffe extension: Sphinx roles in the docstrings shown as code on the API pages.

The docstrings name other objects the numpydoc way (``:func:`score```,
``:class:`~starbench.scenes.Calibration```), which mkdocstrings would print literally. This
extension rewrites each role as a code span before the docstring is parsed: the full target,
or only its last component when the target starts with ``~`` (Sphinx's rule).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(?:func|class|data|attr|meth|mod|exc|obj):`(~?)([^`]+)`")


def plain_roles(text: str) -> str:
    """``text`` with every Sphinx role replaced by a code span of its target."""
    def sub(m: re.Match[str]) -> str:
        target = m.group(2).lstrip(".")
        return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"

    return _ROLE.sub(sub, text)


class SphinxRoles(griffe.Extension):
    """Rewrite Sphinx roles in every loaded object's docstring as code spans."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain_roles(obj.docstring.value)
