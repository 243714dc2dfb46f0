"""The module's MRML logic, for real, with the Qt-free slicer-core wheel (Slicer's MRML libraries)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

slicer = pytest.importorskip("slicer", reason="the slicer-core wheel is part of the test extra")
MODULE_DIR = Path(__file__).resolve().parents[2] / "CatheterRLPlanner"
SCHEMA = Path(__file__).resolve().parent / "data" / "markups-schema-v1.0.3.json"


@pytest.fixture(scope="module")
def module():
    sys.path.insert(0, str(MODULE_DIR))
    import CatheterRLPlanner
    return CatheterRLPlanner


@pytest.fixture(scope="module")
def scenario(module, tmp_path_factory, cohort_root):
    scene = module.newHeadlessScene()
    folder = tmp_path_factory.mktemp("scene")
    outcome = module.runSampleScenario(scene, str(folder), cohortRoot=cohort_root)
    return scene, folder, outcome


def test_logic_is_importable_without_qt(module):
    assert not module.IN_DESKTOP_SLICER
    assert hasattr(module, "CatheterRLPlannerLogic")


def test_volumes_keep_their_oblique_geometry(module, scenario):
    scene, _, outcome = scenario
    tof = outcome["nodes"]["tof"]
    ijk_to_ras = module.CatheterRLPlannerLogic.ijkToRas(tof)
    direction = ijk_to_ras[:3, :3] / np.linalg.norm(ijk_to_ras[:3, :3], axis=0)
    assert np.abs(direction - np.round(direction)).max() > 0.05, "the cohort's ToF is oblique"
    image = module.CatheterRLPlannerLogic.imageFromVolumeNode(tof)
    from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry
    np.testing.assert_allclose(ImageGeometry.from_sitk(image).ijk_to_ras, ijk_to_ras, atol=1e-6)


def test_curves_segments_and_table(scenario):
    scene, _, outcome = scenario
    planners, grid = outcome["planners"], outcome["grid"]
    rows = outcome["rows"]
    assert len(rows) == 2 * len(planners)
    assert all(row["reached"] for row in rows), [row["reason"] for row in rows]
    # Success means a feasible path: a reached path that bends beyond kappa_max is drawn, named so.
    assert all(row["success"] == row["feasible"] for row in rows)
    curves = outcome["curves"]
    assert all(curve.GetName().endswith("(infeasible)") != row["success"] for curve, row in zip(curves, rows))
    assert len(curves) == len(rows)
    assert scene.GetNodesByClass("vtkMRMLMarkupsCurveNode").GetNumberOfItems() == len(rows)
    from CatheterRLPlannerLib.space.validity import clearance_along

    spacing = float(grid.spacing_mm.max())
    measured = [row for row in rows if row["reached"]]
    for curve, row in zip(curves, measured):
        count = curve.GetNumberOfControlPoints()
        points = np.array([curve.GetNthControlPointPositionWorld(i) for i in range(count)])
        starts = np.linalg.norm(outcome["entries_ras"] - points[0], axis=1).min()
        assert starts <= spacing, "the curve starts at an entry point"
        assert np.linalg.norm(points[-1] - outcome["target_ras"]) <= spacing
        # The curve is the measured trajectory: its points and length are the table's.
        assert count == row["point_count"]
        assert curve.GetCurveLengthWorld() == pytest.approx(row["length_mm"], rel=0.01)
        clearance = clearance_along(grid, points).min()
        assert clearance == pytest.approx(row["min_clearance_mm"], abs=1e-6)
        assert row["collision_free"] == (clearance >= grid.catheter_radius_mm - 1e-6)
    segmentation = outcome["segmentation"].GetSegmentation()
    names = [segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments())]
    assert names == ["vessels", "cst", "ventricles", "midline", "target"]   # the no-go anatomy shows too
    red = segmentation.GetSegment(segmentation.GetSegmentIdBySegmentName("vessels")).GetColor()
    assert red[0] > 0.8 and red[1] < 0.2
    table = outcome["table"].GetTable()
    assert table.GetNumberOfRows() == len(rows)
    assert table.GetColumnByName("length_mm").GetValue(0) == pytest.approx(rows[0]["length_mm"])


def test_scene_saves_and_reloads(module, scenario, tmp_path):
    import jsonschema
    scene, folder, outcome = scenario
    mrml = Path(outcome["mrml"])
    assert mrml.exists()
    files = {p.suffix for p in folder.iterdir()} | {"".join(p.suffixes[-2:]) for p in folder.iterdir()}
    assert {".nrrd", ".seg.nrrd", ".mrk.json", ".mrml"} <= files
    schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
    for path in folder.glob("*.mrk.json"):
        jsonschema.validate(json.loads(path.read_text(encoding="utf-8")), schema)
    fresh = module.newHeadlessScene()
    fresh.SetURL(str(mrml))
    assert fresh.Import()
    for class_name in ("vtkMRMLMarkupsCurveNode", "vtkMRMLSegmentationNode", "vtkMRMLScalarVolumeNode",
                       "vtkMRMLTableNode"):
        assert (fresh.GetNodesByClass(class_name).GetNumberOfItems()
                == scene.GetNodesByClass(class_name).GetNumberOfItems()), class_name
    for curve in outcome["curves"]:
        reloaded = fresh.GetFirstNodeByName(curve.GetName())
        assert reloaded is not None and reloaded.GetNumberOfControlPoints() == curve.GetNumberOfControlPoints()
        for i in range(0, curve.GetNumberOfControlPoints(), 7):
            np.testing.assert_allclose(reloaded.GetNthControlPointPositionWorld(i),
                                       curve.GetNthControlPointPositionWorld(i), atol=1e-3)
    segmentation = fresh.GetFirstNodeByClass("vtkMRMLSegmentationNode").GetSegmentation()
    assert sorted(segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments())) == [
        "cst", "midline", "target", "ventricles", "vessels"]


def test_a_reopened_scene_goes_on_with_its_grid_and_device_even_when_moved(module, scenario, tmp_path):
    import shutil

    scene, folder, outcome = scenario
    moved = tmp_path / "moved"
    shutil.copytree(folder, moved)
    fresh = module.newHeadlessScene()
    fresh.SetURL(str(moved / Path(outcome["mrml"]).name))
    assert fresh.Import()
    logic = module.CatheterRLPlannerLogic(fresh)
    curve = fresh.GetFirstNodeByName(outcome["curves"][0].GetName())
    # No plan since the scene was reopened: the profile, the access map and the steering export use the saved ones.
    _, _, profile = logic.clearanceProfile(curve)
    grid = outcome["grid"]
    np.testing.assert_array_equal(logic.lastGrid.occupancy, grid.occupancy)
    np.testing.assert_array_equal(logic.lastGrid.clearance_mm, grid.clearance_mm)
    from CatheterRLPlannerLib.device import default_device
    assert logic.lastDevice == default_device().with_overrides(kappa_max_per_mm=0.014, diameter_mm=2.5)
    expected = module.CatheterRLPlannerLogic(scene)
    expected.lastGrid = grid
    _, _, reference = expected.clearanceProfile(outcome["curves"][0], grid=grid)
    np.testing.assert_allclose(profile["clearance_mm"], reference["clearance_mm"], atol=1e-6)
    state = fresh.GetFirstNodeByName(module.CatheterRLPlannerLogic.STATE_NODE_NAME)
    assert state.GetParameter("GridFolder") == "CatheterRLPlanner_grid"
    assert (moved / "CatheterRLPlanner_grid" / "grid.json").exists()
    assert json.loads((moved / "CatheterRLPlanner_device.json").read_text(encoding="utf-8"))["kappa_max_per_mm"] == \
        logic.lastDevice.kappa_max_per_mm
    # A damaged grid file is refused by its checksum, not planned on.
    damaged = tmp_path / "damaged"
    shutil.copytree(moved, damaged)
    labels = damaged / "CatheterRLPlanner_grid" / "labels.nrrd"
    data = bytearray(labels.read_bytes())
    data[-10] ^= 0xFF
    labels.write_bytes(bytes(data))
    again = module.newHeadlessScene()
    again.SetURL(str(damaged / Path(outcome["mrml"]).name))
    assert again.Import()
    with pytest.raises(Exception, match="grid"):
        module.CatheterRLPlannerLogic(again).resumeFromScene()


def test_bad_inputs_raise_clear_errors(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    empty = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "empty")
    with pytest.raises(ValueError, match="has no points"):
        logic.plan(outcome["nodes"]["t1"], outcome["nodes"]["tof"], None, empty, empty)
    with pytest.raises(ValueError, match="select the ToF"):
        logic.plan(outcome["nodes"]["t1"], None, None, empty, empty)


def _first_curve(outcome):
    return outcome["curves"][0]


def test_views_align_to_the_path_at_a_depth(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    curve = _first_curve(outcome)
    points = logic.curvePointsRas(curve)
    depth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    at = 0.37 * depth[-1]
    segment = int(np.searchsorted(depth, at, side="right")) - 1
    expected_tangent = (points[segment + 1] - points[segment]) / np.linalg.norm(points[segment + 1] - points[segment])
    expected_point = points[segment] + (at - depth[segment]) / (depth[segment + 1] - depth[segment]) * (
        points[segment + 1] - points[segment])
    logic.alignViewsToPath(curve, at)
    red, yellow, green = logic.sliceNodes()

    def column(node, index):
        matrix = node.GetSliceToRAS()
        return np.array([matrix.GetElement(row, index) for row in range(3)])

    np.testing.assert_allclose(column(red, 2), expected_tangent, atol=1e-6)       # the probe's-eye view
    np.testing.assert_allclose(column(red, 3), expected_point, atol=1e-6)
    for node in (yellow, green):                                                  # views containing the path
        assert abs(column(node, 2) @ expected_tangent) < 1e-6
        np.testing.assert_allclose(column(node, 3), expected_point, atol=1e-6)
    assert abs(column(yellow, 2) @ column(green, 2)) < 1e-6


def test_a_depth_beyond_the_curve_is_refused_and_changes_nothing(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    curve = _first_curve(outcome)
    logic.alignViewsToPath(curve, 1.0)
    red = logic.sliceNodes()[0]
    before = [red.GetSliceToRAS().GetElement(r, c) for r in range(4) for c in range(4)]
    count = scene.GetNumberOfNodes()
    with pytest.raises(ValueError, match="not on the curve"):
        logic.alignViewsToPath(curve, 1e4)
    with pytest.raises(ValueError, match="not on the curve"):
        logic.alignViewsToPath(curve, -1.0)
    assert [red.GetSliceToRAS().GetElement(r, c) for r in range(4) for c in range(4)] == before
    assert scene.GetNumberOfNodes() == count


def test_the_clearance_profile_is_a_table_and_a_chart(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    curve = _first_curve(outcome)
    grid = outcome["grid"]
    table, chart, profile = logic.clearanceProfile(curve, grid=grid)
    from CatheterRLPlannerLib.space.validity import clearance_along

    points = logic.curvePointsRas(curve)
    vtk_table = table.GetTable()
    assert vtk_table.GetNumberOfRows() == len(points)
    np.testing.assert_allclose([vtk_table.GetValue(i, 1).ToDouble() for i in range(len(points))],
                               clearance_along(grid, points), atol=1e-9)
    assert vtk_table.GetValue(len(points) - 1, 0).ToDouble() == pytest.approx(
        np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
    assert set(profile["nearest"]) <= {"vessel", "CST", "brain boundary", "none"}
    assert chart.GetNumberOfPlotSeriesNodes() == 2
    radius = chart.GetNthPlotSeriesNode(1)
    assert radius.GetYColumnName() == "radius_mm"
    assert vtk_table.GetValue(0, 2).ToDouble() == pytest.approx(grid.catheter_radius_mm)
    with pytest.raises(ValueError, match="plan first"):
        module.CatheterRLPlannerLogic(module.newHeadlessScene()).clearanceProfile(curve)


def test_steering_export_from_the_logic_reintegrates_onto_the_curve(module, scenario, tmp_path):
    from CatheterRLPlannerLib.steering import integrate_steering

    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    curve = _first_curve(outcome)
    path = tmp_path / "steering.json"
    plan = logic.exportSteering(curve, str(path))
    assert json.loads(path.read_text(encoding="utf-8")) == json.loads(json.dumps(plan))
    points = logic.curvePointsRas(curve)
    back = integrate_steering(plan, 0.02)
    assert np.linalg.norm(back[-1] - points[-1]) < 0.1
    assert np.min(np.linalg.norm(points[:, None] - back[None], axis=2), axis=1).max() < 0.1


def test_the_accessibility_map_is_a_coloured_surface_and_plans_from_a_click(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    logic.lastGrid = outcome["grid"]
    model, result = logic.accessibilityMap(outcome["target_ras"])
    surface = model.GetPolyData()
    assert surface.GetNumberOfPoints() > 1000
    scores = surface.GetPointData().GetArray("min_clearance_mm")
    values = np.array([scores.GetValue(i) for i in range(scores.GetNumberOfTuples())])
    assert values.min() >= -1 and (values > 0).any()
    assert result.reachable.sum() > 0 and len(result.reachable) == outcome["grid"].masks["entry"].sum()
    best = result.entry_cells[int(np.nanargmax(np.where(result.reachable, result.min_clearance_mm, -1)))]
    click = outcome["grid"].index_to_ras_points(best[None].astype(float))[0] + 0.3
    curve, record = logic.planFromSurfacePoint(click, planner="arcs")
    assert record["success"] and curve is not None
    np.testing.assert_allclose(logic.curvePointsRas(curve)[0],
                               outcome["grid"].index_to_ras_points(best[None].astype(float))[0], atol=1e-6)
    count = scene.GetNumberOfNodes()
    with pytest.raises(Exception, match="outside the grid"):
        logic.accessibilityMap((500.0, 0.0, 0.0))
    assert scene.GetNumberOfNodes() == count


def test_the_plan_button_says_what_is_missing(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    nodes = outcome["nodes"]
    empty = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "no points")
    problems = logic.inputProblems(None, nodes["tof"], empty, None)
    assert "select a T1 volume" in problems and "place at least one entry point" in problems
    assert "place at least one target point" in problems
    assert any("kappa_max" in p for p in logic.inputProblems(nodes["t1"], nodes["tof"], empty, empty,
                                                             kappaMaxPerMm=-1.0))
    targets = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "one target")
    targets.AddControlPoint(0.0, 0.0, 0.0)
    assert logic.inputProblems(nodes["t1"], nodes["tof"], targets, targets) == []
    scene.RemoveNode(empty)
    scene.RemoveNode(targets)


def test_dependencies_are_declared_once_and_installed(module):
    logic_class = module.CatheterRLPlannerLogic
    assert "torch==2.13.0" in logic_class.requirements()
    assert logic_class(module.newHeadlessScene()).missingDependencies() == []


def test_the_planner_cache_is_keyed_by_the_device(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    nodes = outcome["nodes"]
    entries = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "cache entry")
    entries.AddControlPoint(*outcome["entries_ras"][0])
    target = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "cache target")
    target.AddControlPoint(*outcome["target_ras"])
    for kappa in (0.01, 0.03):
        out = logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("lattice",),
                         kappaMaxPerMm=kappa)
        row = out["rows"][0]
        assert row["kappa_max_per_mm"] == kappa if row["reached"] else True
        if row["success"]:
            assert row["max_curvature_per_mm"] <= kappa * (1 + 1e-6) + 1e-7
    assert logic.lastDevice.kappa_max_per_mm == 0.03


def test_a_rate_bounded_plan_exports_its_own_profile_from_the_logic(module, scenario, tmp_path):
    """With eden2020-cc the curve carries the planner's insertion heading and curvature profile, so
    the export's profile keeps the rate exactly and integrates back onto the curve."""
    from CatheterRLPlannerLib.steering import integrate_profile

    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    nodes = outcome["nodes"]
    entries = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "ramped entry")
    for entry in outcome["entries_ras"]:
        entries.AddControlPoint(*entry)
    target = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "ramped target")
    target.AddControlPoint(*outcome["target_ras"])
    out = logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("arcs",),
                     device="eden2020-cc")
    feasible = [(row, curve) for row, curve in zip([r for r in out["rows"] if r["reached"]], out["curves"])
                if row["success"]]
    assert feasible, [row["reason"] for row in out["rows"]]
    row, curve = feasible[0]
    assert row["max_curvature_rate_per_mm2"] <= 0.0014 * (1 + 1e-3)
    assert curve.GetAttribute(module.STEERING_ATTRIBUTE)
    plan = logic.exportSteering(curve, str(tmp_path / "ramped.json"))
    assert plan["profile_max_curvature_rate_per_mm2"] <= 0.0014 * (1 + 1e-9)
    points = logic.curvePointsRas(curve)
    assert np.linalg.norm(integrate_profile(plan, 0.05)[-1] - points[-1]) < 0.05


