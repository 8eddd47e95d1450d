"""Shared test configuration.

float64 is enabled for the whole suite (parity tests need it); tests of float32
behaviour create float32 arrays explicitly.
"""

from __future__ import annotations

from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

#: The public benchmark files laid beside the project (never committed to it).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_file(*parts: str) -> Path:
    """Path of a file under ``../shared/data``; skips the test with a reason if absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared benchmark data not present: {path}")
    return path
