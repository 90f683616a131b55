"""The `jpbf` command (every option: `jpbf COMMAND --help`, or docs/cli.md).

    jpbf run SCENE [--out FILE] [--steps N | --duration T] [--set KEY=VALUE ...]
                   [--preset NAME] [--precision float64] [--resume FILE] [--force] [--quiet]
    jpbf sweep SCENE --grid KEY=V1,V2 [--grid ...] [--set ...] [--preset NAME]
                     [--reference KEY=VALUE ...] [--precision float64] --out DIR [--force]
    jpbf scenes [show NAME]
    jpbf info FILE
    jpbf render FILE [--frame K] [--color speed|density] [--surface] [--camera ELEV,AZIM]
                     [--clim LO,HI] [--size WxH] [--dpi N] [--title TEXT] [--engine vtk] --png OUT
    jpbf render FILE [--frames SPEC] [--fps N] [--color ...] [--surface] [...] --mp4 OUT
    jpbf mesh FILE [--frames SPEC] [--method sph|distance] [--format ply|obj] [--out DIR]
    jpbf view SCENE [--frames N] [--unlock-at K] [--screenshot PNG]
    jpbf observe TRAJ.h5 --as front|height|occupancy [--pixel P] [--noise S] --out OBS
    jpbf fit TARGET --scene SCENE --params KEY,KEY [--bounds KEY=LO,HI ...]
                    [--design sobol|lhs|grid] [--design-points N] [--starts K]
                    [--horizons F,F] [--noise S] [--loss NAME] [--window F]
                    [--precision float64] [--steps N] [--set ...] --out FIT.json

Exit status: 0 done, 1 a run that could not go on (frames before it kept), 2 bad input (one
line on stderr starting `error:`, nothing written), 128 + the signal's number interrupted (130
for Ctrl-C, SIGINT; 143 for SIGTERM).

The command keeps XLA's compiled programs in a cache on disk (`$JPBF_CACHE_DIR`, by default
`~/.cache/jpbf/xla`; `JPBF_CACHE_DIR=off` turns it off): a second run or fit of the same scene
loads them instead of compiling again.
"""

from __future__ import annotations

import argparse
import os
import sys

