"""Implicit bodies (jpbf.physics.bodies): distance fields against independent references, the
plane's rest lattice against a brute-force ghost sum, the compiled passes against the pure-JAX ones,
leaks counted by a crossing test, containers and sheets that hold water, and gradients
through the bodies' poses and the friction against central differences."""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpbf import native
from jpbf.physics import bodies, kernels, solver
from jpbf.physics.state import lattice_constants
from jpbf.scene import build, validate
from jpbf.simulate.rollout import Simulator, simulator_for

pytestmark = pytest.mark.xdist_group("bodies")


def _scene(text: str):
    import tomllib

    return validate(tomllib.loads(text))


BLOCK = """
dim = 2
steps = {steps}
[domain]
min = [0.0, 0.0]
max = [0.6, 0.4]
[particles]
spacing = 0.02
[[fluid]]
min = [0.0, 0.0]
max = [0.16, 0.24]
[[static]]
name = "block"
min = [0.3, 0.0]
max = [0.34, 0.1]
boundary = "{boundary}"
[solver]
dt = 0.004
iterations = 4
[physics]
viscosity = 0.01
friction = {friction}
[output]
save_every = {steps}
"""


def block_scene(steps=10, boundary="implicit", friction=0.0):
    return _scene(BLOCK.format(steps=steps, boundary=boundary, friction=friction))


# ----------------------------------------------------------------------------- fields


@pytest.mark.parametrize("dim", [2, 3])
def test_the_box_distance_is_the_distance_to_the_box(dim):
    """Against the distance to densely sampled points of the box's surface (outside) and to
    its faces (inside), and the gradient against central differences."""
    rng = np.random.default_rng(dim)
    lo, hi = np.zeros(dim), np.asarray([0.3, 0.2, 0.1][:dim])
    center, half = (lo + hi) / 2, (hi - lo) / 2
    points = rng.uniform(-0.15, 0.45, (400, dim))
    d, grad = bodies.box_distance(jnp.asarray(points), tuple(center), tuple(half))
    d, grad = np.asarray(d), np.asarray(grad)
    # Reference: the box's surface sampled on a fine grid of each face.
    axes = [np.linspace(lo[k], hi[k], 61) for k in range(dim)]
    surface = []
    for k in range(dim):
        for side in (lo[k], hi[k]):
            grids = [axes[j] if j != k else np.asarray([side]) for j in range(dim)]
            surface.append(np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, dim))
    surface = np.concatenate(surface)
    nearest = np.min(np.linalg.norm(points[:, None] - surface[None], axis=-1), axis=1)
    inside = np.all((points > lo) & (points < hi), axis=1)
    step = max(np.diff(axes[k])[0] for k in range(dim))
    np.testing.assert_allclose(np.abs(d), nearest, atol=step)
    np.testing.assert_array_equal(d < 0, inside)
    eps = 1e-6
    for k in range(dim):
        e = np.zeros(dim)
        e[k] = eps
        up = np.asarray(bodies.box_distance(jnp.asarray(points + e), tuple(center), tuple(half))[0])
        down = np.asarray(
            bodies.box_distance(jnp.asarray(points - e), tuple(center), tuple(half))[0]
        )
        smooth = np.abs(up - down - 2 * eps * grad[:, k]) < 1e-3 * eps  # off ridges
        assert smooth.mean() > 0.95
        np.testing.assert_allclose(((up - down) / (2 * eps))[smooth], grad[smooth, k], atol=1e-6)


@pytest.mark.float32
def test_a_mesh_field_is_a_sphere_s_signed_distance(tmp_path, monkeypatch):
    """libigl's field of an icosphere, read back by trilinear interpolation, against the
    analytic distance |x − c| − r (to the mesh's chord error and the grid's)."""
    import trimesh

    from jpbf.scene.meshes import mesh_field

    monkeypatch.setenv("JPBF_CACHE", str(tmp_path))
    radius = 0.1
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    field = mesh_field([sphere], sheet=False, cell=0.01, pad=0.05)
    assert list(tmp_path.glob("fields/*.npy")), "the field is cached on disk"
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.14, 0.14, (2000, 3))
    s, grad = bodies.sample_field(field, jnp.asarray(points, jnp.float32))
    exact = np.linalg.norm(points, axis=1) - radius
    near = np.abs(exact) < 0.03
    np.testing.assert_allclose(np.asarray(s)[near], exact[near], atol=1.5e-3)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    cosine = np.sum(np.asarray(grad)[near] * radial[near], axis=1)
    assert cosine.min() > 0.98


