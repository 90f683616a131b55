"""A trajectory in the formats ParaView and Blender open as particles: `jpbf export`.

* `xdmf`: an XDMF file (`RUN.xmf`, beside `RUN.h5`) that points into the trajectory's own
  HDF5 datasets without copying them: a temporal collection of Polyvertex grids, one per
  frame with its time, and per particle the position, velocity and density, the static flag
  and one 0/1 field per group (those two from `RUN.flags.h5`, a byte per particle: HDF5
  booleans are enums, which XDMF readers do not read). ParaView opens it with its XDMF
  reader (VTK's `vtkXdmfReader`). Where `jpbf mesh` wrote surfaces (`RUN_mesh/`, or the
  folder given), they are a second temporal collection of Triangle grids, at their frames'
  times, with vertex normals: copied into `RUN.surfaces.h5` (XDMF reads HDF5, not PLY).
* `vtkhdf`: ParaView's VTKHDF temporal PolyData (`RUN.vtkhdf`, written with h5py): every
  frame's points with one vertex cell each, the same fields; the connectivity and the flags
  are stored once and shared by every step. VTK's `vtkHDFReader` (ParaView 5.12+).
* `ply`: one binary PLY point cloud per frame (`RUN_ply/frame_KKKKK.ply`: x, y, z, the
  velocity, the density and the static flag per vertex), for Blender's sequence loaders.

Output is written to a temporary name and moved into place when complete, so a failed
export leaves nothing half-done; an existing output is replaced only with `force`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from xml.sax.saxutils import quoteattr

import h5py
import numpy as np

from jpbf.io import Trajectory, TrajectoryError

FORMATS = ("xdmf", "vtkhdf", "ply")


class ExportError(ValueError):
    """Bad export input: an unknown format, or an output that exists (without `force`)."""


def default_output(path, format: str) -> Path:
    path = Path(path)
    if format == "xdmf":
        return path.with_suffix(".xmf")
    if format == "vtkhdf":
        return path.with_suffix(".vtkhdf")
    return path.with_name(path.stem + "_ply")


def export(path, format: str, out=None, force: bool = False, surfaces=None) -> Path:
    """Write trajectory `path` as `format` (see the module docstring) to `out` (default:
    beside it), with the surface meshes in folder `surfaces` (xdmf; default: `jpbf mesh`'s
    folder where it exists). Returns the path written."""
    from jpbf.io.surface import default_mesh_folder

    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}: choose from {', '.join(FORMATS)}")
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"no trajectory file '{path}'")
    if surfaces is not None and format != "xdmf":
        raise ExportError("surfaces are exported with --format xdmf")
    if surfaces is not None and not Path(surfaces).is_dir():
        raise ExportError(f"no surface folder '{surfaces}'")
    if surfaces is None and format == "xdmf" and default_mesh_folder(path).is_dir():
        surfaces = default_mesh_folder(path)
    out = Path(out) if out is not None else default_output(path, format)
    if out.exists() and not force:
        raise ExportError(f"'{out}' exists: pass --force to replace it")
    with Trajectory(path) as trajectory:
        if trajectory.n_frames == 0:
            raise TrajectoryError(f"'{path}' holds no complete frame")
        if format == "xdmf":
            meshes = surface_files(surfaces, trajectory.n_frames) if surfaces else {}
            flags = flags_path(out)
            _replace(flags, lambda tmp: write_flags(trajectory, tmp))
            written = None
            if meshes:
                target, counts = surfaces_path(out), {}
                _replace(target, lambda tmp: counts.update(write_surfaces(meshes, tmp)))
                written = (target, counts) if counts else None
            text = xdmf_text(trajectory, path, out, flags, written)
            _replace(out, lambda tmp: tmp.write_text(text))
        elif format == "vtkhdf":
            _replace(out, lambda tmp: write_vtkhdf(trajectory, tmp))
        else:
            _replace(out, lambda tmp: write_ply_frames(trajectory, tmp))
    return out


def _replace(out: Path, write) -> None:
    """Run `write(tmp)` on a temporary sibling of `out`, then move it into place."""
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        if out.is_dir():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


# ----------------------------------------------------------------------------- XDMF


def _h5_type(dataset) -> tuple[str, int]:
    kind = dataset.dtype
    if kind.kind == "f":
        return "Float", kind.itemsize
    if kind.kind in "iu":
        return ("UInt" if kind.kind == "u" else "Int"), kind.itemsize
    raise TrajectoryError(f"dataset {dataset.name} of type {kind} has no XDMF number type")


def _frame_slab(dataset, k: int, reference: str) -> str:
    """A DataItem for frame k of a [F, N, ...] dataset: a hyperslab into the HDF5 file."""
    shape = dataset.shape
    number, precision = _h5_type(dataset)
    rank = len(shape)
    start = [k] + [0] * (rank - 1)
    count = [1] + list(shape[1:])
    inner = " ".join(str(d) for d in shape[1:])
    return (
        f'<DataItem ItemType="HyperSlab" Dimensions="{inner}" Type="HyperSlab">'
        f'<DataItem Dimensions="3 {rank}" Format="XML">'
        f"{' '.join(map(str, start))} {' '.join(['1'] * rank)} {' '.join(map(str, count))}"
        "</DataItem>"
        f'<DataItem Dimensions="{" ".join(map(str, shape))}" NumberType="{number}" '
        f'Precision="{precision}" Format="HDF">{reference}:{dataset.name}</DataItem>'
        "</DataItem>"
    )


def flags_path(xmf: Path) -> Path:
    """The small HDF5 file beside an `.xmf` that holds the per-particle flags."""
    return xmf.with_name(xmf.stem + ".flags.h5")


def write_flags(trajectory: Trajectory, path: Path) -> None:
    """The static flag and each group's mask as int8 [N] datasets: HDF5 booleans are enums,
    which XDMF readers do not read; a byte per particle and group, not per frame."""
    with h5py.File(path, "w") as f:
        f.create_dataset("static", data=np.asarray(trajectory.static, np.int8))
        for name, mask in trajectory.groups.items():
            f.create_dataset(f"groups/{name}", data=np.asarray(mask, np.int8))


def surfaces_path(xmf: Path) -> Path:
    """The HDF5 file beside an `.xmf` that holds the surface meshes."""
    return xmf.with_name(xmf.stem + ".surfaces.h5")


def surface_files(folder, n_frames: int) -> dict[int, Path]:
    """The `frame_KKKKK.ply`/`.obj` meshes in `folder` (as `jpbf mesh` names them), by frame."""
    found: dict[int, Path] = {}
    for file in sorted(Path(folder).glob("frame_*")):
        stem, suffix = file.stem, file.suffix.lower()
        if suffix not in (".ply", ".obj") or not stem[6:].isdigit():
            continue
        k = int(stem[6:])
        if k in found:
            raise ExportError(
                f"two surfaces for frame {k} in '{folder}': {found[k].name}, {file.name}"
            )
        if k >= n_frames:
            raise ExportError(
                f"'{file}' is the surface of frame {k}; the trajectory holds {n_frames} frames"
            )
        found[k] = file
    if not found:
        raise ExportError(f"no frame_KKKKK.ply or .obj surface in '{folder}'")
    return found


def write_surfaces(meshes: dict[int, Path], path: Path) -> dict[int, tuple[int, int]]:
    """Each mesh's vertices, triangles and vertex normals into `path` (HDF5), by frame; their
    (vertex, triangle) counts. Meshes without triangles are left out."""
    import trimesh

    shapes = {}
    with h5py.File(path, "w") as f:
        for k, file in meshes.items():
            try:
                mesh = trimesh.load(file, process=False, force="mesh")
            except Exception as err:  # noqa: BLE001 - a broken file: one line naming it
                raise ExportError(f"cannot read the surface '{file}': {err}") from None
            if len(mesh.faces) == 0:
                continue
            group = f.create_group(f"frame_{k:05d}")
            group.create_dataset("vertices", data=np.asarray(mesh.vertices, np.float32))
            group.create_dataset("triangles", data=np.asarray(mesh.faces, np.int32))
            group.create_dataset("normals", data=np.asarray(mesh.vertex_normals, np.float32))
            shapes[k] = (len(mesh.vertices), len(mesh.faces))
    return shapes


def _surface_grids(times, surfaces, xmf: Path) -> list[str]:
    """The second temporal collection: frame k's surface at frame k's time."""
    target, shapes = surfaces
    reference = _reference(target, xmf)

    def item(k, name, rows, columns, number):
        return (
            f'<DataItem Dimensions="{rows} {columns}" NumberType="{number}" Precision="4" '
            f'Format="HDF">{reference}:/frame_{k:05d}/{name}</DataItem>'
        )

    lines = ['  <Grid Name="surface" GridType="Collection" CollectionType="Temporal">']
    for k, (n_vertices, n_triangles) in sorted(shapes.items()):
        lines += [
            f'   <Grid Name="surface {k}" GridType="Uniform">',
            f'    <Time Value="{float(times[k])!r}"/>',
            f'    <Topology TopologyType="Triangle" NumberOfElements="{n_triangles}">'
            f"{item(k, 'triangles', n_triangles, 3, 'Int')}</Topology>",
            f'    <Geometry GeometryType="XYZ">{item(k, "vertices", n_vertices, 3, "Float")}'
            "</Geometry>",
            '    <Attribute Name="normal" AttributeType="Vector" Center="Node">'
            f"{item(k, 'normals', n_vertices, 3, 'Float')}</Attribute>",
            "   </Grid>",
        ]
    return lines + ["  </Grid>"]


def _reference(target: Path, xmf: Path) -> str:
    return os.path.relpath(Path(target).resolve(), Path(xmf).resolve().parent)


def xdmf_text(trajectory: Trajectory, path: Path, xmf: Path, flags: Path, surfaces=None) -> str:
    """The XDMF 2 text for an open trajectory at `path`, written as `xmf`, its flags in
    `flags` (`write_flags`), and `surfaces` (the file and the shapes `write_surfaces` gave) as
    a second collection."""
    reference = _reference(path, xmf)
    frames = trajectory.frames
    n_frames = trajectory.n_frames
    position = frames["position"]
    n, dim = position.shape[1], position.shape[2]
    geometry = "XYZ" if dim == 3 else "XY"
    flag_reference = _reference(flags, xmf)
    flag_items = [("static", "/static")] + [
        (f"group {name}", f"/groups/{name}") for name in trajectory.groups
    ]
    lines = [
        '<?xml version="1.0" ?>',
        '<Xdmf Version="2.0">',
        " <Domain>",
        '  <Grid Name="particles" GridType="Collection" CollectionType="Temporal">',
    ]
    times = frames["time"][:n_frames]
    for k in range(n_frames):
        lines += [
            f'   <Grid Name="frame {k}" GridType="Uniform">',
            f'    <Time Value="{float(times[k])!r}"/>',
            f'    <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1"/>',
            f'    <Geometry GeometryType="{geometry}">'
            f"{_frame_slab(position, k, reference)}</Geometry>",
            '    <Attribute Name="velocity" AttributeType="Vector" Center="Node">'
            f"{_frame_slab(frames['velocity'], k, reference)}</Attribute>",
            '    <Attribute Name="density" AttributeType="Scalar" Center="Node">'
            f"{_frame_slab(frames['density'], k, reference)}</Attribute>",
        ]
        for name, dataset in flag_items:
            lines.append(
                f'    <Attribute Name={quoteattr(name)} AttributeType="Scalar" Center="Node">'
                f'<DataItem Dimensions="{n}" NumberType="Char" Precision="1" Format="HDF">'
                f"{flag_reference}:{dataset}</DataItem></Attribute>"
            )
        lines.append("   </Grid>")
    lines.append("  </Grid>")
    if surfaces:
        lines += _surface_grids(times, surfaces, xmf)
    lines += [" </Domain>", "</Xdmf>", ""]
    return "\n".join(lines)


class _Open:
    """What the XDMF writer reads of a trajectory, from a file a run holds open for writing
    (its complete frames only)."""

    def __init__(self, file: h5py.File):
        from jpbf.io import complete_frames

        self.frames = file["frames"]
        self.n_frames = complete_frames(file)
        self.static = file["particles/static"][()]
        stored = file["particles"].get("groups", {})
        self.groups = {name: stored[name][()] for name in stored}


class LiveXdmf:
    """The XDMF of a trajectory that a run is writing (`jpbf run --xdmf`): called with the
    run's open file after each block of frames, it rewrites `RUN.xmf` for the complete
    frames, so ParaView can follow the run (reload the file). The flags are written once
    per run."""

    def __init__(self, path):
        self.path = Path(path)
        self.xmf = default_output(self.path, "xdmf")
        self.flags = flags_path(self.xmf)
        self._flags_written = False

    def __call__(self, file: h5py.File) -> None:
        trajectory = _Open(file)
        if not self._flags_written:
            _replace(self.flags, lambda tmp: write_flags(trajectory, tmp))
            self._flags_written = True
        text = xdmf_text(trajectory, self.path, self.xmf, self.flags)
        _replace(self.xmf, lambda tmp: tmp.write_text(text))


# ----------------------------------------------------------------------------- VTKHDF


def write_vtkhdf(trajectory: Trajectory, path: Path) -> None:
    """The trajectory as a VTKHDF 2.2 temporal PolyData file: one part per step, points
    and point data per frame, vertex cells and flags stored once (every step's offsets 0)."""
    frames, n_frames = trajectory.frames, trajectory.n_frames
    n, dim = frames["position"].shape[1:]
    with h5py.File(path, "w") as f:
        root = f.create_group("VTKHDF")
        root.attrs["Version"] = np.array([2, 2], np.int64)
        root.attrs.create("Type", np.bytes_("PolyData"), dtype=h5py.string_dtype("ascii", 8))
        root.create_dataset("NumberOfPoints", data=np.full(n_frames, n, np.int64))
        points = root.create_dataset("Points", (n_frames * n, 3), np.float32)
        data = root.create_group("PointData")
        velocity = data.create_dataset("velocity", (n_frames * n, 3), np.float32)
        density = data.create_dataset("density", (n_frames * n,), np.float32)
        data.create_dataset("static", data=np.asarray(trajectory.static, np.int8))
        for name, mask in trajectory.groups.items():
            data.create_dataset(f"group {name}", data=np.asarray(mask, np.int8))
        pad = np.zeros((n, 3 - dim), np.float32)
        for k in range(n_frames):
            rows = slice(k * n, (k + 1) * n)
            points[rows] = np.concatenate([np.asarray(frames["position"][k], np.float32), pad], 1)
            velocity[rows] = np.concatenate([np.asarray(frames["velocity"][k], np.float32), pad], 1)
            density[rows] = frames["density"][k]
        for kind in ("Vertices", "Lines", "Polygons", "Strips"):
            cells = n if kind == "Vertices" else 0
            group = root.create_group(kind)
            group.create_dataset("NumberOfCells", data=np.full(n_frames, cells, np.int64))
            group.create_dataset("NumberOfConnectivityIds", data=np.full(n_frames, cells, np.int64))
            group.create_dataset("Offsets", data=np.arange(cells + 1, dtype=np.int64))
            group.create_dataset("Connectivity", data=np.arange(cells, dtype=np.int64))
        steps = root.create_group("Steps")
        steps.attrs["NSteps"] = np.int64(n_frames)
        steps.create_dataset("Values", data=np.asarray(frames["time"][:n_frames], np.float64))
        steps.create_dataset("PartOffsets", data=np.arange(n_frames, dtype=np.int64))
        steps.create_dataset("NumberOfParts", data=np.ones(n_frames, np.int64))
        steps.create_dataset("PointOffsets", data=np.arange(n_frames, dtype=np.int64) * n)
        steps.create_dataset("CellOffsets", data=np.zeros((n_frames, 4), np.int64))
        steps.create_dataset("ConnectivityIdOffsets", data=np.zeros((n_frames, 4), np.int64))
        offsets = steps.create_group("PointDataOffsets")
        per_frame = np.arange(n_frames, dtype=np.int64) * n
        offsets.create_dataset("velocity", data=per_frame)
        offsets.create_dataset("density", data=per_frame)
        for name in ["static"] + [f"group {g}" for g in trajectory.groups]:
            offsets.create_dataset(name, data=np.zeros(n_frames, np.int64))
        steps.create_group("CellDataOffsets")
        steps.create_group("FieldDataOffsets")


# ----------------------------------------------------------------------------- PLY


def write_ply_frames(trajectory: Trajectory, folder: Path) -> None:
    """One binary little-endian PLY point cloud per complete frame into `folder`."""
    folder.mkdir(parents=True)
    static = np.asarray(trajectory.static, np.uint8)
    for k in range(trajectory.n_frames):
        frame = trajectory.frame(k)
        position, velocity = frame["position"], frame["velocity"]
        n, dim = position.shape
        pad = np.zeros((n, 3 - dim), np.float32)
        vertex = np.empty(
            n,
            dtype=[(name, "<f4") for name in ("x", "y", "z", "vx", "vy", "vz", "density")]
            + [("static", "u1")],
        )
        xyz = np.concatenate([np.asarray(position, np.float32), pad], axis=1)
        uvw = np.concatenate([np.asarray(velocity, np.float32), pad], axis=1)
        for d, name in enumerate("xyz"):
            vertex[name] = xyz[:, d]
            vertex["v" + name] = uvw[:, d]
        vertex["density"] = frame["density"]
        vertex["static"] = static
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            f"comment jpbf frame {k}, step {int(frame['step'])}, t = {float(frame['time'])!r} s\n"
            f"element vertex {n}\n"
            + "".join(f"property float {name}\n" for name in ("x", "y", "z", "vx", "vy", "vz"))
            + "property float density\nproperty uchar static\nend_header\n"
        )
        with open(folder / f"frame_{k:05d}.ply", "wb") as f:
            f.write(header.encode("ascii"))
            f.write(vertex.tobytes())
