"""CatheterRLPlanner: the 3D Slicer scripted module (Slicer 5.x template).

Module, parameter node, Widget, Logic and Test. The planning itself lives in the pure-Python
``CatheterRLPlannerLib`` package beside this file, which never imports Slicer. The Logic only needs
MRML (``slicer.vtkMRMLScene`` and the node classes), so it also runs outside desktop Slicer with the
Qt-free ``slicer-core`` wheel; only the Widget needs Qt.

From the Slicer Python console, one call, nodes in and nodes out::

    logic = slicer.util.getModuleLogic("CatheterRLPlanner")      # or CatheterRLPlannerLogic()
    out = logic.plan(t1Node, tofNode, cstNode, entryPointsNode, targetPointsNode,
                     planners=("lattice", "ga3c", "astar", "rrtstar"), device="eden2020")
    out["curves"], out["segmentation"], out["table"]
"""

import json
import os

import numpy as np

import slicer

import CatheterRLPlannerMRML as mrml
from CatheterRLPlannerMRML import STEERING_ATTRIBUTE, new_headless_scene
from CatheterRLPlannerLib.style import planner_color

try:  # desktop Slicer
    import qt
    import vtk
    from slicer.ScriptedLoadableModule import (ScriptedLoadableModule, ScriptedLoadableModuleLogic,
                                               ScriptedLoadableModuleTest, ScriptedLoadableModuleWidget)
    from slicer.util import VTKObservationMixin
    from slicer.parameterNodeWrapper import parameterNodeWrapper
    from slicer import vtkMRMLMarkupsCurveNode, vtkMRMLMarkupsFiducialNode, vtkMRMLNode, vtkMRMLScalarVolumeNode
    IN_DESKTOP_SLICER = True
except ImportError:  # slicer-core (no Qt): the Logic stays usable, the module classes are not defined
    import vtk
    IN_DESKTOP_SLICER = False

    class ScriptedLoadableModuleLogic:  # the template's base class holds nothing the Logic needs
        def __init__(self):
            pass

