"""The ``lexisg`` command: ``demo``, ``run``, ``eval``, ``optimize`` and ``weights verify``.

Exit codes
----------
0  success.
2  a user mistake: bad option, missing file or folder, missing weights or package,
   unreadable input (one line on stderr, no traceback).
3  the run finished but produced no usable map (every room failed).
1  an unexpected internal error (traceback shown: please report it).
130  interrupted.

Front ends for ``run`` are named (``--reconstructor``, ``--cues``, ``--segmenter``) and
built lazily by name, so a missing torch or upstream package is a one-line error only
when that front end is asked for. ``simulated`` works on a ``lexisg-rgbd`` dataset
folder (it needs the ground truth), or on an image folder / video of a dataset's frames
with ``--simulated-source DATASET`` (the map then has no ground truth); injected
failures are off unless ``--inject-failures``. The model names are those of the
``lexisg_jax.front_ends`` entry points (:mod:`lexisg_jax.plugins`) and take
``--<role>-opt KEY=VALUE`` options passed to their ``from_local`` (for example
``checkpoint=/path/model.pth``).

Responsiveness: this module imports no JAX or numpy at import time. ``demo``, ``run``
and ``eval`` check their arguments, the output folder and the input files (every
frame file's header and end, :mod:`lexisg_jax.io.frame_scan`) before loading JAX, so a
mistake is reported in well under a second. A non-empty ``--out`` is refused unless
``--overwrite`` is given, which removes the previous run's outputs first (and refuses
a folder holding files lexisg does not write). ``run`` on a dataset with ground truth
writes ``metrics.json``; the demo saves its dataset in ``OUT/dataset/`` and ``lexisg
eval OUT`` scores against it with the very same ground truth (the dataset's
``gt_cloud.ply``, poses and room boxes), so it prints the demo's numbers.

XLA runs single-threaded (``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1`` unless ``XLA_FLAGS`` is already set): the mapper's
kernels are small, and on a busy CPU a multi-threaded XLA loses far more to thread
hand-offs than it gains (the pose-graph solve ran 10-50x slower on the shared 2-core
box). For the same reason LAPACK runs on one thread (``OPENBLAS_NUM_THREADS=1`` unless
set): the optimiser's dense solve of the mapper's 64-slot graph took a median 20 ms of CPU
time on one thread and 920 ms with OpenBLAS's own threads on that box under load. JAX
compiles the mapper's kernels once per process; the compiled code is cached on disk in
``$LEXISG_JAX_CACHE`` (default ``~/.cache/lexisg_jax/jax``; ``off`` disables) so later
runs start faster.
"""

from __future__ import annotations

from .common import (
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_NO_MAP,
    EXIT_OK,
    EXIT_USER,
    FRONT_ENDS,
    IMAGE,
    SIMULATED,
    SINGLE_THREAD_XLA,
    UserError,
    enable_compilation_cache,
)
from .dispatch import COMMANDS, main
from .outputs import OUTPUT_NAMES
from .parser import build_parser

# Helpers that tests and benchmarks call by their old ``lexisg_jax.cli`` names.
from .front_ends import _model_front_end, _opts, _simulated_front_end  # noqa: E402,F401
from .outputs import _prepare_out, _summary  # noqa: E402,F401
from .parser import _mapper_config  # noqa: E402,F401

__all__ = [
    "main", "build_parser", "enable_compilation_cache", "COMMANDS", "OUTPUT_NAMES", "UserError",
    "EXIT_OK", "EXIT_INTERNAL", "EXIT_USER", "EXIT_NO_MAP", "EXIT_INTERRUPTED",
    "FRONT_ENDS", "IMAGE", "SIMULATED", "SINGLE_THREAD_XLA",
]
