"""The import rules of docs/architecture.md, checked on the source (no imports run)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "spherevlad_ros"
# Imports inside functions that the rules allow: ROS message packages in the node, and modules whose owners
# still import lazily (docs/architecture.md, "Rules").
LAZY_OK = (
    "spherevlad_ros.node.place_node",
    "spherevlad_ros.cli.simulate",
    "spherevlad_ros.model.",
    "spherevlad_ros.sim.",
)
# training/ imports only the simulator, and evaluation (which imports the simulator), inside functions.
LAZY_TARGETS_OK = {"spherevlad_ros.training.": ("spherevlad_ros.sim.", "spherevlad_ros.evaluation.")}
ADAPTERS = ("spherevlad_ros.node", "spherevlad_ros.cli", "spherevlad_ros.replay")


@functools.cache
def _modules() -> dict[str, tuple[ast.Module, bool]]:
    """Module name -> (syntax tree, is a package)."""
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        is_package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_package else parts)] = (ast.parse(path.read_text()), is_package)
    return out


def _imports(name: str) -> list[tuple[str, bool]]:
    """(imported module, at module level) for every import of module `name`, relative ones resolved."""
    tree, is_package = _modules()[name]
    top = {
        id(n)
        for stmt in tree.body
        if not isinstance(stmt, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)
        for n in ast.walk(stmt)
    }
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = name.split(".") if is_package else name.split(".")[:-1]
                package = package[: len(package) - node.level + 1]
                base = ".".join(package + ([base] if base else []))
            found += [(base, id(node) in top)] + [(f"{base}.{a.name}", id(node) in top) for a in node.names]
    return found


def test_no_cycles_and_arrows_point_at_the_core():
    modules = _modules()
    graph = {m: {t for t, at_top in _imports(m) if at_top and t in modules and t != m} for m in modules}
    for m, targets in graph.items():
        if m.startswith(("spherevlad_ros.core", "spherevlad_ros.io", "spherevlad_ros.evaluation")):
            assert not {t for t in targets if t.startswith(ADAPTERS)}, f"{m} imports an adapter"
        if m.startswith("spherevlad_ros.core"):
            assert not {t for t in targets if t.startswith(("spherevlad_ros.io", "spherevlad_ros.evaluation"))}, m
    seen: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        seen[m] = 1
        for t in graph[m]:
            assert seen.get(t) != 1, "import cycle: " + " -> ".join([*stack[stack.index(t) :], t])
            if t not in seen:
                visit(t, [*stack, t])
        seen[m] = 2

    for m in graph:
        if m not in seen:
            visit(m, [m])


def test_ros_and_bag_libraries_stay_at_the_edges():
    for m in _modules():
        libraries = {t.split(".")[0] for t, _ in _imports(m)}
        if "rclpy" in libraries:
            assert m.startswith("spherevlad_ros.node"), m
        if "rosbags" in libraries:
            assert m in ("spherevlad_ros.io.bags", "spherevlad_ros.io.pointcloud", "spherevlad_ros.sim.writers"), m


def test_package_imports_are_at_module_level():
    lazy = {
        (m, t)
        for m in _modules()
        for t, at_top in _imports(m)
        if not at_top
        and t.startswith("spherevlad_ros")
        and not m.startswith(LAZY_OK)
        and not any(m.startswith(k) and t.startswith(v) for k, v in LAZY_TARGETS_OK.items())
    }
    assert not lazy, sorted(lazy)


def test_no_long_function_without_a_reason():
    """Outside sim/ a function over 80 lines (decorators to last line) says why in its docstring ("Long: ...")."""
    long = []
    for m, (tree, _) in _modules().items():
        if m.startswith("spherevlad_ros.sim."):
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                if node.end_lineno - first + 1 > 80 and "Long:" not in (ast.get_docstring(node) or ""):
                    long.append(f"{m}.{node.name} ({node.end_lineno - first + 1} lines)")
    assert not long, long
