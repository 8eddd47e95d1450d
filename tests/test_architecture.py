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
    assert set(found) == set(FRONT_ENDS) | {"simulated", "image"}, "reinstall (pip install -e .) after editing entry points"
    for name, (_, target) in FRONT_ENDS.items():
        assert found[name].value == target
    assert callable(load_front_end_entry("simulated").make_simulated_frontend)


def test_public_api_names_resolve():
    missing = [name for name in lexisg_jax.__all__ if not hasattr(lexisg_jax, name)]
    assert not missing, missing
    assert lexisg_jax.optimize is __import__("lexisg_jax.optim", fromlist=["optimize"]).optimize


def _module_imports(packages: tuple[str, ...] = ("lexisg_jax",), dynamic: bool = False) -> dict[str, set[str]]:
    """Every module of ``packages`` and the modules of ``packages`` it imports (at any depth of
    the file, function-level imports included, type-checking-only imports not). ``from pkg
    import name`` counts as an import of ``pkg.name`` when that is a module, else of ``pkg``; a
    module's own ancestor packages are not counted (importing a submodule always runs them
    first). With ``dynamic``, a string constant that names a module (``import_module("m")``,
    an entry ``"m:Class"``) and a package's ``_LAZY`` table of submodules count as imports."""
    names: dict[str, Path] = {}
    for pkg in packages:
        for path in (ROOT.parent / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            names[".".join(parts)] = path
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        graph[name] = {d for d in _imports_in(path, package, names, packages, dynamic) if d != name and not name.startswith(d + ".")}
    return graph


def _imports_in(path: Path, package: list[str], names, packages=("lexisg_jax",), dynamic=False) -> set[str]:
    """The modules in ``names`` that the file at ``path`` (in ``package``) imports."""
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
            elif node.module and node.module.split(".")[0] in packages:
                base = node.module
            else:
                continue
            subs = {f"{base}.{a.name}" for a in node.names} & names.keys()
            found |= subs if subs else ({base} & names.keys())
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names} & names.keys()
        elif dynamic and isinstance(node, ast.Constant) and isinstance(node.value, str):
            found |= {node.value.split(":")[0]} & names.keys()
        elif dynamic and isinstance(node, ast.Assign) and ast.unparse(node.targets[0]) == "_LAZY":
            mod = ".".join(package)
            found |= {f"{mod}.{c.value}" for c in ast.walk(node.value) if isinstance(c, ast.Constant)
                      and isinstance(c.value, str)} & names.keys()
    return found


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


#: Modules that the product does not run yet, each with the reason it stays. A module joins
#: this list only with a reason; one that the product starts to run comes off it.
KNOWN_ORPHANS: dict[str, str] = {}  # module -> why it is kept although the product never imports it


def _product_roots() -> set[str]:
    """What the product runs: the ``lexisg`` command (also as ``python -m lexisg_jax.cli``), the entry points in pyproject.toml, the
    mapper, the exporters, the public API re-exported by ``lexisg_jax`` (its ``_LAZY``
    table), and the modules the documented examples in ``examples/`` import."""
    import tomllib

    project = tomllib.loads((ROOT.parent / "pyproject.toml").read_text())["project"]
    targets = list(project.get("scripts", {}).values())
    for group in project.get("entry-points", {}).values():
        targets += list(group.values())
    roots = {t.split(":")[0] for t in targets}
    roots |= {"lexisg_jax", "lexisg_jax.cli", "lexisg_jax.cli.__main__", "lexisg_jax.mapper", "lexisg_jax.export"}
    return roots


def _unreached(graph: dict[str, set[str]], roots: set[str]) -> tuple[list[str], set[str]]:
    """Modules of ``graph`` not imported, transitively, from ``roots``; and those reached."""
    graph = {name: set(deps) for name, deps in graph.items()}
    for name in graph:  # importing a module runs its ancestor packages
        parts = name.split(".")
        graph[name] |= {".".join(parts[:k]) for k in range(1, len(parts))} & graph.keys()
    reached: set[str] = set()
    stack = sorted(roots & graph.keys())
    while stack:
        m = stack.pop()
        if m not in reached:
            reached.add(m)
            stack.extend(graph[m])
    return sorted(graph.keys() - reached), reached


def _orphans() -> tuple[list[str], set[str]]:
    packages = ("lexisg_jax", "models")
    graph = _module_imports(packages, dynamic=True)
    roots = _product_roots()
    for path in sorted((ROOT.parent / "examples").glob("*.py")):
        roots |= _imports_in(path, ["examples"], dict.fromkeys(graph), packages)
    return _unreached(graph, roots)


def test_no_orphan_modules():
    """Every module of ``lexisg_jax`` and ``models`` is run by the product (see
    :func:`_product_roots`) or is a known, listed exception."""
    orphans, reached = _orphans()
    # The walk really follows the product: the CLI reaches the optimiser through the mapper,
    # the entry points reach the front-ends, the public API's lazy table reaches its modules.
    assert {"lexisg_jax.mapper.streaming", "lexisg_jax.optim.lean_sim3", "lexisg_jax.scene_graph.merge",
            "models.adapters.vggt", "lexisg_jax.io.g2o", "lexisg_jax.metrics.ate"} <= reached
    assert all(name in orphans for name in KNOWN_ORPHANS), "a listed module is no longer an orphan (or no longer exists)"
    assert set(orphans) <= set(KNOWN_ORPHANS), f"modules the product never imports: {sorted(set(orphans) - set(KNOWN_ORPHANS))}"


def test_the_orphan_walk_finds_an_unimported_module():
    graph = {"p": set(), "p.a": {"p.b"}, "p.b": set(), "p.c": set(), "p.d": {"p.a"}, "p.e": set(), "p.e.f": set()}
    orphans, reached = _unreached(graph, {"p.a", "p.e.f"})
    assert orphans == ["p.c", "p.d"]  # nothing imports them (d imports a; a does not import d)
    assert reached == {"p", "p.a", "p.b", "p.e", "p.e.f"}  # ancestors of a reached module run
