"""Surface reconstruction: jpbf.io.surface (SPH colour field and distance field, marching cubes
from scikit-image) against splashsurf (`pysplashsurf`, Rust) on the same frames.

    python experiments/surface_bench.py TRAJECTORY.h5 [--frames SPEC] [--out results.json]
    python experiments/surface_bench.py --pools

Reports, per frame and method: wall time, vertices, faces, watertight (trimesh), volume
against N·spacing³. splashsurf is not a jpbf dependency: `pip install pysplashsurf` into
the environment that runs this script (it is skipped with a note if absent). Both colour
fields use a compact support of 2 spacings, a threshold of 0.5 and voxels of half a spacing;
splashsurf's particle radius is spacing/2 (its particles are spheres of the lattice volume).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def splashsurf(points, spacing):
    import pysplashsurf
    import trimesh

    radius = 0.5 * spacing
    t0 = time.perf_counter()
    result = pysplashsurf.reconstruct_surface(
        np.ascontiguousarray(points, np.float64),
        particle_radius=radius,
        rest_density=1000.0,
        # In multiples of the particle radius (this release's reconstruct_surface, despite its
        # docstring: absolute values gave one tiny blob per particle, volume ≈ 0):
        smoothing_length=spacing / radius,  # support 2·smoothing_length = 2 spacings, as jpbf's h
        cube_size=0.5 * spacing / radius,
        iso_surface_threshold=0.5,
        multi_threading=True,
    )
    mesh = result.mesh
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    seconds = time.perf_counter() - t0
    return trimesh.Trimesh(vertices, faces, process=True), seconds


def splashsurf_defaults(points, spacing):
    """splashsurf at its command line's defaults, the particle radius half a spacing:
    smoothing length 2 radii (a compact support of 2 spacings), cubes of half a radius, and
    an iso-surface threshold of 0.6."""
    import pysplashsurf
    import trimesh

    result = pysplashsurf.reconstruct_surface(
        np.ascontiguousarray(points, np.float64),
        particle_radius=0.5 * spacing,
        rest_density=1000.0,
        smoothing_length=2.0,
        cube_size=0.5,
        iso_surface_threshold=0.6,
        multi_threading=True,
    )
    mesh = result.mesh
    return trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)


def pool(seed, layers, drop, jitter, spacing=0.01):
    """A resting pool `layers` particles deep, 30 × 30 wide, `drop` of its lattice points
    taken out at random and the rest moved by Gaussian noise of `jitter` spacings (the
    pools of tests/test_surface.py)."""
    rng = np.random.default_rng(seed)
    across = (np.arange(30) + 0.5) * spacing
    deep = (np.arange(layers) + 0.5) * spacing
    points = np.stack(np.meshgrid(across, deep, across, indexing="ij"), -1).reshape(-1, 3)
    points = points[rng.random(len(points)) > drop]
    return points + rng.normal(0.0, jitter * spacing, points.shape)


def pools(out):
    """`--pools`: thin irregular pools through jpbf's colour field (each particle its own
    volume, and every particle the lattice's) and splashsurf at its defaults: the Euler
    number (2: one closed surface with no hole), the pieces, the volume over N s³."""
    import datetime

    from provenance import provenance

    from jpbf.io.surface import colour_field, reconstruct

    spacing, rows = 0.01, []

    def described(mesh, points):
        parts = mesh.split(only_watertight=False)
        return dict(
            euler=int(mesh.euler_number),
            pieces=len(parts),
            holes=int(sum(max(0, (2 - p.euler_number) // 2) for p in parts)),
            volume_ratio=round(abs(float(mesh.volume)) / (len(points) * spacing**3), 3),
        )

    for layers, drop, jitter in ((1, 0.0, 0.1), (2, 0.1, 0.15), (3, 0.1, 0.2), (3, 0.2, 0.25)):
        for seed in range(4):
            import trimesh
            from skimage.measure import marching_cubes

            points = pool(seed, layers, drop, jitter, spacing)
            field, origin, cell = colour_field(points, spacing, volumes="lattice")
            vertices, faces, _, _ = marching_cubes(field, 0.5, spacing=(cell,) * 3)
            lattice = trimesh.Trimesh(vertices, faces, process=True)
            row = dict(layers=layers, dropped=drop, jitter=jitter, seed=seed)
            row["jpbf"] = described(reconstruct(points, spacing).mesh, points)
            row["jpbf, lattice volumes"] = described(lattice, points)
            row["splashsurf defaults"] = described(splashsurf_defaults(points, spacing), points)
            rows.append(row)
            print(row, flush=True)
    report = {
        "command": "python experiments/surface_bench.py --pools",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "provenance": provenance(),
        "rows": rows,
    }
    with open(out, "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {out}")


def main():
    import trimesh  # noqa: F401
    from provenance import provenance

    from jpbf.io import Trajectory
    from jpbf.io.surface import fluid_positions, parse_frames, reconstruct

    ap = argparse.ArgumentParser()
    ap.add_argument("trajectory", nargs="?")
    ap.add_argument("--pools", action="store_true", help="thin pools: holes against splashsurf")
    ap.add_argument("--frames", default="::5")
    ap.add_argument("--out", default="experiments/results/surface_bench.json")
    args = ap.parse_args()
    if args.pools:
        return pools("experiments/results/surface_pools.json")
    if args.trajectory is None:
        ap.error("a trajectory is needed (or --pools)")
    try:
        import pysplashsurf  # noqa: F401

        have_splash = True
    except ImportError as err:
        have_splash = False
        print(f"splashsurf skipped: {err}")
    rows = []
    with Trajectory(args.trajectory) as traj:
        spacing = float(traj.attrs["spacing"])
        h = float(traj.attrs["kernel_radius"])
        for k in parse_frames(args.frames, traj.n_frames):
            points = fluid_positions(traj, k)
            reference = len(points) * spacing**3
            results = {}
            for method in ("sph", "distance"):
                s = reconstruct(points, spacing, method, kernel_radius=h)
                results[f"jpbf-{method}"] = (s.mesh, s.seconds)
            if have_splash:
                results["splashsurf"] = splashsurf(points, spacing)
            for name, (mesh, seconds) in results.items():
                row = dict(
                    frame=k,
                    particles=len(points),
                    method=name,
                    seconds=round(seconds, 4),
                    vertices=len(mesh.vertices),
                    faces=len(mesh.faces),
                    watertight=bool(mesh.is_watertight),
                    volume_ratio=round(float(mesh.volume / reference), 4)
                    if mesh.is_watertight
                    else None,
                )
                rows.append(row)
                print(row, flush=True)
    summary = {}
    for name in sorted({r["method"] for r in rows}):
        mine = [r for r in rows if r["method"] == name]
        summary[name] = dict(
            frames=len(mine),
            mean_seconds=float(np.mean([r["seconds"] for r in mine])),
            watertight=sum(r["watertight"] for r in mine),
            mean_vertices=float(np.mean([r["vertices"] for r in mine])),
            mean_volume_ratio=float(
                np.mean(
                    [r["volume_ratio"] for r in mine if r["volume_ratio"] is not None] or [np.nan]
                )
            ),
        )
    for name, s in summary.items():
        print(
            f"{name:16s} {s['mean_seconds'] * 1000:8.1f} ms/frame  "
            f"watertight {s['watertight']}/{s['frames']}  "
            f"vertices {s['mean_vertices']:.0f}  volume/(N·s³) {s['mean_volume_ratio']:.3f}"
        )
    with open(args.out, "w") as f:
        report = {"trajectory": args.trajectory, "rows": rows, "summary": summary}
        json.dump(report | {"provenance": provenance()}, f, indent=1)


if __name__ == "__main__":
    main()
