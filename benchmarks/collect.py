"""Assemble ``BENCHMARKS.md`` from the per-benchmark reports in ``benchmarks/results/``.

Each benchmark script writes its own Markdown report (table, exact command, machine);
this script only concatenates them in a fixed order under one header::

    python benchmarks/collect.py
"""

from __future__ import annotations

from pathlib import Path

ORDER = ["pose_graph", "pose_graph_budget", "room_logic", "render", "imagery", "mapper", "paper_tables"]

HEADER = """# Benchmarks

Every number below was measured by the script named in its section, on the machine it names
(a shared 2-core CPU unless said otherwise; other work ran beside it, so absolute times are
noisy: compare the medians and ratios measured side by side in one run). Timings are warm
(after compilation) unless marked as compile time. Inputs marked *simulated* come from the
procedural world and the simulated front-end, not from real data or trained models.

Regenerate a section by running its command, then `python benchmarks/collect.py`.
"""


def main() -> None:
    root = Path(__file__).resolve().parent
    results = root / "results"
    names = [n for n in ORDER if (results / f"{n}.md").exists()]
    names += sorted(p.stem for p in results.glob("*.md") if p.stem not in ORDER)
    parts = [HEADER]
    for name in names:
        text = (results / f"{name}.md").read_text().strip()
        # demote the report's own headings by one level so they nest under this file's title
        text = "\n".join("#" + line if line.startswith("#") else line for line in text.splitlines())
        parts.append(f"<!-- from benchmarks/results/{name}.md -->\n{text}\n")
    (root.parent / "BENCHMARKS.md").write_text("\n".join(parts))
    print(f"wrote BENCHMARKS.md from {len(names)} reports: {', '.join(names)}")


if __name__ == "__main__":
    main()
