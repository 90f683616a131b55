"""jpbf against SPlisHSPlasH's PBF and a Taichi PBF on the benchmark dam break, side by side.

    make bench-peers                      # builds .venv-peers (pysplishsplash 2.19,
                                          # taichi 1.7.4) and runs this
    python experiments/bench_peers.py [--spacings 0.05 0.0294117647] [--steps 20] [--repeats 3]
                                      [--rounds 2] [--settle 50] [--save-every 20]
                                      [--peer-python .venv-peers/bin/python]
                                      [--peers splishsplash taichi] [--no-end-to-end]

Scene: tank 3 × 2 × 1 m, fluid block 1 × 1.25 × 1 m in a corner, particle spacing s (radius
s/2 in SPlisHSPlasH), kernel support 2s, dt 0.005 fixed (no CFL), 4 constraint iterations,
XSPH 0.01, float32 (SPlisHSPlasH's wheel is single precision). All start from the resting
block, run --settle untimed steps, then --repeats windows of --steps timed steps (jpbf and
Taichi re-run each window from the same settled state; SPlisHSPlasH runs consecutive windows,
so its final state is (repeats − 1) × steps later). Every program runs --rounds times, in
turn, since this machine's speed drifts by tens of per cent within minutes. Reported: the
best window's ms per step, each program's own mean density error max(ρ/ρ0 − 1, 0) over fluid
particles at the end, the same by jpbf's estimator on each peer's final positions ("err jpbf
est", without jpbf's wall term: the peers handle their walls themselves), the compile time
where there is one, and the ratios jpbf / peer.

Two jpbf rows: its compiled step (`Simulator.chunk` over the window, lists sized beforehand)
and `jpbf run` end to end (`jpbf.run` with HDF5 frames every --save-every steps, the frame
checks and leak counts: the best run of --settle + W steps minus the best of --settle steps,
W ten windows long).

SPlisHSPlasH: differences that remain: it samples the tank walls with boundary particles
(Akinci 2012) and uses the cubic spline kernel; jpbf's walls are the rest lattice beyond them
in closed form (jpbf.physics.walls) and it uses poly6/spiky. SPlisHSPlasH needs LD_PRELOAD of the
system libGLdispatch.so.0 even headless, and OMP_WAIT_POLICY=passive (spinning OpenMP threads
otherwise steal the second core).

Taichi (experiments/peers/taichi_pbf.py, written as Taichi's own PBF example writes it):
jpbf's formulas, masses, ε and starting positions (passed from jpbf's scene build), box
clamping and no wall term (less work per particle than jpbf's step), float32, on 2 CPU
threads; a uniform grid of cells ≥ h with fixed-capacity buckets and neighbour lists rebuilt
every step. Its first step (kernel compilation, offline cache off) is reported as compile_s.

Without the peers' venv only jpbf is run.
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

from provenance import provenance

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
            "particleRadius": spacing / 2,
            "simulationMethod": 2,
            "gravitation": [0, -9.81, 0],
            "timeStepSize": DT,
            "cflMethod": 0,
            "boundaryHandlingMethod": 0,
            "stopAt": stop_at,
            "PBF": {
                "minIterations": 4,
                "maxIterations": 4,
                "maxError": 1e-6,
                "velocityUpdateMethod": 0,
            },
        },
        "Materials": [
            {
                "id": "Fluid",
                "density0": 1000,
                "viscosityMethod": 0,
                "xsph": 0.01,
                "xsphBoundary": 0.0,
            }
        ],
        "RigidBodies": [
            {
                "geometryFile": str(models / "UnitBox.obj"),
                "translation": [t / 2 for t in TANK],
                "scale": list(TANK),
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                "mapResolution": [30, 20, 10],
            }
        ],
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
        base.init(
            [
                "bench",
                "--no-gui",
                "--no-cache",
                "--no-initial-pause",
                "--output-dir",
                tmp,
                str(scene),
            ],
            "bench",
        )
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
            "iterations": [
                simulation.getTimeStep().getValueInt(sph.TimeStepPBF.MIN_ITERATIONS),
                simulation.getTimeStep().getValueInt(sph.TimeStepPBF.MAX_ITERATIONS),
            ],
            "support_radius": simulation.getSupportRadius(),
            "dt": sph.TimeManager.getCurrent().getTimeStepSize(),
        }
        rho = np.array([fluid.getDensity(i) for i in range(n)])
        position = np.array([fluid.getPosition(i) for i in range(n)])
        np.save(Path(os.environ["JPBF_PEER_OUT"]), position)
        base.cleanup()
    times = np.diff(np.concatenate([[start], stamps])) * 1000  # ms of each step
    windows = [
        float(np.mean(times[settle + k * steps : settle + (k + 1) * steps])) for k in range(repeats)
    ]
    return {
        "program": "SPlisHSPlasH PBF 2.19",
        "particles": int(n),
        "steps_run": len(stamps),
        "ms_per_step": min(windows),
        "ms_per_step_all": windows,
        "settings": settings,
        "density_error_mean": float(np.mean(np.maximum(rho / 1000.0 - 1.0, 0.0))),
    }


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


def _run_worker(
    peer_python: Path, name: str, worker_args: list[str], steps: int, args, env: dict
) -> dict | str:
    """Run this file as a worker in the peers' venv: its JSON result, or why not (one line)."""
    if not peer_python.exists():
        return f"no peer venv at {peer_python} (run `make bench-peers`)"
    command = [
        str(peer_python),
        str(Path(__file__).resolve()),
        *worker_args,
        "--settle",
        str(args.settle),
        "--steps",
        str(steps),
        "--repeats",
        str(args.repeats),
    ]
    # In a scratch folder: SPlisHSPlasH leaves imgui.ini and .polyscope.ini in its working folder.
    with tempfile.TemporaryDirectory() as scratch:
        proc = subprocess.run(command, capture_output=True, text=True, env=env, cwd=scratch)
    if proc.returncode:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return f"{name} failed (exit {proc.returncode}): {tail[0]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_splishsplash(peer_python: Path, spacing: float, args, positions_path: Path) -> dict | str:
    """The peer's result, or why it could not run (one line)."""
    env = dict(os.environ, OMP_WAIT_POLICY="passive", JPBF_PEER_OUT=str(positions_path))
    gl = _gl_dispatch()
    if gl:
        env["LD_PRELOAD"] = gl
    return _run_worker(
        peer_python,
        "SPlisHSPlasH",
        ["--peer-worker", repr(spacing)],
        args.steps_at(spacing),
        args,
        env,
    )


