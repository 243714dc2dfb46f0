"""The package reads bottom-up: no module imports a module of a higher layer, and no imports go round.

Every import is read with ``ast``, at module level and inside functions alike, so a lazy import
that climbs a layer fails here as surely as a top-level one.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

LIB = Path(__file__).resolve().parents[2] / "CatheterRLPlanner" / "CatheterRLPlannerLib"
PACKAGE = "CatheterRLPlannerLib"

# Lowest first; a module may import its own layer and the layers below it. The README's Layout
# section shows the same order.
LAYERS = (
    ("foundation", ("", "errors", "options", "io_utils", "resources", "style", "threads", "cluster", "markups",
                    "device", "prepared")),
    ("anatomy", ("anatomy",)),
    ("space", ("space",)),
    ("trajectories", ("trajectory", "render", "steering")),
    ("environments", ("rl",)),
    ("model", ("model",)),
    ("planners", ("planning",)),
    ("experiments", ("training", "evaluation")),
    ("applications", ("accessibility", "cli", "demo")),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(LIB).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGE] + parts)


def _layer_of(module: str) -> int:
    relative = module[len(PACKAGE) + 1:] if module != PACKAGE else ""
    head = relative.split(".")[0]
    for index, (_, members) in enumerate(LAYERS):
        if head in members:
            return index
    raise AssertionError(f"module {module} is in no layer: add it to LAYERS (and to the README's Layout)")


def _imports(path: Path) -> set[str]:
    """Every module of the package that ``path`` imports, resolved to the deepest importable name."""
    module = _module_name(path)
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names = [prefix] + [f"{prefix}.{alias.name}" for alias in node.names]
        else:
            continue
        for name in names:
            if name == PACKAGE or name.startswith(PACKAGE + "."):
                found.add(name)
    return {_resolve(name) for name in found}


def _resolve(name: str) -> str:
    """The module a dotted name refers to (``pkg.mod.func`` -> ``pkg.mod``)."""
    parts = name.split(".")
    while len(parts) > 1:
        relative = Path(*parts[1:])
        if (LIB / relative).is_dir() or (LIB / relative).with_suffix(".py").exists():
            return ".".join(parts)
        parts = parts[:-1]
    return PACKAGE


def _graph() -> dict[str, set[str]]:
    return {_module_name(path): _imports(path) - {_module_name(path)} for path in sorted(LIB.rglob("*.py"))}


def test_every_module_has_a_layer():
    for module in _graph():
        _layer_of(module)


@pytest.mark.parametrize("module", sorted(_graph()))
def test_no_module_imports_a_higher_layer(module):
    graph = _graph()
    own = _layer_of(module)
    upward = sorted(target for target in graph[module] if _layer_of(target) > own)
    assert not upward, (f"{module} (layer {LAYERS[own][0]}) imports {upward} from higher layers "
                        f"{sorted({LAYERS[_layer_of(t)][0] for t in upward})}")


def test_no_import_cycles():
    graph = _graph()
    # A package's __init__ re-exporting its submodules is not a cycle of the code's logic.
    edges = {module: {t for t in targets if not module.startswith(t + ".")} for module, targets in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(module: str) -> None:
        state[module] = 1
        stack.append(module)
        for target in sorted(edges.get(module, ())):
            if state.get(target) == 1:
                cycle = stack[stack.index(target):] + [target]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if target not in state:
                visit(target)
        stack.pop()
        state[module] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module)


def test_planners_load_models_without_the_trainer():
    graph = _graph()
    for module, targets in graph.items():
        if module.startswith(PACKAGE + ".planning"):
            assert not any(t.startswith(PACKAGE + ".training") for t in targets), module


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
    """The test itself can fail: a lazy import of the planners from the anatomy layer is caught."""
    fake = tmp_path / PACKAGE
    (fake / "anatomy").mkdir(parents=True)
    (fake / "planning").mkdir()
    (fake / "__init__.py").write_text("", encoding="utf-8")
    (fake / "anatomy" / "__init__.py").write_text("", encoding="utf-8")
    (fake / "planning" / "__init__.py").write_text("", encoding="utf-8")
    (fake / "anatomy" / "grid.py").write_text("def f():\n    from ..planning import astar\n", encoding="utf-8")
    (fake / "planning" / "astar.py").write_text("", encoding="utf-8")
    monkeypatch.setattr(sys.modules[__name__], "LIB", fake)
    graph = _graph()
    assert f"{PACKAGE}.planning.astar" in graph[f"{PACKAGE}.anatomy.grid"]
    assert _layer_of(f"{PACKAGE}.planning.astar") > _layer_of(f"{PACKAGE}.anatomy.grid")


def test_the_core_reaches_slicer_only_through_the_scene_writer_and_only_from_the_demo():
    """The core never imports Slicer or Qt (test_packaging); its one way to MRML is the scene writer
    beside it, ``CatheterRLPlannerMRML``, which only the demo imports, inside the function that
    writes the scene, so that nothing else of the core needs Slicer to load."""
    importers = {}
    for path in sorted(LIB.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        top_level = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            if any(name.split(".")[0] == "CatheterRLPlannerMRML" for name in names):
                assert id(node) not in top_level, f"{path.relative_to(LIB)} imports the scene writer at module level"
                importers.setdefault(str(path.relative_to(LIB)), 0)
                importers[str(path.relative_to(LIB))] += 1
    assert importers == {"demo.py": 1}, importers
