"""`jpbf export`: a trajectory as XDMF (pointing into its HDF5), VTKHDF and PLY frames, read
back with VTK's own readers (the `vtk` wheel) and trimesh; positions, fields and times equal
the trajectory's. Bad input is one error line and writes nothing."""

import os
import subprocess
import sys

import numpy as np
import pytest

import jpbf
from jpbf.io import export

# VTK's I/O modules only: the readers need no rendering libraries (a bare CI machine).
pytest.importorskip("vtkmodules")
from vtkmodules.util.numpy_support import vtk_to_numpy  # noqa: E402
from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline  # noqa: E402
from vtkmodules.vtkIOHDF import vtkHDFReader  # noqa: E402
from vtkmodules.vtkIOImage import vtkPNGReader  # noqa: E402
from vtkmodules.vtkIOXdmf2 import vtkXdmfReader  # noqa: E402

READERS = {"vtkXdmfReader": vtkXdmfReader, "vtkHDFReader": vtkHDFReader}


@pytest.fixture(scope="module", params=[2, 3])
def run(request, tmp_path_factory):
    dim = request.param
    name, spacing = ("dam_break_2d", 0.02) if dim == 2 else ("dam_break", 0.05)
    scene = jpbf.load(name, {"steps": 20, "output.save_every": 10, "particles.spacing": spacing})
    path = tmp_path_factory.mktemp(f"export{dim}") / "run.h5"
    jpbf.run(scene, path, progress=False)
    return dim, path


def _read_vtk(reader, path):
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    times = reader.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    for t in times:
        reader.UpdateTimeStep(t)
        out = reader.GetOutputDataObject(0)
        data = out.GetPointData()
        fields = {
            data.GetArrayName(i): vtk_to_numpy(data.GetArray(i))
            for i in range(data.GetNumberOfArrays())
        }
        yield t, vtk_to_numpy(out.GetPoints().GetData()), fields, out.GetNumberOfCells()


@pytest.mark.parametrize("format, reader", [("xdmf", "vtkXdmfReader"), ("vtkhdf", "vtkHDFReader")])
def test_vtk_reads_what_the_trajectory_holds(run, format, reader):
    dim, path = run
    out = export.export(path, format, force=True)
    with jpbf.Trajectory(path) as trajectory:
        read = list(_read_vtk(READERS[reader](), out))
        assert len(read) == trajectory.n_frames == 3
        groups = trajectory.groups
        for k, (t, points, fields, cells) in enumerate(read):
            frame = trajectory.frame(k)
            assert t == pytest.approx(float(frame["time"]), abs=1e-12)
            assert cells == len(points)  # one vertex cell per particle
            np.testing.assert_array_equal(points[:, :dim], frame["position"])
            assert np.all(points[:, dim:] == 0)
            np.testing.assert_array_equal(fields["velocity"][:, :dim], frame["velocity"])
            np.testing.assert_array_equal(fields["density"], frame["density"])
            np.testing.assert_array_equal(fields["static"].astype(bool), trajectory.static)
            for name, mask in groups.items():
                np.testing.assert_array_equal(fields[f"group {name}"].astype(bool), mask)
    if format == "xdmf":  # the positions are the trajectory's own datasets, not copies
        assert out.stat().st_size < 0.1 * path.stat().st_size


@pytest.mark.float32
def test_ply_frames_read_back_with_trimesh(run):
    trimesh = pytest.importorskip("trimesh")
    dim, path = run
    out = export.export(path, "ply", force=True)
    files = sorted(out.glob("frame_*.ply"))
    with jpbf.Trajectory(path) as trajectory:
        assert len(files) == trajectory.n_frames
        for k, file in enumerate(files):
            cloud = trimesh.load(file)
            frame = trajectory.frame(k)
            np.testing.assert_array_equal(
                cloud.vertices[:, :dim], frame["position"].astype(np.float32)
            )
            raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
            np.testing.assert_array_equal(raw["density"], frame["density"].astype(np.float32))
            np.testing.assert_array_equal(raw["static"].astype(bool), trajectory.static)


