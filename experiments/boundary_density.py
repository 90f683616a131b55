"""How well one tangent plane's rest lattice stands for a body's, and a box's lattice cells
(`bodies.box_fraction`) for a box's: at a face, an edge, a corner
and a curved surface.

    python experiments/boundary_density.py

A fluid particle on the rest lattice at distance d from a body should read ρ0: its fluid
neighbours plus the body's share φ. The exact share is the lattice continued into the body,
Σ W(x − x_k)/S over the lattice points x_k inside it (brute force, float64); the step uses
`bodies.planar_fraction` of the particle's distance, as if the body were the half-space
beyond its tangent plane (one plane per body: two bodies meeting in a corner give two).
For each place the table gives the planar φ against the exact one, and the ρ/ρ0 the
particle would read (fluid neighbours outside the body + planar φ); where the place is made
of `[[static]]` boxes, also the boxes' own share (`box_phi`), which the step uses for boxes.
3D, spacing 0.01 m, h = 0.02 m. Writes results/boundary_density.json.
"""

from __future__ import annotations

import datetime
import itertools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from provenance import provenance  # noqa: E402

from jpbf.physics import bodies, density_maps, kernels  # noqa: E402
from jpbf.physics.state import Config, lattice_constants  # noqa: E402

RESULTS = Path(__file__).parent / "results"
SPACING, H, DIM = 0.01, 0.02, 3


def lattice_around(point):
    """Lattice points (spacing SPACING, through `point`) within h of it, [M, 3]."""
    reach = int(np.ceil(H / SPACING)) + 1
    offsets = np.asarray(list(itertools.product(range(-reach, reach + 1), repeat=DIM)), float)
    points = point + SPACING * offsets
    return points[np.sum((points - point) ** 2, axis=1) < H * H]


def share(point, inside):
    """Σ W/S over the lattice points around `point` that `inside` marks, and those it
    does not (the particle's fluid neighbours, self included)."""
    points = lattice_around(point)
    r2 = np.sum((points - point) ** 2, axis=1)
    w = kernels.poly6_constant(DIM, H) * (H * H - r2) ** 3
    s = lattice_constants(DIM, SPACING, H).kernel_sum
    mask = inside(points)
    return float(np.sum(w[mask]) / s), float(np.sum(w[~mask]) / s)


# The density map's node spacings (the default for a mesh at this spacing is 0.005 m).
MAP_CELLS = (0.01, 0.005)


