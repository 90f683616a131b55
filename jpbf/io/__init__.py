"""Output: the HDF5 trajectory file (`trajectory`), ParaView and Blender files read from it
(`export`), and fluid surfaces (`surface`).

The trajectory's public names are re-exported here (`from jpbf.io import Trajectory`)."""

from jpbf.io.trajectory import (
    FORMAT,
    FORMAT_VERSION,
    Trajectory,
    TrajectoryError,
    TrajectoryWriter,
    check,
    complete_frames,
    read,
    stored_run,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "Trajectory",
    "TrajectoryError",
    "TrajectoryWriter",
    "check",
    "complete_frames",
    "read",
    "stored_run",
]