EXIT_BAD_INPUT = 2
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jpbf", description="Differentiable Position Based Fluids in JAX.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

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

    scenes = sub.add_parser("scenes", help="list built-in scenes, or `show NAME` to print one")
    scenes.add_argument("action", nargs="?", choices=("show",))
    scenes.add_argument("name", nargs="?")

    info = sub.add_parser("info", help="summarise a trajectory file")
    info.add_argument("file")

    render = sub.add_parser("render", help="draw a frame of a trajectory")
    render.add_argument("file")
    render.add_argument("--frame", type=int, default=-1, help="frame index (default: the last)")
    render.add_argument("--color", choices=("speed", "density"), default="speed")
    render.add_argument("--png", help="output PNG path (one frame, --frame)")
    render.add_argument("--mp4", help="output MP4 path (the frames of --frames)")
    render.add_argument(
        "--frames", help="frames of the video: all (default), K, A,B,C or START:STOP[:STEP]"
    )
    render.add_argument(
        "--fps",
        type=float,
        help="video frames per second (default: simulated time, every n-th frame above 60)",
    )
    render.add_argument("--surface", action="store_true", help="draw the fluid's surface (3D)")
    render.add_argument(
        "--camera", metavar="ELEV,AZIM", help="3D camera angles in degrees (default 22,-60)"
    )
    render.add_argument(
        "--clim",
        metavar="LO,HI",
        help="colour limits (default: the 1st to 99th percentile of the frames drawn)",
    )
    render.add_argument("--size", metavar="WxH", default="1280x800", help="image size in pixels")
    render.add_argument(
        "--dpi", type=float, default=150.0, help="text and line scale of the image (matplotlib)"
    )
    render.add_argument("--title", help="title; {scene}, {time}, {step} and {frame} are filled in")
    render.add_argument("--force", action="store_true", help="overwrite an existing output")
    render.add_argument(
        "--engine",
        choices=("matplotlib", "vtk"),
        default="matplotlib",
        help="vtk: shaded spheres and a lit surface, offscreen (PNG only; needs the vtk package)",
    )
    export = sub.add_parser(
        "export", help="a trajectory for ParaView or Blender: XDMF, VTKHDF or PLY frames"
    )
    export.add_argument("file")
    export.add_argument(
        "--format",
        required=True,
        help="xdmf (RUN.xmf pointing into RUN.h5), vtkhdf (RUN.vtkhdf) or ply (RUN_ply/)",
    )
    export.add_argument("--out", help="output path (default: beside the trajectory)")
    export.add_argument(
        "--surfaces",
        metavar="DIR",
        help="xdmf: the surfaces `jpbf mesh` wrote, as a second grid (default: RUN_mesh/ if "
        "it exists)",
    )
    export.add_argument("--force", action="store_true", help="replace an existing output")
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
    view = sub.add_parser(
        "view",
        help="a live window (needs a display and polyscope): slider turns gravity, g unlocks",
    )
    view.add_argument("scene")
    view.add_argument("--frames", type=int, help="close after this many frames (scripted runs)")
    view.add_argument("--screenshot", help="save the last frame as PNG (with --frames)")
    view.add_argument(
        "--unlock-at", type=int, help="press 'g' (unlock static groups) at this frame"
    )
    fit = sub.add_parser(
        "fit", help="fit scene parameters to an observation file or a target trajectory"
    )
    fit.add_argument(
        "target",
        help="an observation (front or height CSV, occupancy HDF5; see docs/fitting.md) "
        "or a jpbf trajectory",
    )
    fit.add_argument("--scene", required=True, help="the scene to simulate (name or TOML path)")
    fit.add_argument(
        "--params",
        required=True,
        help="comma-separated scene keys, e.g. physics.vorticity,physics.viscosity",
    )
    fit.add_argument(
        "--loss",
        choices=("positions", "occupancy", "height", "front"),
        help="for a trajectory target: its positions (the default) or what an observation "
        "of that kind would see",
    )
    fit.add_argument(
        "--bounds",
        action="append",
        default=[],
        metavar="KEY=LO,HI",
        help="the box a parameter is searched in (defaults per parameter: docs/fitting.md)",
    )
    fit.add_argument(
        "--design", default="sobol", choices=("sobol", "lhs", "grid"), help="the global pass"
    )
    fit.add_argument(
        "--design-points",
        type=int,
        help="design size (default 16·2^(p−1) for p values; 0: one local fit from the start)",
    )
    fit.add_argument("--starts", type=int, default=3, help="local fits from the best points")
    fit.add_argument(
        "--horizons",
        default="0.25,0.5,0.75,1",
        help="continuation: fractions of the observation times fitted in turn, stopping where "
        "the landscape turns rough",
    )
    fit.add_argument("--noise", type=float, help="the observation noise's standard deviation")
    fit.add_argument("--steps", type=int, help="fit the observation times up to step N only")
    fit.add_argument("--iterations", type=int, default=30, help="L-BFGS-B iterations per stage")
    fit.add_argument(
        "--window",
        type=int,
        metavar="FRAMES",
        help="multiple shooting, trajectory targets only: restart from the target's stored "
        "particle state every FRAMES frames",
    )
    fit.add_argument(
        "--precision",
        choices=("float32", "float64"),
        help="default: a trajectory's own; float32 for an observation",
    )
    fit.add_argument("--seed", type=int, default=0, help="of the design")
    fit.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key (e.g. the starting values)",
    )
    fit.add_argument("--out", required=True, help="JSON file for the fitted values and histories")
    fit.add_argument("--force", action="store_true", help="overwrite an existing --out")
    observe = sub.add_parser(
        "observe", help="write what an experiment would record of a trajectory"
    )
    observe.add_argument("trajectory", help="a jpbf trajectory (HDF5)")
    observe.add_argument(
        "--as", dest="kind", required=True, choices=("front", "height", "occupancy")
    )
    observe.add_argument(
        "--pixel",
        type=float,
        help="occupancy pixel side, or the spacing of height positions, m (default: h)",
    )
    observe.add_argument(
        "--noise", type=float, default=0.0, help="Gaussian noise's standard deviation to add"
    )
    observe.add_argument("--seed", type=int, default=0, help="of the noise")
    observe.add_argument("--out", required=True, help="the observation file (.csv, or .h5)")
    observe.add_argument("--force", action="store_true", help="overwrite an existing --out")
    return p


