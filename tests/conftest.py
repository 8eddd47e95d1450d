"""Shared test configuration.

float64 is enabled for the whole suite (parity tests need it); tests of float32
behaviour create float32 arrays explicitly.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

#: The public benchmark files laid beside the project (never committed to it);
#: ``LEXISG_SHARED_DATA`` points elsewhere (a folder that does not exist runs the suite as a
#: fresh clone would).
SHARED_DATA = Path(
    os.environ.get("LEXISG_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)


def _packaged_copy(parts: tuple[str, ...]) -> Path | None:
    """The same file as shipped inside an installed package, where one ships it: the
    ``gtsam_pose3`` files are GTSAM's own examples, in the ``Data`` folder of its wheel."""
    if parts[0] != "gtsam_pose3":
        return None
    spec = importlib.util.find_spec("gtsam")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "Data" / parts[-1]
    return path if path.exists() else None


def shared_file(*parts: str) -> Path:
    """Path of a public benchmark file: under ``../shared/data``, else the copy an installed
    package ships; skips the test with a reason if neither is present."""
    path = SHARED_DATA.joinpath(*parts)
    if path.exists():
        return path
    packaged = _packaged_copy(parts)
    if packaged is not None:
        return packaged
    pytest.skip(f"public benchmark file not present (../shared/data/{'/'.join(parts)})")