# ----------------------------------------------------------------------------- Taichi


def taichi_spec(spacing: float, folder: Path, walls: str = "boundary") -> Path:
    """jpbf's scene at `spacing` (with `domain.walls = walls`) as the Taichi peer's input:
    starting positions (.npy) and the solver constants jpbf derives (mass ρ0/S, ε =
    relaxation × G0, ...), in a JSON file."""
    import numpy as np

    import jpbf

    sys.path.insert(0, str(HERE))
    from bench_step import tank_scene

    scene = tank_scene(spacing).with_overrides({"domain.walls": walls})
    built = jpbf.build(scene, dtype="float32")
    config, params = built.config, built.params
    # The Taichi step has none of these: the scene must not need them.
    assert (
        not config.has_static
        and not config.vorticity
        and config.substeps == 1
        and not config.max_speed
    )
    mass = np.asarray(built.state.mass)
    assert np.all(mass == mass[0])
    start = folder / "taichi_start.npy"
    np.save(start, np.asarray(built.state.position, np.float32))
    solver = {
        "mass": float(mass[0]),
        "h": config.kernel_radius,
        "dt": float(params.dt),
        "rest_density": float(params.rest_density),
        "epsilon": float(params.relaxation) * config.lattice.gradient_norm,
        "gravity": [float(g) for g in np.asarray(params.gravity)],
        "lo": list(config.domain_min),
        "hi": list(config.domain_max),
        "iterations": config.iterations,
        "scorr_k": float(params.scorr_k) if config.scorr else 0.0,
        "scorr_n": float(params.scorr_n),
        "scorr_dq": float(params.scorr_dq),
        "xsph": float(params.viscosity) if config.xsph else 0.0,
        "unilateral": config.unilateral,
    }
    spec = folder / "taichi_spec.json"
    spec.write_text(json.dumps({"spacing": spacing, "positions": str(start), "solver": solver}))
    return spec