def cmd_fit(args) -> int:
    import json
    import os

    from jpbf import identify, observe
    from jpbf import scene as scene_mod

    out = writable_output(args.out, args.force)  # checked before the fit: nothing is lost
    kind = observe.file_kind(args.target)
    if kind == "trajectory":
        from jpbf.io import stored_run

        precision = args.precision or stored_run(args.target)[1]
    else:
        precision = args.precision or "float32"
        if args.window is not None:
            raise UsageError(
                f"--window restarts from stored particle states, which a {kind} observation "
                "does not hold; fit the whole horizon (with --horizons) instead"
            )
    if precision == "float64":
        from jpbf.runner import enable_float64

        enable_float64()
    scene = scene_mod.load(args.scene, _set_values(args.set))
    keys = [k.strip() for k in args.params.split(",") if k.strip()]
    document = {"scene": scene.data["name"], "params": keys}
    if args.window is not None:
        document.update(_fit_windows(args, scene, keys))
    else:
        try:
            horizons = [float(f) for f in args.horizons.split(",")]
        except ValueError:
            raise UsageError(f"--horizons expects fractions like 0.5,1, got '{args.horizons}'")
        if not all(0 < f <= 1 for f in horizons):
            raise UsageError(f"--horizons fractions must lie in (0, 1], got '{args.horizons}'")
        ident, described = identify.prepare(
            args.target,
            scene,
            keys,
            args.loss,
            _bounds(args.bounds),
            precision,
            args.noise,
            args.steps,
        )
        result = identify.identify(
            ident,
            args.design,
            args.design_points,
            args.starts,
            horizons,
            args.iterations,
            args.seed,
            report=lambda line: print(line, flush=True),
        )
        document.update(described)
        document.update(
            values=dict(zip(keys, result.values.values())),
            standard_errors=result.standard_errors,
            loss=result.loss,
            loss_rms=result.rms,
            success=result.success,
            reason=result.reason,
            checks=result.checks,
            fitted_steps=result.stages["fitted_steps"],
            loss_history=result.stages.pop("loss_history"),
            grad_norm_history=result.stages.pop("grad_norm_history"),
            stages=result.stages,
            evaluations=result.evaluations,
            seconds=result.seconds,
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=1, default=float))
    os.replace(tmp, out)  # atomic: a reader never sees half a file
    shown = ", ".join(f"{k}={v}" for k, v in document["values"].items())
    if "loss_rms" in document:
        errors = ", ".join(
            f"{k} ±{e['relative']:.2g}"
            for k, e in document["standard_errors"].items()
            if "relative" in e
        )
        print(
            f"fitted {shown} (relative standard errors: {errors}): residual "
            f"{document['loss_rms']:.4g} {document['units']} RMS, loss {document['loss']:.4g} "
            f"of the observation's spread², over {document['fitted_steps']} of "
            f"{document['steps']} steps -> {out}"
        )
        horizon = document["checks"]["horizon"]
        if horizon.get("growth_per_step"):
            print(
                f"horizon: sensitivity grows e^{horizon['growth_per_step']:.3f} per step; a "
                f"10 % change moves the observation by its spread from about step "
                f"{horizon['predictable_steps']}"
                + (" (fitted past it)" if horizon.get("past_predictable") else ""),
            )
        if document["fitted_steps"] < document["steps"]:
            print(
                f"note: beyond step {document['fitted_steps']} the landscape is rough (the flow "
                "is chaotic there): the later observations were not fitted",
                file=sys.stderr,
            )
    else:
        print(f"fitted {shown} -> {out}")
    if not document["success"]:
        print(f"warning: the fit is not trustworthy: {document['reason']}", file=sys.stderr)
    if document.get("neighbors_overflowed"):
        print(
            "error: the neighbour list overflowed at the fitted values; the fit is not trustworthy",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return 0


def _bounds(items) -> dict:
    """--bounds KEY=LO,HI strings -> {key: (lo, hi)}."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        low, high = _pair(value, "--bounds", "KEY=LO,HI", shown=item)
        if not sep or not key.strip():
            raise UsageError(f"--bounds expects KEY=LO,HI, got '{item}'")
        out[key.strip()] = (low, high)
    return out


def _fit_windows(args, scene, keys) -> dict:
    """Multiple shooting from a trajectory's stored states: one local fit (`fit_trajectory`)."""
    from jpbf import fit as fit_mod

    def report(iteration, loss, values, grad_norm):
        shown = ", ".join(f"{k}={v}" for k, v in zip(keys, values.values()))
        print(
            f"iteration {iteration}: loss {loss:.6g}  {shown}  |grad| {grad_norm:.3g}", flush=True
        )

    result, info = fit_mod.fit_trajectory(
        args.target,
        scene,
        keys,
        args.loss or "positions",
        args.steps,
        args.iterations,
        report,
        window=args.window,
    )
    return {
        "target": str(args.target),
        "kind": info.pop("loss"),
        **info,
        "values": dict(zip(keys, result.values.values())),
        "loss_history": result.loss_history,
        "grad_norm_history": result.grad_norm_history,
        "success": result.success,
        "reason": "" if result.success else result.message,
        "message": result.message,
        "evaluations": result.evaluations,
    }


def cmd_observe(args) -> int:
    from jpbf import observe
    from jpbf.io import Trajectory

    out = writable_output(args.out, args.force)
    suffix = ".h5" if args.kind == "occupancy" else ".csv"
    if out.suffix.lower() not in (suffix, ".hdf5" if suffix == ".h5" else suffix):
        raise UsageError(f"a {args.kind} observation is {suffix}: '{out}' must end in {suffix}")
    with Trajectory(args.trajectory) as traj:
        obs = observe.measure(traj, args.kind, args.pixel)
    obs = observe.with_noise(obs, args.noise, args.seed)
    observe.write(obs, out, force=True)
    shape = "x".join(map(str, obs.values.shape[1:])) or "1"
    print(
        f"{args.kind}: {len(obs.time)} times x {shape} values"
        + (f", noise {args.noise:g} {observe.UNITS[args.kind]}" if args.noise else "")
        + f" -> {out}"
    )
    return 0


def _set_values(items, option: str = "--set") -> dict:
    """Scene overrides from KEY=VALUE strings (values are TOML), the one parser of them."""
    from jpbf.scene import parse_value

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"{option} expects KEY=VALUE, got '{item}'")
        out[key.strip()] = parse_value(value.strip())
    return out


