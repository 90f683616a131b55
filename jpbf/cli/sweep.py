"""`jpbf sweep`: a grid of scene-key values as batched members."""

from __future__ import annotations

import sys

from jpbf.cli.common import (
    UsageError,
    _overrides,
    _set_values,
    writable_output,
)


def add_parser(sub) -> None:
    sweep = sub.add_parser("sweep", help="run a grid of scene-key values as batched members")
    sweep.add_argument("scene", help="a built-in scene name or a TOML file")
    sweep.add_argument(
        "--grid",
        action="append",
        required=True,
        metavar="KEY=V1,V2,...",
        help="values of one scene key (repeatable; members are the product)",
    )
    sweep.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key for every member",
    )
    sweep.add_argument(
        "--preset", help="solver preset applied to every member before --set and --grid"
    )
    sweep.add_argument("--steps", type=int, help="number of steps (overrides the scene)")
    sweep.add_argument("--duration", type=float, help="simulated seconds (overrides the scene)")
    sweep.add_argument(
        "--reference",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="settings of a converged reference run (e.g. solver.iterations=40); "
        "adds each member's distance to it",
    )
    sweep.add_argument("--precision", choices=("float32", "float64"), default="float32")
    sweep.add_argument("--out", required=True, help="directory for sweep.csv and sweep.h5")
    sweep.add_argument("--force", action="store_true", help="overwrite existing results")
    sweep.add_argument("--quiet", action="store_true", help="no progress output")


def cmd_sweep(args) -> int:
    from pathlib import Path

    from jpbf import scene as scene_mod
    from jpbf.studies import sweep as sweep_mod

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out '{out}' is a file; name a directory for sweep.csv and sweep.h5")
    grid = sweep_mod.parse_grid(args.grid)
    reference = None
    if args.reference is not None:
        reference = _set_values(args.reference, "--reference")
    for values in sweep_mod.members(grid):  # every member's scene valid before --out is made
        scene_mod.load(args.scene, {**_overrides(args), **values})
        if reference is not None:
            scene_mod.load(args.scene, {**_overrides(args), **values, **reference})
    for name in ("sweep.csv", "sweep.h5"):  # checked before any work, so no result is lost
        writable_output(out / name, args.force)
    if args.precision == "float64":
        from jpbf.simulate.runner import enable_float64

        enable_float64()

    next_report: dict = {}

    def progress(group, groups, step, steps):
        # Every step on a terminal; off one, a line at each tenth of a group's steps.
        if args.quiet or (
            not sys.stderr.isatty() and step < next_report.get(group, 0) and step != steps
        ):
            return
        next_report[group] = step + max(1, steps // 10)
        print(f"group {group + 1}/{groups}: step {step}/{steps}", file=sys.stderr, flush=True)

    results = sweep_mod.sweep(
        args.scene, grid, _overrides(args), args.precision, reference, progress=progress
    )
    csv_path, h5_path = sweep_mod.write_results(results, grid, out, force=args.force)
    keys = [k for k, _ in grid]
    print(
        " ".join(f"{k:>18}" for k in keys) + f" {'status':>10} {'s/sim s':>9} {'err mean':>9} "
        f"{'err max':>9} {'ref dist':>9} {'front':>7}"
    )
    for r in results:
        print(
            " ".join(f"{str(r.values[k]):>18}" for k in keys) + f" {r.status:>10} "
            f"{r.wall_seconds_per_simulated_second:9.3g} {r.density_error_mean:9.3%} "
            f"{r.density_error_max:9.3%} {r.reference_distance:9.3g} {r.front_error:7.3g}"
        )
    failed = sum(r.status != "ok" for r in results)
    print(f"{len(results)} members ({failed} failed) -> {csv_path}, {h5_path}")
    return 0
