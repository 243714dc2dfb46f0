"""The main job end to end: `catheter-rl-planner demo` with one pair per map."""

import json

from CatheterRLPlannerLib.cli import main


def test_the_demo_writes_the_reports_the_access_map_the_profile_the_steering_and_the_scene(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--pairs", "1"]) == 0
    printed = capsys.readouterr().out
    assert "oracle:" in printed and "written to" in printed
    for name in ("report_2d.md", "report_3d.md", "clearance_profile_3d_patient7.png", "access/access.nrrd",
                 "access/access.vtk", "access/access_axial.png", "slicer_scene/CatheterRLPlanner_demo.mrml"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["access"]["entries"] > 1000 and summary["access"]["reachable"] > 0
    assert summary["device"]["name"] == "eden2020"
    if summary["steering"]:
        steering = json.loads((out / summary["steering"]).read_text(encoding="utf-8"))
        assert steering["within_device_limit"] and steering["segments"]
    scene = (out / "slicer_scene" / "CatheterRLPlanner_demo.mrml").read_text(encoding="utf-8")
    assert "accessibility" in scene and "PlotChart" in scene
    report = (out / "report_3d.md").read_text(encoding="utf-8")
    assert "The oracle" in report and "clearance_profile_3d_patient7.png" in report
