"""Model error in the identifiability table: fits at spacing s whose targets come from
another model of the same flow, their bias against their standard errors.

    python experiments/model_error.py [--targets twin finer splishsplash] [--kinds ...]
                                      [--fit pair c] [--draws 4] [--steps 30]
                                      [--peer-python .venv-peers/bin/python]

The problem is experiments/scenes/dam_break_small.toml (2D, 200 particles at s = 1.5 cm,
dt 4 ms, hidden XSPH c = 0.05 and vorticity ε = 0.05). Three targets, each observed on the
same pixels and columns (one kernel radius, 3 cm, wide) by `observe.Operator` at the
target's own spacing:

* `twin`: the scene itself (float32): the fit's own model, so its bias is the noise's;
* `finer`: the same scene at s/2 and dt/2 (800 particles, a frame at the same times);
* `splishsplash`: SPlisHSPlasH 2.19's PBF on the same dam break, 2D, run in the peers'
  venv (`make bench-peers` builds it): the same starting positions, dt, 4 iterations, its
  XSPH at jpbf's per-step strength (c dt / 5 ms) and Macklin & Müller's vorticity
  confinement at ε, its cubic kernel of support 2s, the tank as a volume map (Bender et
  al. 2019). Skipped, with the reason, where the venv is missing.

Each target is observed with `--draws` noise draws (occupancy 0.01, heights 2 mm), each
fitted by `fit_observations.fit` from a start 3× too low over the first `--steps` steps (one
horizon), c and ε jointly (`pair`) or c alone (`c`). Reported per target, kind, fit and
parameter: the bias (the mean of log fitted / hidden), the mean relative standard error,
their ratio, how many fits claimed success and how many saw residuals above twice the
noise. Writes results/model_error.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
PROBLEM = "dam_break_small"
NOISE = {"occupancy": 0.01, "height": 0.002}
FITS = {"pair": ["physics.viscosity", "physics.vorticity"], "c": ["physics.viscosity"]}
TARGETS = ("twin", "finer", "splishsplash")
REFERENCE_DT = 0.005  # jpbf's XSPH strength is c dt / REFERENCE_DT (physics.state)


# ----------------------------------------------------------------------------- the peer


def _peer_scene(spec: dict, models: Path) -> dict:
    """SPlisHSPlasH's scene for `spec`: its block is seeded and then replaced by jpbf's
    starting positions, so only its particle count has to match."""
    s = spec["spacing"]
    (x0, y0), (x1, y1) = spec["fluid"]
    # Its walls one spacing from the first particles' centres, as its own examples seed a
    # block (jpbf's lattice ends half a spacing from a wall): the tank half a spacing wider
    # each way, so that the seed is at rest.
    lo = [c - s / 2 for c in spec["domain"][0]]
    hi = [c + s / 2 for c in spec["domain"][1]]
    # SPlisHSPlasH seeds about (length - radius) / spacing particles along an edge
    # (experiments/bench_peers.py): a block (n + 3/4) spacings long seeds n.
    n = [round((x1 - x0) / s), round((y1 - y0) / s)]
    end = [x0 + (n[0] + 0.75) * s, y0 + (n[1] + 0.75) * s, 1.0]
    return {
        "Configuration": {
            "sim2D": True,
            "particleRadius": s / 2,
            "simulationMethod": 2,  # PBF
            "gravitation": [0, -9.81, 0],
            "timeStepSize": spec["dt"],
            "cflMethod": 0,
            "boundaryHandlingMethod": 2,  # volume maps (Bender et al. 2019)
            "stopAt": (spec["steps"] + 0.5) * spec["dt"],
            "PBF": {
                "minIterations": spec["iterations"],
                "maxIterations": spec["iterations"],
                "maxError": 1e-6,
                "velocityUpdateMethod": 0,
            },
        },
        "Materials": [{"id": "Fluid", "density0": 1000, "viscosityMethod": 0}],
        "RigidBodies": [
            {
                "geometryFile": str(models / "UnitBox.obj"),
                "translation": [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0],
                "scale": [hi[0] - lo[0], hi[1] - lo[1], 1.0],
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                "mapResolution": [60, 40, 20],
            }
        ],
        "FluidBlocks": [{"denseMode": 0, "start": [x0, y0, -1.0], "end": end}],
    }


def peer_worker(spec_path: str, out_path: str) -> None:
    """Runs inside the peers' venv: SPlisHSPlasH's PBF from the spec's positions, its fluid
    positions saved every `save_every` steps (frame 0 the start) to `out_path` (.npz)."""
    import pysplishsplash as sph

    spec = json.loads(Path(spec_path).read_text())
    models = Path(sys.executable).parent / "data" / "models"
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "scene.json"
        scene.write_text(json.dumps(_peer_scene(spec, models)))
        base = sph.Exec.SimulatorBase()
        base.init(
            ["peer", "--no-gui", "--no-cache", "--no-initial-pause", "--output-dir", tmp]
            + [str(scene)],
            "peer",
        )
        base.initSimulation()
        simulation = sph.Simulation.getCurrent()
        fluid = simulation.getFluidModel(0)
        start = np.asarray(spec["positions"], float)
        n = fluid.numActiveParticles()
        if n != len(start):
            raise SystemExit(f"SPlisHSPlasH seeded {n} particles, jpbf {len(start)}")
        for i, (x, y) in enumerate(start):
            fluid.setPosition(i, np.array([x, y, 0.0]))
            fluid.setPosition0(i, np.array([x, y, 0.0]))
        # The scene loader does not read these from the material: set them on the model.
        fluid.setVorticityMethod(spec["vorticity_method"])
        fluid.getVorticityBase().setValueFloat(
            sph.VorticityConfinement.VORTICITY_COEFFICIENT, spec["vorticity"]
        )
        fluid.getXSPH().setValueFloat(sph.XSPH.FLUID_COEFFICIENT, spec["xsph"])
        fluid.getXSPH().setValueFloat(sph.XSPH.BOUNDARY_COEFFICIENT, 0.0)
        frames, steps = [start.copy()], [0]

        def saved():
            steps[0] += 1
            if steps[0] % spec["save_every"] == 0:
                frames.append(np.array([fluid.getPosition(i)[:2] for i in range(n)]))

        base.setTimeStepCB(saved)
        base.runSimulation()
        settings = {
            "method": fluid.getVorticityBase().getMethodName(),
            "vorticity": fluid.getVorticityBase().getValueFloat(
                sph.VorticityConfinement.VORTICITY_COEFFICIENT
            ),
            "xsph": fluid.getXSPH().getValueFloat(sph.XSPH.FLUID_COEFFICIENT),
            "iterations": simulation.getTimeStep().getValueInt(sph.TimeStepPBF.MAX_ITERATIONS),
            "support_radius": simulation.getSupportRadius(),
            "dt": sph.TimeManager.getCurrent().getTimeStepSize(),
            "steps_run": steps[0],
        }
        base.cleanup()
    time_of = np.arange(len(frames)) * spec["save_every"] * spec["dt"]
    np.savez(out_path, time=time_of, positions=np.stack(frames), settings=json.dumps(settings))


def _gl_dispatch() -> str | None:
    from bench_peers import _gl_dispatch as found

    return found()


def splishsplash_frames(peer_python: Path, scene, built, tmp: Path):
    """SPlisHSPlasH's frames of the scene: (time, positions, settings), or why not."""
    if not peer_python.exists():
        return f"no peer venv at {peer_python} (run `make bench-peers`)"
    fluid_box = scene.data["fluid"][0]
    spec = {
        "spacing": float(built.config.spacing),
        "fluid": [fluid_box["min"], fluid_box["max"]],
        "domain": [list(built.config.domain_min), list(built.config.domain_max)],
        "dt": float(built.params.dt),
        "steps": int(scene.steps),
        "save_every": int(scene.data["output"]["save_every"]),
        "iterations": int(built.config.iterations),
        "xsph": float(built.params.viscosity) * float(built.params.dt) / REFERENCE_DT,
        "vorticity": float(built.params.vorticity),
        "vorticity_method": 2,  # SPlisHSPlasH's list: none, micropolar, confinement (MM13)
        "positions": np.asarray(built.state.position, float).tolist(),
    }
    spec_path, out = tmp / "peer.json", tmp / "peer.npz"
    spec_path.write_text(json.dumps(spec))
    env = dict(os.environ, OMP_WAIT_POLICY="passive", OMP_NUM_THREADS="2")
    gl = _gl_dispatch()
    if gl:
        env["LD_PRELOAD"] = gl
    done = subprocess.run(
        [
            str(peer_python.absolute()),
            str(Path(__file__).absolute()),
            "--peer-worker",
            str(spec_path),
            str(out),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp,  # SPlisHSPlasH leaves .ini files in its working folder
    )
    if done.returncode:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        return f"SPlisHSPlasH failed (exit {done.returncode}): {tail[0]}"
    saved = np.load(out)
    return saved["time"], list(saved["positions"]), json.loads(str(saved["settings"]))


# ----------------------------------------------------------------------------- targets


def jpbf_frames(scene, tmp: Path, name: str):
    """(time, fluid positions per frame, spacing) of a jpbf run of `scene`."""
    import observation_writers

    import jpbf

    run = tmp / f"{name}.h5"
    jpbf.run(scene, run, force=True, progress=False)
    spacing, _, _, time_of, frames = observation_writers.frames_of(run)
    return time_of, frames, spacing


def observations(time_of, frames, spacing, built, steps):
    """Each kind's clean observation of the frames up to `steps` of the coarse scene."""
    from jpbf.inverse import observe

    keep = time_of <= steps * float(built.params.dt) + 1e-9
    time_of = np.asarray(time_of)[keep]
    frames = [f for f, k in zip(frames, keep) if k]
    return {
        kind: observe.measure_frames(
            kind,
            time_of,
            frames,
            [np.ones(len(f), bool) for f in frames],
            spacing=spacing,
            domain=(built.config.domain_min, built.config.domain_max),
            pixel=float(built.config.kernel_radius),
        )
        for kind in NOISE
    }


def summary(fits, keys):
    """Per key: the bias (mean log of fitted over hidden), its spread over the draws, the
    mean standard error (relative, so of the log) and the bias over it; and how many fits
    claimed success and how many had residuals above twice the noise (the model error the
    fit itself sees)."""
    out = {
        "successes": sum(f["success"] for f in fits),
        "fits": len(fits),
        "residual_above_noise": sum("stalled" in (f["reason"] or "") for f in fits),
    }
    for key in keys:
        logs = np.log1p(np.array([f["relative_errors"][key] for f in fits]))
        errors = np.array([f["standard_errors"][key] for f in fits], float)
        mean_error = float(np.mean(errors)) if np.all(np.isfinite(errors)) else math.inf
        bias = float(np.mean(logs))
        out[key] = dict(
            bias=bias,
            bias_relative=math.expm1(bias),
            spread=float(np.std(logs, ddof=1)) if len(fits) > 1 else None,
            standard_error_mean=mean_error,
            bias_over_standard_error=abs(bias) / mean_error if mean_error > 0 else math.inf,
        )
    return out


def markdown(result) -> str:
    import fit_observations as fo

    def cell(summary, key):
        if key not in summary:
            return "–"
        k = summary[key]
        error = k["standard_error_mean"]
        shown = f"{error:.0%}" if error < 10 else "> 1000 %"
        return f"{k['bias_relative']:+.0%}, {shown} ({k['bias_over_standard_error']:.1f})"

    lines = [
        "| target | observation | fitted | success | residual above twice the noise |"
        " c: bias, mean standard error (bias / standard error, in log) | ε: the same |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in result["rows"]:
        s = row["summary"]
        lines.append(
            f"| {row['target']} | {row['kind']} | {', '.join(fo.short(x) for x in row['keys'])}"
            f" | {s['successes']}/{s['fits']} | {s['residual_above_noise']}/{s['fits']} | "
            f"{cell(s, 'physics.viscosity')} | {cell(s, 'physics.vorticity')} |"
        )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS))
    parser.add_argument("--kinds", nargs="+", choices=tuple(NOISE), default=list(NOISE))
    parser.add_argument("--fit", nargs="+", choices=tuple(FITS), default=list(FITS))
    parser.add_argument("--draws", type=int, default=4)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--peer-python", default=str(ROOT / ".venv-peers" / "bin" / "python"))
    parser.add_argument("--peer-worker", nargs=2, metavar=("SPEC", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--table", action="store_true", help="print the table, run nothing")
    args = parser.parse_args()
    if args.peer_worker:
        peer_worker(*args.peer_worker)
        return
    out = RESULTS / "model_error.json"
    if args.table:
        print(markdown(json.loads(out.read_text())))
        return

    import fit_observations as fo
    from provenance import provenance

    import jpbf
    from jpbf.inverse import observe

    t0 = time.perf_counter()
    scene = jpbf.load(str(fo.scene_file(PROBLEM)))
    built = jpbf.build(scene)
    spacing, dt = float(built.config.spacing), float(built.params.dt)
    result = {"problem": PROBLEM, "steps": args.steps, "rows": [], "targets": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for target in args.targets:
            if target == "twin":
                frames = jpbf_frames(scene, tmp, target)
                described = {"spacing": spacing, "dt": dt}
            elif target == "finer":
                save_every = 2 * int(scene.data["output"]["save_every"])
                finer = jpbf.load(
                    str(fo.scene_file(PROBLEM)),
                    {
                        "particles.spacing": spacing / 2,
                        "solver.dt": dt / 2,
                        "output.save_every": save_every,
                        "steps": 2 * int(scene.steps),
                    },
                )
                frames = jpbf_frames(finer, tmp, target)
                described = {"spacing": spacing / 2, "dt": dt / 2}
            else:
                got = splishsplash_frames(Path(args.peer_python), scene, built, tmp)
                if isinstance(got, str):
                    print(f"{target}: skipped: {got}", flush=True)
                    result["targets"][target] = {"skipped": got}
                    continue
                time_of, positions, settings = got
                frames = (time_of, positions, spacing)
                described = {"spacing": spacing, "dt": dt, "peer_settings": settings}
            time_of, positions, target_spacing = frames
            described |= {"particles": len(positions[0]), "frames": len(positions)}
            result["targets"][target] = described
            print(f"{target}: {described}", flush=True)
            clean = observations(time_of, positions, target_spacing, built, args.steps)
            for kind in args.kinds:
                for fitted in args.fit:
                    keys = FITS[fitted]
                    fits = []
                    for seed in range(args.draws):
                        path = (
                            tmp / f"{target}_{kind}_{seed}.{'h5' if kind == 'occupancy' else 'csv'}"
                        )
                        noisy = observe.with_noise(clean[kind], NOISE[kind], seed)
                        observe.write(noisy, path, force=True)
                        row = {"kind": kind, "seed": seed}
                        row |= fo.fit(PROBLEM, path, keys, NOISE[kind], args.steps, horizons=(1.0,))
                        print(f"{target:12s} ", end="")
                        fo.show(row)
                        fits.append(row)
                    result["rows"].append(
                        dict(
                            target=target,
                            kind=kind,
                            keys=keys,
                            noise=NOISE[kind],
                            summary=summary(fits, keys),
                            fits=fits,
                        )
                    )
    result["provenance"] = provenance()
    result["seconds"] = time.perf_counter() - t0
    RESULTS.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=1, default=float))
    print(markdown(result))
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main()
