"""What every ``lexisg`` command shares: exit codes, front-end names, the user-error
type, printing, and the start of JAX (float64, the persistent compilation cache)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from ..errors import LexisgError

EXIT_OK, EXIT_INTERNAL, EXIT_USER, EXIT_NO_MAP, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: Threads of OpenBLAS (LAPACK under jax.numpy.linalg and scipy), set before numpy loads.
SINGLE_THREAD_BLAS = "1"

#: Front-end name -> "module:factory" (imported only when asked for).
SIMULATED = "simulated"
#: The image-only front end (entry point of that name): the default of run.
IMAGE = "image"
FRONT_ENDS = (IMAGE, SIMULATED)
#: Frames per room batch with the image front end: the paper's 60. A long room subsampled
#: to fewer frames leaves turns of 40-80 degrees between batch frames, which no two-view
#: geometry bridges (on the development world: 2 of 15 rooms failed at 60, 6 at 24, at
#: about the same time, since failing batches cost as much as registering ones).
IMAGE_BATCH = 60
#: The image front end links consecutive rooms without a valid transition pair by a motion
#: prior (``MapperConfig.weak_edge_prior``, its rotation measured across the unregistered
#: frames between them) rather than by the identity between two unrelated room frames.
IMAGE_WEAK_EDGE_PRIOR = True
#: The boundary-window link (``MapperConfig.boundary_window``) stays off for the image front
#: end: on ten rendered worlds it linked 15 of 65 such boundaries, closer in translation
#: than the motion prior (median 0.13 against 0.98 m) but with 5 of 15 more than 10 degrees
#: off, and side by side on five worlds the map ATE was no better (2.72 against 2.66 m).
IMAGE_BOUNDARY_WINDOW = False


class UserError(LexisgError):
    """A mistake in how the command was called (exit code 2)."""


def enable_compilation_cache() -> Optional[str]:
    """Point JAX's persistent compilation cache at ``$LEXISG_JAX_CACHE``; returns the folder."""
    import jax

    where = os.environ.get("LEXISG_JAX_CACHE", str(Path.home() / ".cache" / "lexisg_jax" / "jax"))
    if where.lower() in ("off", "none", "0", ""):
        return None
    try:
        Path(where).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except (OSError, AttributeError):
        return None
    return where


def _heavy_start() -> None:
    """Load JAX (float64, the compilation cache): called by a command once its cheap
    checks of the arguments and input files have passed."""
    import jax

    jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()


def _print(msg: str = "") -> None:
    print(msg, flush=True)
