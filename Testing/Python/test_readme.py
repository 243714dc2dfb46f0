"""The README's quick start, run as written on the shipped sample (cohort patient 7's T1, ToF and
CST streamlines under the README's file names), with its printed output compared to the README's."""

import re
import shlex
import shutil
from pathlib import Path

import pytest

from CatheterRLPlannerLib.cli import main

README = Path(__file__).resolve().parents[2] / "README.md"


def quick_start() -> list[tuple[str, str]]:
    """(command, the output the README shows) of each step of the quick start."""
    section = README.read_text(encoding="utf-8").split("## Plan on your own images")[1].split("\n## ")[0]
    return re.findall(r"```bash\n(catheter-rl-planner [^\n]*)\n```\n```\n(.*?)```", section, re.S)


def _normal(line: str) -> str:
    """A line without its timings and worker count (they vary with the machine's load: the thread
    policy leaves a busy core to the other process)."""
    line = re.sub(r"\d+(\.\d+)? (ms|s)\b", "<time>", line.rstrip())
    return re.sub(r"\b\d+ workers?\b", "<workers>", line)


def test_the_readme_has_a_quick_start_of_at_most_25_lines_of_commands():
    steps = quick_start()
    assert len(steps) == 4, [command for command, _ in steps]
    assert sum(len(output.splitlines()) + 1 for _, output in steps) <= 25


def test_the_quick_start_runs_as_written_and_prints_what_the_readme_shows(tmp_path, monkeypatch, capsys):
    from CatheterRLPlannerLib.anatomy import cohort

    patient = cohort.get_patient(7, "full")
    for source, name in ((patient.t1, "t1.nii.gz"), (patient.tof, "tof.nii.gz"), (patient.cst_streamlines, "cst.tck")):
        shutil.copy(source, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    for command, shown in quick_start():
        argv = shlex.split(command)
        code = main(argv[1:])
        out = capsys.readouterr()
        assert code == 0, (command, out.err)
        printed = [_normal(line) for line in out.out.splitlines()]
        expected = [_normal(line) for line in shown.splitlines()]
        # Up to a '...' the README shows the command's first lines exactly (timings aside).
        head = expected[:expected.index("  ...") if "  ..." in expected else
                        expected.index("    ...") if "    ..." in expected else len(expected)]
        assert printed[:len(head)] == head, command
    for written in ("grid/grid.json", "access/access.vtk", "path.mrk.json", "steer.json"):
        assert (tmp_path / written).exists(), written


@pytest.mark.parametrize("word", ["session", "issue 2", "issue 3"])
def test_the_readme_speaks_of_the_project_only(word):
    assert word not in README.read_text(encoding="utf-8").lower()


def test_the_readme_layout_lists_every_module_of_the_library():
    layout = README.read_text(encoding="utf-8").split("## Layout")[1]
    library = README.parent / "CatheterRLPlanner" / "CatheterRLPlannerLib"
    missing = sorted(str(path.relative_to(library)) for path in library.rglob("*.py")
                     if path.name != "__init__.py" and f"{path.name}`" not in layout.replace(", ", "`, `"))
    assert not missing, f"the README's Layout does not list {missing}"
