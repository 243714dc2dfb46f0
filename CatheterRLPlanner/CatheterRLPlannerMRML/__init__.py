"""The Slicer scene writer: the core library's results as MRML nodes, and a scene saved with their files.

A package beside the core (``CatheterRLPlannerLib``, which never imports Slicer or Qt): this one
imports Slicer (``slicer``: desktop Slicer, or the Qt-free ``slicer-core`` wheel). The Slicer
module's Logic and the core's demo write their scenes with it; the demo imports it inside the
function that writes the scene, so the core runs where Slicer's MRML is missing. Every function
takes the scene it writes into.

* :func:`new_headless_scene`: a scene with the logics desktop Slicer attaches;
* volumes (:func:`load_volume`, :func:`add_volume_from_array`), the no-go anatomy as a segmentation
  (:func:`obstacle_segmentation`), trajectories (:func:`curve_node`), the metrics
  (:func:`results_table`), a clearance profile (:func:`clearance_nodes`), the accessibility surface
  (:func:`access_model_node`);
* :func:`save_scene` writes the .mrml with every node's data beside it and the planning state (the
  grid folder and the device file), which :func:`read_planning_state` takes back from a reopened
  scene; :func:`write_result_scene` is the whole result scene of a plan or the demo.
"""

from __future__ import annotations

import json
import os

import numpy as np
import slicer
import vtk

from CatheterRLPlannerLib.style import STRUCTURE_COLORS, planner_color

TABLE_COLUMNS = ("planner", "pair", "success", "reason", "time_s", "length_mm", "max_curvature_per_mm",
                 "min_clearance_mm", "mean_clearance_mm", "smoothness_index", "feasible")
# A planned curve's exact insertion heading and curvature profile (JSON), for the steering export.
STEERING_ATTRIBUTE = "CatheterRLPlanner.Steering"
STATE_NODE_NAME = "CatheterRLPlanner planning state"
_STATE_ATTRIBUTE = "CatheterRLPlanner.PlanningState"
_EXTENSIONS = {"vtkMRMLSegmentationNode": ".seg.nrrd", "vtkMRMLMarkupsCurveNode": ".mrk.json",
               "vtkMRMLMarkupsFiducialNode": ".mrk.json", "vtkMRMLScalarVolumeNode": ".nrrd",
               "vtkMRMLLabelMapVolumeNode": ".nrrd", "vtkMRMLTableNode": ".tsv", "vtkMRMLModelNode": ".vtk"}


def new_headless_scene():
    """A scene with the logics Slicer would attach (for slicer-core, outside desktop Slicer)."""
    scene = slicer.vtkMRMLScene()
    # MRML's colour logic: the default colour tables, without the Slicer colour logic's search for
    # colour files, which has no application home outside Slicer and prints an error.
    logics = [slicer.vtkSlicerApplicationLogic(), slicer.vtkMRMLColorLogic(),
              slicer.vtkSlicerSegmentationsModuleLogic(), slicer.vtkSlicerMarkupsLogic()]
    for logic in logics:
        logic.SetMRMLScene(scene)
    slicer.mrmlScene = scene
    scene._catheterLogics = logics      # keep the logics alive as long as the scene
    return scene


def add_volume_from_array(scene, array_ijk, ijk_to_ras, name, class_name="vtkMRMLScalarVolumeNode"):
    """A volume node of ``array_ijk`` (i, j, k order) with its IJK-to-RAS matrix."""
    node = scene.AddNewNodeByClass(class_name, name)
    matrix = vtk.vtkMatrix4x4()
    for r in range(4):
        for c in range(4):
            matrix.SetElement(r, c, float(ijk_to_ras[r][c]))
    node.SetIJKToRASMatrix(matrix)
    previous = getattr(slicer, "mrmlScene", None)
    slicer.mrmlScene = scene
    try:
        slicer.util.updateVolumeFromArray(node, np.ascontiguousarray(np.asarray(array_ijk).transpose(2, 1, 0)))
    finally:
        if previous is not None:
            slicer.mrmlScene = previous
    return node


