"""Where the built-in `wine_bottle`'s wine ends up: in the glass, on the floor outside it, or
still in the bottle and the stream; with its bodies implicit (the scene) and as particle
shells (the bottle's mesh and the glass's two walls `boundary = "particles"`).

    python experiments/wine_pour.py [--duration 3.0]

At the end of the run (the scene's 3 s, two substeps a step, and with implicit bodies at one
substep too): the wine particles inside the
glass (between its walls, 0.65 < x < 1.02 m, below its rim at 0.25 m), those on the floor
outside it (below 5 cm, left of x = 0.62 m or right of 1.05 m), and the trajectory's own
leak count, the most in any frame (fluid inside a body, or that crossed one in a step), and
the largest compression of any frame (max and mean of max(ρ/ρ0 − 1, 0)).
Writes results/wine_pour.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf
from jpbf.io import Trajectory

RESULTS = Path(__file__).parent / "results"
GLASS = (0.65, 1.02, 0.25)  # inner walls' x, rim height (m): the scene's [[static]] boxes
WALLS = (0.62, 1.05)
FLOOR = 0.05

SHELLS = {
    "mesh.0.boundary": "particles",
    "static.0.boundary": "particles",
    "static.1.boundary": "particles",
}


def pour(kind: str, duration: float, tmp: Path, substeps: int | None = None) -> dict:
    overrides = {"duration": duration} | (SHELLS if kind == "particles" else {})
    if substeps is not None:
        overrides["solver.substeps"] = substeps
    scene = jpbf.load("wine_bottle", overrides)
    path = tmp / f"{kind}.h5"
    t0 = time.perf_counter()
    jpbf.run(scene, path, force=True, progress=False)
    seconds = time.perf_counter() - t0
    with Trajectory(path) as traj:
        built = jpbf.build(scene)
        wine = np.asarray(built.groups["wine"])
        x = np.asarray(traj.series("position")[-1], float)[wine]
        leaks = np.asarray(traj.series("leaks"))
        compression = np.asarray(traj.series("density_error_max"), float)
        compression_mean = np.asarray(traj.series("density_error_mean"), float)
    inside = (x[:, 0] > GLASS[0]) & (x[:, 0] < GLASS[1]) & (x[:, 1] < GLASS[2])
    floor = (x[:, 1] < FLOOR) & ((x[:, 0] < WALLS[0]) | (x[:, 0] > WALLS[1]))
    row = {
        "kind": kind,
        "duration": duration,
        "substeps": int(scene.data["solver"]["substeps"]),
        "wine": int(len(x)),
        "in_glass": int(inside.sum()),
        "in_glass_fraction": float(inside.mean()),
        "on_floor_outside": int(floor.sum()),
        "leak_count_max": int(leaks.max()) if leaks.size else None,
        "compression_max": float(compression.max()),
        "compression_mean_max": float(compression_mean.max()),
        "seconds": seconds,
    }
    print(json.dumps(row), flush=True)
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [pour(kind, args.duration, Path(tmp)) for kind in ("implicit", "particles")]
        # Implicit bodies take the turning glass's 0.44 spacings a step at one substep.
        rows.append(pour("implicit", args.duration, Path(tmp), substeps=1))
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "wine_pour.json"
    out.write_text(json.dumps({"provenance": provenance(), "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
