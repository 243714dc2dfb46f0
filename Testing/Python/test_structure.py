"""How the code is laid out: one source for each device fact, units small enough to read, and
imports that stay light. Read from the source with ``ast`` (and one subprocess for the imports)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

MODULE_DIR = Path(__file__).resolve().parents[2] / "CatheterRLPlanner"
LIB = MODULE_DIR / "CatheterRLPlannerLib"
SOURCES = sorted([*LIB.rglob("*.py"), MODULE_DIR / "CatheterRLPlanner.py"])

CATHETER_FIELDS = {"kappa_max_per_mm", "kappa_max", "diameter_mm", "catheter_diameter_mm", "catheter_radius_mm"}
MAX_CLASS_LINES = 400
MAX_FUNCTION_LINES = 120
# Today's larger units and their sizes: a ceiling each, to be split, never to grow.
LARGER_UNITS: dict[str, int] = {}


def _tree(path: Path) -> ast.AST:
    return ast.parse(path.read_text(encoding="utf-8"), str(path))


def _compiled(node) -> bool:
    """A numba kernel: its length is the loop it compiles, not prose to split."""
    return any("jit" in ast.unparse(decorator) for decorator in node.decorator_list)


def _units():
    for path in SOURCES:
        for node in ast.walk(_tree(path)):
            if isinstance(node, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f"{path.relative_to(MODULE_DIR)}:{node.name}", node


def test_no_class_over_400_lines_and_no_function_over_120_outside_compiled_kernels():
    too_long = {}
    for name, node in _units():
        lines = node.end_lineno - node.lineno + 1
        limit = MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else MAX_FUNCTION_LINES
        if isinstance(node, ast.ClassDef) or not _compiled(node):
            if lines > LARGER_UNITS.get(name, limit):
                too_long[name] = lines
    assert not too_long, f"split these (lines): {too_long}"


def test_the_listed_larger_units_exist_and_are_still_over_the_limit():
    """An exception that is no longer needed comes off the list."""
    sizes = {name: node.end_lineno - node.lineno + 1 for name, node in _units()}
    for name in LARGER_UNITS:
        assert name in sizes, f"{name} is gone: take it off LARGER_UNITS"
        limit = MAX_CLASS_LINES if name.split(":")[1][0].isupper() else MAX_FUNCTION_LINES
        assert sizes[name] > limit, f"{name} is {sizes[name]} lines now: take it off LARGER_UNITS"


def test_the_planners_read_the_catheter_from_the_problems_device_alone():
    """κ_max and the diameter have one source: the device. No planner has an option or a default
    for them, and every read of them in the planning layer is a device's attribute."""
    for path in sorted((LIB / "planning").glob("*.py")):
        tree = _tree(path)
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                fields = [item.target.id for item in node.body if isinstance(item, ast.AnnAssign)
                          and isinstance(item.target, ast.Name)]
                # (kappa_levels, the lattice's bends as fractions of the device's κ_max, is a resolution.)
                assert not set(fields) & CATHETER_FIELDS, (path.name, node.name, fields)
            if isinstance(node, ast.Attribute) and node.attr in ("kappa_max_per_mm", "diameter_mm"):
                owner = ast.unparse(node.value)
                assert owner.endswith("device"), f"{path.name}:{node.lineno} reads {owner}.{node.attr}"
            if isinstance(node, ast.Name):
                assert node.id != "DEFAULT_KAPPA_MAX_PER_MM", f"{path.name}:{node.lineno} uses a default κ_max"


def test_no_front_end_gives_a_planner_the_catheter_as_an_option():
    for path in SOURCES:
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.Call) and ast.unparse(node.func).endswith("make_planner"):
                keywords = {keyword.arg for keyword in node.keywords}
                assert not keywords & {"kappa_max_per_mm", "diameter_mm"}, f"{path.name}:{node.lineno}"
            if isinstance(node, ast.Dict):
                keys = {key.value for key in node.keys if isinstance(key, ast.Constant)}
                assert "kappa_max_per_mm" not in keys or "model_path" not in keys, f"{path.name}:{node.lineno}"


@pytest.mark.parametrize("module,heavy", [
    ("CatheterRLPlannerLib.cli", ("torch", "numba", "numpy", "scipy", "SimpleITK")),
    ("CatheterRLPlannerLib.planning", ("torch", "numba")),
])
def test_importing_loads_no_heavy_package_before_it_is_needed(module, heavy):
    code = f"import sys, {module}; print(','.join(m for m in {heavy!r} if m in sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                            env={"PYTHONPATH": str(MODULE_DIR), "PATH": ""}).stdout.strip()
    assert loaded == "", f"import {module} loaded {loaded}"


def test_a_planner_is_loaded_when_it_is_made():
    code = ("import sys; from CatheterRLPlannerLib.planning import make_planner; make_planner('ga3c'); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(MODULE_DIR), "PATH": ""}).stdout.strip()
    assert out == "True"
