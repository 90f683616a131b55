"""HDF5 trajectories (layout `jpbf-trajectory`, version 2), written as the run goes.

Layout (N particles, F frames, D = dim):

    /                      attrs: format = "jpbf-trajectory", format_version = 2, jpbf_version,
                           scene (the resolved scene as TOML), scene_name, dim, dt,
                           domain_min, domain_max [D],
                           kernel_radius, spacing, rest_density, steps (the run's target),
                           save_every, precision, complete (bool), error ("" or why it stopped)
    /particles/static      [N] bool
    /particles/mass        [N] kg
    /particles/groups/NAME [N] bool, one per named fluid/static box
    /frames/step           [F] int64, steps since the start
    /frames/time           [F] float64, s
    /frames/position       [F, N, D]
    /frames/velocity       [F, N, D]
    /frames/density        [F, N] SPH density at the stored positions (self, static neighbours
                           and the walls' ghost lattice included)
    /frames/density_error_mean, /frames/density_error_max
                           [F] over fluid particles, of the compression max(ρ/ρ0 − 1, 0)
    /frames/expansion_mean [F] over bulk fluid (not at a free surface), of max(1 − ρ/ρ0, 0)
    /frames/number_density [F] over bulk fluid, the kernel-weighted particle count over the rest
                           lattice's (1 at rest; above 1: the fluid compacts)
    /frames/bulk_fraction  [F] fluid particles counted as bulk, as a fraction of all fluid
    /frames/leaks          [F] int, fluid particles inside static regions or in pockets sealed
                           off from where the fluid started (see `jpbf.physics.diagnostics`), plus,
                           with implicit bodies, the fluid particles found inside a body or
                           crossing one at each step since the frame before (`jpbf.physics.bodies`)
    /frames/neighbor_capacity, /frames/cell_capacity
                           [F] int, the neighbour-list capacities a frame was computed with

Frame 0 is the initial state. Each frame is appended to every dataset and flushed; `step` is
written last, so its length is the number of complete frames even after a crash mid-write.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from jpbf.errors import TrajectoryError

if TYPE_CHECKING:  # only a type: the file layout needs nothing of the simulator
    from jpbf.simulate.rollout import Frame

FORMAT = "jpbf-trajectory"
FORMAT_VERSION = 2  # 2: walls in the density, expansion, number density, bulk, leaks
_PER_FRAME = (
    "time",
    "position",
    "velocity",
    "density",
    "density_error_mean",
    "density_error_max",
    "expansion_mean",
    "number_density",
    "bulk_fraction",
    "leaks",
    "neighbor_capacity",
    "cell_capacity",
)


def _version() -> str:
    from jpbf import __version__

    return __version__


class TrajectoryWriter:
    """Appends frames to a trajectory file; `finish` records whether it completed.

    Frames are written in blocks: each HDF5 write and flush has a fixed cost (about 10 ms
    a frame for the dozen datasets of a frame), so frames wait in memory until
    `flush_seconds` have passed since the last write or they hold `flush_bytes`, and
    `finish` (which every exit from a run calls, errors and interrupts included) writes the
    rest. A reader of a running file sees its frames at most `flush_seconds` late; a process
    killed outright (SIGKILL, power) loses at most that much.
    """

    def __init__(self, file: h5py.File, flush_seconds: float = 1.0, flush_bytes: int = 64 << 20):
        self.file = file
        self.flush_seconds, self.flush_bytes = flush_seconds, flush_bytes
        self.on_flush = None  # called with the file after each flush (`jpbf run --xdmf`)
        self._pending: list[dict] = []
        self._pending_bytes = 0
        self._written_at = time.monotonic()

    @classmethod
    def create(cls, path, scene, built, precision: str, force: bool = False) -> "TrajectoryWriter":
        path = Path(path)
        if path.exists() and not force:
            raise FileExistsError(f"'{path}' exists; pass --force to overwrite it")
        if path.exists():
            _refuse_if_being_written(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        file = h5py.File(path, "w")
        a = file.attrs
        a["format"], a["format_version"], a["jpbf_version"] = FORMAT, FORMAT_VERSION, _version()
        a["scene"], a["scene_name"] = scene.to_toml(), scene.data["name"]
        a["dim"], a["dt"] = scene.dim, scene.dt
        a["domain_min"], a["domain_max"] = scene.data["domain"]["min"], scene.data["domain"]["max"]
        a["kernel_radius"], a["spacing"] = scene.kernel_radius, scene.data["particles"]["spacing"]
        a["rest_density"] = scene.data["physics"]["rest_density"]
        a["steps"], a["save_every"] = scene.steps, scene.save_every
        a["precision"], a["complete"], a["error"] = precision, False, ""
        n, dim = built.state.position.shape
        dtype = np.dtype(precision)
        particles = file.create_group("particles")
        particles["static"] = np.asarray(built.state.static)
        particles["mass"] = np.asarray(built.state.mass)
        groups = particles.create_group("groups")
        for name, mask in built.groups.items():
            groups[name] = mask
        frames = file.create_group("frames")

        def series(name, shape, kind):
            frames.create_dataset(
                name,
                (0, *shape),
                dtype=kind,
                maxshape=(None, *shape),
                chunks=(1, *shape) if shape else (256,),
            )

        series("step", (), np.int64)
        series("time", (), np.float64)
        series("position", (n, dim), dtype)
        series("velocity", (n, dim), dtype)
        series("density", (n,), dtype)
        series("density_error_mean", (), np.float64)
        series("density_error_max", (), np.float64)
        series("expansion_mean", (), np.float64)
        series("number_density", (), np.float64)
        series("bulk_fraction", (), np.float64)
        series("leaks", (), np.int64)
        series("neighbor_capacity", (), np.int64)
        series("cell_capacity", (), np.int64)
        file.flush()
        return cls(file)

    @classmethod
    def reopen(cls, path) -> "TrajectoryWriter":
        """Open an incomplete trajectory to append to it; trims a half-written last frame."""
        check(path)
        try:
            file = h5py.File(path, "a")
        except OSError as err:
            raise TrajectoryError(
                f"cannot open '{path}' for writing ({err.__class__.__name__}); "
                "is another run still writing it?"
            ) from None
        if file.attrs["complete"]:
            file.close()
            raise TrajectoryError(f"'{path}' is already complete; nothing to resume")
        frames = file["frames"]
        count = complete_frames(file)  # 0: killed before its first frame; it starts over
        for name in ("step", *_PER_FRAME):
            frames[name].resize(count, axis=0)
        file.attrs["error"] = ""
        return cls(file)

    def frame_count(self) -> int:
        """The frames written so far."""
        return int(self.file["frames"]["step"].shape[0])

    def series(self, name: str) -> np.ndarray:
        """One per-frame series ([F]: `density_error_mean`, `leaks`, ...) of the frames so far."""
        return np.asarray(self.file["frames"][name][: self.frame_count()])

    def last_frame(self):
        """(step, position, velocity, neighbor_capacity, cell_capacity) of the last frame."""
        frames = self.file["frames"]
        k = frames["step"].shape[0] - 1
        return (
            int(frames["step"][k]),
            frames["position"][k],
            frames["velocity"][k],
            int(frames["neighbor_capacity"][k]),
            int(frames["cell_capacity"][k]),
        )

    def append(self, frame: Frame) -> None:
        values = dict(
            time=frame.time,
            position=np.array(frame.state.position),  # a copy: the caller's may be reused
            velocity=np.array(frame.state.velocity),
            density=np.array(frame.density),
            density_error_mean=frame.density_error_mean,
            density_error_max=frame.density_error_max,
            expansion_mean=frame.expansion_mean,
            number_density=frame.number_density,
            bulk_fraction=frame.bulk_fraction,
            leaks=frame.leaks,
            neighbor_capacity=frame.neighbor_capacity,
            cell_capacity=frame.cell_capacity,
            step=frame.step,
        )
        self._pending.append(values)
        self._pending_bytes += sum(np.asarray(v).nbytes for v in values.values())
        waited = time.monotonic() - self._written_at
        if waited >= self.flush_seconds or self._pending_bytes >= self.flush_bytes:
            self.flush()

    def flush(self) -> None:
        """Write the frames waiting in memory, `step` last (so a half-written block is not
        counted: `complete_frames`), and flush the file."""
        if self._pending:
            frames = self.file["frames"]
            k, m = frames["step"].shape[0], len(self._pending)
            for name in (*_PER_FRAME, "step"):
                frames[name].resize(k + m, axis=0)
                frames[name][k : k + m] = np.stack([np.asarray(v[name]) for v in self._pending])
            self._pending, self._pending_bytes = [], 0
        self.file.flush()
        self._written_at = time.monotonic()
        if self.on_flush is not None:
            self.on_flush(self.file)

    def finish(self, complete: bool, error: str = "") -> None:
        if not self.file.id.valid:
            return
        self.flush()
        self.file.attrs["complete"] = bool(complete)
        self.file.attrs["error"] = error
        self.file.flush()
        self.file.close()


_ATTRS = (
    "format",
    "format_version",
    "jpbf_version",
    "scene",
    "dim",
    "dt",
    "kernel_radius",
    "rest_density",
    "steps",
    "save_every",
    "precision",
    "complete",
    "error",
)
_DATASETS = ("particles/static", "particles/mass", *(f"frames/{n}" for n in ("step", *_PER_FRAME)))


def complete_frames(file: h5py.File) -> int:
    """Frames whose every dataset was written: `step` is written last, and a frame whose step
    is not larger than the one before (a resize not yet filled) is not counted."""
    frames = file["frames"]
    count = min(frames[name].shape[0] for name in ("step", *_PER_FRAME))
    steps = frames["step"][:count]
    while count > 1 and steps[count - 1] <= steps[count - 2]:
        count -= 1
    return count


def _refuse_if_being_written(path: Path) -> None:
    """Raise TrajectoryError where another run holds `path` open to write. HDF5 truncates a
    file it is asked to create before it checks the file's lock, so overwriting a file that
    a running simulation writes would destroy that run's frames and then fail; asking for the
    lock without truncating first (mode r+) leaves them whole. A file HDF5 cannot open at all
    is overwritten, as asked."""
    try:
        h5py.File(path, "r+").close()
    except (OSError, RuntimeError) as err:
        if "unable to lock file" in str(err):  # HDF5's words, whatever the path says
            raise TrajectoryError(
                f"'{path}' is being written by another run (another process holds its lock); "
                "wait for it to end or write elsewhere (--out)"
            ) from None


def check(path) -> None:
    """Raise TrajectoryError unless `path` is a jpbf trajectory of a version we read."""
    path = Path(path)
    if path.is_dir():
        raise TrajectoryError(f"'{path}' is a directory, not a trajectory file")
    if not path.is_file():
        raise TrajectoryError(f"trajectory file '{path}' not found")
    if not os.access(path, os.R_OK):
        raise TrajectoryError(f"cannot read '{path}'")
    try:
        with h5py.File(path, "r", locking=False) as file:
            fmt = file.attrs.get("format")
            if isinstance(fmt, bytes):
                fmt = fmt.decode()
            if fmt != FORMAT:
                raise TrajectoryError(f"'{path}' is an HDF5 file but not a jpbf trajectory")
            version = file.attrs.get("format_version", -1)
            if not isinstance(version, (int, np.integer)) or version != FORMAT_VERSION:
                raise TrajectoryError(
                    f"'{path}' has trajectory format version {version}; "
                    f"this jpbf reads version {FORMAT_VERSION}"
                )
            for name in _ATTRS:
                if name not in file.attrs:
                    raise TrajectoryError(
                        f"'{path}' lacks the attribute '{name}': truncated or damaged"
                    )
            for name in _DATASETS:
                if name not in file:
                    raise TrajectoryError(f"'{path}' lacks /{name}: truncated or damaged")
            _check_shapes(file, path)
    except (OSError, RuntimeError) as err:  # h5py raises RuntimeError for damaged metadata
        raise TrajectoryError(
            f"'{path}' is not a readable HDF5 file ({err.__class__.__name__}): damaged"
        ) from None


def _check_shapes(file: h5py.File, path) -> None:
    """Every dataset sized for the same particles and dimension (else render/resume would fail
    deep inside with an index error)."""
    n = file["particles/static"].shape
    dim = file.attrs["dim"]
    expected = {
        "particles/mass": n,
        "frames/position": (*n, dim),
        "frames/velocity": (*n, dim),
        "frames/density": n,
    }
    for name, shape in expected.items():
        if tuple(file[name].shape[1:] if name.startswith("frames") else file[name].shape) != tuple(
            shape
        ):
            raise TrajectoryError(
                f"'{path}' has /{name} of shape {file[name].shape}, not matching "
                f"{n[0] if n else '?'} particles in {dim}D: damaged"
            )


def stored_run(path) -> tuple[str, str]:
    """(scene TOML, precision) a trajectory was written with, read without changing it."""
    check(path)
    with h5py.File(path, "r", locking=False) as file:
        scene, precision = file.attrs["scene"], file.attrs["precision"]
    decode = lambda v: v.decode() if isinstance(v, bytes) else str(v)  # noqa: E731
    return decode(scene), decode(precision)


class Trajectory:
    """Read access to a trajectory; frames are read lazily. Use as a context manager."""

    def __init__(self, path):
        check(path)
        self.path = Path(path)
        # No lock: `jpbf info` may look at a file a running simulation is still writing.
        self.file = h5py.File(path, "r", locking=False)
        self.frames = self.file["frames"]
        self.n_frames = complete_frames(self.file)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.file.close()

    @property
    def attrs(self) -> dict:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in self.file.attrs.items()}

    @property
    def static(self) -> np.ndarray:
        return self.file["particles/static"][()]

    @property
    def mass(self) -> np.ndarray:
        return self.file["particles/mass"][()]

    @property
    def groups(self) -> dict[str, np.ndarray]:
        """Group name -> [N] bool mask, for every named fluid/static box and mesh."""
        stored = self.file["particles"].get("groups", {})
        return {name: stored[name][()] for name in stored}

    def static_at(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """([N] static, [N] active) masks at `time` (s): the stored scene's events replayed
        on the host, since the file stores the initial mask (`/particles/static`) only."""
        from jpbf import scene
        from jpbf.physics import events

        data = scene.parse(self.attrs["scene"])
        return events.static_at(
            self.static, self.groups, data.get("events") or [], time, float(self.attrs["dt"])
        )

    def series(self, name: str) -> np.ndarray:
        """A per-frame dataset, trimmed to the complete frames."""
        return self.frames[name][: self.n_frames]

    def frame(self, k: int) -> dict:
        if not -self.n_frames <= k < self.n_frames:
            raise TrajectoryError(
                f"frame {k} out of range: '{self.path}' has {self.n_frames} frames"
            )
        k = k % self.n_frames
        return {name: self.frames[name][k] for name in ("step", *_PER_FRAME)}


def read(path) -> dict:
    """The whole trajectory as NumPy arrays (attrs, static, mass, groups and every frame series)."""
    with Trajectory(path) as traj:
        out = {"attrs": traj.attrs, "static": traj.static, "mass": traj.mass, "groups": traj.groups}
        out.update({name: traj.series(name) for name in ("step", *_PER_FRAME)})
        return out