def taichi_worker(spec_path: str, settle: int, steps: int, repeats: int) -> dict:
    """Runs inside the peers' venv: the Taichi PBF on jpbf's scene, timed per window."""
    import numpy as np
    import taichi as ti

    spec = json.loads(Path(spec_path).read_text())
    t0 = time.perf_counter()
    # No offline cache: the first step then always includes compiling the kernels.
    ti.init(
        arch=ti.cpu,
        default_fp=ti.f32,
        cpu_max_num_threads=2,
        offline_cache=False,
        log_level=ti.WARN,
    )
    sys.path.insert(0, str(HERE / "peers"))
    from taichi_pbf import TaichiPBF

    sim = TaichiPBF(np.load(spec["positions"]), **spec["solver"])
    ti.sync()
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step()  # compiles every kernel of the step; the first of the settling steps
    ti.sync()
    compile_s = time.perf_counter() - t0
    for _ in range(settle - 1):
        sim.step()
    ti.sync()
    settle_s = time.perf_counter() - t0  # the first step included
    # Every window from the settled state, as jpbf's: the same steps timed, and the density
    # error at the end is that of jpbf's at the same step.
    settled = sim.positions(), sim.velocities()
    windows = []
    for _ in range(repeats):
        sim.x.from_numpy(settled[0])
        sim.v.from_numpy(settled[1])
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            sim.step()
        ti.sync()
        windows.append(1000 * (time.perf_counter() - t0) / steps)
    rho = sim.density()
    position = sim.positions()
    np.save(Path(os.environ["JPBF_PEER_OUT"]), position)
    finite = bool(np.all(np.isfinite(position)) and np.all(np.isfinite(sim.velocities())))
    return {
        "program": f"Taichi PBF {ti.__version__[0]}.{ti.__version__[1]}.{ti.__version__[2]} (cpu)",
        "particles": sim.n,
        "steps_run": max(settle, 1) + steps * repeats,
        "windows_from": "settled state",
        "ms_per_step": min(windows),
        "ms_per_step_all": windows,
        "compile_s": compile_s,
        "init_s": init_s,
        "settle_s": settle_s,
        "finite": finite,
        "settings": {**spec["solver"], "threads": 2, **sim.capacity_report()},
        "centre_of_mass": [float(c) for c in position.mean(axis=0)],
        "height_max": float(position[:, 1].max()),
        "density_error_mean": float(np.mean(np.maximum(rho / sim.rho0 - 1.0, 0.0))),
    }


def run_taichi(peer_python: Path, spacing: float, args, positions_path: Path) -> dict | str:
    """The Taichi peer's result, or why it could not run (one line)."""
    env = dict(os.environ, JPBF_PEER_OUT=str(positions_path))
    spec = taichi_spec(spacing, positions_path.parent)
    return _run_worker(
        peer_python, "Taichi", ["--taichi-worker", str(spec)], args.steps_at(spacing), args, env
    )


# ----------------------------------------------------------------------------- jpbf


def run_jpbf(spacing: float, args) -> dict:
    """jpbf on the same scene (default neighbour backend), in this process."""
    import jax
    import jax.numpy as jnp

    import jpbf
    from jpbf.physics import neighbors as nbr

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
    compile_s, best, all_ms, out, neighbors = _time_chunk(
        sim, built.params, state, neighbors, args.steps_at(spacing), args.repeats
    )
    from jpbf.physics import solver

    return {
        "program": f"jpbf ({nbr.resolve_backend(built.config.neighbor_backend)} neighbours, "
        f"{solver.resolve_pair_backend(built.config.pair_backend)} pairs)",
        "particles": int(state.n_particles),
        "ms_per_step": best,
        "ms_per_step_all": all_ms,
        "compile_s": compile_s,
        "settle_s": settle_s,
        "density_error_mean": float(out[3][0]),
        "overflowed": bool(nbr.overflowed(out[1])),
    }


