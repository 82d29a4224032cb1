"""Method registries: a name maps to the function that runs it and the options it takes.

Every choice of method in processing (the centroid estimator, the denoiser, the restoration,
the pipeline branch of :func:`~starbench.processing.process`) is one :class:`Registry`, so an
unknown name fails the same way everywhere (naming the parameter, the allowed values and the
value) and a new method is one more entry, not one more ``elif``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

__all__ = ["Method", "Registry"]


@dataclass(frozen=True)
class Method:
    """One registered method.

    Attributes
    ----------
    name : str
        The name callers pass (``method="gauss"``).
    func : callable
        The function that runs it.
    options : mapping
        The keyword options ``func`` takes, with their defaults (read from ``func``'s
        keyword-only parameters by :meth:`of`).
    family : str
        A group the caller may branch on (``"wavelet"``, ``"spatial"`` ...); empty if none.
    """

    name: str
    func: Callable[..., Any]
    options: Mapping[str, Any] = field(default_factory=dict)
    family: str = ""

    @classmethod
    def of(cls, name: str, func: Callable[..., Any], *, family: str = "") -> Method:
        """The entry of ``func``, its options its keyword-only parameters and their
        defaults (``inspect.Parameter.empty`` where a parameter has none).

        Parameters
        ----------
        name : str
            The name callers pass.
        func : callable
            The function that runs the method.
        family : str
            The group the method belongs to; empty if none.

        Returns
        -------
        Method
            The entry, its options a read-only mapping.
        """
        params = inspect.signature(func).parameters.values()
        opts = {p.name: p.default for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY}
        return cls(name, func, MappingProxyType(opts), family)

    def pick(self, given: Mapping[str, Any]) -> dict[str, Any]:
        """The items of ``given`` that are options of this method.

        Parameters
        ----------
        given : mapping
            Keyword options, some of which may belong to other methods.

        Returns
        -------
        dict
            The items whose key is one of :attr:`options`.
        """
        return {k: v for k, v in given.items() if k in self.options}


class Registry(Mapping[str, Method]):
    """Methods by name, for one parameter (``"method"``), in the order registered.

    Parameters
    ----------
    parameter : str
        The parameter the name is passed as; it names the parameter in the error message.
    methods : iterable of Method
        The entries; names must be unique.
    """

    def __init__(self, parameter: str, methods: Iterable[Method]):
        self.parameter = parameter
        self._methods: dict[str, Method] = {}
        for m in methods:
            if m.name in self._methods:
                msg = f"{parameter}: method {m.name!r} registered twice"
                raise ValueError(msg)
            self._methods[m.name] = m

    @property
    def names(self) -> tuple[str, ...]:
        """The names, in registration order."""
        return tuple(self._methods)

    def family(self, family: str) -> tuple[str, ...]:
        """The names of one family, in registration order.

        Parameters
        ----------
        family : str
            The family (``"wavelet"``, ``"spatial"`` ...).

        Returns
        -------
        tuple of str
            The names of its methods; empty if it has none.
        """
        return tuple(n for n, m in self._methods.items() if m.family == family)

    def lookup(self, name) -> Method:
        """The entry of ``name``.

        Parameters
        ----------
        name : str
            The method's name.

        Returns
        -------
        Method
            Its entry.

        Raises
        ------
        ValueError
            If no method has that name (the message names the parameter, the allowed values
            and the value).
        """
        try:
            return self._methods[name]
        except (KeyError, TypeError):
            msg = f"{self.parameter} only takes values from: {sorted(self._methods)}, got {name!r}"
            raise ValueError(msg) from None

    def __getitem__(self, name: str) -> Method:
        return self._methods[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._methods)

    def __len__(self) -> int:
        return len(self._methods)

    def __repr__(self) -> str:
        return f"Registry({self.parameter!r}, {list(self._methods)})"
