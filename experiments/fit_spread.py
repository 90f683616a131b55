"""Standard errors against the spread of repeated fits: XSPH c and vorticity ε fitted
jointly (`--fit pair`) or c alone (`--fit c`) from `--draws` observations of one target run,
each with its own noise draw.

    python experiments/fit_spread.py [--fit pair|c] [--problems ...] [--kinds ...] [--draws 16]
                                     [--noise occupancy=0.005]

Problems (experiments/scenes/): `column_step` (a 2D column released against a step),
`dam_break_small` and `column_block`; each target run (float32, the hidden values in the
scene) is observed as occupancy (pixel fraction noise 0.01) and as heights (noise 2 mm),
and every draw is fitted from a start 3× too low over the same first 30 steps, one horizon
(so that each standard error is of one estimate). For each (problem, kind) and parameter:
the spread of the fitted values (standard deviation of log value) over the fits that claim
success, against their mean relative standard error, and the same over all fits. Writes
results/fit_spread.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import fit_observations as fo
import numpy as np
from provenance import provenance

import jpbf
from jpbf.inverse import observe
from jpbf.io import Trajectory

RESULTS = Path(__file__).parent / "results"
PROBLEMS = ("column_step", "dam_break_small", "column_block")
NOISE = {"occupancy": 0.01, "height": 0.002}
FITS = {"pair": ["physics.viscosity", "physics.vorticity"], "c": ["physics.viscosity"]}
STEPS = 30


def spread_of(fits, keys):
    """Per key: the spread of log values and the mean relative standard error, over the
    given fits (None where fewer than three)."""
    out = {}
    for key in keys:
        values = np.array([f["values"][key] for f in fits])
        errors = np.array([f["standard_errors"][key] for f in fits], float)
        if len(values) < 3 or not np.all(np.isfinite(errors)):
            out[key] = None
            continue
        spread = float(np.std(np.log(values), ddof=1))
        mean_error = float(np.mean(errors))
        out[key] = dict(
            spread=spread,
            standard_error_mean=mean_error,
            ratio=spread / mean_error if mean_error > 0 else float("inf"),
            bias=float(np.mean(np.log(values)) - np.log(fits[0]["hidden"][key])),
        )
    return out


def run(problem, kind, draws, tmp, keys, noise):
    target = tmp / f"{problem}.h5"
    if not target.exists():
        jpbf.run(jpbf.load(str(fo.scene_file(problem))), target, force=True, progress=False)
    with Trajectory(target) as traj:
        clean = observe.measure(traj, kind)
    fits = []
    for seed in range(draws):
        path = tmp / f"{problem}_{kind}_{seed}.{'h5' if kind == 'occupancy' else 'csv'}"
        observe.write(observe.with_noise(clean, noise, seed), path, force=True)
        row = {"kind": kind, "seed": seed}
        row |= fo.fit(problem, path, keys, noise, STEPS, horizons=(1.0,))
        fo.show(row)
        fits.append(row)
    claimed = [f for f in fits if f["success"]]
    summary = dict(
        problem=problem,
        kind=kind,
        noise=noise,
        steps=STEPS,
        draws=draws,
        successes=len(claimed),
        keys=keys,
        claimed=spread_of(claimed, keys),
        all=spread_of(fits, keys),
        fits=fits,
    )
    for label in ("claimed", "all"):
        for key, s in summary[label].items():
            if s:
                print(
                    f"  {problem} {kind} {label:7s} {fo.short(key)}: spread {s['spread']:.2%} "
                    f"against mean standard error {s['standard_error_mean']:.2%} "
                    f"({s['ratio']:.2f}x), bias {s['bias']:+.2%}",
                    flush=True,
                )
    return summary


def markdown(result) -> str:
    lines = [
        "| problem | observation | fitted | noise | success | parameter | spread (claimed) | mean"
        " standard error (claimed) | ratio | spread / ratio over all draws | bias of the mean"
        " (claimed) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["checks"]:
        r.setdefault("keys", FITS["pair"])
        for key in r["keys"]:
            c, a = r["claimed"].get(key), r["all"].get(key)
            claimed = (
                f"{c['spread']:.1%} | {c['standard_error_mean']:.1%} | {c['ratio']:.2f} |"
                if c
                else "– | – | – |"
            )
            every = f"{a['spread']:.1%} / {a['ratio']:.2f}" if a else "–"
            fitted = ", ".join(fo.short(k) for k in r["keys"])
            lines.append(
                f"| {r['problem']} | {r['kind']} | {fitted} | {r['noise']:g} | "
                f"{r['successes']}/{r['draws']}"
                f" | {fo.short(key)} | {claimed} {every} | "
                + (f"{c['bias']:+.1%}" if c else "–")
                + " |"
            )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", choices=PROBLEMS, default=list(PROBLEMS))
    parser.add_argument("--kinds", nargs="+", choices=tuple(NOISE), default=list(NOISE))
    parser.add_argument("--draws", type=int, default=16)
    parser.add_argument("--fit", choices=tuple(FITS), default="pair")
    parser.add_argument(
        "--noise",
        action="append",
        default=[],
        metavar="KIND=SIGMA",
        help="another noise for a kind (default occupancy=0.01, height=0.002)",
    )
    parser.add_argument("--table", action="store_true", help="print the table, run nothing")
    args = parser.parse_args()
    noises = dict(NOISE)
    for item in args.noise:
        kind, value = item.split("=")
        noises[kind] = float(value)
    out = RESULTS / "fit_spread.json"
    if args.table:
        print(markdown(json.loads(out.read_text())))
        return
    t0 = time.perf_counter()
    result = json.loads(out.read_text()) if out.exists() else {"checks": []}
    runs = result.setdefault("runs", [])
    if "provenance" in result:  # a file from before runs were listed
        runs.insert(0, {"provenance": result.pop("provenance"), "seconds": result.pop("seconds")})
    keys = FITS[args.fit]
    runs.append({"provenance": provenance(), "seconds": None})
    RESULTS.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for problem in args.problems:
            for kind in args.kinds:
                check = run(problem, kind, args.draws, Path(tmp), keys, noises[kind])
                same = (problem, kind, keys, noises[kind])
                result["checks"] = [
                    c
                    for c in result["checks"]
                    if (c["problem"], c["kind"], c.get("keys", FITS["pair"]), c["noise"]) != same
                ] + [check]
                runs[-1]["seconds"] = time.perf_counter() - t0
                out.write_text(json.dumps(result, indent=1, default=float))  # each as it ends
    print(markdown(result))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
