"""Layout rules: the core never imports Slicer or Qt, and every core file is packaged and listed."""

import ast
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CORE = ROOT / "CatheterRLPlanner" / "CatheterRLPlannerLib"
FORBIDDEN = {"slicer", "qt", "ctk", "vtkSlicer", "PythonQt"}


def core_files():
    return sorted(p for p in CORE.rglob("*.py") if "__pycache__" not in p.parts)


def test_core_never_imports_slicer_or_qt():
    for path in core_files():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            for name in names:
                assert name.split(".")[0] not in FORBIDDEN, f"{path.relative_to(ROOT)} imports {name}"


def test_every_core_package_is_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    listed = set(config["tool"]["setuptools"]["packages"])
    for init in CORE.rglob("__init__.py"):
        package = ".".join(("CatheterRLPlannerLib",) + init.parent.relative_to(CORE).parts)
        assert package in listed, f"{package} missing from pyproject.toml"


def test_module_cmake_lists_every_core_file():
    cmake = (ROOT / "CatheterRLPlanner" / "CMakeLists.txt").read_text(encoding="utf-8")
    for path in core_files():
        relative = path.relative_to(ROOT / "CatheterRLPlanner").as_posix()
        assert relative in cmake, f"{relative} is not listed in CatheterRLPlanner/CMakeLists.txt"


def test_extension_cmake_follows_slicer_template():
    cmake = (ROOT / "CMakeLists.txt").read_text(encoding="utf-8")
    for required in ["project(CatheterRLPlanner)", "EXTENSION_HOMEPAGE", "EXTENSION_CONTRIBUTORS",
                     "EXTENSION_DESCRIPTION", "EXTENSION_ICONURL", "EXTENSION_SCREENSHOTURLS", "EXTENSION_DEPENDS",
                     "find_package(Slicer REQUIRED)", "include(${Slicer_USE_FILE})",
                     "add_subdirectory(CatheterRLPlanner)", "include(${Slicer_EXTENSION_GENERATE_CONFIG})",
                     "include(${Slicer_EXTENSION_CPACK})"]:
        assert required in cmake, required
    module = (ROOT / "CatheterRLPlanner" / "CMakeLists.txt").read_text(encoding="utf-8")
    assert "slicerMacroBuildScriptedModule" in module and "WITH_GENERIC_TESTS" in module
    assert (ROOT / "CatheterRLPlanner" / "Resources" / "Icons" / "CatheterRLPlanner.png").stat().st_size > 0


def test_readme_has_exactly_two_fresh_machine_commands_and_ci_runs_the_test_one():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```bash fresh-machine\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 2, "the README gives exactly two copy-paste commands for a fresh machine"
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    test_command = blocks[1].strip()
    assert test_command in ci, ".ci/run must run the README's test command verbatim"


def test_resources_are_found_in_an_installed_slicer_extension_layout(tmp_path, monkeypatch):
    """The layout the module CMakeLists installs: qt-scripted-modules/{CatheterRLPlannerLib, Resources}."""
    import importlib.util
    import shutil
    import sys

    scripted = tmp_path / "lib" / "Slicer-5.8" / "qt-scripted-modules"
    package = scripted / "InstalledCatheterLib"
    package.mkdir(parents=True)
    source = ROOT / "CatheterRLPlanner" / "CatheterRLPlannerLib"
    for name in ("resources.py", "errors.py"):
        shutil.copyfile(source / name, package / name)
    (package / "__init__.py").write_text("", encoding="utf-8")
    (scripted / "Resources" / "SampleData").mkdir(parents=True)
    (scripted / "Resources" / "Models").mkdir()
    monkeypatch.delenv("CATHETER_RL_PLANNER_RESOURCES", raising=False)
    spec = importlib.util.spec_from_file_location("InstalledCatheterLib", package / "__init__.py",
                                                  submodule_search_locations=[str(package)])
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "InstalledCatheterLib", module)
    spec.loader.exec_module(module)
    resources = importlib.import_module("InstalledCatheterLib.resources")
    assert resources.resources_dir() == scripted / "Resources"
    assert resources.models_dir() == scripted / "Resources" / "Models"
    module_cmake = (ROOT / "CatheterRLPlanner" / "CMakeLists.txt").read_text(encoding="utf-8")
    assert "Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/Resources" in module_cmake


def test_the_slicer_requirements_are_pyprojects_own():
    """Resources/requirements.txt (what the module installs inside Slicer) repeats no requirement
    differently from pyproject.toml: every line is one of its dependencies, spelt the same."""
    import tomllib

    root = Path(__file__).resolve().parents[2]
    declared = set(tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["project"]["dependencies"])
    lines = [line.strip() for line in (root / "CatheterRLPlanner" / "Resources" / "requirements.txt").read_text(encoding="utf-8")
             .splitlines() if line.strip() and not line.startswith("#")]
    assert lines and set(lines) <= declared, set(lines) - declared


def test_the_command_line_answers_help_without_the_heavy_imports():
    """`--help` builds every subcommand's parser without importing numpy, scipy, SimpleITK or torch
    (they cost seconds); each subcommand has a description and an example."""
    import subprocess
    import sys

    code = ("import sys, argparse; from CatheterRLPlannerLib.cli import build_parser; p = build_parser(); "
            "sub = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)][0]; "
            "bad = [n for n, s in sub.choices.items() if not s.description or 'example' not in (s.epilog or '')]; "
            "heavy = [m for m in ('numpy', 'scipy', 'SimpleITK', 'torch') if m in sys.modules]; print(bad, heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[] []", out


def test_the_extensions_screenshot_and_icon_exist():
    """Every file the extension's CMakeLists points at on the repository is in it."""
    import re
    text = (ROOT / "CMakeLists.txt").read_text(encoding="utf-8")
    urls = re.findall(r"https://raw\.githubusercontent\.com/[^/]+/[^/]+/[^/]+/([^\"\s]+)", text)
    assert urls, "the CMakeLists names no repository file"
    for relative in urls:
        assert (ROOT / relative).is_file(), relative
