"""Front ends found by name through package entry points.

The back end never imports a front-end package. A front end makes itself known by an
entry point in the group :data:`FRONT_END_GROUP` (``lexisg_jax.front_ends``) of its
distribution's metadata, for example in ``pyproject.toml``::

    [project.entry-points."lexisg_jax.front_ends"]
    mapanything = "models.adapters.mapanything:MapAnythingReconstructor"

The object an entry point names must implement one of the protocols of
:mod:`lexisg_jax.protocols` once built (a class with ``from_local(**options)``), or, for
the simulated front end, be a module with ``make_simulated_frontend``. Third-party
packages can register their own models the same way, with no change here.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any, Dict

from .errors import LexisgError

__all__ = ["FRONT_END_GROUP", "front_end_entry_points", "load_front_end_entry"]

FRONT_END_GROUP = "lexisg_jax.front_ends"


def front_end_entry_points() -> Dict[str, Any]:
    """Registered front ends: name -> entry point (nothing is imported)."""
    return {ep.name: ep for ep in entry_points(group=FRONT_END_GROUP)}


def load_front_end_entry(name: str) -> Any:
    """Import and return the object registered as ``name``.

    Raises :class:`~lexisg_jax.errors.LexisgError` for an unknown name; an
    ``ImportError`` of the front end's own dependencies (torch, an upstream model
    package) propagates, so the caller can say which package is missing.
    """
    found = front_end_entry_points()
    if name not in found:
        known = ", ".join(sorted(found)) or "none (is the package installed with its entry points?)"
        raise LexisgError(f"front end: unknown name {name!r}; registered: {known}")
    return found[name].load()