def run_jpbf_end_to_end(spacing: float, args) -> dict:
    """`jpbf run` on the same scene, what a user waits for: `jpbf.run` (HDF5 frames every
    --save-every steps, frame checks, leak counts): the best of --repeats runs of --settle + W
    steps minus the best of as many runs of --settle steps (the best of each, not of their
    differences, which noise pulls low), W ten timed windows long (at least 40 steps)."""
    import jpbf

    sys.path.insert(0, str(HERE))
    from bench_step import tank_scene

    scene = tank_scene(spacing)
    steps = max(40, 10 * args.steps_at(spacing))

    def seconds(total, folder):
        run = scene.with_overrides({"steps": total, "output.save_every": args.save_every})
        t0 = time.perf_counter()
        summary = jpbf.run(run, Path(folder) / f"run_{total}.h5", force=True, progress=False)
        return time.perf_counter() - t0, summary

    shorts, longs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        seconds(args.settle, tmp)  # compiles
        for _ in range(args.repeats):
            shorts.append(seconds(args.settle, tmp)[0])
            long, summary = seconds(args.settle + steps, tmp)
            longs.append(long)
    return {
        "program": f"jpbf run (save_every {args.save_every})",
        "particles": summary.particles,
        "steps_timed": steps,
        "ms_per_step": 1000 * (min(longs) - min(shorts)) / steps,
        "ms_per_step_all": [1000 * (a - b) / steps for a, b in zip(longs, shorts)],
        "seconds_short": shorts,
        "seconds_long": longs,
        "density_error_mean": summary.density_error_mean,
        "reallocations": summary.reallocations,
    }


def jpbf_density_error(positions, spacing: float) -> float:
    """jpbf's density estimator (poly6, jpbf's masses, no walls) on another program's positions."""
    import jax.numpy as jnp
    import numpy as np

    import jpbf
    from jpbf.physics import solver, walls

    sys.path.insert(0, str(HERE))
    from bench_step import tank_scene

    built = jpbf.build(tank_scene(spacing), dtype="float32")
    if len(positions) != built.state.n_particles:
        return float("nan")
    lo, hi = np.asarray(built.config.domain_min), np.asarray(built.config.domain_max)
    state = dataclasses.replace(
        built.state, position=jnp.asarray(np.clip(positions, lo, hi), jnp.float32)
    )
    sim = jpbf.Simulator(built.config)
    rho, _ = solver.frame_density(
        state, sim.allocate(state), built.config, sim.search, built.params.rest_density
    )
    # The peers sample or clamp onto the walls themselves: leave jpbf's ghost lattice out.
    rho = rho - built.params.rest_density * walls.wall_fraction(state.position, built.config)[0]
    return float(solver.density_error(rho, built.params.rest_density, state.dynamic)[0])


def _keep_best(results: dict, key: str, result: dict) -> None:
    """Keep the faster of two rounds' results of one program, with every round's windows."""
    previous = results.get(key)
    if previous is not None:
        windows = previous["ms_per_step_all"] + result["ms_per_step_all"]
        if "seconds_short" in result:  # a difference of runs: of the best of each, over rounds
            shorts = previous["seconds_short"] + result["seconds_short"]
            longs = previous["seconds_long"] + result["seconds_long"]
            best = 1000 * (min(longs) - min(shorts)) / result["steps_timed"]
            result = {**result, "seconds_short": shorts, "seconds_long": longs, "ms_per_step": best}
        else:
            result = min(previous, result, key=lambda r: r["ms_per_step"])
        result = {**result, "ms_per_step_all": windows}
    results[key] = result


