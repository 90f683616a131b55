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
    jpbf design SCENE --vars KEY=LO,HI [--vars ...] --objective inside|calm --group G
                      [--region LO..,HI..] [--window N] [--method M,M] [--seconds S]
                      [--rollouts R] [--seeds K] [--batch B] [--set ...] --out DESIGN.json

Exit status: 0 done, 1 a run that could not go on (frames before it kept), 2 bad input (one
line on stderr starting `error:`, nothing written), 128 + the signal's number interrupted (130
for Ctrl-C, SIGINT; 143 for SIGTERM).

The command keeps XLA's compiled programs in a cache on disk (`$JPBF_CACHE_DIR`, by default
`~/.cache/jpbf/xla`; `JPBF_CACHE_DIR=off` turns it off): a second run or fit of the same scene
loads them instead of compiling again.
"""

from __future__ import annotations

import argparse
import sys

from jpbf.cli import design, export, fit, info, mesh, observe, render, run, scenes, sweep, view
from jpbf.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    UsageError,
    _overrides,
    _Parser,
    compilation_cache_dir,
)

# The names the tests and scripts reach through `jpbf.cli`.
__all__ = [
    "COMMANDS",
    "UsageError",
    "_overrides",
    "_parser",
    "compilation_cache_dir",
    "console",
    "main",
]


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jpbf", description="Differentiable Position Based Fluids in JAX.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run.add_parser(sub)
    sweep.add_parser(sub)
    scenes.add_parser(sub)
    info.add_parser(sub)
    render.add_parser(sub)
    export.add_parser(sub)
    mesh.add_parser(sub)
    view.add_parser(sub)
    fit.add_parser(sub)
    observe.add_parser(sub)
    design.add_parser(sub)
    return p


COMMANDS = {
    "run": run.cmd_run,
    "sweep": sweep.cmd_sweep,
    "scenes": scenes.cmd_scenes,
    "info": info.cmd_info,
    "render": render.cmd_render,
    "export": export.cmd_export,
    "mesh": mesh.cmd_mesh,
    "view": view.cmd_view,
    "fit": fit.cmd_fit,
    "observe": observe.cmd_observe,
    "design": design.cmd_design,
}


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
