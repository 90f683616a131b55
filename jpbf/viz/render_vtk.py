"""Pictures of trajectory frames through VTK, offscreen: `jpbf render --engine vtk`.

Fluid particles are shaded spheres half a spacing in radius, coloured by speed or density
(ρ/ρ0) with a colour bar; static particles are grey spheres, half transparent, so the fluid
inside a container shows; with `Style.surface` (3D) the fluid's surface
(`jpbf.io.surface.reconstruct`) is drawn lit instead of its particles. The domain's box is
outlined. VTK renders without a display through EGL or OSMesa where its wheel finds them;
where it cannot render, `available()` says why and `jpbf render` keeps to matplotlib.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from jpbf.viz.bodies import shapes_at
from jpbf.viz.render import Style, _values, colour_limits, title_text

_PROBE = (
    "import vtk; w = vtk.vtkRenderWindow(); w.SetOffScreenRendering(1); w.SetSize(8, 8); "
    "w.AddRenderer(vtk.vtkRenderer()); w.Render(); print('ok')"
)
# Without a display VTK's default window tries X first and warns "bad X server connection"
# before it falls back: EGL is asked for directly where it renders.
_WINDOW = "VTK_DEFAULT_OPENGL_WINDOW"


def _probe(env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=60, env=env
    )


@functools.lru_cache(maxsize=1)
def unavailable_reason() -> str | None:
    """None where VTK renders offscreen here; else why not (one line). Tried in a child
    process: a renderer without a display can abort the process that asks. Without a
    display, and unless the user chose a window class, EGL is tried first and kept where it
    renders (`_WINDOW` set for this process)."""
    if not os.environ.get("DISPLAY") and _WINDOW not in os.environ:
        try:  # where EGL fails, the default chain is tried below as before
            done = _probe(dict(os.environ, **{_WINDOW: "vtkEGLRenderWindow"}))
            if done.returncode == 0 and "ok" in done.stdout and not done.stderr.strip():
                os.environ[_WINDOW] = "vtkEGLRenderWindow"
                return None
        except (OSError, subprocess.TimeoutExpired):
            pass
    try:
        done = _probe(dict(os.environ))
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"VTK could not be started: {err}"
    if done.returncode or "ok" not in done.stdout:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return f"VTK cannot render offscreen here: {last}"
    return None


def available() -> bool:
    return unavailable_reason() is None


def _points(x):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    x = np.asarray(x, np.float64)
    if x.shape[1] == 2:
        x = np.c_[x, np.zeros(len(x))]
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(x), deep=True))
    data = vtk.vtkPolyData()
    data.SetPoints(points)
    return data


def _spheres(x, radius, scalars=None, lut=None, color=(0.6, 0.6, 0.6), opacity=1.0):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    data = _points(x)
    sphere = vtk.vtkSphereSource()
    sphere.SetRadius(radius)
    sphere.SetThetaResolution(10)
    sphere.SetPhiResolution(8)
    mapper = vtk.vtkGlyph3DMapper()
    mapper.SetInputData(data)
    mapper.SetSourceConnection(sphere.GetOutputPort())
    mapper.ScalingOff()
    actor = vtk.vtkActor()
    if scalars is not None:
        array = numpy_to_vtk(np.ascontiguousarray(scalars, np.float64), deep=True)
        array.SetName("value")
        data.GetPointData().SetScalars(array)
        mapper.SetLookupTable(lut)
        mapper.SetScalarRange(lut.GetRange())
        mapper.ScalarVisibilityOn()
    else:
        mapper.ScalarVisibilityOff()
        actor.GetProperty().SetColor(*color)
    actor.SetMapper(mapper)
    actor.GetProperty().SetOpacity(opacity)
    actor.GetProperty().SetSpecular(0.3)
    return actor


def _lookup(limits):
    """viridis over `limits`, as the matplotlib engine colours (perceptually uniform: a
    rainbow's bands read as features that are not there)."""
    import vtk
    from matplotlib import colormaps

    colours = colormaps["viridis"](np.linspace(0.0, 1.0, 256))
    lut = vtk.vtkLookupTable()
    lut.SetNumberOfTableValues(len(colours))
    lut.SetRange(*limits)
    lut.Build()
    for i, colour in enumerate(colours):
        lut.SetTableValue(i, *colour)
    return lut


def bar_ticks(limits) -> np.ndarray:
    """The colour bar's labels: round numbers within `limits` (matplotlib's locator)."""
    from matplotlib.ticker import MaxNLocator

    lo, hi = limits
    ticks = MaxNLocator(5, steps=[1, 2, 2.5, 5, 10]).tick_values(lo, hi)
    return ticks[(ticks >= lo - 1e-9 * abs(hi - lo)) & (ticks <= hi + 1e-9 * abs(hi - lo))]


def _bar(lut, label, limits):
    """A colour bar with plain labels at round numbers and a legible title."""
    import vtk

    bar = vtk.vtkScalarBarActor()
    bar.SetLookupTable(lut)
    bar.SetTitle(label)
    ticks = vtk.vtkDoubleArray()
    for value in bar_ticks(limits):
        ticks.InsertNextValue(float(value))
    bar.SetUseCustomLabels(True)
    bar.SetCustomLabels(ticks)
    bar.SetLabelFormat("%g")
    for text in (bar.GetTitleTextProperty(), bar.GetLabelTextProperty()):
        text.SetColor(0, 0, 0)
        text.SetBold(False)
        text.SetItalic(False)
        text.SetShadow(False)
    bar.GetTitleTextProperty().SetFontSize(18)
    bar.GetLabelTextProperty().SetFontSize(14)
    bar.SetUnconstrainedFontSize(True)
    bar.SetWidth(0.1)
    return bar


def _surface(vertices, faces, color):
    """A lit triangle mesh's actor."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtkIdTypeArray

    data = _points(vertices)
    cells = vtk.vtkCellArray()
    flat = np.c_[np.full(len(faces), 3), faces].astype(np.int64).ravel()
    cells.SetCells(len(faces), numpy_to_vtkIdTypeArray(flat, deep=True))
    data.SetPolys(cells)
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputData(data)
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputConnection(normals.GetOutputPort())
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(*color)
    return actor


def _outline(polygon):
    """A closed 2D polygon's outline (z = 0), grey."""
    import vtk

    data = _points(np.r_[polygon, polygon[:1]])
    line = vtk.vtkPolyLine()
    line.GetPointIds().SetNumberOfIds(len(polygon) + 1)
    for i in range(len(polygon) + 1):
        line.GetPointIds().SetId(i, i)
    cells = vtk.vtkCellArray()
    cells.InsertNextCell(line)
    data.SetLines(cells)
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(data)
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(0.45, 0.45, 0.45)
    actor.GetProperty().SetLineWidth(2.0)
    return actor


def render_frame_vtk(traj, k: int, png, style: Style = Style()) -> Path:
    """Draw frame `k` of an open `Trajectory` to `png` through VTK, offscreen, as `style`
    says (its camera and dpi are matplotlib's and left alone)."""
    import vtk

    from jpbf.io.surface import flags

    if not available():
        raise RuntimeError(unavailable_reason())
    frame = traj.frame(k)
    attrs = traj.attrs
    static, active = flags(traj, float(frame["time"]))
    x = frame["position"]
    dim = int(attrs["dim"])
    value, label = _values(frame, attrs, style.color)
    fluid, static = ~static & active, static & active
    limits = style.clim or colour_limits(value[fluid])
    lut = _lookup(limits)
    radius = 0.5 * float(attrs["spacing"])
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)
    if static.any():
        renderer.AddActor(_spheres(x[static], radius, opacity=0.3))
    for shape in shapes_at(attrs, float(frame["time"])):  # implicit bodies, grey
        if dim == 3:
            actor = _surface(*shape, color=(0.6, 0.6, 0.6))
            actor.GetProperty().SetOpacity(0.3)
            renderer.AddActor(actor)
        else:
            for polygon in shape:
                renderer.AddActor(_outline(polygon))
    if style.surface and dim == 3 and fluid.any():
        from jpbf.io.surface import reconstruct

        mesh = reconstruct(
            x[fluid], float(attrs["spacing"]), kernel_radius=float(attrs["kernel_radius"])
        ).mesh
        actor = _surface(mesh.vertices, mesh.faces, color=(0.2, 0.45, 0.9))
        actor.GetProperty().SetSpecular(0.4)
        renderer.AddActor(actor)
    elif fluid.any():
        renderer.AddActor(_spheres(x[fluid], radius, value[fluid], lut))
        renderer.AddViewProp(_bar(lut, label, limits))
    box = vtk.vtkOutlineSource()
    lo, hi = list(attrs["domain_min"]), list(attrs["domain_max"])
    box.SetBounds(lo[0], hi[0], lo[1], hi[1], *(lo[2], hi[2]) if dim == 3 else (0.0, 0.0))
    outline = vtk.vtkPolyDataMapper()
    outline.SetInputConnection(box.GetOutputPort())
    outline_actor = vtk.vtkActor()
    outline_actor.SetMapper(outline)
    outline_actor.GetProperty().SetColor(0.3, 0.3, 0.3)
    renderer.AddActor(outline_actor)
    text = vtk.vtkTextActor()
    text.SetInput(title_text(style.title, attrs, frame, k))
    text.GetTextProperty().SetColor(0, 0, 0)
    text.GetTextProperty().SetFontSize(24)
    text.SetPosition(10, 10)
    renderer.AddViewProp(text)
    camera = renderer.GetActiveCamera()
    if dim == 3:
        camera.SetViewUp(0, 1, 0)
        renderer.ResetCamera()
        camera.Azimuth(-35)
        camera.Elevation(22)
    renderer.ResetCamera()
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(*style.size)
    window.AddRenderer(renderer)
    window.Render()
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.Update()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    writer = vtk.vtkPNGWriter()
    writer.SetFileName(str(png))
    writer.SetInputConnection(grab.GetOutputPort())
    writer.Write()
    return png
