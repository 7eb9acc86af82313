"""The package's imports are layered: no module of `camrl_jax` reaches itself through imports.

The graph is read from the source (`ast`), every `import` in a module counted wherever it
stands (a function-level import that dodges a circle at import time is still a circle), and
each module must import with no other module of the package loaded before it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "camrl_jax"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_imports() -> dict[str, set[str]]:
    """`{module: the camrl_jax modules it imports}`: `from p import m` of a submodule `m` is
    an import of `p.m` alone (Python runs `p`'s `__init__` first for any submodule; that is
    no edge), an `__init__` counts as its package."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the importing module's package
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                for alias in node.names:  # a submodule, or a name the module defines
                    submodule = f"{base}.{alias.name}"
                    targets.add(submodule if submodule in modules else base)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_circle_and_only_it() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert circles(graph) == [["a", "b", "c"]]


def test_the_graph_sees_function_level_and_package_imports() -> None:
    graph = package_imports()
    assert "camrl_jax.camrl.frank_wolfe" in graph["camrl_jax.camrl"]  # the package's face
    assert "camrl_jax.config" in graph["camrl_jax.cli"]


def test_no_import_circle_in_the_package() -> None:
    assert circles(package_imports()) == []


def test_camrl_imports_neither_the_loop_nor_the_envs() -> None:
    """Algorithm 1 (`camrl/schedule.py`) drives the loop it is given; only the loop side
    (`camrl_jax.train`) imports `camrl/`."""
    graph = package_imports()
    for module in (m for m in graph if m.startswith("camrl_jax.camrl")):
        bad = [d for d in graph[module] if d.startswith(("camrl_jax.loop", "camrl_jax.envs"))]
        assert bad == [], module
    for module in (m for m in graph if m.startswith("camrl_jax.loop")):
        assert not any(d.startswith("camrl_jax.camrl") for d in graph[module]), module


IMPORT_EACH_ALONE = """
import importlib, sys, traceback
failed = []
for module in sys.argv[1:]:
    for name in [m for m in sys.modules if m == "camrl_jax" or m.startswith("camrl_jax.")]:
        del sys.modules[name]
    try:
        importlib.import_module(module)
    except Exception:
        failed.append(module + ": " + traceback.format_exc(limit=-3))
print("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_every_module_imports_alone() -> None:
    """Each module imported first, with no other module of the package loaded (one process:
    the third-party libraries stay loaded, which no circle of ours depends on)."""
    modules = sorted(package_imports())
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_EACH_ALONE, *modules],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]


MAX_MODULE_LINES = 400


def test_no_module_is_over_400_lines() -> None:
    """A module that grows past this holds more than one thing: split it by responsibility."""
    sizes = {module_name(p): len(p.read_text().splitlines()) for p in PACKAGE.rglob("*.py")}
    assert {m: n for m, n in sizes.items() if n > MAX_MODULE_LINES} == {}


def test_no_function_over_80_lines_without_a_stated_reason() -> None:
    """A longer function says why in its docstring ("Over 80 lines: ...")."""
    long = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                too_long = node.end_lineno - node.lineno + 1 > 80
                if too_long and "Over 80" not in (ast.get_docstring(node) or ""):
                    long.append(f"{module_name(path)}.{node.name}")
    assert long == []