def _overrides(args) -> dict:
    """A command's scene overrides: --preset, then --set, then --steps or --duration."""
    out = {}
    if getattr(args, "preset", None):
        from jpbf.presets import preset_overrides

        out.update(preset_overrides(args.preset))
    out.update(_set_values(args.set))
    if args.steps is not None:
        out["steps"] = args.steps
    if args.duration is not None:
        out["duration"] = args.duration
    return out


def cmd_run(args) -> int:
    from pathlib import Path

    from jpbf import scene as scene_mod

    scene = scene_mod.load(args.scene, _overrides(args))
    if args.resume and args.out and Path(args.out) != Path(args.resume):
        raise UsageError("--resume FILE continues FILE itself; drop --out")
    out = args.resume or args.out or f"out/{scene.data['name']}.h5"
    if not args.resume:
        writable_output(out, args.force)
    from jpbf import runner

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


def cmd_sweep(args) -> int:
    from pathlib import Path

    from jpbf import scene as scene_mod
    from jpbf import sweep as sweep_mod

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
        from jpbf.runner import enable_float64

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


def cmd_scenes(args) -> int:
    from jpbf import scene as scene_mod

    if args.action == "show":
        if not args.name:
            raise UsageError("scenes show needs a NAME")
        print(scene_mod.builtin_text(args.name), end="")
        return 0
    if args.name:
        raise UsageError(
            f"unexpected argument '{args.name}'; did you mean `jpbf scenes show {args.name}`?"
        )
    names = scene_mod.builtin_names()
    width = max(len(name) for name in names)
    for name in names:
        print(f"{name:{width}s}  {_scene_summary(scene_mod.builtin_text(name))}")
    return 0


