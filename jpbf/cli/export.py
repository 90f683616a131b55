"""`jpbf export`: a trajectory as ParaView or Blender files."""

from __future__ import annotations

from jpbf.cli.common import (
    UsageError,
)


def add_parser(sub) -> None:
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


def cmd_export(args) -> int:
    from jpbf.io.export import ExportError, export

    try:
        out = export(args.file, args.format, args.out, args.force, args.surfaces)
    except ExportError as err:
        raise UsageError(str(err)) from None
    print(f"wrote {out}")
    return 0