def test_xdmf_carries_the_surfaces_jpbf_mesh_wrote(run, tmp_path):
    """A second temporal grid: at a meshed frame's time, VTK reads that mesh's vertices and
    triangles beside the particles; at other times no surface."""
    trimesh = pytest.importorskip("trimesh")
    dim, original = run
    if dim == 2:
        pytest.skip("surfaces are 3D")
    path = tmp_path / "run.h5"
    path.write_bytes(original.read_bytes())
    from jpbf import cli

    assert cli.main(["mesh", str(path), "--frames", "0,2"]) == 0  # into run_mesh/
    out = export.export(path, "xdmf")
    reader = vtkXdmfReader()
    reader.SetFileName(str(out))
    reader.UpdateInformation()
    times = reader.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    with jpbf.Trajectory(path) as trajectory:
        assert len(times) == trajectory.n_frames == 3
        for k, t in enumerate(times):
            reader.UpdateTimeStep(t)
            blocks = reader.GetOutputDataObject(0)
            names = [blocks.GetMetaData(b).Get(blocks.NAME()) for b in range(2)]
            assert names == ["particles", "surface"]
            particles, surface = blocks.GetBlock(0), blocks.GetBlock(1)
            points = vtk_to_numpy(particles.GetPoints().GetData())
            np.testing.assert_array_equal(points, trajectory.frame(k)["position"])
            if k == 1:
                assert surface is None
                continue
            mesh = trimesh.load(path.parent / "run_mesh" / f"frame_{k:05d}.ply", process=False)
            vertices = vtk_to_numpy(surface.GetPoints().GetData())
            np.testing.assert_allclose(vertices, mesh.vertices, rtol=0, atol=1e-6)
            cells = vtk_to_numpy(surface.GetCells().GetConnectivityArray()).reshape(-1, 3)
            np.testing.assert_array_equal(cells, mesh.faces)
            kinds = {surface.GetCellType(i) for i in range(surface.GetNumberOfCells())}
            assert kinds == {5}  # VTK_TRIANGLE
    # A surface for a frame the trajectory does not hold: one line, nothing replaced.
    (path.parent / "run_mesh" / "frame_00007.ply").write_bytes(b"")
    before = out.read_text()
    with pytest.raises(export.ExportError, match="frame 7; the trajectory holds 3"):
        export.export(path, "xdmf", force=True)
    assert out.read_text() == before
    with pytest.raises(export.ExportError, match="with --format xdmf"):
        export.export(path, "ply", surfaces=path.parent / "run_mesh")


# The command's answers to bad input do not depend on the dimension: 3D in make test-slow.
@pytest.mark.parametrize("run", [2, pytest.param(3, marks=pytest.mark.slow)], indirect=True)
def test_bad_input_is_one_line_and_writes_nothing(run, tmp_path):
    _, path = run
    cli = [sys.executable, "-m", "jpbf.cli", "export"]
    cases = [
        ([str(tmp_path / "missing.h5"), "--format", "xdmf"], "no trajectory file"),
        ([str(path), "--format", "vtu", "--out", str(tmp_path / "x.vtu")], "unknown export format"),
    ]
    existing = tmp_path / "taken.xmf"
    existing.write_text("mine")
    cases.append(([str(path), "--format", "xdmf", "--out", str(existing)], "pass --force"))
    for args, message in cases:
        done = subprocess.run(cli + args, capture_output=True, text=True)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], done.stderr
    assert existing.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.xmf"]