def _scene_summary(text: str) -> str:
    """A built-in scene's first sentence: its leading comment block, lines joined."""
    lines = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    words = " ".join(lines)
    end = words.find(". ")
    return words if end < 0 else words[: end + 1]


def cmd_info(args) -> int:
    import numpy as np

    from jpbf.io import Trajectory

    with Trajectory(args.file) as traj:
        a = traj.attrs
        static = traj.static
        print(f"file        {args.file}")
        print(
            f"scene       {a.get('scene_name', '?')}  "
            f"(dim {a['dim']}, {a['precision']}, jpbf {a['jpbf_version']})"
        )
        print(
            f"particles   {static.size} ({int((~static).sum())} fluid, {int(static.sum())} static)"
        )
        print(f"frames      {traj.n_frames}, every {a['save_every']} steps, dt {a['dt']} s")
        if traj.n_frames:
            steps, times = traj.series("step"), traj.series("time")
            print(f"steps       {steps[-1]} of {a['steps']}  (t = {times[-1]:.4g} s)")
            mean, worst = traj.series("density_error_mean"), traj.series("density_error_max")
            print(
                f"density err mean {np.mean(mean):.3%} (last {mean[-1]:.3%}), "
                f"max {np.max(worst):.3%}"
            )
            number, expansion = traj.series("number_density"), traj.series("expansion_mean")
            if np.all(np.isnan(number)):
                print("bulk fluid  none (no fluid deeper than h below a free surface)")
            else:
                print(
                    f"bulk fluid  number density {number[-1]:.3f} × the rest lattice's (range "
                    f"{np.nanmin(number):.3f}–{np.nanmax(number):.3f}), expansion "
                    f"{expansion[-1]:.2%} (max {np.nanmax(expansion):.2%})"
                )
            print(
                f"leaks       {int(np.max(traj.series('leaks')))} fluid particles at most in "
                "static regions or sealed pockets"
            )
        print(
            f"complete    {bool(a['complete'])}" + (f"  ({a['error']})" if a.get("error") else "")
        )
        if traj.n_frames:
            from jpbf.diagnostics import warnings
            from jpbf.scene import parse, thin_walls, validate

            checks = {
                name: traj.series(name) for name in ("leaks", "number_density", "expansion_mean")
            }
            lines = thin_walls(validate(parse(a["scene"])).data) + warnings(checks)
            for line in lines:
                print(f"warning     {line}")
    return 0