def _distance_to_triangles(points, triangles, chunk=256):
    """Brute force: each point's distance [P] to the nearest of the triangles [T, 3, 3]
    (the plane where the projection falls inside, else the nearest edge)."""
    a, b, c = (triangles[:, k][None] for k in range(3))
    normal = np.cross(b - a, c - a)
    normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)

    def segment(p, u, v):
        t = np.clip(np.sum((p - u) * (v - u), -1) / np.sum((v - u) ** 2, -1), 0.0, 1.0)
        return np.linalg.norm(p - (u + t[..., None] * (v - u)), axis=-1)

    out = []
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk, None, :]
        height = np.sum((p - a) * normal, -1)
        q = p - height[..., None] * normal
        inside = np.ones(height.shape, bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.sum(np.cross(v - u, q - u) * normal, -1) >= 0
        edges = np.minimum(np.minimum(segment(p, a, b), segment(p, b, c)), segment(p, c, a))
        out.append(np.where(inside, np.abs(height), edges).min(axis=1))
    return np.concatenate(out)


@pytest.mark.float32
def test_an_open_mesh_s_field_has_the_distance_to_its_triangles(tmp_path, monkeypatch):
    """Beside an open mesh (a sphere with its cap cut away) the winding number is neither 0
    nor 1: the field's |s| is still the distance to the nearest triangle (brute force over
    the triangles), away from the lid that closes the hole."""
    import trimesh

    from jpbf.scene.meshes import mesh_field

    monkeypatch.setenv("JPBF_CACHE", str(tmp_path))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    keep = sphere.triangles_center[:, 2] < 0.06
    cup = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    field = mesh_field([cup], sheet=False, cell=0.005, pad=0.03)
    axes = [field.origin[d] + field.cell * np.arange(field.shape[d]) for d in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(1)
    picked = nodes[rng.choice(len(nodes), 3000, replace=False)]
    exact = _distance_to_triangles(picked, np.asarray(cup.triangles))
    edges = cup.edges_sorted[trimesh.grouping.group_rows(cup.edges_sorted, require_count=1)]
    rim = cup.vertices[np.unique(edges)][:, 2].min()
    nearer = exact + 2 * field.cell < rim - picked[:, 2]  # nearer a triangle than the lid
    picked, exact = picked[nearer], exact[nearer]
    assert len(picked) > 1000
    s, _ = bodies.sample_field(field, jnp.asarray(picked, jnp.float32), gradient=False)
    np.testing.assert_allclose(np.abs(np.asarray(s)), exact, atol=1e-5)


@pytest.mark.float32
def test_a_sheet_s_field_has_no_surface_where_there_is_no_sheet(tmp_path, monkeypatch):
    """Above an open tray's rim, where the nearest face's sign flips across the plane of a
    wall, and beyond the sampled grid, D never falls below the distance to the triangles
    (less the interpolation's error): no false surface for fluid to rest on."""
    import trimesh

    from jpbf.scene.meshes import mesh_field

    monkeypatch.setenv("JPBF_CACHE", str(tmp_path))
    _tray(tmp_path / "tray.obj")
    tray = trimesh.load(tmp_path / "tray.obj", process=False)
    field = mesh_field([tray], sheet=True, cell=0.005, pad=0.02)
    assert field.unsigned_cells is not None and field.unsigned_cells.any()
    body = bodies.Body(name="tray", shape="mesh", role="sheet", field=field)
    rng = np.random.default_rng(2)
    above = np.stack(  # across the walls' planes x = 0.04 and 0.26, above the rim (y = 0.26)
        [rng.uniform(0.0, 0.3, 4000), rng.uniform(0.265, 0.32, 4000), rng.uniform(0.0, 0.3, 4000)],
        axis=1,
    )
    below = np.stack(  # under the floor, beyond the grid (it ends 0.02 below it)
        [rng.uniform(0.0, 0.3, 500), rng.uniform(0.0, 0.07, 500), rng.uniform(0.0, 0.3, 500)],
        axis=1,
    )
    points = np.concatenate([above, below])
    exact = _distance_to_triangles(points, np.asarray(tray.triangles))
    for compiled in [False, True] if native.available() else [False]:
        d, _ = bodies.distance(body, jnp.asarray(points, jnp.float32), compiled=compiled)
        assert (np.asarray(d) > exact - 0.5 * field.cell).all()


@pytest.mark.float32
@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_the_compiled_field_reads_and_traces_equal_the_pure_jax_ones(tmp_path, monkeypatch):
    """jpbf/native/fields.cc against `bodies.sample_field` and `bodies.trace` (pure JAX), on
    a container, a holed container and a sheet, at points inside, outside and beyond the
    grid; on the sheet, under vmap with one side unbatched, and their derivatives (the
    pure-JAX ones by construction, at the compiled call's inputs)."""
    import trimesh

    from jpbf.scene.meshes import mesh_field

    monkeypatch.setenv("JPBF_CACHE", str(tmp_path))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    cup = trimesh.Trimesh(
        sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] < 0.06], process=False
    )
    _tray(tmp_path / "tray.obj")
    tray = trimesh.load(tmp_path / "tray.obj", process=False)
    cases = [
        ("container", 0.01, mesh_field([sphere], sheet=False, cell=0.01, pad=0.03)),
        ("container", 0.0, mesh_field([cup], sheet=False, cell=0.01, pad=0.03)),
        ("sheet", 0.0, mesh_field([tray], sheet=True, cell=0.01, pad=0.02)),
    ]
    rng = np.random.default_rng(3)
    for role, thickness, field in cases:
        body = bodies.Body(name="b", shape="mesh", role=role, thickness=thickness, field=field)
        lo = np.asarray(field.origin)
        hi = lo + field.cell * (np.asarray(field.shape) - 1)
        start = jnp.asarray(rng.uniform(lo - 0.03, hi + 0.03, (1500, 3)), jnp.float32)
        end = start + jnp.asarray(rng.normal(0.0, 0.01, start.shape), jnp.float32)

        @jax.jit
        def both(start, end):  # one compilation per field: pure JAX and compiled, side by side
            reads = [bodies.sample_field(field, start, compiled=c) for c in (False, True)]
            traces = [
                [bodies.trace(body, start, end, m, k, compiled=c) for c in (False, True)]
                for m, k in [(0.005, 4), (0.0, 8)]
            ]
            return reads, traces

        (pure, compiled), traces = both(start, end)
        np.testing.assert_allclose(compiled[0], pure[0], atol=1e-6)
        np.testing.assert_allclose(compiled[1], pure[1], atol=2e-5)
        for (margin, _), (a, b) in zip([(0.005, 4), (0.0, 8)], traces):
            np.testing.assert_allclose(b[0], a[0], atol=1e-6)
            np.testing.assert_allclose(b[1], a[1], atol=1e-6)
            if margin > 0:  # at margin 0 a trace may end on a sheet, where ∇D's side is moot
                np.testing.assert_allclose(b[2], a[2], atol=2e-5)
        if role != "sheet":
            continue  # vmap and derivatives on one field (each a compilation of its own)
        batched = jax.jit(
            jax.vmap(lambda e: bodies.trace(body, start, e, 0.005, compiled=True)[0])
        )(jnp.stack([end, end + 0.002]))
        shifted = jax.jit(lambda e: bodies.trace(body, start, e, 0.005)[0])(end + 0.002)
        np.testing.assert_allclose(batched[1], shifted, atol=1e-6)

        def loss(x, compiled):
            point, d, normal = bodies.trace(body, x, end, 0.005, compiled=compiled)
            s, g = bodies.sample_field(field, x, compiled=compiled)
            return jnp.sum(jnp.sin(30.0 * point)) + jnp.sum(d * normal[:, 0]) + jnp.sum(s * g[:, 1])

        gradient = jax.jit(jax.grad(loss), static_argnums=1)
        np.testing.assert_allclose(
            gradient(start, True), gradient(start, False), rtol=1e-4, atol=1e-3
        )


@pytest.mark.parametrize("dim", [2, 3])
def test_the_plane_s_lattice_is_the_ghost_lattice_beyond_it(dim):
    """φ(d) of `planar_fraction` against an explicit sum of W over the rest lattice continued
    beyond a plane at distance d (rows at d + s/2 + k s), over the lattice kernel sum; its
    slope against central differences."""
    spacing, h = 0.01, 0.02
    config = dataclasses.replace(block_scene_config(), dim=dim, spacing=spacing, kernel_radius=h)
    lattice = lattice_constants(dim, spacing, h)
    d = np.linspace(0.0, 0.025, 26)
    phi, slope = bodies.planar_fraction(jnp.asarray(d), config)
    reach = int(np.ceil(h / spacing)) + 1
    expected = []
    for distance in d:
        total = 0.0
        for q in itertools.product(range(-reach, reach + 1), repeat=dim - 1):
            for k in range(reach + 1):
                z = distance + (k + 0.5) * spacing
                r2 = z * z + spacing**2 * sum(c * c for c in q)
                if r2 < h * h:
                    total += kernels.poly6_constant(dim, h) * (h * h - r2) ** 3
        expected.append(total / lattice.kernel_sum)
    np.testing.assert_allclose(np.asarray(phi), expected, rtol=1e-5, atol=1e-9)
    eps = 1e-6
    up = np.asarray(bodies.planar_fraction(jnp.asarray(d[1:-1] + eps), config)[0])
    down = np.asarray(bodies.planar_fraction(jnp.asarray(d[1:-1] - eps), config)[0])
    np.testing.assert_allclose(
        np.asarray(slope)[1:-1], (up - down) / (2 * eps), rtol=1e-4, atol=1e-6
    )
    # A lattice particle half a spacing from the plane reads the full lattice: its fluid
    # neighbours (its own row and the rows on its side) plus φ make 1.
    own_side = 0.0
    for q in itertools.product(range(-reach, reach + 1), repeat=dim - 1):
        for k in range(reach + 1):
            r2 = (k * spacing) ** 2 + spacing**2 * sum(c * c for c in q)
            if r2 < h * h:
                own_side += kernels.poly6_constant(dim, h) * (h * h - r2) ** 3
    half = float(bodies.planar_fraction(jnp.asarray([0.5 * spacing]), config)[0][0])
    assert own_side / lattice.kernel_sum + half == pytest.approx(1.0, rel=1e-6)


# Places around a body (its distance D as a function of a point, the body as a predicate on
# points) and a fluid particle half a spacing off its surface (√2 or √3 times at a convex edge
# or corner); the first layer of the rest lattice.
_HALF = 0.005
DENSITY_PLACES = {
    "face": (lambda g: g[..., 0], lambda p: p[:, 0] < 0, [_HALF, 0.03, 0.03]),
    "convex edge": (
        lambda g: np.where(
            (g[..., 0] > 0) | (g[..., 1] > 0),
            np.hypot(np.maximum(g[..., 0], 0), np.maximum(g[..., 1], 0)),
            np.maximum(g[..., 0], g[..., 1]),
        ),
        lambda p: (p[:, 0] < 0) & (p[:, 1] < 0),
        [_HALF, _HALF, 0.03],
    ),
    "convex corner": (
        lambda g: np.where(
            np.any(g > 0, axis=-1), np.linalg.norm(np.maximum(g, 0), axis=-1), g.max(-1)
        ),
        lambda p: np.all(p < 0, axis=1),
        [_HALF] * 3,
    ),
    "concave edge": (
        lambda g: np.minimum(g[..., 0], g[..., 1]),
        lambda p: (p[:, 0] < 0) | (p[:, 1] < 0),
        [_HALF, _HALF, 0.03],
    ),
    "concave corner": (lambda g: g.min(-1), lambda p: np.any(p < 0, axis=1), [_HALF] * 3),
}


