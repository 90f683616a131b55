"""`jpbf mesh`: surface meshes of a trajectory's frames."""

from __future__ import annotations

from jpbf.cli.common import (
    UsageError,
)


def add_parser(sub) -> None:
    mesh = sub.add_parser("mesh", help="surface meshes of a trajectory's frames (marching cubes)")
    mesh.add_argument("file")
    mesh.add_argument("--frames", help="all (default), K, A,B,C or START:STOP[:STEP]")
    mesh.add_argument(
        "--method",
        choices=("sph", "distance"),
        default="sph",
        help="sph: colour field (default); distance: distance to the nearest particle",
    )
    mesh.add_argument("--format", choices=("ply", "obj"), default="ply")
    mesh.add_argument(
        "--out", help="directory for frame_KKKKK.ply files (default: RUN_mesh/ beside RUN.h5)"
    )
    mesh.add_argument("--force", action="store_true", help="overwrite existing mesh files")


def cmd_mesh(args) -> int:
    from jpbf.io.surface import default_mesh_folder, write_meshes

    out = args.out or default_mesh_folder(args.file)

    def report(k, path, surface):
        m = surface.mesh
        print(
            f"frame {k}: {len(m.vertices)} vertices, {len(m.faces)} faces, "
            f"{'watertight' if m.is_watertight else 'not watertight'}, volume "
            f"{m.volume if m.is_watertight else float('nan'):.4g} m³, "
            f"{surface.seconds:.2f} s -> {path}",
            flush=True,
        )

    try:
        written = write_meshes(
            args.file,
            out,
            args.frames,
            args.method,
            args.format,
            force=args.force,
            report=report,
        )
    except ValueError as err:
        from jpbf.io import TrajectoryError

        if isinstance(err, TrajectoryError):
            raise
        raise UsageError(str(err)) from None
    print(f"wrote {len(written)} meshes to {out}")
    return 0
