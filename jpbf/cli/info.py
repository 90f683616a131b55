"""`jpbf info`: summarise a trajectory file."""

from __future__ import annotations


def add_parser(sub) -> None:
    info = sub.add_parser("info", help="summarise a trajectory file")
    info.add_argument("file")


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
            from jpbf.physics.diagnostics import warnings
            from jpbf.scene import parse, thin_walls, validate

            checks = {
                name: traj.series(name) for name in ("leaks", "number_density", "expansion_mean")
            }
            lines = thin_walls(validate(parse(a["scene"])).data) + warnings(checks)
            for line in lines:
                print(f"warning     {line}")
    return 0
