"""The packages import only downwards: generators < tae_env < agents < benchmarks, with no cycle inside a package.

Every module of the four packages is read with :mod:`ast` (imports at module level and inside functions alike), so
the check needs no import of the packages themselves.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: The packages from the lowest layer to the highest; a module may import its own layer and those before it.
LAYERS = ("generators", "tae_env", "agents", "benchmarks")
#: Modules above every layer, with the reason they may import any of them.
ENTRY_POINTS = {
    "tae_env.cli": "the command line only dispatches: it imports a subcommand's module when that subcommand runs",
}


def module_name(path: Path) -> str:
    """``generators/tae.py`` -> ``generators.tae``; ``agents/__init__.py`` -> ``agents``."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_modules() -> dict[str, Path]:
    """Module name -> file of every module of the four packages."""
    return {module_name(p): p for layer in LAYERS for p in sorted((ROOT / layer).rglob("*.py"))}


def _type_checking_imports(tree: ast.Module) -> set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:`` (read by type checkers only, never run)."""
    found = set()
    for node in ast.walk(tree):
        test = getattr(node, "test", None)
        if isinstance(node, ast.If) and (
            (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
            or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")
        ):
            found |= {
                id(n) for stmt in node.body for n in ast.walk(stmt) if isinstance(n, (ast.Import, ast.ImportFrom))
            }
    return found


def imports(path: Path, module: str, runtime_only: bool = False) -> list[tuple[str, int]]:
    """(imported module, line) of every import in ``path`` (relative imports resolved against ``module``); with
    ``runtime_only``, without the imports under ``if TYPE_CHECKING:``."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_imports(tree) if runtime_only else set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # ``from pkg import mod`` imports the module pkg.mod when there is one.
            found += [(f"{target}.{alias.name}", node.lineno) for alias in node.names]
            found.append((target, node.lineno))
    return found


def resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of dotted ``name`` that is one of ``modules``, or None (a third-party module)."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return None


def layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def import_graph(runtime_only: bool = False) -> dict[str, dict[str, int]]:
    """Module -> {imported package module: first line} over every module of the four packages (``runtime_only``:
    see :func:`imports`)."""
    modules = package_modules()
    graph: dict[str, dict[str, int]] = {}
    for module, path in modules.items():
        edges = graph.setdefault(module, {})
        for name, line in imports(path, module, runtime_only):
            target = resolve(name, modules)
            if target is not None and target != module:
                edges.setdefault(target, line)
    return graph


def test_every_package_is_walked():
    modules = package_modules()
    for name in ("generators.tae", "tae_env.env", "tae_env.cli", "agents.policies", "benchmarks.sweep"):
        assert name in modules
    assert set(ENTRY_POINTS) <= set(modules), "an entry point listed in ENTRY_POINTS no longer exists"


def test_imports_only_look_down():
    modules = package_modules()
    violations = [
        f"{modules[module].relative_to(ROOT)}:{line}: {module} ({LAYERS[layer(module)]}) imports {target} "
        f"({LAYERS[layer(target)]}, a higher layer)"
        for module, edges in import_graph().items()
        if module not in ENTRY_POINTS
        for target, line in edges.items()
        if layer(target) > layer(module)
    ]
    assert not violations, "imports of a higher layer; pass the object in from the caller instead:\n" + "\n".join(
        violations
    )


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle of ``graph`` as [m0, m1, ..., m0], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in graph.get(node, {}):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


@pytest.mark.parametrize("package", LAYERS)
def test_no_import_cycle_inside_a_package(package):
    # Type-only imports (under ``if TYPE_CHECKING:``) never run, so they close no cycle; they still count as layers.
    graph = import_graph(runtime_only=True)
    # A package's __init__ re-exporting its modules is not a cycle of the modules themselves.
    inner = {
        m: {t: line for t, line in edges.items() if t.split(".")[0] == package and t != package}
        for m, edges in graph.items()
        if m.split(".")[0] == package
    }
    cycle = find_cycle(inner)
    modules = package_modules()
    assert cycle is None, "import cycle: " + " -> ".join(
        f"{a} ({modules[a].relative_to(ROOT)}:{graph[a][b]})" for a, b in zip(cycle, cycle[1:], strict=False)
    )


def test_find_cycle_reports_a_cycle():
    assert find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1}, "b": {}}) is None


def test_type_checking_imports_are_left_out_of_runtime_imports(tmp_path):
    source = tmp_path / "mod.py"
    source.write_text(
        "from typing import TYPE_CHECKING\nimport generators.tae\nif TYPE_CHECKING:\n    from agents import policies\n"
    )
    everything = {name for name, _ in imports(source, "generators.mod")}
    runtime = {name for name, _ in imports(source, "generators.mod", runtime_only=True)}
    assert "agents.policies" in everything and "agents.policies" not in runtime
    assert "generators.tae" in runtime
