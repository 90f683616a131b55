"""Observations: what an experiment records, as files, and the same quantities measured on
simulated particles.

Three kinds, each a file a lab can write without jpbf (layouts in docs/fitting.md):

* front – CSV with header `time,front` (s, m): the largest x the fluid reaches;
* height – CSV with header `time,x,height` (2D) or `time,x,z,height` (3D) (s, m, m): the
  water's depth at positions x (and z), every position at every time: its cross-section per
  unit width over a column as wide as the positions are apart (a camera's water line where
  the column is wet from the floor up);
* occupancy – HDF5 with `occupancy` [T, ny, nx] (2D) or [T, nz, ny, nx] (3D), the fraction of
  each pixel covered by fluid in [0, 1], row index growing with y; `time` [T] (s); attributes
  `origin` (m, the low corner of pixel 0, in x, y, z order), `pixel` (m, the side) and,
  optionally, `psf` (m): the standard deviation of the camera's Gaussian blur (absent or 0:
  none).

`Operator` is the observation operator: the function of the fluid positions that the fit
compares with a file, and what `jpbf observe` writes. Each fluid particle stands for the
water of its cell, the cube of side s (its spacing) about it, as the rest lattice tiles the
water. Occupancy is the cells' volume in each pixel over the pixel's (through the file's
blur, where it has one), clipped to 1; height is the cells' volume over a column's floor
area; the front is a soft maximum of x (a weighted mean with weights e^{x/τ}, τ = s/4: the
foremost particle dominates and the weights move smoothly, 0.03–0.11 s short of the hard
maximum on a dam break) plus s/2, the cell's edge. Each is exact per axis (the overlap of
intervals, or its integral against the blur), so a program that rasterises the cells finely
writes the same file (`tests/test_observe.py` has one).
"""

from __future__ import annotations

import csv
import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr

from jpbf.errors import ObservationError

KINDS = ("front", "height", "occupancy")
UNITS = {"front": "m", "height": "m", "occupancy": "pixel fraction", "positions": "m"}


@dataclasses.dataclass(frozen=True)
class Observation:
    """One observation file in memory.

    Attributes:
      kind: "front", "height" or "occupancy".
      time: [T] s, increasing.
      values: front [T] (m); height [T, C] (m); occupancy [T, ny, nx] or [T, nz, ny, nx].
      columns: height only: [C, dim − 1] positions (x) or (x, z), m.
      origin: occupancy only: [dim] the low corner of pixel 0 (x, y, z order), m.
      pixel: occupancy only: the pixel side, m.
      noise: the standard deviation of noise added by `jpbf observe`, where known.
      psf: occupancy only: the standard deviation of the camera's Gaussian blur, m (0: none).
    """

    kind: str
    time: np.ndarray
    values: np.ndarray
    columns: np.ndarray | None = None
    origin: np.ndarray | None = None
    pixel: float | None = None
    noise: float | None = None
    psf: float = 0.0

    @property
    def dim(self) -> int | None:
        if self.kind == "height":
            return self.columns.shape[1] + 1
        if self.kind == "occupancy":
            return self.values.ndim - 1
        return None


# ----------------------------------------------------------------------------- operators