def load_volume(scene, path, name=None, label_map=False):
    """A volume node from an image file (NIfTI, NRRD, MHA; a DICOM series folder), read with the
    library's checked readers, in its own IJK-to-RAS geometry. Works without Slicer's GUI, where
    ``slicer.util.loadVolume`` needs the application."""
    from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, array_from_sitk
    from CatheterRLPlannerLib.anatomy.readers import read_image

    image = read_image(path, role="label map" if label_map else "volume")
    name = name or os.path.basename(str(path)).split(".")[0]
    class_name = "vtkMRMLLabelMapVolumeNode" if label_map else "vtkMRMLScalarVolumeNode"
    return add_volume_from_array(scene, array_from_sitk(image), ImageGeometry.from_sitk(image).ijk_to_ras, name,
                                 class_name)


def obstacle_segmentation(scene, grid, name="CatheterRLPlanner anatomy"):
    """The grid's structures as segments in their colours (vessels red, CST blue, target yellow: the
    paper's Fig. 1)."""
    labels = np.zeros(grid.shape, np.uint8)
    names = [name for name in ("vessels", "cst", "ventricles", "avoid", "midline", "target") if name in grid.masks]
    for value, structure in enumerate(names, start=1):
        labels[grid.masks[structure] & (labels == 0)] = value
    labelmap = add_volume_from_array(scene, labels, grid.ijk_to_ras, "__anatomy_labels", "vtkMRMLLabelMapVolumeNode")
    segmentation = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", name)
    segmentation.CreateDefaultDisplayNodes()
    slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, segmentation)
    scene.RemoveNode(labelmap)
    segments = segmentation.GetSegmentation()
    present = [structure for value, structure in enumerate(names, start=1) if (labels == value).any()]
    for index, structure in enumerate(present):
        segment = segments.GetNthSegment(index)
        segment.SetName(structure)
        segment.SetColor(*STRUCTURE_COLORS[structure])
    return segmentation


def curve_node(scene, points_ras, name, color, stats=None):
    """A locked markups curve of ``points_ras`` in ``color``, with a planner's exact insertion heading
    and curvature profile (from its ``stats``) as a JSON attribute (STEERING_ATTRIBUTE): the
    steering export starts from them, as the points alone give the heading only approximately."""
    from vtk.util.numpy_support import numpy_to_vtk

    curve = scene.AddNewNodeByClass("vtkMRMLMarkupsCurveNode", name)
    # One call for all points: adding them one by one took a second for the demo's 25 curves.
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(np.asarray(points_ras, float).reshape(-1, 3)), deep=True))
    curve.SetControlPointPositionsWorld(points)
    curve.CreateDefaultDisplayNodes()
    display = curve.GetDisplayNode()
    if display is not None:
        display.SetSelectedColor(*color)
        display.SetColor(*color)
    curve.SetLocked(True)
    exact = {key: stats[key] for key in ("insertion_direction_ras", "curvature_profile") if key in (stats or {})}
    if exact:
        curve.SetAttribute(STEERING_ATTRIBUTE, json.dumps(exact))
    return curve


def results_table(scene, rows, name="CatheterRLPlanner results"):
    """A table node of the plans' records, one row each, in TABLE_COLUMNS."""
    table = scene.AddNewNodeByClass("vtkMRMLTableNode", name)
    vtk_table = table.GetTable()
    for column in TABLE_COLUMNS:
        array = vtk.vtkStringArray() if column in ("planner", "reason") else vtk.vtkDoubleArray()
        array.SetName(column)
        vtk_table.AddColumn(array)
    vtk_table.SetNumberOfRows(len(rows))
    for row_index, row in enumerate(rows):
        for column_index, column in enumerate(TABLE_COLUMNS):
            value = row.get(column)
            if column in ("planner", "reason"):
                vtk_table.GetColumn(column_index).SetValue(row_index, str(value or ""))
            else:
                vtk_table.GetColumn(column_index).SetValue(row_index, float("nan") if value is None else float(value))
    table.Modified()
    return table