# ------------------------------------------------------------------------------------------------
# Module, parameter node, widget (desktop Slicer only)
# ------------------------------------------------------------------------------------------------
if IN_DESKTOP_SLICER:

    class CatheterRLPlanner(ScriptedLoadableModule):
        def __init__(self, parent):
            ScriptedLoadableModule.__init__(self, parent)
            self.parent.title = "Catheter RL Planner"
            self.parent.categories = ["IGT"]
            self.parent.dependencies = []
            self.parent.contributors = ["CatheterRLPlanner developers"]
            self.parent.helpText = (
                "Plans curvilinear steerable-catheter trajectories for keyhole neurosurgery from entry points on "
                "the skull to deep targets, avoiding vessels (thresholded ToF), the corticospinal tracts and the "
                "brain's outside, with clearance for the catheter and within its curvature limit. Planners: the "
                "curvature-constrained lattice search and arcs, GA3C reinforcement learning, A* and RRT*. A "
                "success is a path the catheter can follow; paths that reach the target but break the clearance "
                "or the curvature limit are drawn and marked infeasible.")
            self.parent.acknowledgementText = (
                "Reproduces and extends A. Segato, L. Sestini, A. Castellano, E. De Momi, \"GA3C Reinforcement "
                "Learning for Surgical Steerable Catheter Path Planning\", IEEE ICRA 2020, "
                "doi:10.1109/ICRA40945.2020.9196954.")

    @parameterNodeWrapper
    class CatheterRLPlannerParameterNode:
        t1Volume: vtkMRMLScalarVolumeNode
        tofVolume: vtkMRMLScalarVolumeNode
        cstNode: vtkMRMLNode
        entryPoints: vtkMRMLMarkupsFiducialNode
        targetPoints: vtkMRMLMarkupsFiducialNode
        targetRadiusMm: float = 5.0
        t1Threshold: float = 0.0
        tofThreshold: float = 0.0
        catheterDiameterMm: float = 0.0      # 0: the device preset's
        kappaMaxPerMm: float = 0.0           # 0: the device preset's
        gridSpacingMm: float = 2.0
        runGA3C: bool = True
        runAStar: bool = True
        runRRTStar: bool = True
        runLattice: bool = True
        runArcs: bool = False
        modelFile: str = ""
        devicePreset: str = "eden2020"
        # The no-go anatomy and the safety margin (the CLI's grid options), and the planners' objective.
        avoidVentricles: bool = True
        avoidSulci: bool = True
        avoidMidline: bool = True
        marginMm: float = 1.0
        objective: str = "safest"
        entryZone: vtkMRMLMarkupsFiducialNode
        entryZoneRadiusMm: float = 0.0
        inspectCurve: vtkMRMLMarkupsCurveNode
        depthMm: float = 0.0

    class CatheterRLPlannerWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
        """Wires the panel to the Logic; nothing else."""

        def __init__(self, parent=None):
            ScriptedLoadableModuleWidget.__init__(self, parent)
            VTKObservationMixin.__init__(self)
            self.logic = None
            self._parameterNode = None
            self._guiConnections = None
            self._cancelled = False

        def setup(self):
            ScriptedLoadableModuleWidget.setup(self)
            uiWidget = slicer.util.loadUI(self.resourcePath("UI/CatheterRLPlanner.ui"))
            self.layout.addWidget(uiWidget)
            self.ui = slicer.util.childWidgetVariables(uiWidget)
            uiWidget.setMRMLScene(slicer.mrmlScene)
            self.logic = CatheterRLPlannerLogic()
            self.ui.planButton.connect("clicked(bool)", self.onPlan)
            self.ui.cancelButton.connect("clicked(bool)", self.onCancel)
            self.ui.depthSlider.connect("valueChanged(double)", self.onDepthChanged)
            self.ui.profileButton.connect("clicked(bool)", self.onProfile)
            self.ui.accessButton.connect("clicked(bool)", self.onAccessibilityMap)
            self.ui.steeringButton.connect("clicked(bool)", self.onExportSteering)
            self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
            self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)
            self.initializeParameterNode()

        def cleanup(self):
            self.removeObservers()

        def enter(self):
            self.initializeParameterNode()

        def onSceneStartClose(self, caller, event):
            self.setParameterNode(None)
            self.logic.clearCache()

        def onSceneEndClose(self, caller, event):
            if self.parent.isEntered:
                self.initializeParameterNode()

        def updatePlanButton(self, caller=None, event=None):
            p = self._parameterNode
            problems = (["no parameters"] if p is None else
                        self.logic.inputProblems(p.t1Volume, p.tofVolume, p.entryPoints, p.targetPoints,
                                                 p.catheterDiameterMm, p.kappaMaxPerMm))
            if p is not None and not (p.runLattice or p.runArcs or p.runGA3C or p.runAStar or p.runRRTStar):
                problems.append("choose at least one planner")
            self.ui.planButton.enabled = not problems
            self.ui.planButton.toolTip = "Plan every entry/target pair" if not problems else "; ".join(problems)

        def initializeParameterNode(self):
            self.setParameterNode(CatheterRLPlannerParameterNode(self.logic.getParameterNode()))

        def setParameterNode(self, parameterNode):
            if self._parameterNode and self._guiConnections:
                self._parameterNode.disconnectGui(self._guiConnections)
                self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self.updatePlanButton)
            self._parameterNode = parameterNode
            if parameterNode:
                self._guiConnections = parameterNode.connectGui(self.ui)
                self.addObserver(parameterNode, vtk.vtkCommand.ModifiedEvent, self.updatePlanButton)
            self.updatePlanButton()

        def onCancel(self):
            self._cancelled = True

        def onDepthChanged(self, depthMm):
            curve = self._parameterNode.inspectCurve if self._parameterNode else None
            if curve is None:
                return
            self.ui.depthSlider.maximum = curve.GetCurveLengthWorld()
            with slicer.util.tryWithErrorDisplay("Cannot align the views.", waitCursor=False):
                self.logic.alignViewsToPath(curve, min(depthMm, curve.GetCurveLengthWorld()))

        def onProfile(self):
            curve = self._parameterNode.inspectCurve
            with slicer.util.tryWithErrorDisplay("Cannot measure the clearance profile.", waitCursor=True):
                table, chart, _ = self.logic.clearanceProfile(curve)
                slicer.modules.plots.logic().ShowChartInLayout(chart)

        def onAccessibilityMap(self):
            p = self._parameterNode
            with slicer.util.tryWithErrorDisplay("Cannot make the accessibility map.", waitCursor=True):
                target = self.logic.pointsRas(p.targetPoints)[0]
                self.logic.accessibilityMap(target)
                # A click on the map places a point; placing it plans from the nearest candidate.
                picks = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "Entry picked on the map")
                self.addObserver(picks, slicer.vtkMRMLMarkupsNode.PointPositionDefinedEvent, self.onEntryPicked)
                slicer.modules.markups.logic().SetActiveList(picks)
                interaction = slicer.app.applicationLogic().GetInteractionNode()
                interaction.SetCurrentInteractionMode(interaction.Place)
                self.ui.statusLabel.setText("accessibility map ready: click on it to plan from that entry")

        def onEntryPicked(self, caller, event):
            point = [0.0, 0.0, 0.0]
            caller.GetNthControlPointPositionWorld(caller.GetNumberOfControlPoints() - 1, point)
            with slicer.util.tryWithErrorDisplay("Cannot plan from that point.", waitCursor=True):
                curve, record = self.logic.planFromSurfacePoint(point)
                state = "feasible" if record["success"] else (record["reason"] or "no path")
                self.ui.statusLabel.setText(f"planned from the map: {state}")
                if curve is not None:
                    self._parameterNode.inspectCurve = curve

        def onExportSteering(self):
            curve = self._parameterNode.inspectCurve
            path = qt.QFileDialog.getSaveFileName(None, "Export steering", "steering.json", "JSON (*.json)")
            if path:
                with slicer.util.tryWithErrorDisplay("Cannot export the steering plan.", waitCursor=True):
                    self.logic.exportSteering(curve, path)

        def onPlan(self):
            if not self.logic.ensureDependencies(askUser=True):
                return
            p = self._parameterNode
            planners = [name for name, wanted in (("lattice", p.runLattice), ("arcs", p.runArcs), ("ga3c", p.runGA3C),
                                                 ("astar", p.runAStar), ("rrtstar", p.runRRTStar)) if wanted]
            self._cancelled = False
            self.ui.progressBar.setValue(0)

            def progress(done, total, message):
                self.ui.progressBar.setMaximum(total)
                self.ui.progressBar.setValue(done)
                self.ui.statusLabel.setText(message)
                slicer.app.processEvents()   # keeps the GUI responsive and lets Cancel through
                return not self._cancelled

            with slicer.util.tryWithErrorDisplay("Planning failed.", waitCursor=True):
                zone = None
                if p.entryZone is not None and p.entryZone.GetNumberOfControlPoints() and p.entryZoneRadiusMm > 0:
                    zone = (*self.logic.pointsRas(p.entryZone)[0], p.entryZoneRadiusMm)
                device = self.logic.presetDevice(p.devicePreset, p.kappaMaxPerMm or None, p.catheterDiameterMm or None)
                out = self.logic.plan(p.t1Volume, p.tofVolume, p.cstNode, p.entryPoints, p.targetPoints,
                                      planners=planners, targetRadiusMm=p.targetRadiusMm, device=device,
                                      t1Threshold=p.t1Threshold or None, tofThreshold=p.tofThreshold or None,
                                      gridSpacingMm=p.gridSpacingMm, modelFile=p.modelFile or None,
                                      ventricles=p.avoidVentricles, sulci=p.avoidSulci, midline=p.avoidMidline,
                                      marginMm=p.marginMm, objective=p.objective, entryZone=zone, progress=progress)
                self.ui.resultsTable.setMRMLTableNode(out["table"])
                self.ui.statusLabel.setText(f"{len(out['curves'])} trajectories planned")


