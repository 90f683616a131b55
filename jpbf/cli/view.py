"""`jpbf view`: a scene in a live window."""

from __future__ import annotations

from jpbf.cli.common import (
    UsageError,
)


def add_parser(sub) -> None:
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


def cmd_view(args) -> int:
    from jpbf import scene as scene_mod
    from jpbf.viz.view import ViewError, view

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
