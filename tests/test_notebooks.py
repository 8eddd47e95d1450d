"""The notebooks are the example scripts, and they run (nbclient, at a small size).

Every ``notebooks/*.ipynb`` is built from ``examples/<same name>.py``
(``scripts/make_notebooks.py``); here each is checked to hold the script's cells, then
executed in a fresh kernel with ``LEXISG_EXAMPLE_SIZE=small`` and must end without an
error, print no NaN and draw at least one figure.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("make_notebooks", ROOT / "scripts" / "make_notebooks.py")
make_notebooks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_notebooks)

NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_every_notebook_is_an_example_script():
    scripts = {p.stem for p in make_notebooks.notebook_scripts()}
    assert {p.stem for p in NOTEBOOKS} == scripts
    assert len(scripts) >= 5


#: Executed in the default run (CI), at the small size: every notebook.
CI_NOTEBOOKS = tuple(p.stem for p in NOTEBOOKS)


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory) -> Path:
    """One persistent JAX compilation cache for every notebook kernel of this run: a
    program compiled by one notebook (the random graphs' Sim(3) algebra, the solver
    at a shared shape) is loaded, not compiled again, by the next."""
    return tmp_path_factory.mktemp("jax_cache")


@pytest.mark.parametrize(
    "path",
    [p if p.stem in CI_NOTEBOOKS else pytest.param(p, marks=pytest.mark.slow) for p in NOTEBOOKS],
    ids=[p.stem for p in NOTEBOOKS],
)
def test_notebook_matches_script_and_runs(path: Path, tmp_path: Path, compile_cache: Path):
    nb = nbformat.read(path, as_version=4)
    expected = make_notebooks.script_cells((ROOT / "examples" / f"{path.stem}.py").read_text())
    assert [(c.cell_type, c.source) for c in nb.cells] == expected, "regenerate: python scripts/make_notebooks.py"
    env = dict(os.environ, LEXISG_EXAMPLE_SIZE="small", LEXISG_EXAMPLE_OUT=str(tmp_path / "out"),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               JAX_COMPILATION_CACHE_DIR=str(compile_cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.pop("MPLBACKEND", None)  # the kernel's inline backend turns figures into outputs
    run = make_notebooks.build(ROOT / "examples" / f"{path.stem}.py")
    make_notebooks.execute(run, ROOT / "notebooks", env, timeout=600)
    outputs = [o for c in run.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream" and o.name == "stdout")
    assert text.strip() and "nan" not in text.lower()
    assert any("image/png" in o.get("data", {}) for o in outputs), "the notebook draws no figure"