def _pair(text: str | None, option: str, meaning: str, sep=",", kind=float, shown=None):
    """Two numbers from `text` ('A,B'), or one error line naming `option` and what was
    given (`shown`, default `text`)."""
    if text is None:
        return None
    try:
        pair = tuple(kind(v) for v in text.lower().split(sep))
    except ValueError:
        pair = ()
    if len(pair) != 2:
        raise UsageError(f"{option} expects {meaning}, got '{text if shown is None else shown}'")
    return pair


def _render_style(args):
    import math

    from jpbf.render import Style, title_text

    camera = _pair(args.camera, "--camera", "ELEV,AZIM in degrees")
    clim = _pair(args.clim, "--clim", "LO,HI")
    if clim is not None and not (math.isfinite(clim[0]) and clim[0] < clim[1] < math.inf):
        raise UsageError(f"--clim needs finite LO < HI, got '{args.clim}'")
    size = _pair(args.size, "--size", "WIDTHxHEIGHT in pixels", "x", int)
    if min(size) <= 0:
        raise UsageError(f"--size expects WIDTHxHEIGHT in pixels, got '{args.size}'")
    if not args.dpi > 0:
        raise UsageError("--dpi must be positive")
    if args.title is not None:
        try:
            title_text(args.title, {}, {"time": 0.0, "step": 0}, 0)
        except (KeyError, IndexError, ValueError) as err:
            raise UsageError(
                f"--title '{args.title}': {err!r} (use {{scene}}, {{time}}, {{step}}, {{frame}})"
            ) from None
    return Style(args.color, args.surface, camera, clim, size, args.dpi, args.title)


def cmd_render(args) -> int:

    from jpbf.io import Trajectory
    from jpbf.render import render_frame, render_video, video_timing
    from jpbf.surface import parse_frames

    if bool(args.png) == bool(args.mp4):
        raise UsageError("give one of --png OUT or --mp4 OUT")
    style = _render_style(args)
    if args.fps is not None and not args.fps > 0:
        raise UsageError("--fps must be positive")
    if args.surface:
        with Trajectory(args.file) as traj:
            if int(traj.attrs["dim"]) != 3:
                raise UsageError("--surface draws a 3D surface mesh; this trajectory is 2D")
    if args.engine == "vtk":
        return _render_vtk(args, style)
    if args.png:
        writable_output(args.png, args.force, ".png")  # matplotlib would append .png silently
        with Trajectory(args.file) as traj:
            path = render_frame(traj, args.frame, args.png, style)
        print(f"wrote {path}")
        return 0
    writable_output(args.mp4, args.force, ".mp4")
    with Trajectory(args.file) as traj:
        try:
            frames = parse_frames(args.frames, traj.n_frames)
        except ValueError as err:
            raise UsageError(str(err)) from None
        if not frames:
            raise UsageError("--frames selects no frame")
        times = traj.series("time")[frames]
        stride, fps = video_timing(times, args.fps)
        frames = frames[::stride]
        path = render_video(traj, frames, args.mp4, style, fps)
    every = f", every {stride}th frame" if stride > 1 else ""
    timing = "" if args.fps else f", simulated time{every}"
    print(f"wrote {path} ({len(frames)} frames at {fps:.4g} fps{timing})")
    return 0


def _render_vtk(args, style) -> int:
    from jpbf.io import Trajectory

    if not args.png:
        raise UsageError("--engine vtk draws PNG stills (--png); videos use --engine matplotlib")
    try:
        from jpbf import render_vtk
    except ImportError:
        raise UsageError("--engine vtk needs the vtk package (pip install vtk)") from None
    if not render_vtk.available():
        raise UsageError(f"{render_vtk.unavailable_reason()}; use --engine matplotlib")
    writable_output(args.png, args.force, ".png")
    with Trajectory(args.file) as traj:
        path = render_vtk.render_frame_vtk(traj, args.frame, args.png, style)
    print(f"wrote {path}")
    return 0


def cmd_mesh(args) -> int:
    from jpbf.surface import default_mesh_folder, write_meshes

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


