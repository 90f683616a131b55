"""`jpbf observe`: an observation file from a trajectory."""

from __future__ import annotations

from jpbf.cli.common import (
    UsageError,
    writable_output,
)


def add_parser(sub) -> None:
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
        "--psf",
        type=float,
        default=0.0,
        help="occupancy: the camera's Gaussian blur, its standard deviation in m (default 0)",
    )
    observe.add_argument(
        "--noise", type=float, default=0.0, help="Gaussian noise's standard deviation to add"
    )
    observe.add_argument("--seed", type=int, default=0, help="of the noise")
    observe.add_argument("--out", required=True, help="the observation file (.csv, or .h5)")
    observe.add_argument("--force", action="store_true", help="overwrite an existing --out")


def cmd_observe(args) -> int:
    from jpbf.inverse import observe
    from jpbf.io import Trajectory

    out = writable_output(args.out, args.force)
    suffix = ".h5" if args.kind == "occupancy" else ".csv"
    if out.suffix.lower() not in (suffix, ".hdf5" if suffix == ".h5" else suffix):
        raise UsageError(f"a {args.kind} observation is {suffix}: '{out}' must end in {suffix}")
    with Trajectory(args.trajectory) as traj:
        obs = observe.measure(traj, args.kind, args.pixel, psf=args.psf)
    obs = observe.with_noise(obs, args.noise, args.seed)
    observe.write(obs, out, force=True)
    shape = "x".join(map(str, obs.values.shape[1:])) or "1"
    print(
        f"{args.kind}: {len(obs.time)} times x {shape} values"
        + (f", noise {args.noise:g} {observe.UNITS[args.kind]}" if args.noise else "")
        + f" -> {out}"
    )
    return 0
