"""jpbf against SPlisHSPlasH's PBF on issue 7's dam break, side by side in one run.

    make bench-peers                      # builds .venv-peers (pysplishsplash 2.19) and runs this
    python experiments/bench_peers.py [--spacings 0.05 0.0294117647] [--steps 20] [--repeats 3]
                                      [--settle 50] [--peer-python .venv-peers/bin/python]

Scene: tank 3 × 2 × 1 m, fluid block 1 × 1.25 × 1 m in a corner, particle spacing s (radius
s/2 in SPlisHSPlasH), kernel support 2s, dt 0.005 fixed (no CFL), 4 constraint iterations,
XSPH 0.01, float32 (SPlisHSPlasH's wheel is single precision). Both start from the resting
block, run --settle untimed steps, then --repeats windows of --steps timed steps (jpbf re-runs
one compiled chunk from the same state; SPlisHSPlasH runs consecutive windows). Reported: the
best window's ms per step, each program's own mean density error max(ρ/ρ0 − 1, 0) over fluid
particles at the end, and the ratio jpbf / peer.

Differences that remain: SPlisHSPlasH samples the tank walls with boundary particles (Akinci
2012) and uses the cubic spline kernel; jpbf projects onto the box and uses poly6/spiky.
SPlisHSPlasH needs LD_PRELOAD of the system libGLdispatch.so.0 even headless, and
OMP_WAIT_POLICY=passive (spinning OpenMP threads otherwise steal the second core). Without
the peer's venv only jpbf is run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TANK = (3.0, 2.0, 1.0)
BLOCK = (1.0, 1.25, 1.0)
DT = 0.005


# ----------------------------------------------------------------------------- SPlisHSPlasH


def _splishsplash_scene(spacing: float, models: Path, stop_at: float) -> dict:
    # SPlisHSPlasH seeds about (length − radius) / spacing particles along an edge (measured:
    # 20.5 spacings gave 20 at 0.05, 10.5 gave 9 at 0.1): a block (n + 3/4) spacings long
    # seeds jpbf's n = floor(length / spacing) away from the rounding edge.
    end = [(math.floor(b / spacing + 1e-6) + 0.75) * spacing for b in BLOCK]
    return {
        "Configuration": {
            "particleRadius": spacing / 2, "simulationMethod": 2, "gravitation": [0, -9.81, 0],
            "timeStepSize": DT, "cflMethod": 0, "boundaryHandlingMethod": 0, "stopAt": stop_at,
            "PBF": {"minIterations": 4, "maxIterations": 4, "maxError": 1e-6, "velocityUpdateMethod": 0},
        },
        "Materials": [{"id": "Fluid", "density0": 1000, "viscosityMethod": 0,
                       "xsph": 0.01, "xsphBoundary": 0.0}],
        "RigidBodies": [{
            "geometryFile": str(models / "UnitBox.obj"), "translation": [t / 2 for t in TANK],
            "scale": list(TANK), "isDynamic": False, "isWall": True, "mapInvert": True,
            "mapThickness": 0.0, "mapResolution": [30, 20, 10],
        }],
        "FluidBlocks": [{"denseMode": 0, "start": [0.0, 0.0, 0.0], "end": end}],
    }


def splishsplash_worker(spacing: float, settle: int, steps: int, repeats: int) -> dict:
    """Runs inside the peer's venv: one SPlisHSPlasH run, per-step wall times from its callback."""
    import numpy as np
    import pysplishsplash as sph

    models = Path(sys.executable).parent / "data" / "models"
    total = settle + steps * repeats
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "scene.json"
        # Stop a hair after the last step (the scene's stopAt ends runSimulation).
        scene.write_text(json.dumps(_splishsplash_scene(spacing, models, (total + 0.5) * DT)))
        base = sph.Exec.SimulatorBase()
        base.init(["bench", "--no-gui", "--no-cache", "--no-initial-pause", "--output-dir", tmp,
                   str(scene)], "bench")
        stamps = []
        base.setTimeStepCB(lambda: stamps.append(time.perf_counter()))
        base.initSimulation()
        # The scene loader does not read the XSPH coefficient from the material: set it here.
        fluid = sph.Simulation.getCurrent().getFluidModel(0)
        fluid.getXSPH().setValueFloat(sph.XSPH.FLUID_COEFFICIENT, 0.01)
        fluid.getXSPH().setValueFloat(sph.XSPH.BOUNDARY_COEFFICIENT, 0.0)
        start = time.perf_counter()
        base.runSimulation()
        simulation = sph.Simulation.getCurrent()
        fluid = simulation.getFluidModel(0)
        n = fluid.numActiveParticles()
        # What the peer actually ran with, read back (scene keys it does not know are ignored).
        settings = {
            "xsph": fluid.getXSPH().getValueFloat(sph.XSPH.FLUID_COEFFICIENT),
            "iterations": [simulation.getTimeStep().getValueInt(sph.TimeStepPBF.MIN_ITERATIONS),
                           simulation.getTimeStep().getValueInt(sph.TimeStepPBF.MAX_ITERATIONS)],
            "support_radius": simulation.getSupportRadius(),
            "dt": sph.TimeManager.getCurrent().getTimeStepSize(),
        }
        rho = np.array([fluid.getDensity(i) for i in range(n)])
        position = np.array([fluid.getPosition(i) for i in range(n)])
        np.save(Path(os.environ["JPBF_PEER_OUT"]), position)
        base.cleanup()
    times = np.diff(np.concatenate([[start], stamps])) * 1000  # ms of each step
    windows = [float(np.mean(times[settle + k * steps: settle + (k + 1) * steps])) for k in range(repeats)]
    return {"program": "SPlisHSPlasH PBF 2.19", "particles": int(n), "steps_run": len(stamps),
            "ms_per_step": min(windows), "ms_per_step_all": windows, "settings": settings,
            "density_error_mean": float(np.mean(np.maximum(rho / 1000.0 - 1.0, 0.0)))}