def clearance_nodes(scene, profile, curve_name, name=None):
    """A clearance profile (:func:`..trajectory.clearance_profile`) as a table and a plot chart of
    clearance against depth, with the catheter radius as a line: (table, chart)."""
    name = name or f"{curve_name} clearance"
    table = scene.AddNewNodeByClass("vtkMRMLTableNode", name)
    for column, kind in (("depth_mm", vtk.vtkDoubleArray), ("clearance_mm", vtk.vtkDoubleArray),
                         ("radius_mm", vtk.vtkDoubleArray), ("nearest", vtk.vtkStringArray)):
        array = kind()
        array.SetName(column)
        table.GetTable().AddColumn(array)
    count = len(profile["depth_mm"])
    table.GetTable().SetNumberOfRows(count)
    for row in range(count):
        table.GetTable().SetValue(row, 0, vtk.vtkVariant(float(profile["depth_mm"][row])))
        table.GetTable().SetValue(row, 1, vtk.vtkVariant(float(profile["clearance_mm"][row])))
        table.GetTable().SetValue(row, 2, vtk.vtkVariant(float(profile["catheter_radius_mm"])))
        table.GetTable().SetValue(row, 3, vtk.vtkVariant(profile["nearest"][row]))
    chart = scene.AddNewNodeByClass("vtkMRMLPlotChartNode", f"{name} chart")
    for column, color in (("clearance_mm", (0.1, 0.6, 0.1)), ("radius_mm", (0.85, 0.1, 0.1))):
        series = scene.AddNewNodeByClass("vtkMRMLPlotSeriesNode", f"{name} {column}")
        series.SetAndObserveTableNodeID(table.GetID())
        series.SetXColumnName("depth_mm")
        series.SetYColumnName(column)
        series.SetPlotType(slicer.vtkMRMLPlotSeriesNode.PlotTypeScatter)
        series.SetMarkerStyle(slicer.vtkMRMLPlotSeriesNode.MarkerStyleNone)
        series.SetColor(*color)
        chart.AddAndObservePlotSeriesNodeID(series.GetID())
    chart.SetTitle(f"Clearance along {curve_name}")
    chart.SetXAxisTitle("depth along the path (mm)")
    chart.SetYAxisTitle("clearance (mm)")
    return table, chart


def access_model_node(scene, surface, name):
    """A model node of an accessibility surface, coloured by its ``min_clearance_mm`` scalars."""
    model = scene.AddNewNodeByClass("vtkMRMLModelNode", name)
    model.SetAndObservePolyData(surface)
    model.CreateDefaultDisplayNodes()
    display = model.GetDisplayNode()
    if display is not None:
        display.SetActiveScalarName("min_clearance_mm")
        display.SetScalarVisibility(True)
        display.SetScalarRangeFlag(slicer.vtkMRMLDisplayNode.UseDataScalarRange)
    return model


def _state_node(scene, create=False):
    """The scripted-module node that names the planning grid's folder and the device file."""
    for index in range(scene.GetNumberOfNodesByClass("vtkMRMLScriptedModuleNode")):
        node = scene.GetNthNodeByClass(index, "vtkMRMLScriptedModuleNode")
        if node.GetAttribute(_STATE_ATTRIBUTE) == "1":
            return node
    if not create:
        return None
    node = scene.AddNewNodeByClass("vtkMRMLScriptedModuleNode", STATE_NODE_NAME)
    node.SetAttribute(_STATE_ATTRIBUTE, "1")
    return node


