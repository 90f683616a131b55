"""Surface reconstruction: jpbf.io.surface (SPH colour field and distance field, marching cubes
from scikit-image) against splashsurf (`pysplashsurf`, Rust) on the same frames.

    python experiments/surface_bench.py TRAJECTORY.h5 [--frames SPEC] [--out results.json]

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


def main():
    import trimesh  # noqa: F401

    from jpbf.io import Trajectory
    from jpbf.io.surface import fluid_positions, parse_frames, reconstruct

    ap = argparse.ArgumentParser()
    ap.add_argument("trajectory")
    ap.add_argument("--frames", default="::5")
    ap.add_argument("--out", default="experiments/results/surface_bench.json")
    args = ap.parse_args()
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
        json.dump({"trajectory": args.trajectory, "rows": rows, "summary": summary}, f, indent=1)


if __name__ == "__main__":
    main()