@dataclasses.dataclass(frozen=True)
class Operator:
    """The observation operator of one observation kind: `op(position, fluid)` -> one time's
    values (jittable, differentiable). Hashable, so it can be a static argument.

    `columns` (height) and `origin`, `pixel`, `shape` (occupancy, shape as stored: [ny, nx]
    or [nz, ny, nx]), `psf` as in `Observation`; `width` (height) the columns' width, m
    (`column_width`).
    """

    kind: str
    spacing: float
    columns: tuple = ()
    origin: tuple = ()
    pixel: float = 0.0
    shape: tuple = ()
    up: int = 1
    width: float = 0.0
    psf: float = 0.0

    @classmethod
    def over(cls, kind: str, lo, hi, spacing: float, pixel: float, up: int = 1) -> "Operator":
        """The operator of `kind` over a domain [lo, hi]: occupancy pixels of side `pixel`
        from lo, height columns `pixel` apart over the axes other than `up` (their centres
        from lo + pixel/2)."""
        if kind not in KINDS:
            raise ObservationError(
                f"unknown observation kind '{kind}'; choose one of {', '.join(KINDS)}"
            )
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        dim = len(lo)
        if kind == "height":
            axes = [np.arange(lo[d] + pixel / 2, hi[d], pixel) for d in range(dim) if d != up]
            columns = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim - 1)
            columns = tuple(map(tuple, columns))
            return cls(kind, float(spacing), columns=columns, up=up, width=float(pixel))
        if kind == "occupancy":
            counts = [int(np.ceil((hi[d] - lo[d]) / pixel - 1e-9)) for d in range(dim)]
            origin = tuple(float(v) for v in lo)
            return cls(
                kind, float(spacing), origin=origin, pixel=float(pixel), shape=tuple(counts[::-1])
            )
        return cls(kind, float(spacing))

    @classmethod
    def of(cls, obs: Observation, spacing: float) -> "Operator":
        columns = None if obs.columns is None else np.asarray(obs.columns, float)
        return cls(
            obs.kind,
            float(spacing),
            columns=() if columns is None else tuple(map(tuple, columns)),
            origin=() if obs.origin is None else tuple(float(v) for v in obs.origin),
            pixel=float(obs.pixel or 0.0),
            shape=tuple(obs.values.shape[1:]),
            width=0.0 if columns is None else column_width(columns, spacing),
            psf=float(obs.psf or 0.0),
        )

    def __call__(self, position, fluid):
        if self.kind == "front":
            return front(position, fluid, self.spacing)
        if self.kind == "height":
            columns = jnp.asarray(self.columns, position.dtype)
            return height(position, fluid, self.spacing, columns, self.up, self.width)
        if self.kind == "occupancy":
            return occupancy(
                position, fluid, self.spacing, self.origin, self.pixel, self.shape, self.psf
            )
        raise ObservationError(f"unknown observation kind '{self.kind}'")


def column_width(columns: np.ndarray, spacing: float) -> float:
    """The width of a height file's columns, m: the smallest distance between two of its
    positions along an axis (they tile the floor), or two spacings where all lie on one."""
    gaps = [np.diff(np.unique(columns[:, k])) for k in range(columns.shape[1])]
    gaps = np.concatenate([g[g > 1e-12] for g in gaps]) if gaps else np.zeros(0)
    return float(gaps.min()) if gaps.size else 2.0 * float(spacing)


def _cell_share(x, lo, hi, spacing, psf: float = 0.0):
    """[N, K] the length of each particle's cell [x − s/2, x + s/2] (x [N, 1]) within each
    interval [lo_k, hi_k] ([1, K] or [K]), seen through a Gaussian blur of standard
    deviation `psf` (0: the plain overlap): ∫ over the interval of the cell convolved with
    the blur, exactly."""
    if psf <= 0:
        return jnp.maximum(jnp.minimum(x + spacing / 2, hi) - jnp.maximum(x - spacing / 2, lo), 0.0)

    def ramp(a):  # ∫_{-∞}^{a} Φ(t/σ) dt, the blurred ramp
        return a * ndtr(a / psf) + psf * jnp.exp(-0.5 * (a / psf) ** 2) / np.sqrt(2 * np.pi)

    half = spacing / 2
    return ramp(hi - x + half) - ramp(hi - x - half) - ramp(lo - x + half) + ramp(lo - x - half)


def _soft_top(values, weights, tau):
    """Σ w v e^{v/τ} / Σ w e^{v/τ} along the last axis; 0 where every weight is 0."""
    present = weights > 0
    top = jnp.max(jnp.where(present, values, -jnp.inf), axis=-1, keepdims=True)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))  # the mean is shift-free
    w = jnp.where(present, weights * jnp.exp(jnp.where(present, values - top, 0.0) / tau), 0.0)
    total = jnp.sum(w, axis=-1)
    mean = jnp.sum(w * values, axis=-1) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, mean, 0.0), total > 0


def front(position, fluid, spacing):
    """The surge front, m: the fluid's largest x (soft, τ = s/4) plus half a spacing."""
    value, _ = _soft_top(position[:, 0], fluid.astype(position.dtype), spacing / 4)
    return value + spacing / 2


def height(position, fluid, spacing, columns, up: int = 1, width: float | None = None):
    """The fluid's depth at each of `columns` [C, dim − 1] (x, or x and z), m: the volume of
    the particles' cells over a column of side `width` (default two spacings) about each
    position, per unit floor area. A lattice reads its depth exactly wherever the column is
    wet; a splash counts by its volume, so a drop flying over a dry column makes it read
    the drop's volume over the column, not the drop's height."""
    dim = position.shape[1]
    width = 2.0 * spacing if not width else float(width)
    horizontal = [d for d in range(dim) if d != up]
    share = spacing * fluid.astype(position.dtype)[:, None]  # [N, C]
    for k, d in enumerate(horizontal):
        lo, hi = columns[:, k] - width / 2, columns[:, k] + width / 2
        share = share * _cell_share(position[:, d : d + 1], lo, hi, spacing) / width
    return jnp.sum(share, axis=0)


