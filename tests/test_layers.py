"""The package's layers import in one direction only, with no circle and no imports hidden in
functions to dodge one. The checker runs on the package and, to show that it can fail, on a
planted tree with an upward import, a circle and a function-level import."""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "vsm_jax"

# Lower layers first; a module may import its own layer and those before it.
LAYERS = (
    "core",
    "kernels",
    "robot",
    "data",
    "training",
    "evaluation",
    "planning",
    "resilience",
    "bench",
    "viewer",
    "cli",
)


def _module_name(root: Path, path: Path) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(tree: ast.Module, pkg: str, name: str, modules=frozenset()):
    """(target module, line, inside a function) for every import of the package: for `from
    a import b`, a.b where that is a module, else a."""
    func_nodes = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            func_nodes.update(id(n) for n in ast.walk(node) if n is not node)
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = name.split(".")[: -node.level] if not name.endswith("__init__") else None
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [
                f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names
            ]
        for t in targets:
            if t == pkg or t.startswith(pkg + "."):
                yield t, node.lineno, id(node) in func_nodes


def check_layers(root: Path, layers=LAYERS) -> list[str]:
    """Every violation, as 'file:line: why'."""
    pkg = root.name
    files = {p: _module_name(root, p) for p in sorted(root.rglob("*.py"))}
    modules = set(files.values())
    rank = {layer: i for i, layer in enumerate(layers)}
    problems, graph = [], {}

    def layer_of(mod: str):
        parts = mod.split(".")
        return parts[1] if len(parts) > 1 else None

    for path, mod in files.items():
        tree = ast.parse(path.read_text(), str(path))
        own = layer_of(mod)
        where = f"{path.relative_to(root.parent)}"
        if own is not None and own not in rank and path.parent != root:
            problems.append(f"{where}:1: package {own!r} is in no layer")
        for target, line, in_func in _imports(tree, pkg, mod, modules):
            if target not in modules:  # `from pkg.mod import name`: the name, not a module
                continue
            tl = layer_of(target)
            if in_func:
                problems.append(f"{where}:{line}: function-level import of {target}")
            if own is None:  # the top-level package: the public API, may import any layer
                continue
            if tl is None:
                problems.append(f"{where}:{line}: imports the top-level package {pkg}")
            elif tl in rank and own in rank and rank[tl] > rank[own]:
                problems.append(f"{where}:{line}: upward import {own} -> {tl} ({target})")
            if target != mod and not mod.startswith(target + "."):
                graph.setdefault(mod, set()).add(target)

    # circles among modules (a package's __init__ counts as a module)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                problems.append("import circle: " + " -> ".join(stack[stack.index(t) :] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return problems


def test_package_imports_point_down_only():
    problems = check_layers(ROOT)
    assert not problems, "\n".join(problems)


def test_checker_finds_planted_violations(tmp_path):
    pkg = tmp_path / "vsm_jax"
    files = {
        "__init__.py": "",
        "core/__init__.py": "",
        "core/model.py": "from vsm_jax.planning import rrt\n",
        "planning/__init__.py": "",
        "planning/rrt.py": "def f():\n    from vsm_jax.core import model\n",
        "data/__init__.py": "",
        "data/a.py": "from vsm_jax.data import b\n",
        "data/b.py": "from vsm_jax.data import a\n",
    }
    for rel, text in files.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(textwrap.dedent(text))
    problems = "\n".join(check_layers(pkg))
    assert "upward import core -> planning" in problems
    assert "function-level import of vsm_jax.core.model" in problems
    assert "import circle" in problems and "vsm_jax.data.a" in problems
