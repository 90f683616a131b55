"""Meshes to particles (trimesh): containers and obstacles as shells of static particles,
fluid as the filled inside, all on the scene's lattice.

Inside tests use the generalised winding number (Jacobson et al. 2013, *Robust Inside-Outside
Segmentation using Generalized Winding Numbers*): w(p) = Σ_triangles Ω(p)/4π, with each
triangle's solid angle Ω from van Oosterom & Strackee (1983). A closed mesh gives exactly 1
inside and 0 outside; a mesh with holes (a scanned bunny's open base, a low-poly rabbit with
cracks) gives a field that still jumps from ≈ 1 to ≈ 0 across the surface and varies
smoothly across the holes, so `w > 1/2` closes them the way a person would. It was chosen
over voxelising and filling because a flood fill leaks through any hole wider than a voxel
(the bunny's base has several), and over ray parity, which is wrong wherever a ray passes a
hole. A mesh whose winding number is below 1/2 everywhere (an open sheet) has no inside and
is refused with a one-line `SceneError`.

Cost: the winding number is O(points × triangles), so it is evaluated exactly only within a
band of the surface (where the answer changes); the lattice points farther away are split
into connected regions and each region is labelled by a sample of its points, falling back to
every point of a region whose samples disagree (a region that reaches through a hole).

Roles (each a set of lattice points, the lattice x = origin + spacing·(i + 1/2)):
  fluid      the lattice points inside (w > 1/2).
  container  the points outside within `thickness` of an inside point: a closed shell around
             the inside, holes included, so fluid put inside cannot leak.
  obstacle   the points inside within `thickness` of an outside point (a solid's skin).
`thickness` defaults to the kernel radius, so a fluid particle next to the shell sees static
particles over its whole support (no density hole, no gap to leak through).

Transforms: points are scaled (uniformly), then rotated by Euler angles in degrees about the
fixed x, then y, then z axes (extrinsic "xyz": R = Rz·Ry·Rx), then translated.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jpbf.errors import GeometryError

if TYPE_CHECKING:
    import trimesh


def packaged_meshes() -> list[str]:
    """File names of the meshes shipped with jpbf (usable as `file` in a scene)."""
    return sorted(
        p.name
        for p in resources.files("jpbf").joinpath("data", "meshes").iterdir()
        if p.name.rsplit(".", 1)[-1].lower() in ("obj", "ply", "stl", "off")
    )


def resolve_path(file: str, base_dir: str | Path | None) -> Path:
    """A scene's mesh `file`: relative to the scene file's folder, else a packaged mesh."""
    path = Path(file)
    candidates = [path] if path.is_absolute() else []
    if not path.is_absolute() and base_dir is not None:
        candidates.append(Path(base_dir) / path)
    if not path.is_absolute():
        candidates.append(Path(str(resources.files("jpbf").joinpath("data", "meshes", file))))
        candidates.append(path)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise GeometryError(
        f"mesh file '{file}' not found (relative to the scene file, or one of "
        f"the packaged meshes: {', '.join(packaged_meshes())})"
    )


def transform_matrix(
    scale=1.0, rotation=(0.0, 0.0, 0.0), translation=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """4×4 matrix: uniform scale, then extrinsic x-y-z Euler rotation (degrees), then
    translation."""
    ax, ay, az = np.radians(np.asarray(rotation, float))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    matrix = np.eye(4)
    matrix[:3, :3] = rz @ ry @ rx * float(scale)
    matrix[:3, 3] = np.asarray(translation, float)
    return matrix


def load_meshes(path, matrix=None, object_name: str = "") -> list[tuple[str, "trimesh.Trimesh"]]:
    """The triangle meshes of a file as (object name, mesh), transformed by `matrix`.

    An OBJ with several objects (or any file trimesh loads as a scene) gives one entry per
    object, with the scene graph's transforms applied; `object_name` keeps only that one.
    """
    import trimesh

    meshes = []
    try:
        if str(path).lower().endswith(".obj"):
            meshes = _obj_objects(path)
        else:
            loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as err:  # noqa: BLE001 - trimesh raises many kinds
        raise GeometryError(
            f"cannot read mesh '{path}': "
            f"{str(err).splitlines()[0] if str(err) else err.__class__.__name__}"
        ) from None
    for node in [] if meshes else loaded.graph.nodes_geometry:
        transform, geometry_name = loaded.graph[node]
        geometry = loaded.geometry[geometry_name]
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        mesh = geometry.copy()
        mesh.apply_transform(transform)
        meshes.append((str(geometry_name), mesh))
    if object_name:
        names = [name for name, _ in meshes]
        meshes = [(name, mesh) for name, mesh in meshes if name == object_name]
        if not meshes:
            raise GeometryError(
                f"mesh '{path}' has no object '{object_name}' (it has: {', '.join(names)})"
            )
    if not meshes:
        raise GeometryError(f"mesh '{path}' holds no triangles")
    if matrix is not None:
        for _, mesh in meshes:
            mesh.apply_transform(matrix)
    return meshes


def _obj_objects(path) -> list:
    """The `o` objects of an OBJ file as (name, Trimesh), in file order (trimesh's own loader
    merges objects or renames them by material). Polygons are fanned into triangles."""
    import trimesh

    vertices, objects, name, faces = [], [], "", []

    def close():
        if faces:
            objects.append((name or f"object{len(objects)}", list(faces)))

    for line in Path(path).read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            vertices.append([float(x) for x in parts[1:4]])
        elif parts[0] == "o":
            close()
            name, faces = " ".join(parts[1:]), []
        elif parts[0] == "f":
            index = [int(p.split("/")[0]) for p in parts[1:]]
            index = [i - 1 if i > 0 else len(vertices) + i for i in index]
            faces += [(index[0], index[k], index[k + 1]) for k in range(1, len(index) - 1)]
    close()
    vertices = np.asarray(vertices, float)
    out = []
    for object_name, object_faces in objects:
        f = np.asarray(object_faces, int)
        used, inverse = np.unique(f, return_inverse=True)
        out.append(
            (object_name, trimesh.Trimesh(vertices[used], inverse.reshape(f.shape), process=False))
        )
    return out


def merged(meshes) -> "trimesh.Trimesh":
    import trimesh

    return meshes[0][1] if len(meshes) == 1 else trimesh.util.concatenate([m for _, m in meshes])


# ----------------------------------------------------------------------------- winding numbers


def winding_number(triangles: np.ndarray, points: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Generalised winding number of [M, 3] points w.r.t. [T, 3, 3] triangles.

    w = Σ Ω/(4π), Ω = 2 atan2(a·(b×c), |a||b||c| + (a·b)|c| + (b·c)|a| + (c·a)|b|) with a, b, c
    the triangle's corners relative to the point (van Oosterom & Strackee 1983). Evaluated in
    float32 with a jitted JAX kernel, `chunk` points at a time (≈ 3 ns per point-triangle pair
    here, against 230 ns in NumPy); float32 decides w > 1/2 reliably except within about 1e-6
    of the surface, and lattice points are never that close.
    """
    triangles = np.asarray(triangles, np.float64)
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return np.zeros(0)
    # Centre on the mesh so float32 keeps its digits for the relative coordinates.
    centre = triangles.reshape(-1, 3).mean(axis=0)
    tri = (triangles - centre).astype(np.float32)
    pts = (points - centre).astype(np.float32)
    # Shapes rounded up to powers of two, so the jitted kernel compiles a few times only;
    # padding triangles are degenerate (three equal corners: solid angle 0).
    size = 1 << max(5, int(np.ceil(np.log2(max(len(tri), 1)))))
    tri = np.concatenate([tri, np.zeros((size - len(tri), 3, 3), np.float32)])
    chunk = min(chunk, 1 << max(4, int(np.ceil(np.log2(len(pts))))))
    padded = -(-len(pts) // chunk) * chunk
    pts = np.concatenate([pts, np.zeros((padded - len(pts), 3), np.float32)])
    kernel = _winding_kernel()
    out = [np.asarray(kernel(tri, pts[s : s + chunk])) for s in range(0, padded, chunk)]
    return np.concatenate(out)[: len(points)].astype(np.float64)


_KERNEL = None


def _winding_kernel():
    global _KERNEL
    if _KERNEL is None:
        import jax
        import jax.numpy as jnp

        def kernel(tri, pts):
            rel = tri[None] - pts[:, None, None, :]  # [m, T, 3, 3]
            a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
            norm = lambda v: jnp.sqrt(jnp.sum(v * v, axis=-1))  # noqa: E731
            dot = lambda u, v: jnp.sum(u * v, axis=-1)  # noqa: E731
            la, lb, lc = norm(a), norm(b), norm(c)
            det = dot(a, jnp.cross(b, c))
            denominator = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
            return jnp.sum(jnp.arctan2(det, denominator), axis=1) / (2 * jnp.pi)

        _KERNEL = jax.jit(kernel)
    return _KERNEL


def fast_winding_number(
    triangles: np.ndarray, points: np.ndarray, cell: float, reach: int = 2
) -> np.ndarray:
    """The winding number with far triangles lumped into dipoles (Barnes–Hut, one level).

    Triangles are binned into cubic cells of side `cell`. For points in one cell, triangles
    in cells up to `reach` cells away are summed exactly; each farther cell contributes the
    solid angle of its vector area A = Σ a_t n_t seen from its area centroid c,
    Ω ≈ A·(c − p)/|c − p|³ (the far-field term of a small patch; error ∝ (size/distance)²,
    measured below 0.01 in w on the bunny with reach 2). Same result as `winding_number` to
    that accuracy at a fraction of its cost on big meshes.
    """
    triangles = np.asarray(triangles, np.float64)
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return np.zeros(0)
    centroid = triangles.mean(axis=1)
    lo = np.minimum(centroid.min(axis=0), points.min(axis=0)) - 1e-9
    tri_cell = np.floor((centroid - lo) / cell).astype(int)
    pt_cell = np.floor((points - lo) / cell).astype(int)
    vector_area = 0.5 * np.cross(
        triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    )
    area = np.linalg.norm(vector_area, axis=1)
    cells, tri_of = np.unique(tri_cell, axis=0, return_inverse=True)
    tri_of = tri_of.reshape(-1)
    moment = np.zeros((len(cells), 3))
    np.add.at(moment, tri_of, vector_area)
    weight = np.zeros(len(cells))
    np.add.at(weight, tri_of, area)
    centre = np.zeros((len(cells), 3))
    np.add.at(centre, tri_of, centroid * area[:, None])
    centre /= np.maximum(weight, 1e-300)[:, None]
    out = np.zeros(len(points))
    groups, pt_of = np.unique(pt_cell, axis=0, return_inverse=True)
    pt_of = pt_of.reshape(-1)
    for g, key in enumerate(groups):
        members = np.nonzero(pt_of == g)[0]
        near_cells = np.all(np.abs(cells - key) <= reach, axis=1)
        near_tris = near_cells[tri_of]
        w = winding_number(triangles[near_tris], points[members]) if near_tris.any() else 0.0
        far = ~near_cells
        d = centre[far][None] - points[members][:, None]  # [m, C, 3]
        r3 = np.sum(d * d, axis=-1) ** 1.5
        out[members] = w + np.sum(np.einsum("mck,ck->mc", d, moment[far]) / r3, axis=1) / (
            4 * np.pi
        )
    return out


@dataclasses.dataclass(frozen=True)
class LatticeGrid:
    """Lattice points origin + spacing·(index + 1/2) covering a box, as a 3D index grid."""

    origin: np.ndarray  # [3]
    spacing: float
    start: np.ndarray  # [3] int, index of grid cell (0, 0, 0)
    shape: tuple

    @classmethod
    def covering(cls, lo, hi, origin, spacing) -> "LatticeGrid":
        origin = np.asarray(origin, float)
        start = np.floor((np.asarray(lo) - origin) / spacing - 0.5).astype(int)
        stop = np.ceil((np.asarray(hi) - origin) / spacing - 0.5).astype(int) + 1
        return cls(origin, float(spacing), start, tuple(int(s) for s in stop - start))

    def points(self, mask=None) -> np.ndarray:
        index = np.argwhere(mask) if mask is not None else np.indices(self.shape).reshape(3, -1).T
        return self.origin + self.spacing * (index + self.start + 0.5)


def inside_grid(
    mesh, grid: LatticeGrid, band: float | None = None, samples: int = 8, seed: int = 0
) -> np.ndarray:
    """[grid.shape] bool: lattice points with winding number > 1/2 (see the module docstring).

    Three kinds of points, cheapest first:
      * within `band` of the surface, where the closest point lies inside a triangle and the
        point sits squarely in front of or behind it (|cos| > 0.5 between the offset and the
        face normal): the side of that face decides, as the winding number's jump across a
        face does;
      * other points within `band` (near edges, corners and the rims of holes): the winding
        number, exactly;
      * points farther away: connected regions; one whose bordering band points all have
        one label takes it (checked at `samples` points), one bordered by both (a region
        reaching through a hole, where w crosses 1/2 away from any face) is decided by
        `_region_winding`.

    The face-side rule assumes one surface locally: a file's objects are tested one by one
    (`mesh_particles` unites their insides), so overlapping objects do not confuse it.
    """
    import trimesh
    from scipy import ndimage
    from scipy.spatial import cKDTree

    spacing = grid.spacing
    band = 1.5 * spacing if band is None else band
    triangles = mesh.vertices[mesh.faces]
    normals = mesh.face_normals
    points = grid.points()
    # Nearest face from a dense sample of the surface, then the exact closest point on it.
    count = int(np.clip(mesh.area / (0.25 * spacing) ** 2, 1000, 2_000_000))
    surface, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    distance, nearest = cKDTree(surface).query(points, distance_upper_bound=band)
    near = distance < band
    winding = np.full(len(points), np.nan)
    idx = np.nonzero(near)[0]
    faces = face[nearest[idx]]
    closest = trimesh.triangles.closest_point(triangles[faces], points[idx])
    offset = points[idx] - closest
    length = np.linalg.norm(offset, axis=1)
    cosine = np.einsum("ij,ij->i", offset, normals[faces]) / np.maximum(length, 1e-300)
    confident = (length > 1e-9 * spacing) & (np.abs(cosine) > 0.5)
    winding[idx[confident]] = np.where(cosine[confident] < 0, 1.0, 0.0)
    # The face-side rule holds where w jumps from 0 to 1 across a face: check it on a sample
    # (an open sheet, or a surface inside another, fails it) and trust it only if it holds.
    check = idx[confident][np.random.default_rng(seed).permutation(int(confident.sum()))[:256]]
    if len(check) and np.any(
        (winding_number(triangles, points[check]) > 0.5) != (winding[check] > 0.5)
    ):
        confident[:] = False
    unsure = idx[~confident]
    winding[unsure] = winding_number(triangles, points[unsure])
    labels, regions = ndimage.label(~near.reshape(grid.shape))
    flat_labels = labels.reshape(-1)
    order = np.argsort(flat_labels, kind="stable")
    bounds = np.searchsorted(flat_labels[order], np.arange(regions + 2))
    # A region's label, from the band points that border it: the level set w = 1/2 leaves
    # the band only through holes, and a region it crosses then borders band points of both
    # labels. Regions bordered by one label take it (checked at a few points); the rest are
    # decided point by point.
    band_inside = np.where(near.reshape(-1), winding > 0.5, False).reshape(grid.shape)
    near_grid = near.reshape(grid.shape)
    border_in = np.zeros(regions + 1, np.int64)
    border_out = np.zeros(regions + 1, np.int64)
    for axis in range(3):
        for shift in (1, -1):
            lab = np.roll(labels, shift, axis=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1
            lab[tuple(edge)] = 0  # no wrap-around
            pair = near_grid & (lab > 0)
            border_in += np.bincount(lab[pair & band_inside], minlength=regions + 1)
            border_out += np.bincount(lab[pair & ~band_inside], minlength=regions + 1)
    rng = np.random.default_rng(seed)
    for region in range(1, regions + 1):
        members = order[bounds[region] : bounds[region + 1]]
        probe = rng.choice(members, min(samples, len(members)), replace=False)
        w = winding_number(triangles, points[probe])
        # A few mislabelled band points (a face-side call at a sharp crease) must not send a
        # big region to the point-by-point path: a region through a hole borders both sides
        # over whole surfaces, so a minority under 10 % is taken as noise.
        minority = min(border_in[region], border_out[region])
        one_sided = minority <= 0.1 * (border_in[region] + border_out[region])
        if one_sided and (np.all(w > 0.5) or np.all(w <= 0.5)):
            winding[members] = w.mean()
        else:  # the region reaches through a hole: decide point by point
            winding[members] = _region_winding(triangles, points, members, grid.shape)
    return (winding > 0.5).reshape(grid.shape)


def _region_winding(triangles, points, members, shape):
    """Winding numbers of a region's points, away from the surface (where w is smooth): exact
    on the even sublattice, and for the other points taken from their even neighbours where
    those all lie on one side of 1/2 (exact where they do not)."""
    index = np.stack(np.unravel_index(members, shape), axis=1)
    even = np.all(index % 2 == 0, axis=1)
    field = np.full(shape, np.nan)
    field[tuple(index[even].T)] = winding_number(triangles, points[members[even]])
    odd = index[~even]
    low = np.full(len(odd), np.inf)
    high = np.full(len(odd), -np.inf)
    for corner in np.ndindex(2, 2, 2):
        neighbour = odd - (odd % 2) + 2 * np.asarray(corner) * (odd % 2)
        neighbour = np.minimum(neighbour, np.asarray(shape) - 1)
        values = field[tuple(neighbour.T)]
        ok = np.isfinite(values)
        low[ok] = np.minimum(low[ok], values[ok])
        high[ok] = np.maximum(high[ok], values[ok])
    settled = np.isfinite(low) & ((low > 0.5) | (high <= 0.5))
    out = np.empty(len(members))
    out[even] = field[tuple(index[even].T)]
    odd_values = np.where(low > 0.5, 1.0, 0.0)
    unsettled = ~settled
    if unsettled.any():
        odd_values[unsettled] = winding_number(triangles, points[members[~even][unsettled]])
    out[~even] = odd_values
    return out


# ----------------------------------------------------------------------------- particles


_INSIDE_CACHE: dict = {}


def mesh_particles(
    mesh,
    role: str,
    spacing: float,
    origin,
    thickness: float,
    clip_min=None,
    clip_max=None,
    label: str = "mesh",
) -> np.ndarray:
    """Lattice points [M, 3] (float64) for one mesh in one role (see the module docstring).

    `mesh` is a Trimesh or a list of them (a file's objects): their insides are united.
    `clip_min`/`clip_max` keep only points inside that box (e.g. fill a container half).
    """
    from scipy import ndimage

    if role not in ("fluid", "container", "obstacle"):
        raise GeometryError(f"role must be fluid, container or obstacle, got {role!r}")
    objects = [m for m in (mesh if isinstance(mesh, (list, tuple)) else [mesh]) if len(m.faces)]
    if not objects:
        raise GeometryError(f"{label} has no triangles")
    pad = thickness + 2.0 * spacing
    lo = np.min([m.bounds[0] for m in objects], axis=0) - pad
    hi = np.max([m.bounds[1] for m in objects], axis=0) + pad
    grid = LatticeGrid.covering(lo, hi, origin, spacing)
    inside = np.zeros(grid.shape, bool)
    for obj in objects:
        # The same mesh as container and as fluid (a filled bunny) is tested once.
        key = (
            hash(np.asarray(obj.vertices[obj.faces]).tobytes()),
            spacing,
            tuple(grid.start),
            grid.shape,
            tuple(np.asarray(origin, float)),
        )
        if key not in _INSIDE_CACHE:
            if len(_INSIDE_CACHE) > 32:
                _INSIDE_CACHE.clear()
            _INSIDE_CACHE[key] = inside_grid(obj, grid)
        inside |= _INSIDE_CACHE[key]
    if not inside.any():
        raise GeometryError(
            f"{label} has no inside on the lattice (winding number ≤ 1/2 at every point at "
            f"spacing {spacing}): an open sheet, inverted faces, or too small for the spacing"
        )
    if role == "fluid":
        keep = inside
    elif role == "container":
        # Outside points within `thickness` of an inside point.
        keep = ~inside & (
            ndimage.distance_transform_edt(~inside) * spacing <= thickness + 1e-9 * spacing
        )
    else:
        keep = inside & (
            ndimage.distance_transform_edt(inside) * spacing <= thickness + 1e-9 * spacing
        )
    points = grid.points(keep)
    if clip_min is not None:
        points = points[np.all(points >= np.asarray(clip_min), axis=1)]
    if clip_max is not None:
        points = points[np.all(points <= np.asarray(clip_max), axis=1)]
    return points


# ----------------------------------------------------------------------------- shapes


def bottle_profiles(
    height=0.6,
    radius=0.1,
    neck_radius=0.05,
    neck_length=0.15,
    wall=0.03,
    base=0.03,
    shoulder_height=0.09,
    segments=24,
):
    """(glass, cavity) profiles of a wine bottle in the (r, y) plane, y up from 0, in metres.

    The glass profile runs up the outside, over the lip and down the inside, so revolving
    it gives a closed solid wall `wall` thick (open at the neck); the cavity profile is the
    inside up to the shoulder, closed, for filling with wine. The defaults suit a lattice
    spacing of 0.01 m: the wall is three lattice layers (with two, wine pressed sideways
    against it leaked: 7 of 4368 particles in the pour), the neck 4 spacings wide inside.
    """
    shoulder = height - neck_length
    r_in, neck_in = radius - wall, neck_radius - wall
    if neck_in <= 0:
        raise GeometryError("the neck is narrower than the wall is thick")
    t = np.linspace(0.0, np.pi / 2, segments // 3 + 2)[1:-1]
    body_top = shoulder - shoulder_height

    def shoulder_curve(r_neck, r_body, angles):  # a quarter-ellipse from the body to the neck
        return [
            (r_neck + (r_body - r_neck) * np.cos(a), body_top + shoulder_height * np.sin(a))
            for a in angles
        ]

    outside = (
        [(radius, 0.0), (radius, body_top)]
        + shoulder_curve(neck_radius, radius, t)
        + [(neck_radius, shoulder), (neck_radius, height)]
    )
    inside_up = (
        [(r_in, base), (r_in, body_top)] + shoulder_curve(neck_in, r_in, t) + [(neck_in, shoulder)]
    )
    glass = np.array([(0.0, 0.0)] + outside + [(neck_in, height)] + inside_up[::-1] + [(0.0, base)])
    cavity = np.array([(0.0, base)] + inside_up + [(0.0, shoulder)])
    return glass, cavity


def revolve(profile: np.ndarray, sections: int = 48) -> "trimesh.Trimesh":
    """A solid of revolution about y from an (r, y) profile that starts and ends on the axis."""
    import trimesh

    mesh = trimesh.creation.revolve(np.asarray(profile, float), sections=sections)
    # trimesh revolves about its z axis: make that y (up in jpbf scenes).
    mesh.apply_transform(np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float))
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def write_wine_bottle(path) -> None:
    """Write the packaged `wine_bottle.obj`: objects `glass` (the wall, a closed solid) and
    `wine` (the inside up to the shoulder), both revolved from `bottle_profiles`.

    Made with `python -c "from jpbf.scene.meshes import write_wine_bottle as w; w('jpbf/data/meshes/wine_bottle.obj')"`.
    """  # noqa: E501 - a shell command to copy whole
    glass, cavity = bottle_profiles()
    lines, offset = (
        ["# jpbf wine bottle: revolved profiles (jpbf.scene.meshes.write_wine_bottle), metres"],
        1,
    )
    for name, profile in (("glass", glass), ("wine", cavity)):
        mesh = revolve(profile)
        lines.append(f"o {name}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in mesh.faces]
        offset += len(mesh.vertices)
    Path(path).write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- distance maps

_FIELD_CACHE: dict = {}
# Part of every cached field's key: raise it when the sampling changes.
FIELD_VERSION = 6


def field_cache_dir() -> Path:
    """Where sampled distance fields are kept between runs (`JPBF_CACHE`, default
    ~/.cache/jpbf/fields)."""
    import os

    root = os.environ.get("JPBF_CACHE") or Path.home() / ".cache" / "jpbf"
    return Path(root) / "fields"


def mesh_field(meshes, sheet: bool, cell: float, pad: float, label: str = "mesh"):
    """The signed distance to a mesh's triangles, sampled on a grid of node
    spacing `cell` over the mesh's bounds grown by `pad` (`jpbf.physics.bodies.SampledField`).

    libigl's `signed_distance` gives the distance and the closest points; the sign is the
    fast generalised winding number's (open and non-watertight meshes close as in
    `inside_grid`, `_close_holes`), or for a `sheet` the nearest face's pseudonormal (so it
    flips across the sheet itself). Cached by a hash of the triangles, the sign and the
    grid, in memory and on disk (`field_cache_dir`).
    """
    import trimesh

    from jpbf.physics.bodies import SampledField, field_digest

    objects = [
        m for m in (meshes if isinstance(meshes, (list, tuple)) else [meshes]) if len(m.faces)
    ]
    if not objects:
        raise GeometryError(f"{label} has no triangles")
    mesh = objects[0] if len(objects) == 1 else trimesh.util.concatenate(objects)
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    lo = vertices.min(axis=0) - pad
    shape = tuple(int(c) for c in np.ceil((vertices.max(axis=0) + pad - lo) / cell) + 1)
    digest = field_digest(FIELD_VERSION, vertices[faces], bool(sheet), float(cell), lo, shape)
    if digest in _FIELD_CACHE:
        return _FIELD_CACHE[digest]
    path = field_cache_dir() / f"{digest}.npy"
    values = _load_quietly(path, shape)
    if values is None:
        values = _sample_signed_distance(vertices, faces, lo, cell, shape, sheet)
        _save_quietly(path, values)
    flags = unsigned_cells(values, cell) if sheet else None
    field = SampledField(tuple(float(v) for v in lo), float(cell), values, digest, flags)
    if len(_FIELD_CACHE) > 16:
        _FIELD_CACHE.clear()
    _FIELD_CACHE[digest] = field
    return field


def density_field(
    field, role: str, thickness: float, spacing: float, h: float, domain=None, boxes=()
):
    """A mesh body's density map (`jpbf.physics.density_maps`) on its distance field's grid,
    as a `SampledField` of δ; cached beside the distance field. `domain` and `boxes`: what a
    body that does not move leaves to the walls and to static boxes (`density_distance`)."""
    from jpbf.physics import density_maps
    from jpbf.physics.bodies import SampledField, body_distance_values, field_digest

    domain = None if domain is None else tuple(tuple(map(float, c)) for c in domain)
    boxes = tuple(tuple(tuple(map(float, c)) for c in box) for box in boxes)
    digest = field_digest(
        "density",
        density_maps.MAP_VERSION,
        field.digest,
        role,
        float(thickness),
        float(spacing),
        float(h),
        *(() if domain is None and not boxes else (domain, boxes)),
    )
    if digest in _FIELD_CACHE:
        return _FIELD_CACHE[digest]
    path = field_cache_dir() / f"{digest}.npy"
    values = _load_quietly(path, field.shape)
    if values is None:
        distance = body_distance_values(field.values, role, thickness)
        values = density_maps.density_distance(
            distance, field.cell, field.values.ndim, spacing, h, field.origin, domain, boxes
        ).astype(np.float32)
        _save_quietly(path, values)
    density = SampledField(field.origin, field.cell, values, digest)
    _FIELD_CACHE[digest] = density
    return density


def _load_quietly(path: Path, shape: tuple) -> np.ndarray | None:
    """A cached grid of `shape`, or None where there is none (or it is unreadable)."""
    if not path.is_file():
        return None
    try:
        values = np.load(path)
    except (OSError, ValueError):
        return None
    return values if values.shape == shape else None


def _save_quietly(path: Path, values: np.ndarray) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(temporary, values)
        temporary.replace(path)
    except OSError:
        pass  # a read-only home: the field is rebuilt next time


def _sample_signed_distance(vertices, faces, lo, cell, shape, sheet: bool) -> np.ndarray:
    import igl

    axes = [lo[d] + cell * np.arange(shape[d]) for d in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sign_type = (
        igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL
        if sheet
        else igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    )
    signed, _, closest, *_ = igl.signed_distance(points, vertices, faces, sign_type=sign_type)
    # The winding-number sign comes as (1 − 2w)·d: where w is neither 0 nor 1 (near a hole,
    # or beside an open mesh) that shrinks |s|. The distance is the closest point's.
    magnitude = np.linalg.norm(points - closest, axis=1)
    signed = np.where(signed < 0, -magnitude, magnitude).reshape(shape)
    if not sheet:
        winding = igl.fast_winding_number(vertices, faces, points).reshape(shape)
        signed = _close_holes(signed, cell, winding)
    return signed.astype(np.float32)


def unsigned_cells(values, cell) -> np.ndarray:
    """[*(shape − 1)] uint8: the cells of a sheet's field whose corners are to be read as
    |s|. Two nodes of opposite sign whose distances add up to more than the segment between
    them (|s_a| + |s_b| > |a − b|) cannot lie across the sheet itself: the sign flipped
    across the plane of an open edge, and interpolating there would put a surface where
    there is none."""
    dim = values.ndim
    cells = tuple(n - 1 for n in values.shape)
    corners = list(itertools.product((0, 1), repeat=dim))
    view = [values[tuple(slice(c, c + n) for c, n in zip(corner, cells))] for corner in corners]
    flagged = np.zeros(cells, bool)
    for i, j in itertools.combinations(range(len(corners)), 2):
        length = cell * np.sqrt(sum((a - b) ** 2 for a, b in zip(corners[i], corners[j])))
        opposite = (view[i] < 0) != (view[j] < 0)
        flagged |= opposite & (np.abs(view[i]) + np.abs(view[j]) > 1.01 * length)
    return flagged.astype(np.uint8)


def _close_holes(signed, cell, winding):
    """Where a mesh has holes, the winding number's sign flips across them, away from any
    triangle: the distance to the triangles jumps there (−a to +a). The surface that closes
    a hole is where the winding number w is ½; near it, nodes take the distance to it from
    w's first-order expansion, (½ − w)/|∇w|, and farther from it the distance to the nearest
    node of the other sign (a Euclidean distance transform, less half a cell), whichever is
    smaller. Where the distance to the triangles agrees with the node distance to a cell
    (at every triangle), it is kept."""
    from scipy import ndimage

    inside = signed < 0
    to_other = np.where(
        inside,
        ndimage.distance_transform_edt(inside, sampling=cell),
        ndimage.distance_transform_edt(~inside, sampling=cell),
    )
    to_other = np.maximum(to_other - 0.5 * cell, 0.0)
    jump = np.abs(signed) > to_other + cell
    if not jump.any():
        return signed
    slope = np.linalg.norm(np.stack(np.gradient(winding, cell), axis=-1), axis=-1)
    to_lid = np.abs(0.5 - winding) / np.maximum(slope, 1e-12)
    near_lid = to_lid < to_other + cell
    magnitude = np.minimum(np.abs(signed), np.where(near_lid, to_lid, to_other))
    return np.where(jump, np.where(inside, -magnitude, magnitude), signed)
