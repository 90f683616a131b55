"""What the observation operators read of files another program writes, at the truth.

    python experiments/observation_writers.py

A writer that knows nothing of jpbf's operators rasterises each fluid particle's cell (side
s) on 20 samples a pixel and writes, by the layouts of docs/fitting.md: occupancy as the
cells' volume per pixel (the layout's definition), through a sampled Gaussian blur of one
spacing, and as the cells' union (a silhouette camera, which sees the gaps between particles
as dry); heights as the cells' depth per column; the front as the furthest wet sample. Two
runs: the column against a step (scenes/column_step.toml, 2 cm; `tests/test_observe.py`
runs this writer on it) and the built-in 2D dam
break (1 cm), pixels of two spacings. Reports the RMS residual of `observe.Operator` on the
same frames, over all pixels and over the wet ones. Writes results/observation_writers.json.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance
from scipy import ndimage

from jpbf import cli
from jpbf.inverse import observe
from jpbf.io import Trajectory

RESULTS = Path(__file__).parent / "results"
STEP = Path(__file__).parent / "scenes" / "column_step.toml"


class Camera:
    """The cells rasterised on `fine` samples a pixel side (see the module docstring)."""

    def __init__(self, lo, hi, spacing, pixel, fine=20):
        self.spacing, self.pixel, self.fine = spacing, pixel, fine
        self.shape = tuple(int(round((h - a) / pixel)) for a, h in zip(lo, hi))[::-1]
        self.cell = pixel / fine
        self.x = lo[0] + (np.arange(self.shape[1] * fine) + 0.5) * self.cell
        self.y = lo[1] + (np.arange(self.shape[0] * fine) + 0.5) * self.cell

    def water(self, positions):
        image = np.zeros((len(self.y), len(self.x)))
        half = self.spacing / 2
        for px, py in positions:
            i0, i1 = np.searchsorted(self.x, [px - half, px + half])
            j0, j1 = np.searchsorted(self.y, [py - half, py + half])
            image[j0:j1, i0:i1] += 1.0
        return image

    def pixels(self, image):
        ny, nx = self.shape
        return np.minimum(image.reshape(ny, self.fine, nx, self.fine).mean(axis=(1, 3)), 1.0)

    def occupancy(self, positions, psf=0.0, silhouette=False):
        image = self.water(positions)
        if silhouette:
            image = (image > 0).astype(float)
        if psf:
            image = ndimage.gaussian_filter(image, psf / self.cell, mode="constant", truncate=6)
        return self.pixels(image)

    def heights(self, positions):
        depth = self.water(positions).sum(axis=0) * self.cell
        return depth.reshape(-1, self.fine).mean(axis=1)

    def front(self, positions):
        return self.x[np.flatnonzero(self.water(positions).any(axis=0)).max()] + self.cell / 2


def frames_of(run):
    """(spacing, domain low and high corners, frame times, each frame's fluid positions)."""
    with Trajectory(run) as traj:
        spacing = float(traj.attrs["spacing"])
        lo, hi = np.asarray(traj.attrs["domain_min"]), np.asarray(traj.attrs["domain_max"])
        time = np.asarray(traj.series("time"), float)
        frames = [
            np.asarray(x, float)[~traj.static_at(float(t))[0]]
            for x, t in zip(traj.series("position"), time)
        ]
    return spacing, lo, hi, time, frames


def residuals(run) -> dict:
    spacing, lo, hi, time, frames = frames_of(run)
    pixel = 2 * spacing
    camera = Camera(lo, hi, spacing, pixel)
    ny, nx = camera.shape
    columns = camera.x.reshape(-1, camera.fine).mean(axis=1)
    operators = {
        "occupancy": observe.Operator(
            "occupancy", spacing, origin=tuple(lo), pixel=pixel, shape=(ny, nx)
        ),
        "occupancy, blur of one spacing": observe.Operator(
            "occupancy", spacing, origin=tuple(lo), pixel=pixel, shape=(ny, nx), psf=spacing
        ),
        "height": observe.Operator(
            "height", spacing, columns=tuple((c,) for c in columns), width=pixel
        ),
        "front": observe.Operator("front", spacing),
    }
    writers = {
        "occupancy": ("occupancy", lambda x: camera.occupancy(x)),
        "occupancy, blur of one spacing": (
            "occupancy, blur of one spacing",
            lambda x: camera.occupancy(x, psf=spacing),
        ),
        "occupancy, silhouette": ("occupancy", lambda x: camera.occupancy(x, silhouette=True)),
        "height": ("height", camera.heights),
        "front": ("front", camera.front),
    }
    out = dict(spacing=spacing, pixel=pixel, frames=len(frames), fluid=len(frames[0]))
    for label, (operator_name, write) in writers.items():
        read = jax.jit(operators[operator_name].__call__)
        written = np.stack([np.asarray(write(x), float) for x in frames])
        got = np.stack([np.asarray(read(jnp.asarray(x), jnp.ones(len(x), bool))) for x in frames])
        wet = (written > 0) | (got > 0)
        row = dict(
            rms=float(np.sqrt(np.mean((got - written) ** 2))),
            rms_wet=float(np.sqrt(np.mean((got - written)[wet] ** 2))),
            scale=float(np.ptp(written) if label == "front" else np.abs(written).max()),
        )
        out[label] = row
        print(
            f"  {label:32s} RMS {row['rms']:.5f} (wet {row['rms_wet']:.5f}, "
            f"scale {row['scale']:.3f})"
        )
    return out


def main() -> int:
    result = {"provenance": provenance()}
    with tempfile.TemporaryDirectory() as tmp:
        for name, source, extra in (
            ("step, 2 cm", str(STEP), []),
            ("dam_break_2d, 1 cm", "dam_break_2d", ["--set", "duration=0.6"]),
        ):
            run = Path(tmp) / "run.h5"
            argv = ["run", source, "--out", str(run), "--quiet", "--force", *extra]
            assert cli.main(argv) == 0
            print(name)
            result[name] = residuals(run)
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "observation_writers.json"
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
