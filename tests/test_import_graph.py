"""No import cycles anywhere in marvl_envs (issue 12), counting function-local and importlib imports.

A cycle hidden behind a function-local import still couples two modules both ways (env.py and
reward/vlm.py once did); only ``if TYPE_CHECKING:`` imports are exempt (annotations only).
"""

from __future__ import annotations

import ast
from pathlib import Path

from test_layering import PACKAGE, REPO, imports, module_name


def type_checking_imports(path: Path) -> set[str]:
    """Module names imported only under ``if TYPE_CHECKING:`` in ``path``."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in ast.walk(node):
                if isinstance(child, ast.ImportFrom) and child.module:
                    names.add(child.module)
                    names.update(f"{child.module}.{a.name}" for a in child.names)
                elif isinstance(child, ast.Import):
                    names.update(a.name for a in child.names)
    return names


def import_graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        only_typing = type_checking_imports(path)
        graph[name] = {dep for dep, _ in imports(path) if dep in files and dep != name and dep not in only_typing}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as a path of module names, or None (iterative DFS with colours)."""
    colour = dict.fromkeys(graph, 0)  # 0 new, 1 on the current path, 2 done
    for root in sorted(graph):
        if colour[root]:
            continue
        path, stack = [root], [iter(sorted(graph[root]))]
        colour[root] = 1
        while stack:
            dep = next(stack[-1], None)
            if dep is None:
                colour[path.pop()] = 2
                stack.pop()
            elif colour[dep] == 1:
                return [*path[path.index(dep) :], dep]
            elif colour[dep] == 0:
                colour[dep] = 1
                path.append(dep)
                stack.append(iter(sorted(graph[dep])))
    return None


def test_the_package_has_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    graph = import_graph()
    assert "marvl_envs.compose" in graph["marvl_envs.env"]  # the walk sees the package's real imports
    assert REPO in PACKAGE.parents