def _write_planning_state(scene, mrml_path, grid, device):
    """The grid (a grid folder) and device (a .json) beside the scene, named by the state node
    relative to the scene's folder, so that a reopened scene can go on."""
    from CatheterRLPlannerLib.anatomy.grid_io import save_grid
    from CatheterRLPlannerLib.io_utils import write_json_atomic

    if grid is None:
        return
    folder = os.path.dirname(os.path.abspath(mrml_path))
    stem = os.path.splitext(os.path.basename(mrml_path))[0]
    grid_folder, device_file = f"{stem}_grid", f"{stem}_device.json"
    save_grid(grid, os.path.join(folder, grid_folder))
    node = _state_node(scene, create=True)
    node.SetParameter("GridFolder", grid_folder)
    if device is not None:
        write_json_atomic(os.path.join(folder, device_file), device.to_dict())
        node.SetParameter("DeviceFile", device_file)


def read_planning_state(scene):
    """(grid, device or None) from a reopened scene's planning state (:func:`save_scene`), or None
    when it holds none. The grid folder's checksums are verified on loading."""
    from CatheterRLPlannerLib.anatomy.grid_io import load_grid
    from CatheterRLPlannerLib.device import load_device

    node = _state_node(scene)
    if node is None or not node.GetParameter("GridFolder"):
        return None
    root = scene.GetRootDirectory() or os.path.dirname(scene.GetURL() or "")
    grid = load_grid(os.path.join(root, node.GetParameter("GridFolder")))
    device = load_device(os.path.join(root, node.GetParameter("DeviceFile"))) if node.GetParameter("DeviceFile") \
        else None
    return grid, device


def save_scene(scene, mrml_path, grid=None, device=None):
    """Write the scene (.mrml) with every node's data beside it (.nrrd, .seg.nrrd, .mrk.json, .tsv,
    .vtk) and, given them, the planning grid's folder and the device file, which
    :func:`read_planning_state` reads back. Returns ``mrml_path``."""
    folder = os.path.dirname(os.path.abspath(mrml_path))
    os.makedirs(folder, exist_ok=True)
    _write_planning_state(scene, mrml_path, grid, device)
    for index in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(index)
        extension = _EXTENSIONS.get(node.GetClassName())
        if extension is None or not node.IsA("vtkMRMLStorableNode"):
            continue
        storage = node.GetStorageNode()
        if storage is None:
            node.AddDefaultStorageNode()
            storage = node.GetStorageNode()
        if storage is None:
            continue
        safe_name = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in node.GetName())
        storage.SetFileName(os.path.join(folder, f"{safe_name}_{node.GetID()}{extension}"))
        if not storage.WriteData(node):
            raise OSError(f"could not write {node.GetName()} to {storage.GetFileName()}")
    scene.SetURL(os.path.abspath(mrml_path))
    scene.SetRootDirectory(folder)
    if not scene.Commit():
        raise OSError(f"could not write the scene {mrml_path}")
    return mrml_path


def write_result_scene(mrml_path, t1_path, grid, trajectories, rows, scene=None, access_surface=None, device=None):
    """Write a scene with the T1, the anatomy segmentation, the trajectories ((name, planner,
    points_ras) each), the metrics table, the first trajectory's clearance profile (table and chart),
    when given the accessibility map, and the grid and device (the default one with the grid's
    catheter when none is given)."""
    from CatheterRLPlannerLib.device import default_device
    from CatheterRLPlannerLib.trajectory import clearance_profile

    scene = scene or new_headless_scene()
    device = device or default_device(2.0 * grid.catheter_radius_mm)
    load_volume(scene, t1_path, "T1")
    obstacle_segmentation(scene, grid)
    curves = [(name, curve_node(scene, points, name, planner_color(planner))) for name, planner, points in trajectories]
    results_table(scene, rows)
    if curves:
        name, points = trajectories[0][0], trajectories[0][2]
        clearance_nodes(scene, clearance_profile(grid, np.asarray(points, float)), name)
    if access_surface is not None:
        access_model_node(scene, access_surface, "CatheterRLPlanner accessibility")
    return save_scene(scene, mrml_path, grid, device)
