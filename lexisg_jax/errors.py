"""The one error type that the library raises for bad input."""

from __future__ import annotations


class LexisgError(ValueError):
    """Bad input at the edge of the library.

    Every message names the offending field and, where there is one, the index
    (or file and line) of the bad entry, e.g. ``"edges.sqrt_info[3]: not finite"``.
    Nothing is ever repaired silently: either the input is accepted as given, or
    this error is raised before any work is done.
    """


def field_error(field: str, index: object | None, problem: str) -> LexisgError:
    """Build a :class:`LexisgError` whose message names ``field[index]``."""
    where = field if index is None else f"{field}[{index}]"
    return LexisgError(f"{where}: {problem}")
