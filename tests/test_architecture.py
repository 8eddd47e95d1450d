"""Architecture rules that code review alone would not keep: the back end never needs torch
or the front-end package ``models``."""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import lexisg_jax

ROOT = Path(lexisg_jax.__file__).resolve().parent

_BLOCK_AND_IMPORT = r"""
import importlib, importlib.abc, pkgutil, sys

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "models"):
            raise ModuleNotFoundError(f"blocked: {name}")
        return None

sys.meta_path.insert(0, Block())
import lexisg_jax
names = [m.name for m in pkgutil.walk_packages(lexisg_jax.__path__, "lexisg_jax.")]
for name in names:
    importlib.import_module(name)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "models"))
assert not loaded, loaded
print(len(names))
"""


def test_every_backend_module_imports_without_torch_or_models():
    out = subprocess.run([sys.executable, "-c", _BLOCK_AND_IMPORT], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) >= 20  # the walk really found the package's modules


def test_no_backend_source_imports_torch_or_models():
    offenders = []
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            else:
                continue
            offenders += [f"{path.relative_to(ROOT)}: {m}" for m in mods if m.split(".")[0] in ("torch", "models")]
    assert not offenders, offenders


def test_no_backend_source_names_models_in_a_dynamic_import():
    offenders = []
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
                value = node.args[0].value
                func = ast.unparse(node.func)
                if isinstance(value, str) and ("import_module" in func or func == "__import__") and value.split(".")[0] in ("torch", "models"):
                    offenders.append(f"{path.relative_to(ROOT)}: {func}({value!r})")
    assert not offenders, offenders


def test_front_end_entry_points_match_the_model_registry():
    from lexisg_jax.plugins import front_end_entry_points, load_front_end_entry
    from models.adapters import FRONT_ENDS

    found = front_end_entry_points()
    assert set(found) == set(FRONT_ENDS) | {"simulated"}, "reinstall (pip install -e .) after editing entry points"
    for name, (_, target) in FRONT_ENDS.items():
        assert found[name].value == target
    assert callable(load_front_end_entry("simulated").make_simulated_frontend)


def test_public_api_names_resolve():
    missing = [name for name in lexisg_jax.__all__ if not hasattr(lexisg_jax, name)]
    assert not missing, missing
    assert lexisg_jax.optimize is __import__("lexisg_jax.optim", fromlist=["optimize"]).optimize
