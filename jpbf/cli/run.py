"""`jpbf run`: simulate a scene into an HDF5 trajectory."""

from __future__ import annotations

import sys

from jpbf.cli.common import (
    UsageError,
    _overrides,
    writable_output,
)


def add_parser(sub) -> None:
    run = sub.add_parser("run", help="simulate a scene into an HDF5 trajectory")
    run.add_argument("scene", help="a built-in scene name (see `jpbf scenes`) or a TOML file")
    run.add_argument("--out", help="trajectory file (default out/SCENE.h5)")
    length = run.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, help="number of steps (overrides the scene)")
    length.add_argument("--duration", type=float, help="simulated seconds (overrides the scene)")
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key, e.g. --set solver.iterations=8 (repeatable)",
    )
    run.add_argument(
        "--preset",
        help="solver preset from the speed-accuracy measurement "
        "(fast, balanced, accurate); --set overrides it",
    )
    run.add_argument("--precision", choices=("float32", "float64"), default="float32")
    run.add_argument("--resume", metavar="FILE", help="finish an interrupted trajectory")
    run.add_argument("--force", action="store_true", help="overwrite an existing output file")
    run.add_argument("--quiet", action="store_true", help="no progress output")
    run.add_argument(
        "--xdmf",
        action="store_true",
        help="keep OUT.xmf (ParaView's XDMF reader) up to date with the frames written",
    )


def cmd_run(args) -> int:
    from pathlib import Path

    from jpbf import scene as scene_mod

    scene = scene_mod.load(args.scene, _overrides(args))
    if args.resume and args.out and Path(args.out) != Path(args.resume):
        raise UsageError("--resume FILE continues FILE itself; drop --out")
    out = args.resume or args.out or f"out/{scene.data['name']}.h5"
    if not args.resume:
        writable_output(out, args.force)
    from jpbf.simulate import runner

    if args.precision == "float64":
        runner.enable_float64()
    summary = runner.run(
        scene,
        out,
        precision=args.precision,
        force=args.force,
        resume=bool(args.resume),
        progress=not args.quiet,
        xdmf=args.xdmf,
    )
    rate = summary.steps / summary.wall_seconds if summary.wall_seconds > 0 else float("nan")
    print(
        f"{scene.data['name']}: {summary.particles} particles ({summary.fluid_particles} fluid), "
        f"{summary.steps} steps in {summary.wall_seconds:.1f} s ({rate:.1f} steps/s, first chunk "
        f"with compilation {summary.compile_seconds:.1f} s), density error mean "
        f"{summary.density_error_mean:.3%} max {summary.density_error_max:.3%}, "
        f"{summary.frames_written} frames -> {summary.path}"
    )
    for line in summary.warnings:
        print(f"warning: {line}", file=sys.stderr)
    return 0
