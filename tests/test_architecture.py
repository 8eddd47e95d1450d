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


def _module_imports() -> dict[str, set[str]]:
    """Every back-end module and the back-end modules it imports (at any depth of the file,
    function-level imports included, type-checking-only imports not). ``from pkg import name`` counts as an import of
    ``pkg.name`` when that is a module, else of ``pkg``; a module's own ancestor packages
    are not counted (importing a submodule always runs them first)."""
    names: dict[str, Path] = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        found: set[str] = set()
        tree = ast.parse(path.read_text(), str(path))
        type_only = {  # imports under ``if TYPE_CHECKING:`` never run
            id(n) for block in ast.walk(tree)
            if isinstance(block, ast.If) and ast.unparse(block.test).endswith("TYPE_CHECKING")
            for n in ast.walk(block)
        }
        for node in ast.walk(tree):
            if id(node) in type_only:
                continue
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
                elif node.module and node.module.split(".")[0] == "lexisg_jax":
                    base = node.module
                else:
                    continue
                subs = {f"{base}.{a.name}" for a in node.names} & names.keys()
                found |= subs if subs else ({base} & names.keys())
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names} & names.keys()
        graph[name] = {d for d in found if d != name and not name.startswith(d + ".")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_back_end_modules_import_no_circle():
    graph = _module_imports()
    assert {"lexisg_jax.graph", "lexisg_jax.validation", "lexisg_jax.optim.api"} <= graph.keys()
    assert "lexisg_jax.field_checks" in graph["lexisg_jax.graph.validate"]  # the walk sees imports
    assert _cycles(graph) == []
