"""Camera intrinsics from a small file (the ``--intrinsics FILE`` option of ``lexisg run``).

Accepted: JSON with numbers ``fx``, ``fy``, ``cx``, ``cy`` (a lexisg-rgbd
``intrinsics.json`` is one), or whitespace- or comma-separated text holding the four
numbers ``fx fy cx cy`` or the nine entries of the 3x3 pinhole matrix, row by row.
Pixels; OpenCV's convention (integer pixel centres).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Tuple

from ..errors import LexisgError

__all__ = ["read_intrinsics"]


def read_intrinsics(path: Any) -> Tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from a file: JSON with those keys (a lexisg-rgbd
    ``intrinsics.json``), or whitespace-separated text holding 4 numbers or a 3x3 matrix."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise LexisgError(f"--intrinsics {p}: cannot be read ({err.strerror or err})") from None
    try:
        obj = json.loads(text)
    except ValueError:
        obj = None
    if isinstance(obj, dict):
        try:
            vals = [float(obj[k]) for k in ("fx", "fy", "cx", "cy")]
        except (KeyError, TypeError, ValueError):
            raise LexisgError(f"--intrinsics {p}: JSON needs numbers fx, fy, cx, cy") from None
    else:
        try:
            nums = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            raise LexisgError(f"--intrinsics {p}: expected 4 numbers (fx fy cx cy) or a 3x3 matrix") from None
        if len(nums) == 9:
            vals = [nums[0], nums[4], nums[2], nums[5]]
        elif len(nums) == 4:
            vals = nums
        else:
            raise LexisgError(f"--intrinsics {p}: {len(nums)} numbers, expected 4 (fx fy cx cy) or 9 (3x3)")
    if not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise LexisgError(f"--intrinsics {p}: fx and fy must be positive and finite, got {vals}")
    return tuple(vals)  # type: ignore[return-value]