def _parameter_names(module_path):
    """The parameter node's fields, read from the module source (the wrapper exists only in Slicer)."""
    import ast
    tree = ast.parse(Path(module_path).read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "CatheterRLPlannerParameterNode":
            return {item.target.id for item in node.body if isinstance(item, ast.AnnAssign)}
    raise AssertionError("no parameter node class")


def test_every_panel_widget_is_bound_to_a_parameter_and_back():
    import xml.etree.ElementTree as ET
    ui = ET.parse(MODULE_DIR / "Resources" / "UI" / "CatheterRLPlanner.ui")
    bound = {prop.find("string").text for prop in ui.iter("property") if prop.get("name") == "SlicerParameterName"}
    fields = _parameter_names(MODULE_DIR / "CatheterRLPlanner.py")
    assert bound == fields, (bound ^ fields)
    # The safety controls a clinical planner needs are on the panel.
    assert {"avoidVentricles", "avoidSulci", "avoidMidline", "marginMm", "objective", "entryZone",
            "entryZoneRadiusMm", "devicePreset"} <= bound


def _one_pair(scene, outcome, entry=None):
    entries = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "safety entry")
    entries.AddControlPoint(*(outcome["entries_ras"][0] if entry is None else entry))
    target = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "safety target")
    target.AddControlPoint(*outcome["target_ras"])
    return entries, target