# ------------------------------------------------------------------------------------------------
# Logic: MRML nodes in, MRML nodes out
# ------------------------------------------------------------------------------------------------
class PlanningCancelled(Exception):
    pass


class CatheterRLPlannerLogic(ScriptedLoadableModuleLogic):
    """Builds the occupancy grid from volume nodes, plans, and writes curves, segments and a table."""

    REQUIREMENTS_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "Resources", "requirements.txt")

    def __init__(self, scene=None):
        ScriptedLoadableModuleLogic.__init__(self)
        self.scene = scene if scene is not None else slicer.mrmlScene
        self._planners = {}
        self.lastGrid = self.lastDevice = self.lastAccess = None

    # --- dependencies, installed the Slicer way ---------------------------------------------------
    @classmethod
    def requirements(cls):
        """The requirement lines of ``Resources/requirements.txt`` (the module's declared dependencies)."""
        with open(cls.REQUIREMENTS_FILE, encoding="utf-8") as handle:
            return [line.strip() for line in handle if line.strip() and not line.lstrip().startswith("#")]

    def missingDependencies(self):
        """The requirements not installed, or installed at a version they do not allow."""
        import importlib.metadata
        import re

        missing = []
        for requirement in self.requirements():
            name = re.split(r"[<>=!~ ]", requirement, maxsplit=1)[0]
            try:
                installed = importlib.metadata.version(name)
            except importlib.metadata.PackageNotFoundError:
                missing.append(requirement)
                continue
            pinned = re.match(r"^[A-Za-z0-9_.-]+==(.+)$", requirement)
            if pinned and installed.split("+")[0] != pinned.group(1):
                missing.append(requirement)
        return missing

    def ensureDependencies(self, askUser=True):
        """Install the missing requirements with ``slicer.util.pip_install``, once the user agrees."""
        missing = self.missingDependencies()
        if not missing:
            return True
        if askUser and not slicer.util.confirmOkCancelDisplay(
                f"CatheterRLPlanner needs these Python packages: {', '.join(missing)}. Install them now?"):
            return False
        slicer.util.pip_install(" ".join(f'"{requirement}"' for requirement in missing))
        return not self.missingDependencies()

    def inputProblems(self, t1Node, tofNode, entryPointsNode, targetPointsNode, catheterDiameterMm=2.5,
                      kappaMaxPerMm=0.014):
        """What keeps the Plan button disabled, in words (empty when planning can start)."""
        problems = []
        for role, node in (("a T1 volume", t1Node), ("a ToF volume", tofNode)):
            if node is None or node.GetImageData() is None:
                problems.append(f"select {role}")
        for role, node in (("entry", entryPointsNode), ("target", targetPointsNode)):
            if node is None or node.GetNumberOfControlPoints() == 0:
                problems.append(f"place at least one {role} point")
        from CatheterRLPlannerLib.device import default_device
        from CatheterRLPlannerLib.errors import PlannerInputError
        try:
            default_device().with_overrides(kappa_max_per_mm=kappaMaxPerMm, diameter_mm=catheterDiameterMm)
        except PlannerInputError as error:
            problems.append(str(error))
        return problems

    @staticmethod
    def presetDevice(preset="eden2020", kappaMaxPerMm=None, catheterDiameterMm=None):
        """The panel's device: a preset (Resources/Devices) or a device .json, with the panel's
        curvature limit and diameter (None keeps the preset's)."""
        from CatheterRLPlannerLib.device import load_device
        return load_device(preset or "eden2020").with_overrides(kappa_max_per_mm=kappaMaxPerMm,
                                                                diameter_mm=catheterDiameterMm)

    def clearCache(self):
        """Forget the last plan's grid, device and map (their nodes go with a closed scene)."""
        self.lastGrid = self.lastDevice = self.lastAccess = None

    # --- nodes -> core inputs -----------------------------------------------------------------------
    @staticmethod
    def ijkToRas(volumeNode):
        matrix = vtk.vtkMatrix4x4()
        volumeNode.GetIJKToRASMatrix(matrix)
        return np.array([[matrix.GetElement(r, c) for c in range(4)] for r in range(4)])

    @classmethod
    def imageFromVolumeNode(cls, volumeNode):
        """A SimpleITK image with the node's real IJK->RAS geometry (never identity by assumption)."""
        from vtk.util.numpy_support import vtk_to_numpy
        from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, sitk_from_array

        imageData = volumeNode.GetImageData()
        if imageData is None:
            raise ValueError(f"volume '{volumeNode.GetName()}' has no image data")
        dims = imageData.GetDimensions()
        values = vtk_to_numpy(imageData.GetPointData().GetScalars()).reshape(dims[::-1])   # [k, j, i]
        geometry = ImageGeometry(shape=dims, ijk_to_ras=cls.ijkToRas(volumeNode))
        return sitk_from_array(np.ascontiguousarray(values.transpose(2, 1, 0)), geometry)

    def cstInput(self, cstNode, tubeRadiusMm=2.0):
        from CatheterRLPlannerLib.anatomy.readers import CstInput

        if cstNode is None:
            return None
        if cstNode.IsA("vtkMRMLSegmentationNode"):
            labelmap = self.scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", "__cst_export")
            try:
                # Static: a second module logic on the scene would register its nodes again (a warning).
                slicer.vtkSlicerSegmentationsModuleLogic.ExportAllSegmentsToLabelmapNode(
                    cstNode, labelmap, slicer.vtkSegmentation.EXTENT_REFERENCE_GEOMETRY)
                return CstInput(mask_image=self.imageFromVolumeNode(labelmap), source=cstNode.GetName())
            finally:
                self.scene.RemoveNode(labelmap)
        if cstNode.IsA("vtkMRMLScalarVolumeNode"):
            return CstInput(mask_image=self.imageFromVolumeNode(cstNode), source=cstNode.GetName())
        if cstNode.IsA("vtkMRMLModelNode"):
            from vtk.util.numpy_support import vtk_to_numpy
            polydata = cstNode.GetPolyData()
            points = vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)   # model nodes are in RAS
            lines = polydata.GetLines()
            offsets = vtk_to_numpy(lines.GetOffsetsArray())
            connectivity = vtk_to_numpy(lines.GetConnectivityArray())
            streamlines = [points[connectivity[a:b]] for a, b in zip(offsets[:-1], offsets[1:]) if b - a > 0]
            return CstInput(streamlines_ras=streamlines, tube_radius_mm=tubeRadiusMm, source=cstNode.GetName())
        raise ValueError(f"the CST node '{cstNode.GetName()}' must be a segmentation, a label map or a streamline model")

    def loadVolume(self, path, name=None, labelMap=False):
        """A volume node from an image file (NIfTI, NRRD, MHA; a DICOM series folder), read with the
        library's checked readers (``CatheterRLPlannerMRML.load_volume``). Works without Slicer's
        GUI, where ``slicer.util.loadVolume`` needs the application."""
        return mrml.load_volume(self.scene, path, name, labelMap)

    @staticmethod
    def pointsRas(markupsNode):
        count = markupsNode.GetNumberOfControlPoints() if markupsNode is not None else 0
        if count == 0:
            raise ValueError(f"point list '{markupsNode.GetName() if markupsNode else None}' has no points")
        position = [0.0, 0.0, 0.0]
        points = []
        for index in range(count):
            markupsNode.GetNthControlPointPositionWorld(index, position)
            points.append(list(position))
        return np.array(points)

    # --- core outputs -> nodes -----------------------------------------------------------------------
    def addVolumeFromArray(self, arrayIjk, ijkToRas, name, className="vtkMRMLScalarVolumeNode"):
        return mrml.add_volume_from_array(self.scene, arrayIjk, ijkToRas, name, className)

    def obstacleSegmentation(self, grid, name="CatheterRLPlanner anatomy"):
        """The grid's structures as segments (vessels red, CST blue, target yellow: the paper's Fig. 1)."""
        return mrml.obstacle_segmentation(self.scene, grid, name)

    def curveNode(self, pointsRas, name, color, stats=None):
        """A locked curve of the points; a planner's ``stats`` leave its exact insertion heading and
        curvature profile on it (attribute STEERING_ATTRIBUTE), for :meth:`exportSteering`."""
        return mrml.curve_node(self.scene, pointsRas, name, color, stats)

    def resultsTable(self, rows, name="CatheterRLPlanner results"):
        return mrml.results_table(self.scene, rows, name)

    # --- the one call -----------------------------------------------------------------------------------
    def plan(self, t1Node, tofNode, cstNode, entryPointsNode, targetPointsNode, planners=("ga3c", "astar", "rrtstar"),
             targetRadiusMm=5.0, catheterDiameterMm=2.5, kappaMaxPerMm=0.014, t1Threshold=None, tofThreshold=None,
             gridSpacingMm=2.0, gridExtentMm=256.0, cstTubeRadiusMm=2.0, modelFile=None, rrtstarBudgetS=1.0,
             seed=0, progress=None, device=None, ventricles=True, sulci=True, midline=True, marginMm=None,
             structureMarginsMm=None, objective="safest", entryZone=None, entryAnywhere=False):
        """Plan every entry/target pair with every planner.

        The catheter is ``device`` (a preset name, a device .json file or a ``Device``) when given,
        otherwise the default preset with ``catheterDiameterMm`` and ``kappaMaxPerMm``. The grid
        avoids the ventricles, the sulci and the midline unless turned off, with ``marginMm``
        (default 1 mm) beyond the catheter radius, per structure in ``structureMarginsMm``;
        ``entryZone`` (R, A, S, radius mm) restricts the entries, and an entry outside the entry region
        is refused naming the nearest valid one (``entryAnywhere=True`` skips that check). The
        curvature planners use ``objective`` ("safest" or "shortest"). Returns a
        dict: ``grid`` (the core OccupancyGrid), ``segmentation``, ``curves`` (a curve node per
        reached path; an infeasible one is named so), ``table`` and ``rows`` (the metrics, with
        ``success`` meaning feasible). ``progress(done, total, message)`` returning False cancels.
        """
        from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid
        from CatheterRLPlannerLib.device import Device, default_device, load_device
        from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
        from CatheterRLPlannerLib.planning.measure import plan_and_measure

        for role, node in (("T1", t1Node), ("ToF", tofNode), ("entry points", entryPointsNode),
                           ("target points", targetPointsNode)):
            if node is None:
                raise ValueError(f"select the {role}")
        entries, targets = self.pointsRas(entryPointsNode), self.pointsRas(targetPointsNode)
        pairs = [(e, t) for t in targets for e in entries]
        total = 1 + len(pairs) * len(planners)
        done = 0

        def report(message):
            if progress is not None and progress(done, total, message) is False:
                raise PlanningCancelled("planning was cancelled")

        if device is None:
            device = default_device().with_overrides(kappa_max_per_mm=kappaMaxPerMm, diameter_mm=catheterDiameterMm)
        elif not isinstance(device, Device):
            device = load_device(device)
        report("building the occupancy grid")
        from CatheterRLPlannerLib.anatomy.structures import DEFAULT_MARGIN_MM
        config = GridConfig(spacing_mm=gridSpacingMm, extent_mm=gridExtentMm, catheter_diameter_mm=device.diameter_mm,
                            t1_threshold=t1Threshold, tof_threshold=tofThreshold, cst_tube_radius_mm=cstTubeRadiusMm,
                            centre_ras=None, ventricles=bool(ventricles), sulci=bool(sulci), midline=bool(midline),
                            margin_mm=DEFAULT_MARGIN_MM if marginMm is None else float(marginMm),
                            margins_mm=dict(structureMarginsMm or {}),
                            entry_zone=tuple(float(v) for v in entryZone) if entryZone is not None else None)
        config.validate()          # bad settings are refused before the images are read
        target = TargetSpec(centre_ras=tuple(targets.mean(axis=0)), radius_mm=max(targetRadiusMm, float(
            np.linalg.norm(targets - targets.mean(axis=0), axis=1).max()) + targetRadiusMm))
        grid = build_grid(self.imageFromVolumeNode(t1Node), self.imageFromVolumeNode(tofNode),
                          self.cstInput(cstNode, cstTubeRadiusMm), target, config)
        done += 1
        segmentation = self.obstacleSegmentation(grid)
        curves, rows = [], []
        for name in planners:
            options = {"model_path": modelFile} if name == "ga3c" else {}
            # Keyed by the options that change a plan (GA3C's model); the device comes with each problem.
            key = (name, modelFile if name == "ga3c" else None)
            planner = self._planners.get(key) or make_planner(name, **options)
            self._planners[key] = planner
            for pairIndex, (entry, targetPoint) in enumerate(pairs):
                report(f"{name}: pair {pairIndex + 1} of {len(pairs)}")
                problem = PlanningProblem.from_ras(grid, entry, targetPoint, budget_s=rrtstarBudgetS, seed=seed + pairIndex,
                                                   device=device, objective=objective,
                                                   entry_region=not entryAnywhere)
                measured = plan_and_measure(planner, problem)
                row = {"pair": pairIndex, **measured.record()}
                if measured.reached:
                    # The curve is the measured trajectory itself (a control point per step), so what
                    # the user sees in the views is what the table's metrics describe.
                    label = f"{name} pair {pairIndex + 1}" + ("" if measured.result.success else " (infeasible)")
                    curves.append(self.curveNode(measured.trajectory_ras, label, planner_color(name),
                                                 measured.result.stats))
                rows.append(row)
                done += 1
        report("done")
        self.lastGrid, self.lastDevice = grid, device
        return {"grid": grid, "segmentation": segmentation, "curves": curves, "rows": rows,
                "table": self.resultsTable(rows)}

    # --- inspecting a path ------------------------------------------------------------------------------------
    @staticmethod
    def curvePointsRas(curveNode):
        """The curve's control points (RAS), which are the measured trajectory of a planned curve."""
        if curveNode is None or curveNode.GetNumberOfControlPoints() < 2:
            raise ValueError("select a curve with at least two points")
        return np.array([curveNode.GetNthControlPointPositionWorld(i) for i in range(curveNode.GetNumberOfControlPoints())])

    def pointAndTangentAtDepth(self, curveNode, depthMm):
        """The point at ``depthMm`` of arc along the curve's polyline and the unit tangent there."""
        points = self.curvePointsRas(curveNode)
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], steps > 1e-9])
        points = points[keep]
        depth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        if not (np.isfinite(depthMm) and 0.0 <= depthMm <= depth[-1]):
            raise ValueError(f"the depth {depthMm} mm is not on the curve: it is {depth[-1]:.1f} mm long")
        segment = min(int(np.searchsorted(depth, depthMm, side="right")) - 1, len(points) - 2)
        fraction = (depthMm - depth[segment]) / (depth[segment + 1] - depth[segment])
        tangent = points[segment + 1] - points[segment]
        return points[segment] + fraction * tangent, tangent / np.linalg.norm(tangent)

    def sliceNodes(self):
        """The Red, Yellow and Green slice nodes; made when the scene has none (a headless scene)."""
        found = {}
        nodes = self.scene.GetNodesByClass("vtkMRMLSliceNode")
        for index in range(nodes.GetNumberOfItems()):
            node = nodes.GetItemAsObject(index)
            found.setdefault(node.GetLayoutName(), node)
        for name in ("Red", "Yellow", "Green"):
            if name not in found:
                node = self.scene.AddNewNodeByClass("vtkMRMLSliceNode", name)
                node.SetLayoutName(name)
                found[name] = node
        return found["Red"], found["Yellow"], found["Green"]

    def alignViewsToPath(self, curveNode, depthMm):
        """The probe's-eye view (Red, normal to the path) and two views containing the path's
        tangent (Yellow, Green) at ``depthMm`` along the curve. Returns the point and the tangent."""
        point, tangent = self.pointAndTangentAtDepth(curveNode, depthMm)      # checks before any change
        helper = np.eye(3)[int(np.argmin(np.abs(tangent)))]
        across = np.cross(tangent, helper)
        across /= np.linalg.norm(across)
        other = np.cross(tangent, across)
        red, yellow, green = self.sliceNodes()
        for node, normal, transverse in ((red, tangent, across), (yellow, across, tangent), (green, other, tangent)):
            node.SetSliceToRASByNTP(*normal, *transverse, *point, 0)
        return point, tangent

    def clearanceProfile(self, curveNode, grid=None, name=None):
        """Depth, clearance and nearest structure along the curve, as a table and a plot chart
        (clearance against depth, with the catheter radius as a line). Returns (table, chart, profile)."""
        from CatheterRLPlannerLib.trajectory import clearance_profile

        grid = self._planningGrid(grid, "the profile is measured")
        profile = clearance_profile(grid, self.curvePointsRas(curveNode))
        table, chart = mrml.clearance_nodes(self.scene, profile, curveNode.GetName(), name)
        return table, chart, profile

    def exportSteering(self, curveNode, path=None, device=None):
        """The curve as device commands (``CatheterRLPlannerLib.steering``); written as JSON when
        ``path`` is given. ``device`` defaults to the last plan's."""
        from CatheterRLPlannerLib.io_utils import write_json_atomic
        from CatheterRLPlannerLib.steering import steering_plan

        if device is None and self.lastDevice is None:
            self.resumeFromScene()
        exact = json.loads(curveNode.GetAttribute(STEERING_ATTRIBUTE) or "{}")
        plan = steering_plan(self.curvePointsRas(curveNode), device or self.lastDevice, None,
                             exact.get("insertion_direction_ras"), exact.get("curvature_profile"))
        if path:
            write_json_atomic(path, plan)
        return plan

    def accessibilityMap(self, targetRas, grid=None, device=None, name="CatheterRLPlanner accessibility"):
        """Every entry candidate scored for the target (``accessibility``) as a model node of the
        brain surface coloured by the best feasible path's clearance (dark red: no feasible path).
        Returns (model node, the AccessMap). ``planFromSurfacePoint`` plans from a clicked point."""
        from CatheterRLPlannerLib.accessibility import access_map, surface_scores

        grid = self._planningGrid(grid, "the map is computed")
        device = device or self.lastDevice
        targetCell = grid.ras_to_cell(np.asarray(targetRas, float), "target")
        result = access_map(grid, targetCell, device=device)
        model = self.accessModelNode(surface_scores(grid, result), name)
        self.lastAccess = (grid, result, np.asarray(targetRas, float))
        return model, result

    def accessModelNode(self, surface, name):
        """A model node of an accessibility surface, coloured by its ``min_clearance_mm`` scalars."""
        return mrml.access_model_node(self.scene, surface, name)

    def planFromSurfacePoint(self, pointRas, planner="lattice"):
        """Plan from the entry candidate nearest a point clicked on the accessibility map to its
        target. Returns (curve node or None, the measured plan's record)."""
        from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
        from CatheterRLPlannerLib.planning.measure import plan_and_measure

        if self.lastAccess is None:
            raise ValueError("make the accessibility map first")
        grid, result, targetRas = self.lastAccess
        entries = grid.index_to_ras_points(result.entry_cells.astype(float))
        nearest = int(np.argmin(np.linalg.norm(entries - np.asarray(pointRas, float), axis=1)))
        problem = PlanningProblem(grid, tuple(int(v) for v in result.entry_cells[nearest]), result.target_cell,
                                  device=self.lastDevice)
        measured = plan_and_measure(make_planner(planner), problem)
        curve = None
        if measured.reached:
            label = f"{planner} from the map" + ("" if measured.result.success else " (infeasible)")
            curve = self.curveNode(measured.trajectory_ras, label, planner_color(planner), measured.result.stats)
        return curve, measured.record()

    # --- saving and reopening --------------------------------------------------------------------------------
    STATE_NODE_NAME = mrml.STATE_NODE_NAME

    def resumeFromScene(self):
        """Take the planning grid and the device back from a reopened scene (see :meth:`saveScene`);
        True when the scene holds them. The grid folder's checksums are verified on loading."""
        state = mrml.read_planning_state(self.scene)
        if state is None:
            return False
        self.lastGrid = state[0]
        if state[1] is not None:
            self.lastDevice = state[1]
        return True

    def _planningGrid(self, grid, what):
        if grid is not None:
            return grid
        if self.lastGrid is None and not self.resumeFromScene():
            raise ValueError(f"plan first (or pass the grid): {what} on the planning grid")
        return self.lastGrid

    def saveScene(self, mrmlPath):
        """Write the scene (.mrml) with every node's data beside it (.nrrd, .seg.nrrd, .mrk.json, .tsv),
        and the last plan's grid folder and device file, which :meth:`resumeFromScene` reads back."""
        return mrml.save_scene(self.scene, mrmlPath, self.lastGrid, self.lastDevice)