@pytest.mark.parametrize("cell", [0.01, 0.005])
def test_a_density_map_counts_a_body_s_edges_and_corners(cell):
    """A fluid particle of the rest lattice beside a face, a convex or concave edge or
    corner reads ρ0 within 4 % with the body's density map (`density_maps`), where the one
    tangent plane is off by up to 29 %: its fluid neighbours (the lattice outside the body,
    brute force) plus the map's φ. The map is built from D on a grid not aligned with the
    lattice (its nodes 0.37 cells off), as a mesh's is."""
    from jpbf.physics import density_maps

    spacing, h = 0.01, 0.02
    config = dataclasses.replace(block_scene_config(), dim=3, spacing=spacing, kernel_radius=h)
    lattice = lattice_constants(3, spacing, h)
    reach = int(np.ceil(h / spacing)) + 1
    offsets = spacing * np.asarray(list(itertools.product(range(-reach, reach + 1), repeat=3)))
    plane_errors = {}
    for name, (distance, inside, point) in DENSITY_PLACES.items():
        point = np.asarray(point)
        neighbours = point + offsets
        r2 = np.sum(offsets**2, axis=1)
        w = np.where(r2 < h * h, kernels.poly6_constant(3, h) * (h * h - r2) ** 3, 0.0)
        fluid = np.sum(w[~inside(neighbours)]) / lattice.kernel_sum
        n = int(np.ceil(2 * (h + 4 * cell) / cell)) + 1
        origin = point - (n // 2 + 0.37) * cell
        axes = [origin[a] + cell * np.arange(n) for a in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        delta = density_maps.density_distance(distance(grid), cell, 3, spacing, h)
        field = bodies.SampledField(tuple(origin), cell, delta, name)
        read, _ = bodies.sample_field(field, jnp.asarray([point]))
        phi = float(bodies.planar_fraction(read, config)[0][0])
        assert fluid + phi == pytest.approx(1.0, abs=0.04), name
        d = jnp.asarray([max(float(distance(point[None])[0]), 0.0)])
        plane_errors[name] = fluid + float(bodies.planar_fraction(d, config)[0][0]) - 1.0
    # On the face the map is the plane; at a concave edge and corner the plane is far off.
    assert plane_errors["face"] == pytest.approx(0.0, abs=1e-6)
    assert plane_errors["concave edge"] < -0.15 and plane_errors["concave corner"] < -0.25


def test_a_body_s_density_map_leaves_the_lattice_beyond_the_walls_to_them():
    """A body standing on the domain's floor: a wall x < 0 reaching below the floor y = 0,
    and a floor face under the floor. A rest-lattice particle in the corner (half a spacing
    from both) reads its fluid neighbours, the floor's ghost lattice and the map's φ; the map
    built with the domain (`density_distance(..., domain=)`) takes the body's share beyond the
    floor off its own, so the sum is 1 within 2 % (it reads 1.8 % under), where the map of
    the whole body counts the corner's lattice beyond both twice (3 % over). A body that lies
    wholly below the floor then counts nothing, where its whole map counts the floor's
    lattice a second time."""
    from jpbf.physics import density_maps

    spacing, h, cell = 0.01, 0.02, 0.005
    config = dataclasses.replace(block_scene_config(), dim=3, spacing=spacing, kernel_radius=h)
    lattice = lattice_constants(3, spacing, h)
    reach = int(np.ceil(h / spacing)) + 1
    offsets = spacing * np.asarray(list(itertools.product(range(-reach, reach + 1), repeat=3)))
    r2 = np.sum(offsets**2, axis=1)
    w = np.where(r2 < h * h, kernels.poly6_constant(3, h) * (h * h - r2) ** 3, 0.0)
    domain = ((-1.0, 0.0, -1.0), (1.0, 1.0, 1.0))

    def reading(distance, point, **elsewhere):
        n = int(np.ceil(2 * (h + 4 * cell) / cell)) + 1
        origin = point - (n // 2 + 0.37) * cell
        axes = [origin[a] + cell * np.arange(n) for a in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        delta = density_maps.density_distance(
            distance(grid), cell, 3, spacing, h, tuple(origin), **elsewhere
        )
        field = bodies.SampledField(tuple(origin), cell, delta, "body")
        read, _ = bodies.sample_field(field, jnp.asarray([point]))
        return float(bodies.planar_fraction(read, config)[0][0])

    floor = float(bodies.planar_fraction(jnp.asarray([_HALF]), config)[0][0])
    corner = np.asarray([_HALF, _HALF, 0.03])
    neighbours = corner + offsets
    fluid = np.sum(w[(neighbours[:, 0] > 0) & (neighbours[:, 1] > 0)]) / lattice.kernel_sum
    wall = lambda g: g[..., 0]  # noqa: E731
    assert fluid + floor + reading(wall, corner, domain=domain) == pytest.approx(1.0, abs=0.02)
    assert fluid + floor + reading(wall, corner) > 1.02
    under = lambda g: g[..., 1]  # noqa: E731  (the body is y < 0: all beyond the floor)
    point = np.asarray([0.03, _HALF, 0.03])
    assert reading(under, point, domain=domain) == pytest.approx(0.0, abs=1e-9)
    assert reading(under, point) == pytest.approx(floor, abs=1e-3)


def block_scene_config():
    return build(block_scene()).config


@pytest.mark.parametrize("dim", [2, 3])
def test_a_box_s_density_is_its_lattice_cells_inside_it(dim):
    """`box_fraction` against an independent sum: each rest-lattice point around a particle
    weighted by the fraction of its cell inside the box, the fraction counted on a 256-point
    subgrid per axis of the cell; its gradient against central differences; on a face, the
    same wherever the particle sits along it and the plane's φ at lattice distances; and
    the inverse of the plane's φ."""
    spacing, h = 0.01, 0.02
    config = dataclasses.replace(
        block_scene_config(),
        dim=dim,
        spacing=spacing,
        kernel_radius=h,
        domain_min=(0.0,) * dim,
        domain_max=(1.0,) * dim,
    )
    lattice = lattice_constants(dim, spacing, h)
    center, half = (0.3,) * dim, (0.023, 0.04, 0.031)[:dim]
    body = bodies.box_body("box", np.subtract(center, half), np.add(center, half))
    rng = np.random.default_rng(4)
    x = rng.uniform(np.subtract(center, half) - h, np.add(center, half) + h, (60, dim))
    sub = (np.arange(256) + 0.5) / 256 - 0.5  # the cell's subgrid, in spacings
    lo, hi = np.subtract(center, half), np.add(center, half)
    reach = int(np.ceil(h / spacing))
    expected = []
    for point in x:
        total = 0.0
        for q in itertools.product(range(-reach, reach + 1), repeat=dim):
            r2 = spacing**2 * sum(c * c for c in q)
            if r2 >= h * h:
                continue
            site = point + spacing * np.asarray(q)
            inside = 1.0
            for a in range(dim):
                y = site[a] + spacing * sub
                inside *= np.mean((y > lo[a]) & (y < hi[a]))
            total += kernels.poly6_constant(dim, h) * (h * h - r2) ** 3 * inside
        expected.append(total / lattice.kernel_sum)
    phi, grad = bodies.box_fraction(body, jnp.asarray(x), config)
    # the subgrid counts a cell's overlap to 1/512 of it per axis; the weights sum to 1
    np.testing.assert_allclose(np.asarray(phi), expected, atol=dim / 512)
    eps = 1e-7
    for a in range(dim):
        step = np.zeros(dim)
        step[a] = eps
        up = np.asarray(bodies.box_fraction(body, jnp.asarray(x + step), config)[0])
        down = np.asarray(bodies.box_fraction(body, jnp.asarray(x - step), config)[0])
        np.testing.assert_allclose(np.asarray(grad)[:, a], (up - down) / (2 * eps), atol=1e-5)
    # Beside the face y = hi, far from its edges: the same wherever along the face, and the
    # plane's φ where the particle is a lattice distance from the face (s/2, 3s/2).
    d = np.asarray([0.5, 1.5, 0.2, 0.8, 1.1]) * spacing
    along = rng.uniform(-0.005, 0.005, (4, len(d), dim))
    face = np.asarray(center) + along
    face[..., 1] = hi[1] + d
    on_face = np.asarray(bodies.box_fraction(body, jnp.asarray(face.reshape(-1, dim)), config)[0])
    on_face = on_face.reshape(4, len(d))
    np.testing.assert_allclose(on_face, np.broadcast_to(on_face[0], on_face.shape), atol=1e-12)
    planar = np.asarray(bodies.planar_fraction(jnp.asarray(d), config)[0])
    np.testing.assert_allclose(on_face[0, :2], planar[:2], atol=1e-12)
    target = jnp.asarray(np.linspace(0.0, float(planar[0]), 40))
    back = bodies.planar_fraction(bodies.planar_distance(target, config), config)[0]
    np.testing.assert_allclose(np.asarray(back), np.asarray(target), atol=1e-9)


BOX_SEED = """
dim = 3
steps = 1
[domain]
min = [0.0, 0.0, 0.0]
max = [0.12, 0.1, 0.12]
[particles]
spacing = 0.01
[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.12, 0.08, 0.12]
[[static]]
name = "box"
min = [{lo}, 0.0, {lo}]
max = [{hi}, {top}, {hi}]
[solver]
dt = {dt}
iterations = 4
[output]
save_every = 1
"""


def test_overlapping_boxes_count_their_lattice_once():
    """An L of two `[[static]]` boxes that overlap (a floor [0.2, 0.4] × [0, 0.04] and a
    wall [0.36, 0.4] × [0, 0.2]) counts, at points all round it, what the same L cut into two
    boxes that only touch counts (their cells add exactly); without the overlap's correction
    the corner would count twice."""
    text = BLOCK.format(steps=1, boundary="implicit", friction=0.0).replace(
        'name = "block"\nmin = [0.3, 0.0]\nmax = [0.34, 0.1]',
        'name = "floor"\nmin = [0.2, 0.0]\nmax = [0.4, 0.04]\nboundary = "implicit"\n'
        '[[static]]\nname = "wall"\nmin = [0.36, 0.0]\nmax = [0.4, 0.2]',
    )
    config = build(_scene(text)).config
    assert [b.name for b in config.bodies] == ["floor", "wall"]
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform([0.15, 0.0], [0.45, 0.25], size=(400, 2)))
    counted = sum(bodies.box_fraction(b, x, config)[0] for b in config.bodies)
    cut = [
        bodies.box_body("a", (0.2, 0.0), (0.36, 0.04)),
        bodies.box_body("b", (0.36, 0.0), (0.4, 0.2)),
    ]
    expected = sum(bodies.box_fraction(b, x, config)[0] for b in cut)
    np.testing.assert_allclose(np.asarray(counted), np.asarray(expected), atol=1e-12)
    plain = [dataclasses.replace(b, overlaps=()) for b in config.bodies]
    doubled = sum(bodies.box_fraction(b, x, config)[0] for b in plain)
    assert float(jnp.max(doubled - expected)) > 0.1  # the corner, counted twice


@pytest.mark.parametrize("shift", [0.0, 0.37])
def test_water_seeded_at_rest_around_a_box_is_moved_by_gravity_alone(shift):
    """A lattice seed around a box standing on the floor, the box on the lattice's lines and
    moved off them by 0.37 spacings: after one step no fluid is faster than 2 g dt, at dt
    4·10⁻³ s and at 2.5·10⁻⁴ s, where any excess density of the boundary would show 16x
    larger."""
    for dt in (4e-3, 2.5e-4):
        d = shift * 0.01
        scene = _scene(BOX_SEED.format(lo=0.04 + d, hi=0.08 + d, top=0.05 + d, dt=dt))
        built = build(scene)
        sim = simulator_for(built.config)
        neighbors = sim.allocate_run(built.state)
        out, _ = sim.rollout(built.params, built.state, neighbors, 1, checkpoint=False)
        speed = np.linalg.norm(np.asarray(out.velocity), axis=1)
        assert speed.max() < 2 * 9.81 * dt, (dt, speed.max() / (9.81 * dt))


MESH_TANK = """
dim = 3
steps = 1
[domain]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.2, 0.2]
[particles]
spacing = 0.02
[[mesh]]
file = "{file}"
role = "container"
[[fluid]]
min = [0.05, 0.05, 0.05]
max = [0.15, 0.13, 0.15]
[solver]
dt = {dt}
iterations = 4
[output]
save_every = 1
"""


def test_water_seeded_in_a_mesh_tank_is_moved_by_gravity_alone(tmp_path, monkeypatch):
    """A lattice seed filling a box mesh (a container: concave edges and corners, its
    density by its map) is settled at build: after one step no fluid is faster than 2 g dt
    at dt 2.5·10⁻⁴ s; unsettled, the map's small excess beside the edges pushes it faster."""
    import trimesh

    from jpbf.physics import solver as solver_mod

    monkeypatch.setenv("JPBF_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "tank.obj"
    trimesh.creation.box(bounds=[[0.05, 0.05, 0.05], [0.15, 0.2, 0.15]]).export(path)
    dt = 2.5e-4
    scene = _scene(MESH_TANK.format(file=path, dt=dt))

    def first_speed():
        built = build(scene)
        assert built.config.bodies[0].density is not None
        sim = simulator_for(built.config)
        neighbors = sim.allocate_run(built.state)
        out, _ = sim.rollout(built.params, built.state, neighbors, 1, checkpoint=False)
        return float(np.linalg.norm(np.asarray(out.velocity), axis=1).max()) / (9.81 * dt)

    assert first_speed() < 2.0
    monkeypatch.setattr(solver_mod, "settle", lambda params, state, config: state)
    assert first_speed() > 4.0


def test_water_in_a_mesh_tank_standing_on_the_floor_is_moved_by_gravity_alone(
    tmp_path, monkeypatch
):
    """The same tank standing on the domain's floor (its inside from y = 0, its floor's
    shell beyond the domain's), at spacing 0.01 m: the map leaves the lattice beyond the
    floor to the floor's wall, so after one step no fluid is faster than 2 g dt at dt
    2.5·10⁻⁴ s (1.4; at spacing 0.02 m 2.1); the tank's whole map, counting that lattice a
    second time, pushes the bottom layer far faster (45)."""
    import importlib

    import trimesh

    monkeypatch.setenv("JPBF_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "tank.obj"
    trimesh.creation.box(bounds=[[0.05, 0.0, 0.05], [0.15, 0.15, 0.15]]).export(path)
    dt = 2.5e-4
    text = MESH_TANK.format(file=path, dt=dt).replace("spacing = 0.02", "spacing = 0.01")
    text = text.replace(
        "min = [0.05, 0.05, 0.05]\nmax = [0.15, 0.13, 0.15]",
        "min = [0.05, 0.0, 0.05]\nmax = [0.15, 0.08, 0.15]",
    )
    scene = _scene(text)

    def first_speed():
        built = build(scene)
        sim = simulator_for(built.config)
        neighbors = sim.allocate_run(built.state)
        out, _ = sim.rollout(built.params, built.state, neighbors, 1, checkpoint=False)
        return float(np.linalg.norm(np.asarray(out.velocity), axis=1).max()) / (9.81 * dt)

    assert first_speed() < 2.0
    building = importlib.import_module("jpbf.scene.build")
    whole = building.density_field
    monkeypatch.setattr(
        building,
        "density_field",
        lambda field, role, t, s, h, *elsewhere: whole(field, role, t, s, h),
    )
    assert first_speed() > 4.0


# ----------------------------------------------------------------------------- the passes


@pytest.mark.float32
@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_the_compiled_passes_with_bodies_equal_the_pure_jax_passes():
    """One step of a column pressed against an implicit block, both pair backends."""
    built = build(block_scene())
    state = built.state
    moved = state.position + jnp.asarray([0.15, 0.0], jnp.float32)
    state = dataclasses.replace(state, position=moved, velocity=jnp.full_like(moved, 0.4))
    outs = {}
    for backend in ("native", "jax"):
        config = dataclasses.replace(built.config, pair_backend=backend)
        sim = simulator_for(config)
        neighbors = sim.allocate(state)
        out, _ = jax.jit(sim.step)(built.params, state, neighbors)
        outs[backend] = np.asarray(out.position)
    block = built.config.bodies[0]
    d, _ = bodies.box_distance(jnp.asarray(outs["jax"]), block.center, block.half)
    assert float(jnp.min(d)) >= 0.5 * 0.02 * (1 - 1e-4)  # the push reached the block
    assert np.sum(np.asarray(d) < 0.03) > 5
    np.testing.assert_allclose(outs["native"], outs["jax"], atol=2e-6)


# ----------------------------------------------------------------------------- leaks


@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_the_compiled_frame_checks_count_the_bodies_as_the_pure_ones_do():
    """A frame's density and checks beside an implicit block: the compiled frame pass (the
    bodies' φ handed to it) against the pure-JAX density and checks (float64), on a column
    pressed against the block so that the block's lattice counts in many neighbourhoods."""
    built = build(block_scene(), dtype="float64")
    state = built.state
    moved = state.position + jnp.asarray([0.15, 0.0])
    state = dataclasses.replace(state, position=moved)
    frames = {}
    for backend in ("native", "jax"):
        sim = simulator_for(dataclasses.replace(built.config, pair_backend=backend))
        frames[backend] = jax.jit(sim._diagnostics_impl)(built.params, state, sim.allocate(state))
    (rho, checks, _), (pure_rho, pure_checks, _) = frames["native"], frames["jax"]
    np.testing.assert_allclose(np.asarray(rho), np.asarray(pure_rho), rtol=1e-10)
    for name in ("density_error_mean", "density_error_max", "expansion_mean", "number_density"):
        assert float(getattr(checks, name)) == pytest.approx(
            float(getattr(pure_checks, name)), rel=1e-9, abs=1e-12
        ), name
    assert float(checks.bulk_fraction) == float(pure_checks.bulk_fraction)
    # The block counts: without its φ the frame would read the particles beside it lighter.
    planes = bodies.frame_planes(built.params, state, built.config)
    phi, _ = bodies.boundary_terms(state.position, planes, built.config)
    assert np.sum(np.asarray(phi) > 0.05) > 5


def test_a_substepped_frame_counts_a_moving_body_where_it_is():
    """With 2 substeps a state's step count is in substeps: its frame (density, checks)
    counts a moving block at the block's pose at the frame's time, as the same state's frame
    in a scene of one step of dt/2 does, not at twice that time."""
    moving = BLOCK.format(steps=40, boundary="implicit", friction=0.0).replace(
        "[solver]",
        '[[motion]]\ngroup = "block"\n[[motion.keys]]\nt = 0.0\n[[motion.keys]]\nt = 1.0\n'
        "translation = [-0.25, 0.0]\n[solver]\nsubsteps = 2",
    )
    built = build(_scene(moving))
    assert built.config.substeps == 2
    sim = simulator_for(built.config)
    state = list(sim.frames(built.params, built.state, 40, 40))[-1].state  # t = 0.16 s
    assert int(state.step) == 80
    rho, _, _ = jax.jit(sim._diagnostics_impl)(built.params, state, sim.allocate(state))
    single = dataclasses.replace(built.config, substeps=1)
    half = built.params.replace(dt=built.params.dt / 2)
    reference = simulator_for(single)
    rho_1, _, _ = jax.jit(reference._diagnostics_impl)(half, state, reference.allocate(state))
    np.testing.assert_allclose(np.asarray(rho), np.asarray(rho_1), rtol=1e-6)
    # The block is in the fluid's reach: at twice the time it would count elsewhere.
    early = bodies.frame_planes(built.params, state, built.config, t=jnp.asarray(0.32))
    here = bodies.frame_planes(built.params, state, built.config)
    assert float(jnp.max(jnp.abs(early.offset - here.offset))) > 0.01


@pytest.mark.float32
def test_a_particle_across_a_thin_wall_is_counted():
    """A move that jumps a wall thinner than itself ends outside it, and is a leak; a move
    beside the wall, over its top or along it is not."""
    config = build(block_scene()).config
    params, state = build(block_scene()).params, build(block_scene()).state
    start = np.asarray(
        [[0.29, 0.05], [0.29, 0.05], [0.29, 0.15], [0.29, 0.05], [0.31, 0.11]], np.float32
    )
    end = np.asarray(
        [[0.35, 0.05], [0.32, 0.05], [0.35, 0.15], [0.29, 0.08], [0.33, 0.11]], np.float32
    )
    n = len(start)
    small = dataclasses.replace(
        state,
        position=jnp.asarray(start),
        velocity=jnp.zeros((n, 2), jnp.float32),
        mass=jnp.ones(n, jnp.float32),
        static=jnp.zeros(n, bool),
    )
    leaked = np.asarray(bodies.leak_mask(params, small, jnp.asarray(end), config))
    # through (both ends outside), into, over the top, along, over the top's margin
    np.testing.assert_array_equal(leaked, [True, True, False, False, False])
    inside = bodies.inside_count(
        params, dataclasses.replace(small, position=jnp.asarray(end)), config
    )
    assert int(inside) == 1


@pytest.mark.float32
def test_every_move_through_a_body_is_counted():
    """A column thrown 0.2 m to the right at a 4 cm block, from many starting offsets: the
    leak count against a brute-force test of 2 000 points along each move."""
    built = build(block_scene())
    block = built.config.bodies[0]
    base = np.asarray(built.state.position)
    for shift in (0.06, 0.1, 0.13, 0.17):
        start = base + np.asarray([shift, 0.0])
        end = start + np.asarray([0.2, 0.03])
        state = dataclasses.replace(built.state, position=jnp.asarray(start, jnp.float32))
        leaked = np.asarray(
            bodies.leak_mask(built.params, state, jnp.asarray(end, jnp.float32), built.config)
        )
        samples = start[:, None] + np.linspace(0, 1, 2000)[None, :, None] * (end - start)[:, None]
        d, _ = bodies.box_distance(jnp.asarray(samples.reshape(-1, 2)), block.center, block.half)
        through = (np.asarray(d).reshape(len(start), -1) < 0).any(axis=1)
        started_inside = (
            np.asarray(bodies.box_distance(jnp.asarray(start), block.center, block.half)[0]) < 0
        )
        assert through.sum() > 5
        np.testing.assert_array_equal(leaked, through | started_inside, err_msg=str(shift))


# ----------------------------------------------------------------------------- scenes

SPHERE = """
dim = 3
duration = {duration}
[domain]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.3, 0.3]
[particles]
spacing = 0.02
[[mesh]]
file = "{file}"
role = "container"
name = "ball"
translation = [0.15, 0.15, 0.15]
[[mesh]]
file = "{file}"
role = "fluid"
name = "water"
translation = [0.15, 0.15, 0.15]
clip_max = [0.3, 0.15, 0.3]
[[gravity_keys]]
t = 0.0
value = [0.0, -9.81, 0.0]
[[gravity_keys]]
t = {turn}
value = [8.5, 4.9, 0.0]
[solver]
dt = 0.004
iterations = 4
[output]
save_every = 25
"""


@pytest.fixture(scope="module")
def sphere_file(tmp_path_factory):
    import trimesh

    path = tmp_path_factory.mktemp("meshes") / "ball.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=0.12).export(path)
    return path


def _run(scene):
    built = build(scene)
    sim = simulator_for(built.config)
    neighbors = sim.allocate_run(built.state)
    frames = list(
        sim.frames(built.params, built.state, scene.steps, scene.save_every, 0, neighbors)
    )
    return built, frames


def test_a_closed_container_keeps_its_fluid_under_turning_gravity(sphere_file):
    """A sphere half full, gravity turned 120° in 0.4 s: no fluid particle ever inside the
    shell or beyond it, and none counted crossing."""
    scene = _scene(SPHERE.format(file=sphere_file, duration=0.8, turn=0.4))
    built, frames = _run(scene)
    assert built.config.bodies and built.config.bodies[0].role == "container"
    assert not np.asarray(built.state.static).any()  # a field, no particles
    centre = np.asarray([0.15, 0.15, 0.15])
    for frame in frames:
        fluid = np.asarray(frame.state.position)
        assert np.linalg.norm(fluid - centre, axis=1).max() < 0.12
        assert int(bodies.inside_count(built.params, frame.state, built.config)) == 0
    assert int(frames[-1].state.leaks) == 0
    # The fluid did follow gravity round: its centroid moved toward +x.
    assert np.asarray(frames[-1].state.position)[:, 0].mean() > centre[0] + 0.02


def _fluid_at(state, positions):
    """`state` with fluid particles at `positions` [n, 3], at rest (float32)."""
    n = len(positions)
    return dataclasses.replace(
        state,
        position=jnp.asarray(positions, jnp.float32),
        velocity=jnp.zeros((n, 3), jnp.float32),
        mass=jnp.ones(n, jnp.float32),
        static=jnp.zeros(n, bool),
    )


@pytest.mark.float32
def test_the_compiled_leak_count_is_the_reference_s(sphere_file):
    """The leak count of a mesh body in one compiled call (fields.cc's LeakAll) against the
    pure-JAX test (two reads and a sphere trace) on moves in, out, through the shell and
    beside it: the same particles counted, and some of every kind."""
    scene = _scene(SPHERE.format(file=sphere_file, duration=0.8, turn=0.4))
    built = build(scene)
    rng = np.random.default_rng(3)
    n = 4000
    centre = np.full(3, 0.15)
    start = centre + rng.uniform(-0.14, 0.14, (n, 3))
    end = start + rng.normal(0.0, 0.03, (n, 3))
    state = _fluid_at(built.state, start)
    end = jnp.asarray(end, jnp.float32)
    masks = {}
    for backend in ("native", "jax"):
        config = dataclasses.replace(built.config, pair_backend=backend)
        assert bodies.compiled_fields(config) == (backend == "native")
        masks[backend] = np.asarray(bodies.leak_mask(built.params, state, end, config))
    np.testing.assert_array_equal(masks["native"], masks["jax"])
    radius = np.linalg.norm(np.asarray(end) - centre, axis=1)
    inside_at_end = masks["jax"] & (np.abs(radius - 0.12) < 0.02)
    assert 20 < masks["jax"].sum() < n - 20 and inside_at_end.sum() > 5


@pytest.mark.float32
@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_the_reads_a_trace_s_floor_skips_would_find_nothing(sphere_file):
    """The push out and the leak test after the passes read a mesh only where the trace's
    floor (`bodies.Reach`) leaves a push or a leak possible: on moves in, out, through and
    beside the shell, they move and count exactly the particles the full reads do, and the
    floors skip most of them."""
    scene = _scene(SPHERE.format(file=sphere_file, duration=0.8, turn=0.4))
    built = build(scene)
    config, params = built.config, built.params
    assert bodies.gated(config.bodies[0], config)
    rng = np.random.default_rng(5)
    n = 4000
    centre = np.full(3, 0.15)
    start = centre + rng.uniform(-0.14, 0.14, (n, 3))
    predicted = start + rng.normal(0.0, 0.02, (n, 3))
    final = predicted + rng.normal(0.0, 0.001, (n, 3))  # what the passes move
    state = _fluid_at(built.state, start)
    predicted, final = jnp.asarray(predicted, jnp.float32), jnp.asarray(final, jnp.float32)
    _, reach = bodies.contact_planes(params, state, predicted, config)
    floor = np.asarray(reach.floor(0, final, config.spacing))
    skipped = floor >= bodies.body_margin(config)
    assert 0.2 < skipped.mean() < 0.95
    full = np.asarray(bodies.project_out(params, state, final, config))
    gated = np.asarray(bodies.project_out(params, state, final, config, reach=reach))
    np.testing.assert_array_equal(gated, full)
    assert (np.abs(full - np.asarray(final)).max(axis=1) > 0).sum() > 50  # some were pushed
    full = np.asarray(bodies.leak_mask(params, state, final, config))
    gated = np.asarray(bodies.leak_mask(params, state, final, config, reach))
    np.testing.assert_array_equal(gated, full)
    assert 20 < full.sum() < n - 20


@pytest.mark.float32
@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_a_run_with_the_floors_is_the_run_without_them_to_the_bit(sphere_file, monkeypatch):
    """The sphere under turning gravity for 50 steps, its reads gated by the trace's floors
    and not: the same positions, velocities and leak count, bit for bit."""
    scene = _scene(SPHERE.format(file=sphere_file, duration=0.2, turn=0.1))
    built = build(scene)
    runs = {}
    for label in ("gated", "full"):
        if label == "full":
            monkeypatch.setattr(bodies, "gated", lambda body, config: False)
        sim = Simulator(built.config)  # its own compilation, traced with the patch
        last = list(sim.frames(built.params, built.state, scene.steps, scene.steps))[-1]
        runs[label] = last.state
    for field in ("position", "velocity"):
        np.testing.assert_array_equal(getattr(runs["gated"], field), getattr(runs["full"], field))
    assert int(runs["gated"].leaks) == int(runs["full"].leaks)


TRAY = """
dim = 3
duration = 0.6
[domain]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.3, 0.3]
[particles]
spacing = 0.02
[[mesh]]
file = "{file}"
role = "sheet"
name = "tray"
[[fluid]]
min = [0.06, 0.12, 0.06]
max = [0.24, 0.22, 0.24]
[solver]
dt = 0.004
iterations = 4
[output]
save_every = 50
"""


def _tray(path):
    """An open box of five zero-thickness rectangles (no lid): x, z in [0.04, 0.26], floor at
    y = 0.1, walls to y = 0.26."""
    import trimesh

    lo, hi = np.asarray([0.04, 0.1, 0.04]), np.asarray([0.26, 0.26, 0.26])
    box = trimesh.creation.box(bounds=[lo, hi])
    top = box.triangles_center[:, 1] > hi[1] - 1e-9
    tray = trimesh.Trimesh(box.vertices, box.faces[~top], process=False)
    assert not tray.is_watertight
    tray.export(path)


@pytest.mark.float32
def test_an_open_sheet_holds_water_and_stays_open(tmp_path):
    """Water dropped into a tray made of one open sheet: none passes its floor or walls (a
    crossing would be counted and would put fluid below the floor), and the tray has no lid
    (fluid seeded above the rim is not dropped or pushed)."""
    path = tmp_path / "tray.obj"
    _tray(path)
    scene = _scene(TRAY.format(file=path))
    built, frames = _run(scene)
    final = np.asarray(frames[-1].state.position)
    assert len(final) == 81 * 5  # 9 x 5 x 9 seeded: nothing dropped, no lid in the way
    assert final[:, 1].min() > 0.1  # above the floor
    assert (np.abs(final[:, [0, 2]] - 0.15) < 0.11).all()  # inside the walls
    assert int(frames[-1].state.leaks) == 0
    # Fluid above the rim: a column dropped from there falls in (the top is open).
    high = dataclasses.replace(
        built.state,
        position=built.state.position + jnp.asarray([0.0, 0.06, 0.0], jnp.float32),
    )
    sim = simulator_for(built.config)
    neighbors = sim.allocate_run(high)
    out, _ = sim.rollout(built.params, high, neighbors, 30, checkpoint=False)
    assert np.asarray(out.position)[:, 1].max() < 0.26


# ----------------------------------------------------------------------------- gradients

MOVING = """
dim = 2
steps = 12
[domain]
min = [0.0, 0.0]
max = [0.4, 0.3]
[particles]
spacing = 0.02
[[fluid]]
min = [0.0, 0.0]
max = [0.14, 0.14]
[[static]]
name = "paddle"
min = [0.16, 0.04]
max = [0.2, 0.14]
[[motion]]
group = "paddle"
[[motion.keys]]
t = 0.0
[[motion.keys]]
t = 0.05
translation = [-0.03, 0.0]
rotation = [30.0]
[solver]
dt = 0.004
iterations = 4
[physics]
friction = 0.05
[output]
save_every = 12
"""


def test_forward_mode_through_a_block_scene_is_finite_and_central_differences():
    """Water resting on the floor beside a box: the wall clamps a bottom particle's
    prediction back onto itself, a move of exactly 0, which the body's trace takes the
    length of. Forward mode through 8 steps (in a scan, as `jpbf fit` runs it) of
    d(mean x)/d(XSPH c) is finite and agrees with central differences (float64)."""
    built = build(block_scene(steps=8), dtype="float64")
    config = dataclasses.replace(built.config, derivatives="forward")
    sim = simulator_for(config)
    neighbors = sim.allocate(built.state, capacity=64)

    def mean_x(c):
        final, _ = sim.rollout(
            built.params.replace(viscosity=c), built.state, neighbors, 8, checkpoint=False
        )
        return jnp.mean(final.position[:, 0])

    c = built.params.viscosity
    _, tangent = jax.jit(lambda c: jax.jvp(mean_x, (c,), (jnp.ones_like(c),)))(c)
    f, eps = jax.jit(mean_x), 1e-4
    central = (f(c + eps) - f(c - eps)) / (2 * eps)
    assert np.isfinite(float(tangent)) and abs(float(central)) > 1e-7
    np.testing.assert_allclose(float(tangent), float(central), rtol=1e-3)


@pytest.mark.parametrize("law", ["viscous", "drag"])
def test_pose_and_friction_gradients_match_central_differences(law):
    """d(mean x of the fluid after 12 steps)/d(key translation, key rotation, pivot,
    friction), float64, against central differences of the same rollout (the pose
    through the viscous law's scene; the drag law's friction alone)."""
    # float64 (the test session enables x64: conftest).
    text = (
        MOVING
        if law == "viscous"
        else MOVING.replace("friction = 0.05", 'friction = 0.05\nfriction_law = "drag"')
    )
    built = build(_scene(text), dtype="float64")
    assert built.config.friction_law == law
    config = dataclasses.replace(built.config, pair_backend="jax")
    assert config.bodies and config.bodies[0].motion == 0 and config.friction
    sim = simulator_for(config)
    neighbors = sim.allocate(built.state, capacity=64)

    def loss(params):
        final, _ = sim.rollout(params, built.state, neighbors, 12, checkpoint=False)
        fluid = ~built.state.static
        return jnp.sum(jnp.where(fluid, final.position[:, 0], 0.0)) / jnp.sum(fluid)

    grads = jax.jit(jax.grad(loss))(built.params)
    f = jax.jit(loss)
    # A box's density weights lattice cells by their fraction inside it: piecewise linear
    # in the positions, so a central difference must stay within one piece (at 1e-4 m it
    # spans kinks and is off by 0.3 %; at 1e-6 and 1e-7 m it agrees to 1e-9; the rotation
    # likewise at 1e-3 degrees, not at 1e-2).
    checks = [
        ("motion_translation", (0, 1, 0), 1e-6),
        ("motion_rotation", (0, 1, 0), 1e-3),
        ("motion_pivot", (0, 1), 1e-6),
        ("friction", (), 1e-3),
    ]
    if law == "drag":
        checks = checks[-1:]
    for name, index, eps in checks:
        value = getattr(built.params, name)
        plus = built.params.replace(**{name: value.at[index].add(eps)})
        minus = built.params.replace(**{name: value.at[index].add(-eps)})
        central = (f(plus) - f(minus)) / (2 * eps)
        analytic = getattr(grads, name)[index]
        assert abs(float(central)) > 1e-6, name  # the loss does depend on it
        np.testing.assert_allclose(float(analytic), float(central), rtol=2e-3, err_msg=name)


@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_the_native_path_s_gradient_with_bodies_is_the_pure_jax_one():
    """With bodies the compiled passes take the pure-JAX passes' derivatives: the friction
    gradient through a native run equals the pure-JAX run's."""
    built = build(_scene(MOVING))
    values = {}
    for backend in ("native", "jax"):
        config = dataclasses.replace(built.config, pair_backend=backend)
        sim = simulator_for(config)
        neighbors = sim.allocate(built.state, capacity=64)

        def loss(params):
            final, _ = sim.rollout(params, built.state, neighbors, 12)
            return jnp.mean(final.position[:, 0])

        values[backend] = jax.jit(jax.grad(loss))(built.params)
    for name in ("friction", "motion_translation", "viscosity"):
        np.testing.assert_allclose(
            np.asarray(getattr(values["native"], name)),
            np.asarray(getattr(values["jax"], name)),
            rtol=2e-3,
            atol=1e-6,
            err_msg=name,
        )


# ----------------------------------------------------------------------------- friction


@pytest.mark.float32
def test_friction_slows_a_flow_along_the_floor_and_not_a_resting_one():
    """Friction takes tangential speed from fluid flowing along the floor (the dam break's
    front is behind the frictionless one) and leaves water at rest at rest."""
    fronts = {}
    for friction in (0.0, 1.0):
        built, frames = _run(block_scene(steps=20, friction=friction))
        fronts[friction] = np.asarray(frames[-1].state.position)[:, 0].max()
    assert fronts[0.0] < 0.29  # not yet at the block
    assert fronts[1.0] < fronts[0.0] - 0.005
    config = dataclasses.replace(build(block_scene(friction=0.1)).config, bodies=())
    velocity = jnp.zeros((3, 2), jnp.float32)
    position = jnp.asarray([[0.1, 0.01], [0.2, 0.15], [0.01, 0.2]], jnp.float32)
    params = build(block_scene(friction=0.1)).params
    state = build(block_scene()).state
    change = bodies.friction_change(params, state, position, velocity, None, config)
    np.testing.assert_array_equal(np.asarray(change), 0.0)
    moving = jnp.asarray([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]], jnp.float32)
    change = np.asarray(bodies.friction_change(params, state, position, moving, None, config))
    assert change[0, 0] < 0 and change[0, 1] == 0  # along the floor: slowed, not lifted
    assert change[1, 0] == 0  # far from every wall
    assert change[2, 1] < 0 and change[2, 0] == 0  # along the left wall


@pytest.mark.parametrize("spacing", [0.02, 0.01])
def test_the_drag_law_takes_the_wall_s_stress_at_any_spacing(spacing):
    """A 2D lattice block sliding at u along the floor, out of reach of every other wall:
    the drag law's momentum taken in one step, Σ m Δv / dt, is the wall shear stress
    ρ0 C_f u² over the block's length, at two spacings."""
    text = (
        BLOCK.format(steps=1, boundary="implicit", friction=0.01)
        .replace("friction = 0.01", 'friction = 0.01\nfriction_law = "drag"')
        .replace("spacing = 0.02", f"spacing = {spacing}")
    )
    built = build(_scene(text))
    config = dataclasses.replace(built.config, bodies=())
    length, u = 0.2, 0.5
    columns = np.arange(round(length / spacing)) * spacing + 0.2 + spacing / 2
    rows = (np.arange(6) + 0.5) * spacing  # beyond the floor's reach from the third row
    position = jnp.asarray(np.stack(np.meshgrid(columns, rows, indexing="ij"), -1).reshape(-1, 2))
    velocity = jnp.zeros_like(position).at[:, 0].set(u)
    change = bodies.friction_change(built.params, built.state, position, velocity, None, config)
    mass = float(built.state.mass[0])
    taken = -mass * float(jnp.sum(change[:, 0])) / float(built.params.dt)
    stress = 1000.0 * 0.01 * u * u * length
    assert taken == pytest.approx(stress, rel=0.02)
    assert float(jnp.max(jnp.abs(change[:, 1]))) == 0.0  # along the floor only


def test_solver_step_has_no_body_code_without_bodies():
    """A scene without bodies compiles none of it (no trace, no planes, no leak count)."""
    built = build(block_scene(boundary="particles"))
    assert built.config.bodies == () and built.state.leaks is None
    sim = simulator_for(built.config)
    neighbors = sim.allocate(built.state)
    text = str(jax.make_jaxpr(sim.step)(built.params, built.state, neighbors))
    assert "bodies" not in text
    assert solver.pair_backend(built.config) in ("native", "jax")


DRUM = """
dim = 3
duration = 1.0
[domain]
min = [0.0, 0.0, 0.0]
max = [0.24, 0.24, 0.12]
[particles]
spacing = 0.01
[[mesh]]
file = "{file}"
role = "container"
name = "drum"
translation = [0.12, 0.12, 0.06]
[[mesh]]
file = "{file}"
role = "fluid"
name = "water"
translation = [0.12, 0.12, 0.06]
clip_max = [0.24, 0.12, 0.12]
[[motion]]
group = "drum"
pivot = [0.12, 0.12, 0.06]
[[motion.keys]]
t = 0.0
[[motion.keys]]
t = 0.5
rotation = [0.0, 0.0, 90.0]
[[motion.keys]]
t = 1.0
rotation = [0.0, 0.0, 180.0]
[solver]
dt = 0.004
iterations = 4
[physics]
friction = {friction}
[output]
save_every = 125
"""


@pytest.mark.slow  # two 3D runs of 250 steps with a moving mesh field (make test-slow)
def test_a_turning_drum_drags_its_water_round(tmp_path):
    """A closed drum (a cylinder mesh, axis z, 9 spacings in radius) half full, turned at
    0.5 rev/s for 1 s: with friction the water turns with it, without friction barely; neither
    leaks. The turn is the water's angular momentum about the axis over Σ r² (the rigid
    rotation's, docs/boundaries.md's L / L_rigid times the drum's rate): about 0.4 of the
    drum's with friction, 0.06 without. A mean of each particle's own angular velocity
    would weigh the particles near the axis by 1/r². At 4.5 spacings a radius the
    frictionless drum itself carries the water at about 0.3 of a rigid rotation."""
    import trimesh

    path = tmp_path / "drum.obj"
    trimesh.creation.cylinder(radius=0.09, height=0.08, sections=48).export(path)
    spin = {}
    for friction in (0.0, 0.5):
        built, frames = _run(_scene(DRUM.format(file=path, friction=friction)))
        state = frames[-1].state
        x = np.asarray(state.position)[:, :2] - 0.12
        v = np.asarray(state.velocity)[:, :2]
        momentum = np.sum(x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0])
        spin[friction] = float(momentum / np.sum(x * x))  # rad/s
        assert int(state.leaks) == 0
        assert np.linalg.norm(x, axis=1).max() < 0.09
    drum = np.pi  # rad/s
    assert spin[0.5] > 0.05 * drum, spin
    assert spin[0.5] > 3 * abs(spin[0.0]), spin


def test_jpbf_run_runs_a_scene_whose_motion_moves_an_implicit_body(tmp_path):
    """`wine_bottle`'s bottle is an implicit body on a motion: the run's leak map has no
    particles of it to leave out, and the run completes with its frames' leak counts."""
    import jpbf

    scene = jpbf.load("wine_bottle", {"duration": 0.008, "output.save_every": 2})
    summary = jpbf.run(scene, tmp_path / "wine.h5", progress=False)
    assert summary.frames_written == 2  # steps 0 and 2
    assert jpbf.read(tmp_path / "wine.h5")["leaks"].max() == 0


@pytest.mark.float32
@pytest.mark.skipif(not native.available(), reason="compiled kernels not built")
def test_the_fused_body_calls_are_the_calls_they_stand_for(sphere_file, monkeypatch):
    """fields.cc's contact read (a body's trace and its density map's read at the move's end in
    one pass) against the two compiled calls it stands for, to the bit, on moves in, out,
    through and beside a sphere's shell, and under vmap with the start unbatched; its
    derivatives the pure-JAX pair's; PushAll (both rounds of the push out in one call, with
    and without the trace's floors) against the rounds of reads it stands for, to rounding
    (x + push·n: XLA contracts it into an FMA where optimising, the compiled call does not),
    and its derivative the pure-JAX rounds'; and 10 steps of the sphere under turning
    gravity with the fused calls and without them, to a thousandth of a spacing (a rounding
    grows by chaos: in the bunny 3·10⁻⁷ m at 10 steps, 1.4 mm at 20)."""
    scene = _scene(SPHERE.format(file=sphere_file, duration=0.04, turn=0.02))
    built = build(scene)
    body = built.config.bodies[0]
    assert bodies.fused_contact(body, compiled=True)
    rng = np.random.default_rng(7)
    n = 4000
    start = np.full(3, 0.15) + rng.uniform(-0.14, 0.14, (n, 3))
    end = jnp.asarray(start + rng.normal(0.0, 0.02, (n, 3)), jnp.float32)
    start = jnp.asarray(start, jnp.float32)
    margin, steps = 0.005, bodies.TRACE_STEPS

    def fused(a, b):
        return bodies._compiled_contact(body, margin, steps, a, b)

    def separate(a, b):
        point, d, normal = bodies.trace(body, a, b, margin, steps, compiled=True)
        return (point, d, normal, *bodies.sample_field(body.density, b, compiled=True))

    for f, s in zip(jax.jit(fused)(start, end), jax.jit(separate)(start, end)):
        np.testing.assert_array_equal(f, s)
    shifted = jnp.stack([end, end + 0.002])
    batched = jax.jit(jax.vmap(lambda b: fused(start, b)[3]))(shifted)
    np.testing.assert_array_equal(batched[1], jax.jit(separate)(start, end + 0.002)[3])

    def loss(x, compiled):
        contact = (
            fused if compiled else functools.partial(bodies._pure_contact, body, margin, steps)
        )
        point, d, normal, delta, slope = contact(x, end)
        return (
            jnp.sum(jnp.sin(30.0 * point))
            + jnp.sum(d * normal[:, 0])
            + jnp.sum(delta * slope[:, 1])
        )

    gradient = jax.jit(jax.grad(loss), static_argnums=1)
    np.testing.assert_allclose(gradient(start, True), gradient(start, False), rtol=1e-4, atol=1e-3)

    config, params = built.config, built.params
    assert bodies.fused_push(config)
    state = _fluid_at(built.state, np.asarray(start))
    _, reach = bodies.contact_planes(params, state, end, config)
    final = end + jnp.asarray(rng.normal(0.0, 0.001, end.shape), jnp.float32)

    def push(x, fused, floors):
        with monkeypatch.context() as patch:
            patch.setattr(bodies, "fused_push", lambda config: fused)
            return bodies.project_out(params, state, x, config, reach=reach if floors else None)

    pushes = {
        (f, g): jax.jit(push, static_argnums=(1, 2))(final, f, g) for f in (0, 1) for g in (0, 1)
    }
    for key, pushed in pushes.items():
        np.testing.assert_allclose(pushed, pushes[(0, 0)], rtol=0, atol=1e-6, err_msg=str(key))
    assert (np.abs(np.asarray(pushes[(0, 0)] - final)).max(axis=1) > 0).sum() > 50
    push_loss = lambda x, fused: jnp.sum(jnp.sin(30.0 * push(x, fused, True)))  # noqa: E731
    push_gradient = jax.jit(jax.grad(push_loss), static_argnums=1)
    np.testing.assert_allclose(
        push_gradient(final, True), push_gradient(final, False), rtol=1e-4, atol=1e-3
    )

    runs = {}
    for label in ("fused", "separate"):
        if label == "separate":
            monkeypatch.setattr(bodies, "fused_contact", lambda body, compiled: False)
            monkeypatch.setattr(bodies, "fused_push", lambda config: False)
        sim = Simulator(built.config)  # its own compilation, traced with the patch
        runs[label] = list(sim.frames(built.params, built.state, scene.steps, scene.steps))[-1]
    spacing = built.config.spacing
    np.testing.assert_allclose(
        runs["fused"].state.position, runs["separate"].state.position, atol=1e-3 * spacing
    )
