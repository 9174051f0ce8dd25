"""The architecture the folders show: no import cycles between the library's modules (top-level
imports), the library free of `render/` (only the CLI front ends generate data), no module over
400 lines, and every subpackage's re-exports resolve."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dinloc_jax"
FRONT_ENDS = {"dinloc_jax.cli", "dinloc_jax.demo"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        out[name] = p
    return out


def _top_level_imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Library modules imported at module level (not inside functions, not under TYPE_CHECKING)."""
    found = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        found.update(n for n in names if n in modules)
    return found


def test_no_import_cycles():
    modules = _modules()
    graph = {m: _top_level_imports(p, modules) for m, p in modules.items()}
    # a package's __init__ is lazy: importing `dinloc_jax.x.y` runs `dinloc_jax.x`'s __init__ first
    for m in modules:
        parts = m.split(".")
        for i in range(2, len(parts)):
            parent = ".".join(parts[:i])
            graph[m] |= {parent} if parent in modules and parent != m else set()
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n, stack + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_library_does_not_import_render():
    for name, path in _modules().items():
        if name in FRONT_ENDS:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "render":
                pytest.fail(f"{path}:{node.lineno} imports render/ (only {sorted(FRONT_ENDS)} may)")
            if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "render" for a in node.names):
                pytest.fail(f"{path}:{node.lineno} imports render/")


def test_no_module_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 400}
    assert not long, long


@pytest.mark.parametrize("package", ["geometry", "features", "masks", "scoring", "rendering", "localization",
                                     "evaluation", "data"])
def test_subpackage_exports_resolve(package):
    mod = importlib.import_module(f"dinloc_jax.{package}")
    assert mod.__all__, package
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"dinloc_jax.{package}.{name}"
    with pytest.raises(AttributeError, match="no attribute"):
        getattr(mod, "no_such_name")
