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
from .io_utils import atomic_path  # noqa: E402
from .style import ENTRY_POINT_COLOR, STRUCTURE_COLORS, TARGET_POINT_COLOR, planner_color  # noqa: E402

VIEWS = ("sagittal", "coronal", "axial", "closeup")
SURFACES = {structure: (STRUCTURE_COLORS[structure], 1.0) for structure in ("vessels", "cst", "target")}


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


def render_scene(grid: OccupancyGrid, trajectories: dict[str, list[np.ndarray]], out_png: str | os.PathLike,
                 view: str = "sagittal", size: tuple[int, int] = (900, 750), entries_ras=None, target_ras=None) -> Path:
    """Render the anatomy and trajectories (``{planner: [points_ras, ...]}``) to a PNG."""
    import vtk

    if grid.ndim != 3:
        raise ValueError("3D pictures need a 3D grid")
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)
    matrix = np.asarray(grid.ijk_to_ras, float)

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
    # A coarse brain shell is enough for context and keeps rendering quick.
    step = 2 if max(grid.shape) > 160 else 1
    coarse = matrix.copy()
    coarse[:3, :3] *= step
    add(_mask_surface(brain[::step, ::step, ::step], coarse), (0.85, 0.8, 0.75), 0.12)
    for structure, (color, opacity) in SURFACES.items():
        mask = grid.masks.get(structure)
        if mask is not None and mask.any():
            add(_mask_surface(mask, matrix, smooth=structure != "target"), color, opacity)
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
    renderer.ResetCameraClippingRange()
    if view != "closeup":
        renderer.ResetCamera()
        camera.Zoom(1.3)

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