def test_a_run_keeps_its_xdmf_up_to_date(tmp_path, monkeypatch):
    """`jpbf run --xdmf`: the .xmf is rewritten after every block of frames written (here
    every frame, with no wait), holds each time the frames then complete, and at the end
    reads like an export of the finished file."""
    from jpbf import io
    from jpbf.simulate import runner

    seen = []
    original = export.LiveXdmf.__call__

    def spy(self, file):
        original(self, file)
        reader = vtkXdmfReader()
        reader.SetFileName(str(self.xmf))
        reader.UpdateInformation()
        steps = reader.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
        seen.append((io.complete_frames(file), len(steps or ()) if steps else 1))

    monkeypatch.setattr(export.LiveXdmf, "__call__", spy)
    monkeypatch.setattr(io.TrajectoryWriter, "__init__", _no_wait(io.TrajectoryWriter.__init__))
    scene = jpbf.load(
        "dam_break_2d", {"steps": 30, "output.save_every": 10, "particles.spacing": 0.02}
    )
    path = tmp_path / "run.h5"
    runner.run(scene, path, progress=False, xdmf=True)
    assert [frames for frames, _ in seen][-1] == 4 and len(seen) >= 4
    assert all(read == frames for frames, read in seen)  # every version read whole
    live = (tmp_path / "run.xmf").read_text()
    assert live == export.xdmf_text(
        jpbf.Trajectory(path), path, tmp_path / "run.xmf", tmp_path / "run.flags.h5"
    )


def _no_wait(init):
    def patched(self, file, flush_seconds=1.0, flush_bytes=64 << 20):
        init(self, file, 0.0, flush_bytes)

    return patched


def test_the_vtk_engine_renders_offscreen(run, tmp_path):
    """`jpbf render --engine vtk` (where VTK renders without a display): a PNG of the asked
    size with the particles in it (not one colour), static and fluid drawn."""
    from jpbf.viz import render_vtk

    if not render_vtk.available():
        pytest.skip(render_vtk.unavailable_reason())
    dim, path = run
    png = tmp_path / "frame.png"

    def render(*args):
        command = [sys.executable, "-m", "jpbf.cli", "render", str(path), "--engine", "vtk"]
        # As a user's shell has it: no window class chosen (this process's probe may have).
        env = {k: v for k, v in os.environ.items() if k != "VTK_DEFAULT_OPENGL_WINDOW"}
        return subprocess.run(command + list(args), capture_output=True, text=True, env=env)

    done = render("--size", "320x200", "--png", str(png))
    assert done.returncode == 0, done.stderr
    if not os.environ.get("DISPLAY"):  # no display: no warning about one (EGL asked first)
        assert "X server" not in done.stderr, done.stderr
    reader = vtkPNGReader()
    reader.SetFileName(str(png))
    reader.Update()
    image = reader.GetOutput()
    assert image.GetDimensions()[:2] == (320, 200)
    pixels = vtk_to_numpy(image.GetPointData().GetScalars())
    assert len(np.unique(pixels[:, :3], axis=0)) > 20  # shaded particles, not a blank frame
    video = render("--mp4", str(tmp_path / "v.mp4"))
    assert video.returncode == 2 and "--engine matplotlib" in video.stderr


def test_the_vtk_engine_colours_by_viridis_with_round_labels():
    """The VTK engine's colour table is matplotlib's viridis, end to end, and the colour bar
    is labelled at round numbers inside the limits (not 3.17, 2.38, …)."""
    from matplotlib import colormaps

    from jpbf.viz import render_vtk

    if not render_vtk.available():
        pytest.skip(render_vtk.unavailable_reason())
    lut = render_vtk._lookup((0.0, 3.17))
    viridis = colormaps["viridis"]
    for value in (0.0, 1.0, 2.5, 3.17):
        rgb = [0.0, 0.0, 0.0]
        lut.GetColor(value, rgb)
        np.testing.assert_allclose(rgb, viridis(value / 3.17)[:3], atol=1.5 / 255)
    ticks = render_vtk.bar_ticks((0.0, 3.17))
    assert len(ticks) >= 3 and ticks.min() >= 0.0 and ticks.max() <= 3.17
    np.testing.assert_allclose(ticks * 2, np.round(ticks * 2))  # halves or whole numbers
