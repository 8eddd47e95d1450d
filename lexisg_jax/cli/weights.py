"""``lexisg weights verify``: a command the model extras register (entry point group
``lexisg_jax.commands``)."""

from __future__ import annotations

import argparse
from typing import Any

from .common import UserError


def _command_entry(name: str) -> Any:
    """A command a front-end package registers (entry point group ``lexisg_jax.commands``)."""
    from importlib.metadata import entry_points

    found = {ep.name: ep for ep in entry_points(group="lexisg_jax.commands")}
    if name not in found:
        raise UserError(f"{name}: comes with the model extras; install them (pip install 'lexisg_jax[models]')")
    return found[name].load()


def cmd_weights(args: argparse.Namespace) -> int:
    return int(_command_entry("weights")(args.action, args.path, args.name))
