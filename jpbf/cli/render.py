"""`jpbf render`: a frame as a PNG or frames as an MP4 (matplotlib or VTK)."""

from __future__ import annotations

from jpbf.cli.common import (
    UsageError,
    _pair,
    writable_output,
)


def add_parser(sub) -> None:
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


def _render_style(args):
    import math

    from jpbf.viz.render import Style, title_text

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
    from jpbf.io.surface import parse_frames
    from jpbf.viz.render import render_frame, render_video, video_timing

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
        from jpbf.viz import render_vtk
    except ImportError:
        raise UsageError("--engine vtk needs the vtk package (pip install vtk)") from None
    if not render_vtk.available():
        raise UsageError(f"{render_vtk.unavailable_reason()}; use --engine matplotlib")
    writable_output(args.png, args.force, ".png")
    with Trajectory(args.file) as traj:
        path = render_vtk.render_frame_vtk(traj, args.frame, args.png, style)
    print(f"wrote {path}")
    return 0