def occupancy(position, fluid, spacing, origin, pixel, shape, psf: float = 0.0):
    """Fraction of each pixel covered by fluid, [ny, nx] or [nz, ny, nx], clipped to 1: the
    volume of the particles' cells in the pixel over the pixel's, each cell seen through a
    Gaussian blur of standard deviation `psf` (m; 0: none). Exact per axis, so a full
    lattice covers a pixel 1."""
    dim = position.shape[1]
    counts = shape[::-1]  # stored [.., y, x]: counts per axis in x, y, z order
    factors = []
    for d in range(dim):
        edges = origin[d] + pixel * jnp.arange(counts[d] + 1, dtype=position.dtype)
        share = _cell_share(position[:, d : d + 1], edges[:-1], edges[1:], spacing, psf)
        factors.append(share / pixel)
    weight = fluid.astype(position.dtype)
    spec = "nx,ny,n->yx" if dim == 2 else "nx,ny,nz,n->zyx"
    return jnp.minimum(jnp.einsum(spec, *factors, weight), 1.0)


def front_edge(x: np.ndarray, spacing: float) -> float:
    """`front` as its τ goes to 0, on the host: the foremost fluid x [N] plus half a
    spacing (the front of saved frames, as sweeps and experiments read it)."""
    return float(np.max(x, initial=-np.inf)) + 0.5 * spacing


def cell_occupancy(position, static, lo, hi, cells, width):
    """Fluid occupancy on a grid of `cells` per axis over [lo, hi]: each fluid particle
    spreads a Gaussian of standard deviation `width` (m), normalised over the cell centres
    (a correspondence-free comparison of two runs, `jpbf.studies.sweep`)."""
    dim = position.shape[1]
    w = jnp.asarray(jnp.logical_not(static), position.dtype)
    axes = [lo[d] + (hi[d] - lo[d]) * (jnp.arange(cells[d]) + 0.5) / cells[d] for d in range(dim)]
    # Separable: one [N, cells_d] factor per axis, combined by an einsum.
    factors = [
        jnp.exp(-0.5 * ((position[:, d : d + 1] - axes[d][None, :]) / width) ** 2)
        for d in range(dim)
    ]
    factors = [f / jnp.maximum(jnp.sum(f, axis=1, keepdims=True), 1e-30) for f in factors]
    letters = "abc"[:dim]
    spec = ",".join(f"n{c}" for c in letters) + ",n->" + letters
    return jnp.einsum(spec, *factors, w)


def measure(
    traj, kind: str, pixel: float | None = None, columns=None, psf: float = 0.0
) -> Observation:
    """`kind` measured on every frame of a trajectory (`io.Trajectory`), with `Operator`.

    `pixel` (m) is the occupancy pixel or the spacing of height columns (default: the kernel
    radius); `columns` overrides the height positions ([C] x, or [C, 2] x and z); `psf` (m)
    the occupancy's blur.
    """
    attrs = traj.attrs
    time = np.asarray(traj.series("time"), float)
    fluid = [~traj.static_at(float(t))[0] for t in time]
    return measure_frames(
        kind,
        time,
        traj.series("position"),
        fluid,
        spacing=float(attrs["spacing"]),
        domain=(attrs["domain_min"], attrs["domain_max"]),
        pixel=float(pixel or attrs["kernel_radius"]),
        columns=columns,
        psf=psf,
    )


