"""Identifiability: `jpbf fit`'s default robust fit on problems it was not tuned on, from
each kind of observation.

    python experiments/fit_observations.py [--problems ...] [--sets pair four] [--part ...]

Problems (experiments/scenes/): `dam_break_small` (the 2D dam break of
experiments/identify.py, 200 particles), `column_block` (a 2D column of 192 against a static
block) and `column_3d` (a 3D column of 300 in a box); 60 steps of 4 ms, a frame every 10
steps. The values in each scene are hidden; a target run (float32) is observed as positions,
front, height and occupancy (`jpbf.inverse.observe`), and each observation is fitted from a start
3× too low: XSPH c and vorticity ε jointly ("pair"), relaxation ε, s_corr k, c and ε jointly
("four"), or each of c and ε alone ("single"). Then (`--part noise`) the standard errors are
checked against the spread of repeated fits over independent noise draws. Writes
results/fit_observations.json (rows kept from earlier runs unless re-measured).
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
from jpbf.inverse import identify, observe
from jpbf.io import Trajectory

HERE = Path(__file__).parent
RESULTS = HERE / "results"
PROBLEMS = ("dam_break_small", "column_block", "column_3d")
KINDS = ("positions", "front", "height", "occupancy")
SETS = {
    "pair": [["physics.viscosity", "physics.vorticity"]],
    "four": [["solver.relaxation", "physics.scorr_k", "physics.viscosity", "physics.vorticity"]],
    "single": [["physics.viscosity"], ["physics.vorticity"]],
}
OFF = 3.0  # each start is its hidden value / OFF


def scene_file(problem):
    return HERE / "scenes" / f"{problem}.toml"


def hidden_values(problem, keys):
    scene = jpbf.load(str(scene_file(problem)))
    return {k: float(scene.data[k.split(".")[0]].get(k.split(".")[1], _default(k))) for k in keys}


def _default(key):
    from jpbf.physics.state import PARAM_DEFAULTS

    return PARAM_DEFAULTS[key.split(".")[1]]


def fit(problem, target_path, keys, noise=None, steps=None, **kwargs):
    hidden = hidden_values(problem, keys)
    scene = jpbf.load(str(scene_file(problem)), {k: v / OFF for k, v in hidden.items()})
    t0 = time.perf_counter()
    ident, _ = identify.prepare(target_path, scene, keys, noise=noise, steps=steps)
    result = identify.identify(ident, **kwargs)
    values = [float(np.ravel(v)[0]) for v in result.values.values()]
    return {
        "problem": problem,
        "keys": keys,
        "hidden": hidden,
        "values": dict(zip(keys, values)),
        "relative_errors": {k: v / hidden[k] - 1 for k, v in zip(keys, values)},
        "standard_errors": {
            k: e["relative"] for k, e in zip(keys, result.standard_errors.values())
        },
        "success": result.success,
        "reason": result.reason,
        "stages_agree": result.checks.get("stages_agree"),
        "fitted_steps": result.stages["fitted_steps"],
        "first_stage_steps": result.stages.get("design", {}).get("steps"),
        "growth_per_step": result.checks["horizon"].get("growth_per_step"),
        "evaluations": result.evaluations,
        "seconds": time.perf_counter() - t0,
        "loss": result.loss,
        # Each continuation stage taken: its horizon, values and loss (the mean squared
        # residual over the values' scale, so √loss is the residual's relative RMS).
        "stages": [
            {"steps": st["steps"], "values": st["values"], "loss": st["loss"]}
            for st in result.stages.get("continuation", [])
        ],
    }


def observations(problem, tmp):
    """The target run of `problem` and each observation of it: {kind: path}."""
    run = tmp / f"{problem}.h5"
    if run.exists():
        return {"positions": run} | {
            kind: tmp / f"{problem}_{kind}.{'h5' if kind == 'occupancy' else 'csv'}"
            for kind in KINDS[1:]
        }
    jpbf.run(jpbf.load(str(scene_file(problem))), run, force=True, progress=False)
    files = {"positions": run}
    with Trajectory(run) as traj:
        for kind in KINDS[1:]:
            path = tmp / f"{problem}_{kind}.{'h5' if kind == 'occupancy' else 'csv'}"
            observe.write(observe.measure(traj, kind), path)
            files[kind] = path
    return files


def short(key):
    return {"viscosity": "c", "vorticity": "ε", "relaxation": "relax", "scorr_k": "k"}[
        key.split(".")[1]
    ]


def show(row):
    errors = "  ".join(f"{short(k)} {e:+.2%}" for k, e in row["relative_errors"].items())
    print(
        f"{row['problem']:15s} {row['kind']:9s} {errors}  success {row['success']}  "
        f"{row['fitted_steps']} steps  {row['evaluations']} evaluations  "
        f"{row['seconds']:.0f} s  {row['reason']}",
        flush=True,
    )


def noise_check(problem, run, tmp, draws, sigma, steps):
    """The standard error of c fitted alone against the spread of fits over `draws`
    occupancy observations with independent noise draws of `sigma`, every fit over the
    same `steps` (so that each standard error is of the same estimate)."""
    with Trajectory(run) as traj:
        clean = observe.measure(traj, "occupancy")
    repeats = []
    for seed in range(draws):
        path = tmp / f"noisy{sigma}_{seed}.h5"
        observe.write(observe.with_noise(clean, sigma, seed), path)
        row = {
            "kind": "occupancy",
            **fit(problem, path, ["physics.viscosity"], sigma, steps, horizons=(1.0,)),
        }
        show(row)
        repeats.append(row)
    values = np.array([r["values"]["physics.viscosity"] for r in repeats])
    errors = np.array([r["standard_errors"]["physics.viscosity"] for r in repeats])
    check = {
        "problem": problem,
        "kind": "occupancy",
        "noise": sigma,
        "steps": steps,
        "fits": repeats,
        "spread_relative": float(np.std(np.log(values), ddof=1)),
        "standard_error_relative_mean": float(errors.mean()),
        "standard_error_relative_median": float(np.median(errors)),
        "provenance": provenance(),  # the file's own is its last run's, of whichever part
    }
    print(
        f"noise {sigma}: spread of fitted c {check['spread_relative']:.2%} (of log c), "
        f"standard error mean {check['standard_error_relative_mean']:.2%}, median "
        f"{check['standard_error_relative_median']:.2%}",
        flush=True,
    )
    return check


def markdown(out) -> str:
    """The identifiability table (and the noise checks) of a results file, as Markdown."""
    lines = [
        "| problem | observation | fitted | relative errors | standard errors | horizon | "
        "evaluations | time | success |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def order(r):
        return PROBLEMS.index(r["problem"]), KINDS.index(r["kind"]), len(r["keys"]), r["keys"]

    for r in sorted(out["fits"], key=order):
        keys = r["keys"]
        lines.append(
            f"| {r['problem']} | {r['kind']} | {', '.join(short(k) for k in keys)} | "
            + ", ".join(f"{short(k)} {r['relative_errors'][k]:+.2%}" for k in keys)
            + " | "
            + ", ".join(f"{r['standard_errors'][k]:.2g}" for k in keys)
            + f" | {r['fitted_steps']} | {r['evaluations']} | {r['seconds']:.0f} s | "
            + ("yes" if r["success"] else f"no: {r['reason']}")
            + " |"
        )
    for c in out.get("noise_checks", []):
        values = [f["values"]["physics.viscosity"] for f in c["fits"]]
        lines.append(
            f"\nnoise {c['noise']}: c = "
            + ", ".join(f"{v:.4f}" for v in values)
            + f"; spread {c['spread_relative']:.1%} of log c against standard errors "
            f"mean {c['standard_error_relative_mean']:.1%}, median "
            f"{c['standard_error_relative_median']:.1%}"
        )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", choices=PROBLEMS, default=list(PROBLEMS))
    parser.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    parser.add_argument("--sets", nargs="+", choices=tuple(SETS), default=["pair", "four"])
    parser.add_argument("--part", choices=("all", "fits", "noise"), default="all")
    parser.add_argument("--draws", type=int, default=8, help="noise draws per level")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.005, 0.02])
    parser.add_argument("--table", action="store_true", help="print the table, run nothing")
    args = parser.parse_args()
    path = RESULTS / "fit_observations.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    if args.table:
        print(markdown(out))
        return
    out.setdefault("fits", [])
    out.setdefault("noise_checks", [])
    out.pop("noise_check", None)

    def save():
        out["date"] = time.strftime("%Y-%m-%d")
        out["provenance"] = provenance()
        RESULTS.mkdir(exist_ok=True)
        path.write_text(json.dumps(out, indent=1, default=float))

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for problem in args.problems if args.part != "noise" else ():
            files = observations(problem, tmp)
            for kind in args.kinds:
                for keys in [k for s in args.sets for k in SETS[s]]:
                    row = {"kind": kind, **fit(problem, files[kind], keys)}
                    show(row)
                    key = (problem, kind, keys)
                    out["fits"] = [
                        r for r in out["fits"] if (r.get("problem"), r["kind"], r["keys"]) != key
                    ] + [row]
                    save()
        if args.part != "fits":
            run = observations("column_block", tmp)["positions"]
            for sigma in args.noise:
                check = noise_check("column_block", run, tmp, args.draws, sigma, steps=30)
                out["noise_checks"] = [c for c in out["noise_checks"] if c["noise"] != sigma] + [
                    check
                ]
                save()


if __name__ == "__main__":
    main()