PEERS = {"splishsplash": ("peer", run_splishsplash), "taichi": ("taichi", run_taichi)}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--spacings", type=float, nargs="+", default=[0.05, 1 / 34])
    parser.add_argument(
        "--steps", type=int, default=20, help="timed steps per window at 10k (scaled 1/N)"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--settle", type=int, default=50)
    parser.add_argument(
        "--rounds",
        type=int,
        default=2,
        help="every program is run this many times, alternating (the machine drifts)",
    )
    parser.add_argument("--save-every", type=int, default=20, help="for the jpbf run row")
    parser.add_argument("--no-end-to-end", action="store_true", help="leave out jpbf run")
    parser.add_argument("--peer-python", default=str(ROOT / ".venv-peers" / "bin" / "python"))
    parser.add_argument(
        "--peers",
        nargs="*",
        default=list(PEERS),
        choices=list(PEERS),
        help="which peers to run beside jpbf",
    )
    parser.add_argument("--peer-worker", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--taichi-worker", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(HERE / "results" / "bench_peers.json"))
    args = parser.parse_args()
    if args.peer_worker:
        print(
            json.dumps(splishsplash_worker(args.peer_worker, args.settle, args.steps, args.repeats))
        )
        return
    if args.taichi_worker:
        print(json.dumps(taichi_worker(args.taichi_worker, args.settle, args.steps, args.repeats)))
        return
    # Timed steps per window: --steps at 10k particles, fewer above (about 1/N).
    args.steps_at = lambda s: max(4, int(args.steps * 10000 / max(1.25 / s**3, 10000)))  # noqa: E731
    # Absolute: the peers run in a scratch folder of their own.
    peer_python = Path(os.path.abspath(args.peer_python))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spacing in args.spacings:
            row = {"spacing": spacing}
            results = {}
            for _ in range(args.rounds):
                for name in args.peers:
                    key, run = PEERS[name]
                    positions = Path(tmp) / f"{name}_positions.npy"
                    result = run(peer_python, spacing, args, positions)
                    if isinstance(result, dict):
                        import numpy as np

                        result["density_error_mean_jpbf_estimator"] = jpbf_density_error(
                            np.load(positions), spacing
                        )
                        _keep_best(results, key, result)
                    else:
                        row[f"{key}_unavailable"] = result
                        print(f"{name} not run: {result}", file=sys.stderr)
                _keep_best(results, "jpbf", run_jpbf(spacing, args))
                if not args.no_end_to_end:
                    _keep_best(results, "jpbf_run", run_jpbf_end_to_end(spacing, args))
            row.update(results)
            for key in results:
                if key not in ("jpbf", "jpbf_run"):
                    for mine in ("jpbf", "jpbf_run"):
                        if mine in results:
                            row[f"ratio_{mine}_over_{key}"] = (
                                results[mine]["ms_per_step"] / results[key]["ms_per_step"]
                            )
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(
        f"\n{'particles':>9} {'program':>32} {'ms/step':>8} {'err mean':>9} "
        f"{'err jpbf est':>12} {'compile s':>9}"
    )
    for row in rows:
        for key in ("peer", "taichi", "jpbf", "jpbf_run"):
            if key in row:
                r = row[key]
                jpbf_est = r.get("density_error_mean_jpbf_estimator", r["density_error_mean"])
                compile_s = f"{r['compile_s']:9.1f}" if "compile_s" in r else f"{'':9}"
                print(
                    f"{r['particles']:9d} {r['program']:>32} {r['ms_per_step']:8.1f} "
                    f"{r['density_error_mean']:9.4f} {jpbf_est:12.4f} {compile_s}"
                )
        for mine, name in (("jpbf", "jpbf step"), ("jpbf_run", "jpbf run")):
            for key, label in (("peer", "SPlisHSPlasH"), ("taichi", "Taichi")):
                if f"ratio_{mine}_over_{key}" in row:
                    label = f"ratio {name} / {label}"
                    print(f"{'':9} {label:>32} {row[f'ratio_{mine}_over_{key}']:8.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from bench_step import native_build

    meta = {
        "provenance": provenance(),
        "date": time.strftime("%Y-%m-%d"),
        "command": "python experiments/bench_peers.py " + " ".join(sys.argv[1:]),
        "cpus": os.cpu_count(),
        "native_build": native_build(),
        "settle_steps": args.settle,
        "repeats": args.repeats,
        "rounds": args.rounds,
        "save_every": args.save_every,
        "note": "shared 2-core machine; best window over rounds × repeats, programs alternating",
    }
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