def cmd_export(args) -> int:
    from jpbf.export import ExportError, export

    try:
        out = export(args.file, args.format, args.out, args.force, args.surfaces)
    except ExportError as err:
        raise UsageError(str(err)) from None
    print(f"wrote {out}")
    return 0


def cmd_view(args) -> int:
    from jpbf import scene as scene_mod
    from jpbf.view import ViewError, view

    scene = scene_mod.load(args.scene)
    if args.frames is not None and args.frames <= 0:
        raise UsageError("--frames must be positive")
    try:
        drawn = view(
            scene, frames=args.frames, screenshot=args.screenshot, unlock_at=args.unlock_at
        )
    except ViewError as err:
        raise UsageError(str(err)) from None
    print(
        f"{drawn.frames} frames drawn; {drawn.static} particles static at the end, the fastest "
        f"that started static at {drawn.fastest_formerly_static:.3g} m/s; "
        f"implicit bodies drawn: {drawn.bodies}"
        + (f"; wrote {args.screenshot}" if args.screenshot else "")
    )
    return 0


COMMANDS = {
    "run": cmd_run,
    "scenes": cmd_scenes,
    "info": cmd_info,
    "render": cmd_render,
    "fit": cmd_fit,
    "observe": cmd_observe,
    "sweep": cmd_sweep,
    "mesh": cmd_mesh,
    "export": cmd_export,
    "view": cmd_view,
}


def writable_output(path, force: bool, suffix: str | None = None):
    """`path` as a Path, once it is sure the command may write it: not a directory, the right
    suffix, not overwritten without --force, and its directory made and writable."""
    import os
    from pathlib import Path

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"'{path}' is a directory; name a file")
    if suffix and path.suffix.lower() != suffix:
        raise UsageError(f"'{path}' must end in {suffix}")
    if path.exists() and not force:
        raise FileExistsError(f"'{path}' exists; pass --force to overwrite it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot make the directory of '{path}': {err.strerror or err}") from None
    if not os.access(path.parent, os.W_OK):
        raise UsageError(f"cannot write to '{path.parent}': permission denied")
    return path


def main(argv=None) -> int:
    try:
        args = _parser().parse_args(argv)
        return COMMANDS[args.command](args)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as err:
        from jpbf.errors import Interrupted

        name = err.name if isinstance(err, Interrupted) else "SIGINT"
        print(
            f"error: interrupted ({name}); the trajectory keeps every frame written "
            "(finish it with `jpbf run SCENE --resume FILE`)",
            file=sys.stderr,
        )
        return 128 + err.signum if isinstance(err, Interrupted) else EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - every failure becomes one line
        from jpbf.errors import ObservationError, SceneError, SimulationError, TrajectoryError

        message = str(err).splitlines()[0] if str(err) else err.__class__.__name__
        if isinstance(err, SimulationError):
            print(f"error: {message}; frames before it are kept", file=sys.stderr)
            return EXIT_FAILED
        if isinstance(err, (SceneError, TrajectoryError, ObservationError, OSError)):
            print(f"error: {message}", file=sys.stderr)
            return EXIT_BAD_INPUT
        raise


def compilation_cache_dir() -> str | None:
    """Where the command keeps XLA's compiled programs, or None where the cache is off."""
    where = os.environ.get("JPBF_CACHE_DIR")
    if where is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        where = os.path.join(base, "jpbf", "xla")
    return None if where in ("", "off") else where


def console() -> int:
    """The `jpbf` command: `main` with XLA's persistent compilation cache on (JAX keys each
    program by its computation, the XLA flags and the backend, so an entry is never a
    stale program). Every program is kept, however quick to compile: a threshold on compile
    time kept a program near it in one run and not in the next, as the machine's load went."""
    where = compilation_cache_dir()
    if where is not None:
        import jax

        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return main()


if __name__ == "__main__":
    sys.exit(console())