def _gl_dispatch() -> str | None:
    """The system libGLdispatch.so.0 (SPlisHSPlasH's wheel needs it preloaded, even headless)."""
    try:
        listing = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True).stdout
    except OSError:
        return None
    for line in listing.splitlines():
        if line.strip().startswith("libGLdispatch.so.0") and "x86-64" in line:
            return line.split("=>")[-1].strip()
    return None


def run_splishsplash(peer_python: Path, spacing: float, args, positions_path: Path) -> dict | str:
    """The peer's result, or why it could not run (one line)."""
    if not peer_python.exists():
        return f"no peer venv at {peer_python} (run `make bench-peers`)"
    env = dict(os.environ, OMP_WAIT_POLICY="passive", JPBF_PEER_OUT=str(positions_path))
    gl = _gl_dispatch()
    if gl:
        env["LD_PRELOAD"] = gl
    command = [str(peer_python), str(Path(__file__).resolve()), "--peer-worker", repr(spacing), "--settle", str(args.settle),
               "--steps", str(args.steps_at(spacing)), "--repeats", str(args.repeats)]
    # In a scratch folder: the peer leaves imgui.ini and .polyscope.ini in its working folder.
    with tempfile.TemporaryDirectory() as scratch:
        proc = subprocess.run(command, capture_output=True, text=True, env=env, cwd=scratch)
    if proc.returncode:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return f"SPlisHSPlasH failed (exit {proc.returncode}): {tail[0]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- jpbf