def measure_frames(
    kind: str,
    time,
    positions,
    fluid,
    spacing: float,
    domain,
    pixel: float,
    columns=None,
    psf: float = 0.0,
) -> Observation:
    """`kind` measured with `Operator` on frames of positions from any source: `time` [T] (s),
    `positions` (T arrays [N, dim]), `fluid` (T arrays [N], bool: the particles that are
    water), particles of `spacing` (m) in the domain `domain` = (low corner, high corner).
    `pixel`, `columns` and `psf` as in `measure` (`pixel` required)."""
    if kind not in KINDS:
        raise ObservationError(
            f"unknown observation kind '{kind}'; choose one of {', '.join(KINDS)}"
        )
    lo, hi = (np.asarray(corner, float) for corner in domain)
    dim = len(lo)
    if pixel <= 0:
        raise ObservationError(f"--pixel must be positive, got {pixel}")
    time = np.asarray(time, float)
    base = Observation(kind, time, np.zeros((len(time),)))
    if kind == "height":
        if columns is None:
            axes = [
                np.arange(lo[d] + pixel / 2, hi[d], pixel) for d in ([0] if dim == 2 else [0, 2])
            ]
            columns = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim - 1)
        columns = np.asarray(columns, float).reshape(-1, dim - 1)
        base = dataclasses.replace(
            base, columns=columns, values=np.zeros((len(time), len(columns)))
        )
    elif kind == "occupancy":
        counts = [int(np.ceil((hi[d] - lo[d]) / pixel - 1e-9)) for d in range(dim)]
        if psf < 0:
            raise ObservationError(f"--psf must be at least 0, got {psf}")
        base = dataclasses.replace(
            base,
            origin=lo,
            pixel=pixel,
            values=np.zeros((len(time), *counts[::-1])),
            psf=float(psf),
        )
    operator = jax.jit(Operator.of(base, spacing).__call__)
    values = [
        np.asarray(operator(jnp.asarray(x), jnp.asarray(wet))) for x, wet in zip(positions, fluid)
    ]
    return dataclasses.replace(base, values=np.asarray(values, float))


def with_noise(obs: Observation, sigma: float, seed: int = 0) -> Observation:
    """Gaussian noise of standard deviation `sigma` (the observation's units) added to every
    value; occupancy stays within [0, 1] and heights above 0."""
    if sigma < 0:
        raise ObservationError(f"--noise must be at least 0, got {sigma}")
    if sigma == 0:
        return obs
    noisy = obs.values + np.random.default_rng(seed).normal(0.0, sigma, obs.values.shape)
    if obs.kind == "occupancy":
        noisy = np.clip(noisy, 0.0, 1.0)
    elif obs.kind == "height":
        noisy = np.maximum(noisy, 0.0)
    return dataclasses.replace(obs, values=noisy, noise=float(sigma))


# ----------------------------------------------------------------------------- files


def file_kind(path) -> str:
    """ "front", "height", "occupancy" or "trajectory", told by the file itself."""
    path = Path(path)
    if not path.is_file():
        raise ObservationError(f"'{path}' not found")
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        import h5py

        with h5py.File(path, "r", locking=False) as file:
            if "occupancy" in file:
                return "occupancy"
            if "frames" in file:
                return "trajectory"
        raise ObservationError(
            f"'{path}' is not a jpbf trajectory (no /frames) nor an occupancy observation "
            "(no /occupancy)"
        )
    header = _header(path)
    for kind, columns in _CSV_HEADERS.items():
        if header in columns:
            return kind
    raise ObservationError(
        f"'{path}': header {','.join(header)!r} is not an observation "
        "(time,front | time,x,height | time,x,z,height)"
    )


_CSV_HEADERS = {
    "front": [("time", "front")],
    "height": [("time", "x", "height"), ("time", "x", "z", "height")],
}


def _header(path) -> tuple:
    try:
        with open(path, newline="") as f:
            return tuple(c.strip() for c in next(csv.reader(f), []))
    except UnicodeDecodeError:
        raise ObservationError(f"'{path}' is neither a CSV observation nor HDF5") from None


def _numbers(path, header) -> np.ndarray:
    """The CSV's rows under its header as a [rows, columns] float array; a row of the wrong
    length or a field that is not a number is named by its line and column."""
    rows = []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        next(reader, None)
        for fields in reader:
            if not any(field.strip() for field in fields):
                continue  # a blank line
            line = reader.line_num
            if len(fields) != len(header):
                raise ObservationError(
                    f"'{path}' is not a table of numbers: line {line} has {len(fields)} "
                    f"values for the {len(header)} columns ({', '.join(header)})"
                )
            row = []
            for name, field in zip(header, fields):
                try:
                    row.append(float(field))
                except ValueError:
                    raise ObservationError(
                        f"'{path}' is not a table of numbers: line {line}, column {name}: "
                        f"{field.strip()!r}"
                    ) from None
            rows.append(row)
    return np.asarray(rows, float).reshape(len(rows), len(header))


