"""No import cycles anywhere in marvl_envs (issue 12), counting function-local and importlib imports; and no
layering problem: the registry (data validation) never imports the simulator adapters (issue 33).

A cycle hidden behind a function-local import still couples two modules both ways (env.py and
reward/vlm.py once did); only ``if TYPE_CHECKING:`` imports are exempt (annotations only).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from test_layering import PACKAGE, REPO, imports, module_name

SIM = "marvl_envs.sim"  # the adapter package: simulators, scripted experts, renderers
# the registry layer: loading and validating registry files, the ids they make, the backend table they check against
REGISTRY_LAYER = ("marvl_envs.catalog", "marvl_envs.registry", "marvl_envs.backends")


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


def reachable(graph: dict[str, set[str]], roots: tuple[str, ...]) -> set[str]:
    """Every module ``roots`` import, directly or through others (function-local imports included)."""
    seen: set[str] = set()
    stack = list(roots)
    while stack:
        name = stack.pop()
        if name not in seen:
            seen.add(name)
            stack.extend(graph.get(name, ()))
    return seen


def is_sim(module: str) -> bool:
    return module == SIM or module.startswith(SIM + ".")


def test_the_registry_layer_never_imports_the_simulator_adapters():
    """Statically: nothing the registry, the catalog or the backend table import, however indirectly (inside a
    function too), is ``marvl_envs.sim`` or one of its modules; the backend table is data beside ``sim/``."""
    graph = import_graph()
    assert all(name in graph for name in REGISTRY_LAYER)
    loaded = reachable(graph, REGISTRY_LAYER)
    assert "marvl_envs.backends" in reachable(graph, ("marvl_envs.registry",))  # it validates against the table
    offenders = sorted(m for m in loaded if is_sim(m))
    assert not offenders, f"the registry layer imports {offenders}"
    # the walk sees sim/: the adapters import the table (not the other way round)
    assert "marvl_envs.backends" in graph["marvl_envs.sim.metaworld"] and is_sim("marvl_envs.sim.base")


# Loads the registry the way a user does (the package, the built-in registry, a user registry file, the ids) and
# prints which marvl_envs.sim modules that loaded.
LOAD_REGISTRY = """
import json, sys

import marvl_envs
from marvl_envs import catalog

after_import = sorted(m for m in sys.modules if m == "marvl_envs.sim" or m.startswith("marvl_envs.sim."))
reg = catalog.registry()
ids = marvl_envs.register_file(sys.argv[1])
names = list(marvl_envs.ENV_IDS)
sim = sorted(m for m in sys.modules if m == "marvl_envs.sim" or m.startswith("marvl_envs.sim."))
print(json.dumps({"after_import": after_import, "sim": sim, "ids": ids, "n_ids": len(names),
                  "backends": "marvl_envs.backends" in sys.modules, "suites": sorted(reg.suites)}))
"""

USER_FILE = """
schema = 1
[tasks.layering-reach]
suite = "metaworld"
backend_task = "reach-v3"
instruction = "reach the target"
cameras = ["corner2"]
[[tasks.layering-reach.stages]]
text = "reach the target"
until = "success > 0.5"
"""


def test_loading_the_registry_loads_no_sim_module(tmp_path: Path):
    """At run time, in a fresh interpreter: importing the package, loading the built-in registry and checking a
    user's registry file (its backend, camera and stage signals) load the backend table and no ``marvl_envs.sim``
    module at all (checked in ``sys.modules``)."""
    user = tmp_path / "user.toml"
    user.write_text(textwrap.dedent(USER_FILE))
    out = subprocess.run(
        [sys.executable, "-c", LOAD_REGISTRY, str(user)], env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-4000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["backends"] and {"metaworld", "panda"} <= set(result["suites"])
    assert result["ids"] and result["n_ids"] > 400  # the file was checked and registered, with every built-in id
    assert result["after_import"] == [], result["after_import"]
    assert result["sim"] == [], f"loading the registry imported {result['sim']}"