def run_jpbf(spacing: float, args) -> dict:
    """jpbf on the same scene (default neighbour backend), in this process."""
    import jax
    import jax.numpy as jnp

    import jpbf
    from jpbf import neighbors as nbr

    sys.path.insert(0, str(HERE))
    from bench_step import _time_chunk, tank_scene

    t0 = time.perf_counter()
    built = jpbf.build(tank_scene(spacing), dtype="float32")
    sim = jpbf.Simulator(built.config)
    frame = None
    for frame in sim.frames(built.params, built.state, args.settle, args.settle):
        pass
    settle_s = time.perf_counter() - t0
    state = jax.tree_util.tree_map(jnp.asarray, frame.state)
    neighbors = sim.allocate(state, frame.neighbor_capacity)
    compile_s, best, all_ms, out, neighbors = _time_chunk(sim, built.params, state, neighbors,
                                                          args.steps_at(spacing), args.repeats)
    return {"program": f"jpbf ({nbr.resolve_backend(built.config.neighbor_backend)} neighbours)",
            "particles": int(state.n_particles), "ms_per_step": best, "ms_per_step_all": all_ms,
            "compile_s": compile_s, "settle_s": settle_s,
            "density_error_mean": float(out[3][0]), "overflowed": bool(nbr.overflowed(out[1]))}


def jpbf_density_error(positions, spacing: float) -> float:
    """jpbf's density estimator (poly6, jpbf's masses, no walls) on another program's positions."""
    import jax.numpy as jnp
    import numpy as np

    import jpbf
    from jpbf import solver

    sys.path.insert(0, str(HERE))
    from bench_step import tank_scene

    built = jpbf.build(tank_scene(spacing), dtype="float32")
    if len(positions) != built.state.n_particles:
        return float("nan")
    lo, hi = np.asarray(built.config.domain_min), np.asarray(built.config.domain_max)
    state = dataclasses.replace(built.state, position=jnp.asarray(np.clip(positions, lo, hi), jnp.float32))
    sim = jpbf.Simulator(built.config)
    rho, _ = solver.frame_density(state, sim.allocate(state), built.config, sim.search)
    return float(solver.density_error(rho, built.params.rest_density, state.dynamic)[0])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--spacings", type=float, nargs="+", default=[0.05, 1 / 34])
    parser.add_argument("--steps", type=int, default=20, help="timed steps per window at 10k (scaled 1/N)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--settle", type=int, default=50)
    parser.add_argument("--peer-python", default=str(ROOT / ".venv-peers" / "bin" / "python"))
    parser.add_argument("--peer-worker", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(HERE / "results" / "bench_peers.json"))
    args = parser.parse_args()
    if args.peer_worker:
        print(json.dumps(splishsplash_worker(args.peer_worker, args.settle, args.steps, args.repeats)))
        return
    # Timed steps per window: --steps at 10k particles, fewer above (about 1/N).
    args.steps_at = lambda s: max(4, int(args.steps * 10000 / max(1.25 / s**3, 10000)))  # noqa: E731
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spacing in args.spacings:
            positions = Path(tmp) / "peer_positions.npy"
            # Absolute: the peer runs in a scratch folder of its own.
            peer = run_splishsplash(Path(os.path.abspath(args.peer_python)), spacing, args, positions)
            mine = run_jpbf(spacing, args)
            row = {"spacing": spacing, "jpbf": mine}
            if isinstance(peer, dict):
                import numpy as np

                peer["density_error_mean_jpbf_estimator"] = jpbf_density_error(np.load(positions), spacing)
                row["peer"] = peer
                row["ratio_jpbf_over_peer"] = mine["ms_per_step"] / peer["ms_per_step"]
            else:
                row["peer_unavailable"] = peer
                print(f"peer not run: {peer}", file=sys.stderr)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n{'particles':>9} {'program':>32} {'ms/step':>8} {'err mean':>9}")
    for row in rows:
        for key in ("peer", "jpbf"):
            if key in row:
                r = row[key]
                print(f"{r['particles']:9d} {r['program']:>32} {r['ms_per_step']:8.1f} {r['density_error_mean']:9.4f}")
        if "ratio_jpbf_over_peer" in row:
            print(f"{'':9} {'ratio jpbf / peer':>32} {row['ratio_jpbf_over_peer']:8.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"cpus": os.cpu_count(), "settle_steps": args.settle, "repeats": args.repeats,
            "note": "shared 2-core machine; best window of repeats"}
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