# The console recipe's names (``CatheterRLPlannerMRML`` writes the scenes).
newHeadlessScene = new_headless_scene
writeResultScene = mrml.write_result_scene


# ------------------------------------------------------------------------------------------------
# The sample scenario: shared by the desktop Test class and the slicer-core pytest suite
# ------------------------------------------------------------------------------------------------
def runSampleScenario(scene, folder, patientId=2, planners=("astar", "rrtstar", "ga3c"), entryCount=2,
                      cohortRoot=None):
    """Load a cohort patient into ``scene`` as nodes (oblique ToF included), plan, and save the scene."""
    from CatheterRLPlannerLib.anatomy import cohort
    from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid
    from CatheterRLPlannerLib.model.model_io import default_model_path

    patient = cohort.get_patient(patientId, "reduced", root=cohortRoot)
    logic = CatheterRLPlannerLogic(scene)
    nodes = {}
    for role, path in (("t1", patient.t1), ("tof", patient.tof), ("cst", patient.cst_label)):
        nodes[role] = logic.loadVolume(path, role.upper(), labelMap=role == "cst")
    structures = patient.structures
    target = json.loads(structures.read_text(encoding="utf-8"))["structures"][patient.default_target]
    grid = build_grid(patient.t1, patient.tof, str(patient.cst_label), TargetSpec(name=patient.default_target),
                      GridConfig(spacing_mm=2.0), structures_file=structures)
    targetCell = np.argwhere(grid.masks["target"])
    centre = np.asarray(target["centre_ras"])
    targetIndex = targetCell[np.argmin(np.linalg.norm(grid.index_to_ras_points(targetCell) - centre, axis=1))]
    targetRas = grid.index_to_ras_points(targetIndex)
    # Entries a user would pick: in a seeded random order, the first that a feasible curve reaches
    # (with the no-go anatomy and its margins most random entries have none; the access map shows which).
    from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
    arcs = make_planner("arcs")
    entryCells = np.argwhere(grid.masks["entry"])
    order = np.random.default_rng(patientId).permutation(len(entryCells))
    chosen = []
    for index in order:
        cell = tuple(int(v) for v in entryCells[index])
        if arcs.solve(PlanningProblem(grid, cell, tuple(int(v) for v in targetIndex))).success:
            chosen.append(entryCells[index])
            if len(chosen) == entryCount:
                break
    entryRas = grid.index_to_ras_points(np.asarray(chosen, float))
    entryNode = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "Entry points")
    for point in entryRas:
        entryNode.AddControlPoint(vtk.vtkVector3d(*point))
    targetNode = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "Targets")
    targetNode.AddControlPoint(vtk.vtkVector3d(*targetRas))
    if "ga3c" in planners and not default_model_path(3).exists():
        planners = tuple(p for p in planners if p != "ga3c")
    outcome = logic.plan(nodes["t1"], nodes["tof"], nodes["cst"], entryNode, targetNode, planners=planners,
                         targetRadiusMm=4.0)
    outcome.update({"entries_ras": entryRas, "target_ras": targetRas, "nodes": nodes, "planners": planners,
                    "mrml": logic.saveScene(os.path.join(folder, "CatheterRLPlanner.mrml"))})
    return outcome


# ------------------------------------------------------------------------------------------------
# Test (runs inside desktop Slicer; the same scenario runs under pytest with slicer-core)
# ------------------------------------------------------------------------------------------------
if IN_DESKTOP_SLICER:

    class CatheterRLPlannerTest(ScriptedLoadableModuleTest):
        def setUp(self):
            slicer.mrmlScene.Clear()

        def runTest(self):
            self.setUp()
            self.test_plan_on_sample_patient()

        def test_plan_on_sample_patient(self):
            outcome = runSampleScenario(slicer.mrmlScene, os.path.join(slicer.app.temporaryPath,
                                                                       "CatheterRLPlannerTest"))
            self.assertEqual(len(outcome["rows"]), 2 * len(outcome["planners"]))
            self.assertGreater(len(outcome["curves"]), 0)
            self.assertTrue(os.path.exists(outcome["mrml"]))
            self.delayDisplay("CatheterRLPlanner test passed")
