"""The machine and its load, as benchmark reports name them."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def describe() -> str:
    """``"2-core x86_64 CPU (model name)"``."""
    cpu = ""
    info = Path("/proc/cpuinfo")
    if info.exists():
        cpu = next((ln.split(":", 1)[1].strip() for ln in info.read_text().splitlines()
                    if ln.startswith("model name")), "")
    return f"{os.cpu_count()}-core {platform.machine()} CPU" + (f" ({cpu})" if cpu else "")


def load() -> str:
    """The 1-minute load average, or ``"?"`` where the system does not say."""
    path = Path("/proc/loadavg")
    return path.read_text().split()[0] if path.exists() else "?"


def report_head(title: str, command: str) -> list[str]:
    """A report's first lines: its title and the command that writes it."""
    return [f"# {title}", "", "Command (repository root):", "", "```", command, "```", ""]


def write_report(lines: list[str], path) -> Path:
    """Write a report's ``lines`` to ``path`` (folders made as needed); returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out
