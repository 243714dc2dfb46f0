"""Offscreen 3D pictures of the anatomy and the trajectories (the paper's Fig. 7), with plain VTK.

Vessels red, CST blue, target yellow, the brain as a transparent shell, and each planner's
trajectory as a tube (GA3C green, RRT* yellow, A* magenta). Works headless: VTK's EGL window is
selected before VTK's rendering classes load (``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

from .anatomy.grid import OccupancyGrid  # noqa: E402
from .prepared import PreparedGrids  # noqa: E402
from .io_utils import atomic_path  # noqa: E402
from .style import (ENTRY_POINT_COLOR, PLANNER_LABELS, STRUCTURE_COLORS, TARGET_POINT_COLOR,  # noqa: E402
                    planner_color)

VIEWS = ("sagittal", "coronal", "axial", "closeup")
# Ventricles half transparent: the deep targets lie beside them.
SURFACES = {structure: (STRUCTURE_COLORS[structure], 0.45 if structure == "ventricles" else 1.0)
            for structure in ("vessels", "cst", "ventricles", "avoid", "target")}


def _mask_surface(mask: np.ndarray, ijk_to_ras: np.ndarray, smooth: bool = True):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    image = vtk.vtkImageData()
    image.SetDimensions(*mask.shape)
    # VTK image scalars run with i fastest: Fortran order of the [i, j, k] array.
    scalars = numpy_to_vtk(np.asfortranarray(mask.astype(np.uint8)).ravel(order="F"), deep=True)
    image.GetPointData().SetScalars(scalars)
    surface = vtk.vtkFlyingEdges3D()
    surface.SetInputData(image)
    surface.SetValue(0, 0.5)
    output = surface.GetOutputPort()
    if smooth:
        smoother = vtk.vtkWindowedSincPolyDataFilter()
        smoother.SetInputConnection(output)
        smoother.SetNumberOfIterations(15)
        smoother.SetPassBand(0.1)
        smoother.NormalizeCoordinatesOn()
        output = smoother.GetOutputPort()
    matrix = vtk.vtkMatrix4x4()
    for r in range(4):
        for c in range(4):
            matrix.SetElement(r, c, float(ijk_to_ras[r, c]))
    transform = vtk.vtkTransform()
    transform.SetMatrix(matrix)
    to_ras = vtk.vtkTransformPolyDataFilter()
    to_ras.SetInputConnection(output)
    to_ras.SetTransform(transform)
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputConnection(to_ras.GetOutputPort())
    normals.Update()
    return normals.GetOutput()


# The anatomy surfaces of the last grid drawn: the demo draws one grid five times.
_ANATOMY = PreparedGrids()


def _anatomy_surfaces(grid: OccupancyGrid) -> list:
    """(polydata, colour, opacity) of the brain shell and the structures of ``grid``, in RAS."""
    return _ANATOMY.get(grid, _build_anatomy_surfaces)


def _build_anatomy_surfaces(grid: OccupancyGrid) -> list:
    matrix = np.asarray(grid.ijk_to_ras, float)
    brain = ~grid.masks["outside_brain"]
    # A coarse brain shell is enough for context and keeps rendering quick.
    step = 2 if max(grid.shape) > 160 else 1
    coarse = matrix.copy()
    coarse[:3, :3] *= step
    surfaces = [(_mask_surface(brain[::step, ::step, ::step], coarse), (0.85, 0.8, 0.75), 0.12)]
    for structure, (color, opacity) in SURFACES.items():
        mask = grid.masks.get(structure)
        if mask is not None and mask.any():
            surfaces.append((_mask_surface(mask, matrix, smooth=structure != "target"), color, opacity))
    return surfaces


def _tube(points_ras: np.ndarray, radius_mm: float):
    import vtk

    points = vtk.vtkPoints()
    line = vtk.vtkPolyLine()
    line.GetPointIds().SetNumberOfIds(len(points_ras))
    for index, point in enumerate(np.asarray(points_ras, float)):
        points.InsertNextPoint(*point)
        line.GetPointIds().SetId(index, index)
    cells = vtk.vtkCellArray()
    cells.InsertNextCell(line)
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(points)
    polydata.SetLines(cells)
    tube = vtk.vtkTubeFilter()
    tube.SetInputData(polydata)
    tube.SetRadius(radius_mm)
    tube.SetNumberOfSides(16)
    tube.CappingOn()
    tube.Update()
    return tube.GetOutput()


def _write_png(renderer, size: tuple[int, int], out_png: str | os.PathLike) -> Path:
    """Render offscreen and write the picture atomically."""
    import vtk

    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(*size)
    window.AddRenderer(renderer)
    window.Render()
    grabber = vtk.vtkWindowToImageFilter()
    grabber.SetInput(window)
    grabber.Update()
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        writer = vtk.vtkPNGWriter()
        writer.SetFileName(str(tmp))
        writer.SetInputConnection(grabber.GetOutputPort())
        writer.Write()
    window.Finalize()
    return out_png


# Anatomical letters of the RAS axes, for the edges of a picture.
_AXIS_LETTERS = (("R", "L"), ("A", "P"), ("S", "I"))
SCALE_BAR_MM = 20.0


def edge_letter(vector: np.ndarray) -> str:
    """The anatomical direction(s) a screen direction points to, largest first ('R', 'AS', ...)."""
    vector = np.asarray(vector, float)
    order = np.argsort(-np.abs(vector))
    letters = [(_AXIS_LETTERS[a][0] if vector[a] > 0 else _AXIS_LETTERS[a][1]) for a in order
               if abs(vector[a]) > 0.35 * np.abs(vector).max()]
    return "".join(letters)


def _text(renderer, text: str, x: float, y: float, size: int = 16, justify: str = "left", bold: bool = False):
    import vtk

    actor = vtk.vtkTextActor()
    actor.SetInput(text)
    prop = actor.GetTextProperty()
    prop.SetFontSize(size)
    prop.SetColor(0.0, 0.0, 0.0)
    prop.SetBold(bold)
    prop.SetJustification({"left": 0, "centre": 1, "right": 2}[justify])
    actor.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
    actor.SetPosition(x, y)
    renderer.AddViewProp(actor)
    return actor


def _annotate(renderer, size: tuple[int, int], title: str, legend: list[tuple[str, tuple]],
              scale_bar: bool = True) -> None:
    """Title, the anatomical directions of the four edges, a colour legend and (the view is
    orthographic) a scale bar: what a surgeon needs to read a picture on its own."""
    import vtk

    camera = renderer.GetActiveCamera()
    up = np.asarray(camera.GetViewUp(), float)
    forward = np.asarray(camera.GetDirectionOfProjection(), float)
    right = np.cross(forward, up)
    _text(renderer, title, 0.02, 0.95, size=18, bold=True)
    _text(renderer, edge_letter(up), 0.5, 0.90, size=20, justify="centre", bold=True)
    _text(renderer, edge_letter(-up), 0.5, 0.02, size=20, justify="centre", bold=True)
    _text(renderer, edge_letter(right), 0.97, 0.5, size=20, justify="right", bold=True)
    _text(renderer, edge_letter(-right), 0.03, 0.5, size=20, bold=True)
    if legend:
        box = vtk.vtkLegendBoxActor()
        box.SetNumberOfEntries(len(legend))
        for index, (label, color) in enumerate(legend):
            square = vtk.vtkCubeSource()
            square.Update()
            box.SetEntry(index, square.GetOutput(), label, [float(c) for c in color])
        box.GetEntryTextProperty().SetColor(0.0, 0.0, 0.0)
        box.GetEntryTextProperty().SetFontSize(14)
        box.BorderOff()
        box.UseBackgroundOn()           # readable over the anatomy in a close-up
        box.SetBackgroundColor(1.0, 1.0, 1.0)
        box.SetBackgroundOpacity(0.85)
        box.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
        box.SetPosition(0.74, 0.62)
        box.SetPosition2(0.25, min(0.3, 0.035 * len(legend) + 0.02))
        renderer.AddViewProp(box)
    if scale_bar and camera.GetParallelProjection():
        # Orthographic: the window's height spans 2 x the parallel scale (mm).
        pixels = SCALE_BAR_MM * size[1] / (2.0 * camera.GetParallelScale())
        points = vtk.vtkPoints()
        x0, y0 = 0.05 * size[0], 0.07 * size[1]
        points.InsertNextPoint(x0, y0, 0)
        points.InsertNextPoint(x0 + pixels, y0, 0)
        line = vtk.vtkCellArray()
        line.InsertNextCell(2)
        line.InsertCellPoint(0)
        line.InsertCellPoint(1)
        polydata = vtk.vtkPolyData()
        polydata.SetPoints(points)
        polydata.SetLines(line)
        mapper = vtk.vtkPolyDataMapper2D()
        mapper.SetInputData(polydata)
        actor = vtk.vtkActor2D()
        actor.SetMapper(mapper)
        actor.GetProperty().SetColor(0.0, 0.0, 0.0)
        actor.GetProperty().SetLineWidth(4)
        renderer.AddViewProp(actor)
        _text(renderer, f"{SCALE_BAR_MM:g} mm", 0.05, 0.09, size=14)


def render_scene(grid: OccupancyGrid, trajectories: dict[str, list[np.ndarray]], out_png: str | os.PathLike,
                 view: str = "sagittal", size: tuple[int, int] = (900, 750), entries_ras=None, target_ras=None,
                 title: str | None = None) -> Path:
    """Render the anatomy and trajectories (``{planner: [points_ras, ...]}``) to a PNG, orthographic,
    with a title, the anatomical directions, a legend and a scale bar."""
    import vtk

    if grid.ndim != 3:
        raise ValueError("3D pictures need a 3D grid")
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)

    def add(polydata, color, opacity):
        mapper = vtk.vtkPolyDataMapper()
        mapper.SetInputData(polydata)
        mapper.ScalarVisibilityOff()
        actor = vtk.vtkActor()
        actor.SetMapper(mapper)
        actor.GetProperty().SetColor(*color)
        actor.GetProperty().SetOpacity(opacity)
        renderer.AddActor(actor)
        return actor

    brain = ~grid.masks["outside_brain"]
    for polydata, color, opacity in _anatomy_surfaces(grid):
        add(polydata, color, opacity)
    all_points = []
    for planner, paths in trajectories.items():
        for points in paths:
            if len(points) >= 2:
                add(_tube(points, 0.8), planner_color(planner), 1.0)
                all_points.append(np.asarray(points))
    for points, color in ((entries_ras, ENTRY_POINT_COLOR), ((None if target_ras is None else [target_ras]), TARGET_POINT_COLOR)):
        if points is None:
            continue
        for point in np.atleast_2d(points):
            sphere = vtk.vtkSphereSource()
            sphere.SetCenter(*point)
            sphere.SetRadius(2.0)
            sphere.Update()
            add(sphere.GetOutput(), color, 1.0)

    camera = renderer.GetActiveCamera()
    centroid = grid.index_to_ras_points(np.argwhere(brain).mean(axis=0))
    directions = {"sagittal": ((1, 0, 0), (0, 0, 1)), "coronal": ((0, 1, 0), (0, 0, 1)), "axial": ((0, 0, 1), (0, 1, 0)),
                  "closeup": ((0.6, 0.5, 0.6), (0, 0, 1))}
    position_direction, view_up = directions[view]
    focus = centroid
    distance = 450.0
    if view == "closeup" and all_points:
        stacked = np.vstack(all_points)
        focus = stacked.mean(axis=0)
        distance = max(80.0, 2.2 * float(np.linalg.norm(stacked.max(axis=0) - stacked.min(axis=0))))
    direction = np.asarray(position_direction, float)
    direction /= np.linalg.norm(direction)
    camera.SetFocalPoint(*focus)
    camera.SetPosition(*(np.asarray(focus) + distance * direction))
    camera.SetViewUp(*view_up)
    camera.ParallelProjectionOn()
    if view != "closeup":
        renderer.ResetCamera()
        camera.Zoom(1.3)
    else:
        camera.SetParallelScale(0.5 * distance / 2.2 * 1.2)
    renderer.ResetCameraClippingRange()
    legend = [(name, color) for name, (color, _) in SURFACES.items()
              if grid.masks.get(name) is not None and grid.masks[name].any()]
    legend += [(f"{PLANNER_LABELS.get(planner, planner)} path", planner_color(planner))
               for planner, paths in trajectories.items() if any(len(p) >= 2 for p in paths)]
    legend += ([("entry", ENTRY_POINT_COLOR)] if entries_ras is not None else []) + \
              ([("target point", TARGET_POINT_COLOR)] if target_ras is not None else [])
    _annotate(renderer, size, title or f"{view} view", legend)
    return _write_png(renderer, size, out_png)


def render_access_map(surface_ras, out_png: str | os.PathLike, target_ras=None, view: str = "axial",
                      size: tuple[int, int] = (900, 750), max_clearance_mm: float | None = None,
                      title: str | None = None) -> Path:
    """The accessibility map (a brain surface whose ``min_clearance_mm`` point scalars are the best
    feasible path's clearance, 0 where no feasible path reaches the target, -1 where no entry
    candidate lies) to a PNG: grey outside the entry region, dark red where no feasible path
    starts, then yellow (the catheter radius) to green (the most clearance), with a colour bar."""
    import vtk
    from vtk.util import numpy_support

    values = numpy_support.vtk_to_numpy(surface_ras.GetPointData().GetArray("min_clearance_mm"))
    reachable = values[values > 0]
    low = float(reachable.min()) if len(reachable) else 1.0          # at least the catheter radius
    top = float(max_clearance_mm or (reachable.max() if len(reachable) else low + 1.0))
    top = max(top, low + 1e-3)
    table = vtk.vtkLookupTable()
    count = 512
    table.SetNumberOfTableValues(count)
    table.SetTableRange(-1.0, top)
    table.Build()
    for index in range(count):
        value = -1.0 + (top + 1.0) * (index + 0.5) / count
        if value < -0.5:
            table.SetTableValue(index, 0.75, 0.75, 0.75, 1.0)          # no entry candidate
        elif value < 0.5 * low:
            table.SetTableValue(index, 0.6, 0.0, 0.0, 1.0)             # no feasible path from here
        else:
            t = min(1.0, max(0.0, (value - low) / (top - low)))
            table.SetTableValue(index, 1.0 - 0.85 * t, 0.8 + 0.15 * t, 0.1, 1.0)
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(surface_ras)
    mapper.SetLookupTable(table)
    mapper.SetScalarRange(-1.0, top)
    mapper.SetScalarModeToUsePointFieldData()
    mapper.SelectColorArray("min_clearance_mm")
    mapper.ScalarVisibilityOn()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)
    renderer.AddActor(actor)
    if target_ras is not None:
        sphere = vtk.vtkSphereSource()
        sphere.SetCenter(*target_ras)
        sphere.SetRadius(3.0)
        sphere_mapper = vtk.vtkPolyDataMapper()
        sphere_mapper.SetInputConnection(sphere.GetOutputPort())
        sphere_actor = vtk.vtkActor()
        sphere_actor.SetMapper(sphere_mapper)
        sphere_actor.GetProperty().SetColor(*TARGET_POINT_COLOR)
        renderer.AddActor(sphere_actor)
    bar = vtk.vtkScalarBarActor()
    bar.SetLookupTable(table)
    bar.SetTitle("clearance mm")
    bar.SetNumberOfLabels(4)
    bar.GetPositionCoordinate().SetCoordinateSystemToNormalizedViewport()
    bar.SetPosition(0.88, 0.12)
    bar.SetWidth(0.1)
    bar.SetHeight(0.42)
    bar.GetTitleTextProperty().SetColor(0, 0, 0)
    bar.GetLabelTextProperty().SetColor(0, 0, 0)
    renderer.AddViewProp(bar)
    directions = {"axial": ((0, 0, 1), (0, 1, 0)), "sagittal": ((1, 0, 0), (0, 0, 1)), "coronal": ((0, 1, 0), (0, 0, 1))}
    if view not in directions:
        raise ValueError(f"view must be one of {tuple(directions)}, got {view!r}")
    direction, view_up = directions[view]
    bounds = np.asarray(surface_ras.GetBounds(), float).reshape(3, 2)
    focus = bounds.mean(axis=1)
    camera = renderer.GetActiveCamera()
    camera.SetFocalPoint(*focus)
    camera.SetPosition(*(focus + 450.0 * np.asarray(direction, float)))
    camera.SetViewUp(*view_up)
    camera.ParallelProjectionOn()
    renderer.ResetCamera()
    camera.Zoom(1.3)
    renderer.ResetCameraClippingRange()
    legend = [("no entry candidate", (0.75, 0.75, 0.75)), ("no feasible path", (0.6, 0.0, 0.0)),
              ("feasible: least clearance", (1.0, 0.8, 0.1)), ("feasible: most clearance", (0.15, 0.95, 0.1))]
    if target_ras is not None:
        legend.append(("target", TARGET_POINT_COLOR))
    _annotate(renderer, size, title or f"Entry accessibility, {view} view", legend)
    return _write_png(renderer, size, out_png)