def test_the_safety_settings_reach_the_grid_and_the_plans(module, scenario):
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    nodes = outcome["nodes"]
    entries, target = _one_pair(scene, outcome)
    plain = logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("arcs",),
                       ventricles=False, sulci=False, midline=False, marginMm=0.0, objective="shortest")
    counts = plain["grid"].voxel_counts()
    assert counts.get("ventricles", 0) == 0 and counts.get("sulci", 0) == 0 and counts.get("midline", 0) == 0
    assert all(value == 0.0 for value in plain["grid"].margins_mm.values())
    safe = logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("arcs",), marginMm=1.0,
                      structureMarginsMm={"ventricles": 2.5})
    grid = safe["grid"]
    assert grid.voxel_counts()["ventricles"] > 0 and grid.voxel_counts()["sulci"] > 0
    assert grid.margins_mm["ventricles"] == 2.5 and grid.margins_mm["vessels"] == 1.0
    segments = safe["segmentation"].GetSegmentation()
    names = {segments.GetNthSegment(i).GetName() for i in range(segments.GetNumberOfSegments())}
    assert "ventricles" in names
    for rows in (plain["rows"], safe["rows"]):
        assert rows[0]["planner"] == "arcs"
    if safe["rows"][0]["success"]:
        assert safe["rows"][0]["min_clearance_mm"] >= grid.catheter_radius_mm - 1e-6
        assert safe["rows"][0]["nearest_structure"] is not None
    with pytest.raises(ValueError, match="margin"):
        logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("arcs",), marginMm=float("nan"))


