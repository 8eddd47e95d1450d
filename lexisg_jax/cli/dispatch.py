"""The ``lexisg`` entry point: parse, start JAX when the command needs it, run the
command, and turn errors into exit codes."""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

from ..errors import LexisgError
from .common import EXIT_INTERRUPTED, EXIT_USER, SINGLE_THREAD_BLAS, SINGLE_THREAD_XLA, _heavy_start
from .demo import cmd_demo
from .evaluate import cmd_eval
from .optimize import cmd_optimize
from .parser import build_parser
from .run import cmd_run
from .weights import cmd_weights


COMMANDS = {"demo": cmd_demo, "run": cmd_run, "eval": cmd_eval, "optimize": cmd_optimize, "weights": cmd_weights}
#: Commands that check their arguments and inputs before loading JAX (``_heavy_start``);
#: ``weights`` never needs JAX.
CHECK_FIRST = ("demo", "run", "eval", "weights")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``lexisg`` console script; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", SINGLE_THREAD_BLAS)  # read when numpy loads
    try:
        if args.command not in CHECK_FIRST:
            _heavy_start()
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        sys.stderr.write("lexisg: interrupted\n")
        return EXIT_INTERRUPTED
    except (LexisgError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as err:
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        sys.stderr.write(f"lexisg {args.command}: error: {msg}\n")
        return EXIT_USER
