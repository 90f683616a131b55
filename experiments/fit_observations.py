"""`jpbf fit` on a problem it was not tuned on, from each kind of observation.

    python experiments/fit_observations.py [--quick]

The problem (experiments/scenes/column_block.toml): a 2D column of 192 fluid particles
collapses against a static block, 60 steps of 4 ms, a frame every 10 steps, with XSPH c and
vorticity ε hidden at 0.05. A target run (float32, `jpbf run`) is observed as positions,
front, height and occupancy (`jpbf.observe`), and each is fitted with the default robust fit
from starts 3.3× too low (0.015): c and ε jointly, and each alone with the other at its
hidden value. Then the standard errors are checked against the spread of repeated fits on
observations with independent noise draws. Writes results/fit_observations.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import jpbf
from jpbf import identify, observe
from jpbf.io import Trajectory

HERE = Path(__file__).parent
SCENE = HERE / "scenes" / "column_block.toml"
RESULTS = HERE / "results"
HIDDEN = {"physics.viscosity": 0.05, "physics.vorticity": 0.05}
START = 0.015
KINDS = ("positions", "front", "height", "occupancy")


def fit(target_path, keys, noise=None, **kwargs):
    start = {**HIDDEN, **{k: START for k in keys}}
    scene = jpbf.load(str(SCENE), start)
    t0 = time.perf_counter()
    ident, described = identify.prepare(target_path, scene, keys, noise=noise)
    result = identify.identify(ident, **kwargs)
    return {
        "keys": keys,
        "values": dict(zip(keys, result.values.values())),
        "relative_errors": {
            k: float(np.ravel(v)[0] / HIDDEN[k] - 1) for k, v in zip(keys, result.values.values())
        },
        "standard_errors": {
            k: e["relative"] for k, e in zip(keys, result.standard_errors.values())
        },
        "success": result.success,
        "reason": result.reason,
        "fitted_steps": result.stages["fitted_steps"],
        "first_stage_steps": result.stages.get("design", {}).get("steps"),
        "evaluations": result.evaluations,
        "seconds": time.perf_counter() - t0,
        "loss": result.loss,
    }


def noise_check(run, tmp, draws, sigma=0.02):
    """Standard errors against the spread of repeated fits of c alone, on occupancy
    observations with independent noise draws of `sigma`."""
    with Trajectory(run) as traj:
        clean = observe.measure(traj, "occupancy")
    repeats = []
    for seed in range(draws):
        path = tmp / f"noisy{seed}.h5"
        observe.write(observe.with_noise(clean, sigma, seed), path)
        repeats.append(fit(path, ["physics.viscosity"], noise=sigma))
    values = np.array([r["values"]["physics.viscosity"] for r in repeats])
    errors = np.array([r["standard_errors"]["physics.viscosity"] for r in repeats])
    check = {
        "kind": "occupancy",
        "noise": sigma,
        "fits": repeats,
        "spread_relative": float(np.std(np.log(values), ddof=1)),
        "standard_error_relative_mean": float(errors.mean()),
    }
    print(
        f"noise {sigma}: spread of fitted c {check['spread_relative']:.2%} (of log c), mean "
        f"standard error {check['standard_error_relative_mean']:.2%}",
        flush=True,
    )
    return check


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="joint fits only, 2 noise draws")
    parser.add_argument(
        "--part", choices=("all", "fits", "noise"), default="all", help="what to (re)measure"
    )
    args = parser.parse_args()
    previous = RESULTS / "fit_observations.json"
    kept = json.loads(previous.read_text()) if previous.exists() and args.part != "all" else {}
    out = {"scene": str(SCENE.relative_to(HERE.parent)), "hidden": HIDDEN, "start": START}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = tmp / "target.h5"
        jpbf.run(jpbf.load(str(SCENE)), run, force=True, progress=False)
        files = {"positions": run}
        with Trajectory(run) as traj:
            for kind in KINDS[1:]:
                path = tmp / f"{kind}.{'h5' if kind == 'occupancy' else 'csv'}"
                observe.write(observe.measure(traj, kind), path)
                files[kind] = path
        rows = [] if args.part != "noise" else kept.get("fits", [])
        for kind in KINDS if args.part != "noise" else ():
            sets = [list(HIDDEN)] + ([] if args.quick else [[k] for k in HIDDEN])
            for keys in sets:
                row = {"kind": kind, **fit(files[kind], keys)}
                rows.append(row)
                print(
                    f"{kind:9s} {','.join(k.split('.')[1] for k in keys):20s} "
                    + "  ".join(
                        f"{k.split('.')[1]} {e:+.2%}" for k, e in row["relative_errors"].items()
                    )
                    + f"  success {row['success']}  {row['fitted_steps']} steps  "
                    f"{row['evaluations']} evaluations  {row['seconds']:.0f} s",
                    flush=True,
                )
        out["fits"] = rows
        out["noise_check"] = kept.get("noise_check")
        if args.part != "fits":
            out["noise_check"] = noise_check(run, tmp, draws=2 if args.quick else 6)
    out["date"] = time.strftime("%Y-%m-%d")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "fit_observations.json").write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