def test_the_entry_zone_and_the_entry_region_from_the_logic(module, scenario):
    from CatheterRLPlannerLib.errors import EmptyMaskError, PlannerInputError
    scene, _, outcome = scenario
    logic = module.CatheterRLPlannerLogic(scene)
    nodes = outcome["nodes"]
    entries, target = _one_pair(scene, outcome)
    entry = np.asarray(outcome["entries_ras"][0])
    zoned = logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("arcs",),
                       entryZone=(*entry, 8.0))
    grid = zoned["grid"]
    points = grid.index_to_ras_points(np.argwhere(grid.masks["entry"]))
    assert len(points) and np.linalg.norm(points - entry, axis=1).max() <= 8.0 + 1e-6
    assert zoned["rows"][0]["status"] != "invalid_start"
    with pytest.raises(EmptyMaskError, match="nearest entry voxel"):
        logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entries, target, planners=("arcs",),
                   entryZone=(*outcome["target_ras"], 5.0))
    # An entry inside the brain, off the convexity: refused, naming the nearest valid entry.
    midway = np.asarray(outcome["target_ras"]) + (entry - np.asarray(outcome["target_ras"])) * 0.5
    free = np.argwhere(grid.free & ~grid.masks["entry"])
    deep = grid.index_to_ras_points(free[np.argmin(np.linalg.norm(grid.index_to_ras_points(free) - midway, axis=1))])
    inner, _ = _one_pair(scene, outcome, entry=deep)
    with pytest.raises(PlannerInputError, match="nearest valid entry is"):
        logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], inner, target, planners=("arcs",))


def test_the_panels_device_preset_and_overrides(module):
    logic = module.CatheterRLPlannerLogic
    assert logic.presetDevice("unc100").kappa_max_per_mm == 0.01
    device = logic.presetDevice("eden2020", 0.02, None)
    assert device.kappa_max_per_mm == 0.02 and device.diameter_mm == 2.5
    from CatheterRLPlannerLib.errors import PlannerInputError
    with pytest.raises(PlannerInputError, match="unknown device"):
        logic.presetDevice("nope")
