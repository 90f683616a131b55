"""How precise a one-parameter fit is, about its own value and about the truth: XSPH c
alone fitted to noise draws of one occupancy observation, as `fit_spread.py --fit c` fits
them, then, over the bootstrap's grid about each fit (33 points over its final width):

- the observation's profile, Δχ² = χ²(grid point) − its least over the grid;
- for synthetic observations drawn at each grid point (its prediction plus the noise,
  clipped as the observation is, 400 draws), the refits' spread and their central 68 %
  range, a Neyman belt (Feldman & Cousins 1998 without their ordering): the grid points
  whose range holds the fitted value are the values the observation does not rule out.

A bootstrap drawn about the fit alone says how precise the fit is where it landed; the
belt says whether that precision holds where the truth may lie.

    python experiments/fit_belt.py [--problem column_block] [--seeds 8,10,2]

Writes results/fit_belt.json.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import fit_observations as fo
import numpy as np
from fit_spread import NOISE, STEPS
from provenance import provenance

import jpbf
from jpbf.inverse import identify, observe
from jpbf.io import Trajectory

RESULTS = Path(__file__).parent / "results"
KEY = "physics.viscosity"


def belt(predictions, offsets, fitted, sigma, clip, draws=400, seed=0):
    """Per grid point: the refits' mean offset, spread, central 68 % range and the fraction
    on the grid's edge, from synthetic observations drawn at that point (the same noise
    draws at every point)."""
    noise = np.random.default_rng(seed).normal(0.0, sigma, (draws, predictions.shape[1]))
    rows = []
    for g in range(len(offsets)):
        synthetic = np.clip(predictions[g] + noise, *clip)
        refit, inner = identify.refit_on_grid(predictions, offsets, synthetic)
        low, high = np.quantile(refit, [0.1587, 0.8413])
        rows.append(
            dict(
                offset=float(offsets[g]),
                mean=float(refit.mean()),
                spread=float(refit.std(ddof=1)),
                low=float(low),
                high=float(high),
                at_edge=float(1.0 - inner.mean()),
                holds_fit=bool(low <= offsets[fitted] <= high),
            )
        )
    return rows


def grid_about(ident, result, count):
    """The bootstrap's final grid about the fit: (the fit's x, offsets, predictions, σ, the
    fit's index, the observation's χ² at each point)."""
    x = np.array([math.log(float(np.ravel(result.values[KEY.split(".")[1]])[0]))])
    boot = next(iter(result.standard_errors.values()))["bootstrap"]
    sigma = identify.bootstrap_noise(ident.target, ident.jacobian(x, count)[0])
    step = boot["width"] / 16
    offsets, predictions = identify.grid_predictions(ident, x, count, step, range(-16, 17))
    observed = np.asarray(ident.target.values[:count], float).ravel()
    chi2 = np.sum((predictions - observed) ** 2, axis=1) / sigma**2
    fitted = int(np.argmin(np.abs(offsets)))
    return x[0], offsets, predictions, sigma, fitted, chi2


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="column_block")
    parser.add_argument("--seeds", default="8,10,2")
    args = parser.parse_args()
    kind = "occupancy"
    out = dict(
        command=f"python experiments/fit_belt.py --problem {args.problem} --seeds {args.seeds}",
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        provenance=provenance(),
        problem=args.problem,
        kind=kind,
        noise=NOISE[kind],
        steps=STEPS,
        fits=[],
    )
    hidden = fo.hidden_values(args.problem, [KEY])[KEY]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        target = tmp / f"{args.problem}.h5"
        jpbf.run(jpbf.load(str(fo.scene_file(args.problem))), target, force=True, progress=False)
        with Trajectory(target) as traj:
            clean = observe.measure(traj, kind)
        for seed in (int(s) for s in args.seeds.split(",")):
            path = tmp / f"{args.problem}_{kind}_{seed}.h5"
            observe.write(observe.with_noise(clean, NOISE[kind], seed), path, force=True)
            scene = jpbf.load(str(fo.scene_file(args.problem)), {KEY: hidden / fo.OFF})
            ident, _ = identify.prepare(path, scene, [KEY], noise=NOISE[kind], steps=STEPS)
            result = identify.identify(ident, horizons=(1.0,))
            error = next(iter(result.standard_errors.values()))
            count = len(ident.target.steps)
            x, offsets, predictions, sigma, fitted, chi2 = grid_about(ident, result, count)
            rows = belt(predictions, offsets, fitted, sigma, (0.0, 1.0))
            truth = math.log(hidden) - x
            held = [r["offset"] for r in rows if r["holds_fit"]]
            nearest = min(rows, key=lambda r: abs(r["offset"] - truth))
            fit = dict(
                seed=seed,
                value=math.exp(x),
                relative_error=math.exp(x) / hidden - 1,
                standard_error=error["relative"],
                success=result.success,
                truth_offset=truth,
                spread_at_fit=rows[fitted]["spread"],
                spread_at_truth=nearest["spread"],
                truth_range=[nearest["low"], nearest["high"]],
                belt_set=[min(held), max(held)] if held else None,
                delta_chi2=(chi2 - chi2.min()).tolist(),
                belt=rows,
            )
            out["fits"].append(fit)
            print(
                f"seed {seed}: c {fit['relative_error']:+.1%} at ±{fit['standard_error']:.1%}"
                f" (success {result.success}); refit spread {fit['spread_at_fit']:.3f} about the"
                f" fit, {fit['spread_at_truth']:.3f} about the truth (offset {truth:+.3f},"
                f" refits {nearest['low']:+.3f} … {nearest['high']:+.3f}); values not ruled"
                f" out {fit['belt_set']}",
                flush=True,
            )
    path = RESULTS / "fit_belt.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
