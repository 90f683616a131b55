"""Fluid surfaces from particles: a smooth field on a grid, then marching cubes (scikit-image).

Two fields, both of the fluid particles only (static ones are walls, not water):

* `"sph"` (the default): the SPH colour field c(x) = Σ_j V_j W_poly6(x − x_j, h) with each
  particle's own volume V_j = 1/Σ_k W_jk (`particle_volumes`, as splashsurf weighs its
  particles by m_j/ρ_j): 1/S inside fluid at rest (S the rest lattice's kernel sum), so c = 1
  there and falls to 0 over one kernel radius outside, and larger where the fluid is thin or
  sparse, so a pool one or two particles deep still reads c ≈ 1 and closes (with 1/S for
  every particle it tore open); the surface is c = 1/2, about half a spacing beyond the outer
  particle centres (a lattice block of n³ particles gives a box of about (n·spacing)³).
* `"distance"`: the seed's field, distance to the nearest particle minus a particle radius
  (0.75 spacing by default) from a k-d tree (scipy); the surface is the union of balls, bumpy
  at the particle scale, and cheap.

The grid extends a kernel radius beyond the particles, so the field is 0 (resp. positive
distance) on its border and every surface comes out closed (watertight) unless the fluid
touches the grid's edge, which it cannot.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

METHODS = ("sph", "distance")


@dataclasses.dataclass(frozen=True)
class Surface:
    """A reconstructed surface: the trimesh mesh and what it cost."""

    mesh: "trimesh.Trimesh"
    seconds: float
    grid_shape: tuple


def _grid(points, margin, cell):
    lo = points.min(axis=0) - margin
    hi = points.max(axis=0) + margin
    shape = tuple(int(s) for s in np.ceil((hi - lo) / cell).astype(int) + 1)
    return lo, shape


def particle_volumes(points, h):
    """Each particle's volume 1 / Σ_k W(x_j − x_k) (its own number density's inverse, self
    included), as splashsurf weighs its particles: 1/S inside fluid at rest, larger where
    the fluid is thin or sparse, so that a sheet a particle or two thick still reads c ≈ 1."""
    from scipy.spatial import cKDTree

    from jpbf.physics import kernels

    pairs = cKDTree(points).sparse_distance_matrix(cKDTree(points), h, output_type="coo_matrix")
    r2 = pairs.data**2
    w = kernels.poly6_constant(3, h) * (h * h - r2) ** 3
    density = np.bincount(pairs.row, weights=w, minlength=len(points))
    density += kernels.poly6_constant(3, h) * h**6  # self (distance 0 is not stored)
    return 1.0 / density


def colour_field(points, spacing, kernel_radius=None, cell=None, volumes="particles"):
    """SPH colour field on a grid: (field [nx, ny, nz], origin [3], cell). `volumes`:
    "particles" (`particle_volumes`, the default) or "lattice" (1/S for every particle)."""
    from jpbf.physics import kernels
    from jpbf.physics.state import lattice_constants

    h = float(kernel_radius or 2.0 * spacing)
    cell = float(cell or 0.5 * spacing)
    if volumes == "particles":
        volume = particle_volumes(points, h)
    else:
        volume = np.full(len(points), 1.0 / lattice_constants(3, float(spacing), h).kernel_sum)
    origin, shape = _grid(points, h + 2 * cell, cell)
    field = np.zeros(int(np.prod(shape)))
    reach = int(np.ceil(h / cell))
    offsets = np.stack(np.meshgrid(*[np.arange(-reach, reach + 2)] * 3, indexing="ij"), -1).reshape(
        -1, 3
    )
    # Only nodes that can be within h of a particle somewhere in its cell.
    offsets = offsets[np.linalg.norm(np.maximum(np.abs(offsets - 0.5) - 0.5, 0), axis=1) * cell < h]
    base = np.floor((points - origin) / cell).astype(int)
    constant = kernels.poly6_constant(3, h)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    # Splat each particle onto the grid nodes within h, a block of particles at a time.
    for start in range(0, len(points), 4096):
        b = base[start : start + 4096]
        nodes = b[:, None, :] + offsets[None]  # [m, O, 3]
        rel = (
            (b - (points[start : start + 4096] - origin) / cell)[:, None, :] + offsets[None]
        ).astype(np.float32)
        r2 = np.einsum("mok,mok->mo", rel, rel) * np.float32(cell * cell)
        inside = r2 < h * h
        share = np.broadcast_to(volume[start : start + 4096, None], inside.shape)[inside]
        weights = constant * (h * h - r2[inside]) ** 3 * share
        flat = nodes[inside] @ strides
        field += np.bincount(flat, weights=weights, minlength=field.size)
    return field.reshape(shape), origin, cell


def distance_field(points, spacing, radius=None, cell=None):
    """(particle radius − distance to the nearest particle) on a grid, positive inside."""
    from scipy.spatial import cKDTree

    radius = float(radius or 0.75 * spacing)
    cell = float(cell or 0.5 * spacing)
    origin, shape = _grid(points, radius + 3 * cell, cell)
    axes = [origin[d] + cell * np.arange(shape[d]) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    distance, _ = cKDTree(points).query(grid, distance_upper_bound=radius + 2 * cell)
    distance = np.minimum(distance, radius + 2 * cell)
    return (radius - distance).reshape(shape), origin, cell


def reconstruct(points, spacing, method: str = "sph", kernel_radius=None, cell=None) -> Surface:
    """The surface of a set of fluid particle positions [N, 3] (see the module docstring)."""
    import time

    import trimesh
    from skimage.measure import marching_cubes

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError("surfaces need 3D positions")
    t0 = time.perf_counter()
    if len(points) == 0:
        return Surface(trimesh.Trimesh(), 0.0, (0, 0, 0))
    if method == "sph":
        field, origin, cell = colour_field(points, spacing, kernel_radius, cell)
        level = 0.5
    else:
        field, origin, cell = distance_field(points, spacing, cell=cell)
        level = 0.0
    if not (field.min() < level < field.max()):
        return Surface(trimesh.Trimesh(), time.perf_counter() - t0, field.shape)
    vertices, faces, _, _ = marching_cubes(field, level, spacing=(cell, cell, cell))
    mesh = trimesh.Trimesh(vertices + origin, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return Surface(mesh, time.perf_counter() - t0, field.shape)


def fluid_positions(traj, k: int):
    """The fluid particles' positions of frame k of an open Trajectory (events applied:
    unlocked particles count as fluid, disabled ones are left out)."""
    frame = traj.frame(k)
    static, active = flags(traj, float(frame["time"]))
    return frame["position"][~static & active]


def flags(traj, time: float):
    """(static, active) of a trajectory's particles at `time`, from its scene's events."""
    from jpbf import scene as scene_mod
    from jpbf.physics import events as ev

    static = traj.static
    try:
        data = scene_mod.parse(traj.attrs["scene"])
    except Exception:  # noqa: BLE001 - an old or odd file: no events
        data = {}
    scene_events = data.get("events") or []
    if not scene_events:
        return static, np.ones_like(static)
    groups = {
        name: traj.file["particles/groups"][name][()] for name in traj.file["particles/groups"]
    }
    return ev.static_at(static, groups, scene_events, time, float(traj.attrs["dt"]))


def parse_frames(spec: str | None, n_frames: int) -> list[int]:
    """Frame indices from `all`, `K`, `A,B,C` or a slice `START:STOP[:STEP]` (negative from the
    end)."""
    if spec in (None, "", "all"):
        return list(range(n_frames))
    try:
        if ":" in spec:
            parts = [int(p) if p else None for p in spec.split(":")]
            return list(range(n_frames))[slice(*parts)]
        picked = [int(p) for p in spec.split(",")]
    except ValueError:
        raise ValueError(
            f"--frames expects all, K, A,B,C or START:STOP[:STEP], got '{spec}'"
        ) from None
    for k in picked:
        if not -n_frames <= k < n_frames:
            raise ValueError(f"frame {k} out of range: the trajectory has {n_frames} frames")
    return [k % n_frames for k in picked]


def default_mesh_folder(path) -> Path:
    """Where `jpbf mesh RUN.h5` writes its meshes without --out: `RUN_mesh/` beside it (and
    where `jpbf export --format xdmf` looks for them)."""
    path = Path(path)
    return path.with_name(path.stem + "_mesh")


def write_meshes(
    path,
    out_dir,
    frames: str | None = None,
    method: str = "sph",
    fmt: str = "ply",
    force: bool = False,
    report=None,
) -> list[Path]:
    """`jpbf mesh`: a surface file per chosen frame of a trajectory, in `out_dir`."""
    from jpbf.io import Trajectory, TrajectoryError

    if fmt not in ("ply", "obj"):
        raise ValueError(f"format must be ply or obj, got {fmt!r}")
    out_dir = Path(out_dir)
    written = []
    with Trajectory(path) as traj:
        if int(traj.attrs["dim"]) != 3:
            raise TrajectoryError(
                f"'{path}' is a {traj.attrs['dim']}D trajectory; surfaces need 3D"
            )
        spacing = float(traj.attrs["spacing"])
        h = float(traj.attrs["kernel_radius"])
        picked = parse_frames(frames, traj.n_frames)
        targets = [out_dir / f"frame_{k:05d}.{fmt}" for k in picked]
        existing = [t for t in targets if t.exists()]
        if existing and not force:
            raise FileExistsError(f"'{existing[0]}' exists; pass --force to overwrite it")
        out_dir.mkdir(parents=True, exist_ok=True)
        for k, target in zip(picked, targets):
            surface = reconstruct(fluid_positions(traj, k), spacing, method, kernel_radius=h)
            tmp = target.with_name(target.name + ".tmp")
            surface.mesh.export(tmp, file_type=fmt)
            tmp.replace(target)
            written.append(target)
            if report:
                report(k, target, surface)
    return written