def map_phi(distance, point, cell, config):
    """φ of a density map (`density_maps`) built from D on a grid around `point` whose
    nodes sit 0.37 cells off it (a mesh's grid is not aligned with the lattice)."""
    n = int(np.ceil(2 * (H + 4 * cell) / cell)) + 1
    origin = point - (n // 2 + 0.37) * cell
    axes = [origin[a] + cell * np.arange(n) for a in range(DIM)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    delta = density_maps.density_distance(distance(grid), cell, DIM, SPACING, H)
    field = bodies.SampledField(tuple(origin), cell, delta, "place")
    read, _ = bodies.sample_field(field, jnp.asarray([point]))
    return float(bodies.planar_fraction(read, config)[0][0])


def main():
    config = Config(DIM, 4, H, SPACING, (-2.0,) * DIM, (2.0,) * DIM)
    # A box body [0, 1]³ shifted so that the lattice continues into it: faces at x = 0 etc.
    # The fluid particle sits at distance d (the first layer: half a spacing) outside.
    rows = []
    half = 0.5 * SPACING

    def box_inside(points):
        return np.all(points < 0.0, axis=1)  # the octant x, y, z < 0 stands for the box

    def face_inside(points):
        return points[:, 0] < 0.0

    def edge_inside(points):
        return (points[:, 0] < 0.0) & (points[:, 1] < 0.0)

    radius = 0.05  # a sphere of 5 spacings: the particle outside it, and inside a shell of it

    def ball_inside(points):
        return np.linalg.norm(points, axis=1) < radius

    def hollow_inside(points):  # a spherical container: the body outside the radius
        return np.linalg.norm(points, axis=1) > radius

    places = {
        "face": (face_inside, [half, 0.3, 0.3], half),
        "convex edge": (edge_inside, [half, half, 0.3], np.sqrt(2) * half),
        "convex corner": (box_inside, [half, half, half], np.sqrt(3) * half),
        "concave edge (the fluid in a corner of two walls)": (
            lambda p: (p[:, 0] < 0.0) | (p[:, 1] < 0.0),
            [half, half, 0.3],
            half,
        ),
        "concave corner (three walls)": (
            lambda p: (p[:, 0] < 0.0) | (p[:, 1] < 0.0) | (p[:, 2] < 0.0),
            [half, half, half],
            half,
        ),
        "sphere r = 5 spacings, outside": (ball_inside, [radius + half, 0.0, 0.0], half),
        "sphere r = 5 spacings, inside (a container)": (
            hollow_inside,
            [radius - half, 0.0, 0.0],
            half,
        ),
    }
    # Two bodies (two boxes) meeting in a concave edge: each its own plane, summed.
    places["concave edge of two bodies (two planes)"] = (
        lambda p: (p[:, 0] < 0.0) | (p[:, 1] < 0.0),
        [half, half, 0.3],
        (half, half),
    )

    # The same places as `[[static]]` boxes (`bodies.box_fraction`, the lattice cells inside
    # each box), where the place is made of boxes: each box's share, summed.
    def box(lo, hi):
        return bodies.box_body("box", lo, hi)

    far = 1.0
    boxes = {
        "face": [box((-far, -far, -far), (0.0, far, far))],
        "convex edge": [box((-far, -far, -far), (0.0, 0.0, far))],
        "convex corner": [box((-far, -far, -far), (0.0, 0.0, 0.0))],
        "concave edge of two bodies (two planes)": [
            box((-far, -far, -far), (0.0, far, far)),
            box((0.0, -far, -far), (far, 0.0, far)),  # the floor begins where the wall ends
        ],
    }
    body_distances = {  # each place's body distance D, for its density map
        "face": lambda g: g[..., 0],
        "convex edge": lambda g: np.where(
            (g[..., 0] > 0) | (g[..., 1] > 0),
            np.hypot(np.maximum(g[..., 0], 0), np.maximum(g[..., 1], 0)),
            np.maximum(g[..., 0], g[..., 1]),
        ),
        "convex corner": lambda g: np.where(
            np.any(g > 0, axis=-1), np.linalg.norm(np.maximum(g, 0), axis=-1), g.max(-1)
        ),
        "concave edge (the fluid in a corner of two walls)": lambda g: np.minimum(
            g[..., 0], g[..., 1]
        ),
        "concave corner (three walls)": lambda g: g.min(-1),
        "sphere r = 5 spacings, outside": lambda g: np.linalg.norm(g, axis=-1) - radius,
        "sphere r = 5 spacings, inside (a container)": lambda g: (
            radius - np.linalg.norm(g, axis=-1)
        ),
    }
    for name, (inside, point, d) in places.items():
        exact, fluid = share(np.asarray(point, float), inside)
        mapped = {}
        if name in body_distances:
            for cell in MAP_CELLS:
                mapped[cell] = map_phi(body_distances[name], np.asarray(point, float), cell, config)
        in_boxes = None
        if name in boxes:
            at = jnp.asarray([point], jnp.float64)
            in_boxes = float(sum(bodies.box_fraction(b, at, config)[0][0] for b in boxes[name]))
        distances = jnp.atleast_1d(jnp.asarray(d))
        planar = float(jnp.sum(bodies.planar_fraction(distances, config)[0]))
        d = float(distances[0])
        rows.append(
            {
                "place": name,
                "distance_spacings": d / SPACING,
                "exact_phi": exact,
                "planar_phi": planar,
                "density_with_exact": fluid + exact,
                "density_with_planar": fluid + planar,
                "box_phi": in_boxes,
                "map_phi": {str(c): v for c, v in mapped.items()} or None,
                "density_with_map": {str(c): fluid + v for c, v in mapped.items()} or None,
            }
        )
        print(
            f"{name:48s} d = {d / SPACING:.2f} s: φ exact {exact:.4f}, planar {planar:.4f}; "
            f"ρ/ρ0 with planar φ {fluid + planar:.4f}"
            + ("" if in_boxes is None else f"; boxes' φ {in_boxes:.4f}")
            + "".join(f"; map at {c} m: φ {v:.4f}, ρ/ρ0 {fluid + v:.4f}" for c, v in mapped.items())
        )
    RESULTS.mkdir(exist_ok=True)
    report = {
        "command": "python experiments/boundary_density.py",
        "provenance": provenance(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "spacing": SPACING,
        "kernel_radius": H,
        "rows": rows,
    }
    (RESULTS / "boundary_density.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
