"""What `jpbf export` costs: each format's time and size for a large trajectory, and VTK's time
to read its last frame back.

    python experiments/export_bench.py [--particles 48552] [--frames 100]

The benchmark dam break of experiments/bench_step.py (`tank_scene`) at about `--particles`
particles, run for `--frames` steps with a frame every step (float32), then exported to
xdmf, vtkhdf and ply (`jpbf.io.export.export`), each timed once after the trajectory has
been read once (the page cache warm, as after a run). VTK's readers then load the last frame
of the xdmf and vtkhdf files. Writes results/export_bench.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from bench_step import spacing_for, tank_scene
from provenance import provenance

import jpbf
from jpbf.io import Trajectory, export

RESULTS = Path(__file__).parent / "results"


def size_of(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    siblings = list(path.parent.glob(path.stem + ".*")) if path.suffix == ".xmf" else [path]
    return sum(p.stat().st_size for p in siblings if p != path.parent / "run.h5")


def read_last_frame(path: Path, format: str) -> float:
    """Seconds for VTK to read the last time step's points."""
    import vtk

    if format == "xdmf":
        reader = vtk.vtkXdmfReader()
    else:
        reader = vtk.vtkHDFReader()
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    times = reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    t0 = time.perf_counter()
    reader.UpdateTimeStep(times[-1])
    points = reader.GetOutputDataObject(0)
    count = points.GetNumberOfPoints()
    seconds = time.perf_counter() - t0
    if count <= 0:
        raise RuntimeError(f"VTK read no points from {path}")
    return seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=48552)
    parser.add_argument("--frames", type=int, default=100)
    args = parser.parse_args()
    scene = tank_scene(spacing_for(args.particles)).with_overrides(
        {"steps": args.frames, "output.save_every": 1}
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run.h5"
        summary = jpbf.run(scene, run, force=True, progress=False)
        run.read_bytes()  # the page cache warm, as right after a run
        for format in ("xdmf", "vtkhdf", "ply"):
            t0 = time.perf_counter()
            out = export.export(run, format, force=True)
            seconds = time.perf_counter() - t0
            row = {"format": format, "seconds": seconds, "bytes": size_of(out)}
            if format != "ply":
                row["vtk_read_last_frame_seconds"] = read_last_frame(out, format)
            rows.append(row)
            print(json.dumps(row), flush=True)
        with Trajectory(run) as traj:
            frames = traj.n_frames
        report = {
            "provenance": provenance(),
            "particles": int(summary.particles),
            "frames": int(frames),
            "trajectory_bytes": run.stat().st_size,
            "rows": rows,
        }
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "export_bench.json"
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