def read(path) -> Observation:
    """An observation file (front or height CSV, occupancy HDF5), checked."""
    kind = file_kind(path)
    if kind == "trajectory":
        raise ObservationError(f"'{path}' is a trajectory, not an observation file")
    if kind == "occupancy":
        return _read_occupancy(path)
    header = _header(path)
    table = _numbers(path, header)
    if table.shape[0] == 0:
        raise ObservationError(f"'{path}' has no rows")
    if not np.all(np.isfinite(table)):
        raise ObservationError(f"'{path}' holds values that are not finite")
    if kind == "front":
        order = np.argsort(table[:, 0], kind="stable")
        time, values = table[order, 0], table[order, 1]
        _check_times(path, time)
        return Observation("front", time, values)
    time_all, where, h = table[:, 0], table[:, 1 : len(header) - 1], table[:, -1]
    time = np.unique(time_all)
    columns = np.unique(where, axis=0)
    values = np.full((len(time), len(columns)), np.nan)
    ti = np.searchsorted(time, time_all)
    ci = np.array([np.flatnonzero(np.all(columns == w, axis=1))[0] for w in where])
    values[ti, ci] = h
    if np.isnan(values).any():
        missing = int(np.isnan(values).sum())
        raise ObservationError(
            f"'{path}': {missing} (time, position) pairs missing: give every position at every time"
        )
    if np.any(values < 0):
        raise ObservationError(f"'{path}': a height is negative")
    _check_times(path, time)
    return Observation("height", time, values, columns=columns)


def _read_occupancy(path) -> Observation:
    import h5py

    with h5py.File(path, "r", locking=False) as file:
        missing = [n for n in ("occupancy", "time") if n not in file]
        missing += [a for a in ("origin", "pixel") if a not in file.attrs]
        if missing:
            raise ObservationError(f"'{path}' lacks {', '.join(missing)} (see docs/fitting.md)")
        values = np.asarray(file["occupancy"][()], float)
        time = np.asarray(file["time"][()], float).reshape(-1)
        origin = np.asarray(file.attrs["origin"], float).reshape(-1)
        pixel = float(file.attrs["pixel"])
        noise = float(file.attrs["noise"]) if "noise" in file.attrs else None
        psf = float(file.attrs["psf"]) if "psf" in file.attrs else 0.0
    if values.ndim not in (3, 4) or values.shape[0] != len(time):
        raise ObservationError(
            f"'{path}': occupancy {values.shape} must be [T, ny, nx] or [T, nz, ny, nx] with "
            f"T = {len(time)} times"
        )
    if len(origin) != values.ndim - 1 or pixel <= 0:
        raise ObservationError(f"'{path}': origin needs {values.ndim - 1} values and pixel > 0")
    if not np.isfinite(psf) or psf < 0:
        raise ObservationError(f"'{path}': psf must be a blur's standard deviation ≥ 0 (m)")
    if not np.all(np.isfinite(values)) or values.min() < 0 or values.max() > 1:
        raise ObservationError(f"'{path}': occupancy must be finite fractions in [0, 1]")
    _check_times(path, time)
    return Observation("occupancy", time, values, origin=origin, pixel=pixel, noise=noise, psf=psf)


def _check_times(path, time):
    if np.any(time < 0) or np.any(np.diff(time) <= 0):
        raise ObservationError(f"'{path}': times must be at least 0 and distinct")


def write(obs: Observation, path, force: bool = False) -> Path:
    """Write `obs` in its kind's layout, atomically (a temporary file, then a rename)."""
    path = Path(path)
    if path.exists() and not force:
        raise ObservationError(f"'{path}' exists; pass --force to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if obs.kind == "occupancy":
        import h5py

        with h5py.File(tmp, "w") as file:
            file.create_dataset("occupancy", data=obs.values.astype(np.float32), compression="gzip")
            file.create_dataset("time", data=obs.time)
            file.attrs["origin"], file.attrs["pixel"] = obs.origin, obs.pixel
            if obs.noise is not None:
                file.attrs["noise"] = obs.noise
            if obs.psf:
                file.attrs["psf"] = obs.psf
    else:
        with open(tmp, "w", newline="") as f:
            out = csv.writer(f)
            if obs.kind == "front":
                out.writerow(["time", "front"])
                out.writerows(
                    (repr(float(t)), repr(float(v))) for t, v in zip(obs.time, obs.values)
                )
            else:
                names = ["x"] if obs.columns.shape[1] == 1 else ["x", "z"]
                out.writerow(["time", *names, "height"])
                for t, row in zip(obs.time, obs.values):
                    for where, h in zip(obs.columns, row):
                        out.writerow(
                            [repr(float(t)), *map(repr, map(float, where)), repr(float(h))]
                        )
    os.replace(tmp, path)
    return path
