"""Write ``notebooks/*.ipynb`` from the percent-format scripts in ``examples/``.

    python scripts/make_notebooks.py            # write and execute every notebook (outputs kept)
    python scripts/make_notebooks.py --no-run   # write them without outputs

Each example with ``# %%`` cell markers becomes a notebook of the same name: ``# %%`` starts a
code cell, ``# %% [markdown]`` a markdown cell (its lines lose their ``# ``). The notebooks are
executed with nbclient at their default size, from ``notebooks/``, so a reader sees the
printed results and figures; ``tests/test_notebooks.py`` checks that notebooks and scripts
agree and executes the notebooks at a small size.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
NOTEBOOKS = ROOT / "notebooks"
MARK = "# %%"


def script_cells(text: str) -> list[tuple[str, str]]:
    """``(kind, source)`` cells of a percent-format script (``kind``: code or markdown)."""
    cells: list[tuple[str, list[str]]] = []
    for line in text.splitlines():
        if line.startswith(MARK):
            cells.append(("markdown" if "[markdown]" in line else "code", []))
        elif cells:
            cells[-1][1].append(line)
    out = []
    for kind, lines in cells:
        if kind == "markdown":
            lines = [ln[2:] if ln.startswith("# ") else ln.lstrip("#") for ln in lines]
        out.append((kind, "\n".join(lines).strip("\n")))
    return out


def notebook_scripts() -> list[Path]:
    """The examples that are notebooks (those with cell markers)."""
    return sorted(p for p in EXAMPLES.glob("*.py") if MARK in p.read_text())


def build(script: Path) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    make = {"code": nbformat.v4.new_code_cell, "markdown": nbformat.v4.new_markdown_cell}
    nb.cells = [make[kind](source) for kind, source in script_cells(script.read_text())]
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    for k, cell in enumerate(nb.cells):  # stable ids, so regenerating changes nothing
        cell["id"] = f"{script.stem[:40]}-{k}"
    return nb


def execute(nb: nbformat.NotebookNode, cwd: Path, env: dict | None = None, timeout: int = 600):
    """Run ``nb`` in a fresh kernel from ``cwd`` (outputs stored in ``nb``)."""
    from nbclient import NotebookClient

    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(cwd)}})
    client.execute(env=env)
    return nb


def drop_stderr(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Remove stderr streams (progress bars, warnings) from the stored outputs."""
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs = [o for o in cell.get("outputs", []) if o.get("name") != "stderr"]
    return nb


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-run", action="store_true", help="write without executing")
    parser.add_argument("names", nargs="*", help="example stems (default: all)")
    args = parser.parse_args(argv)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               LEXISG_EXAMPLE_OUT="example_out")
    for script in notebook_scripts():
        if args.names and script.stem not in args.names:
            continue
        nb = build(script)
        if not args.no_run:
            drop_stderr(execute(nb, NOTEBOOKS, env))
        NOTEBOOKS.mkdir(exist_ok=True)
        nbformat.write(nb, NOTEBOOKS / f"{script.stem}.ipynb")
        print("wrote", NOTEBOOKS / f"{script.stem}.ipynb", file=sys.stderr)


if __name__ == "__main__":
    main()
