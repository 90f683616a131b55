"""The `sloshing_tank` scene against linear sloshing theory: the free surface at the tank's
wall after it was shaken at the first mode's frequency.

    python experiments/sloshing.py [--spacings 0.02 0.01 0.005] [--iterations 6]
                                   [--scorr-k 0.01 0]

The tank (a moving static group) is translated by A sin(2π f1 t) for two periods, then held.
Linear theory for a tank of length L and depth H: ω_n² = g k_n tanh(k_n H), k_n = nπ/L; the
first mode's f1 = ω1/2π. Measured: the elevation η(t) of the free surface at each side wall
(the highest fluid particle within two spacings of the wall, less its mean over the free
part), then a damped sinusoid a e^(−δt) cos(2π f t + φ) + c fitted to the free part (after
the shaking, from 0.2 s on). Reported per resolution and s_corr strength (its artificial
pressure acts at the free surface much as surface tension would): f / f1, the damping ratio,
and the amplitude; dt in proportion to the spacing. Writes results/sloshing.json and
results/sloshing.png.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf

RESULTS = Path(__file__).parent / "results"


def theory(length: float, depth: float, g: float = 9.81, mode: int = 1) -> float:
    k = mode * math.pi / length
    return math.sqrt(g * k * math.tanh(k * depth)) / (2 * math.pi)


def elevations(spacing: float, iterations: int, overrides: dict | None = None):
    """(times, η at the left wall, η at the right wall, tank length, depth, forcing end)."""
    # dt in proportion to the spacing (5 ms at 1 cm): at a fixed dt a finer, deeper lattice
    # compresses under its own weight (14 % at 5 mm and 6 iterations) and blows up.
    settings = {
        "particles.spacing": spacing,
        "solver.iterations": iterations,
        "solver.dt": 0.005 * spacing / 0.01,
    }
    scene = jpbf.load("sloshing_tank", {**settings, "output.save_every": 2, **(overrides or {})})
    data = scene.data
    fluid_box = data["fluid"][0]
    left, right = fluid_box["min"][0], fluid_box["max"][0]
    depth = fluid_box["max"][1] - fluid_box["min"][1]
    built = jpbf.build(scene)
    tank = built.groups["tank"]
    fluid = ~np.asarray(built.state.static)
    start = np.asarray(built.state.position)[tank, 0].mean()
    times, eta_left, eta_right = [], [], []
    for frame in jpbf.simulator_for(built.config).frames(built.params, built.state, scene.steps, 2):
        x = frame.state.position
        offset = x[tank, 0].mean() - start
        px, py = x[fluid, 0] - offset, x[fluid, 1]
        near_left = px < left + 2 * spacing
        near_right = px > right - 2 * spacing
        times.append(frame.time)
        eta_left.append(py[near_left].max())
        eta_right.append(py[near_right].max())
    forcing_end = data["motion"][0]["keys"][-1]["t"]
    return (
        np.array(times),
        np.array(eta_left),
        np.array(eta_right),
        right - left,
        depth,
        forcing_end,
    )


def fit_free(times, eta, f_guess):
    from scipy.optimize import curve_fit

    def model(t, a, delta, f, phase, c):
        return a * np.exp(-delta * t) * np.cos(2 * np.pi * f * t + phase) + c

    t0 = times[0]
    best = None
    for phase in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        try:
            p, _ = curve_fit(
                model,
                times - t0,
                eta,
                p0=[np.ptp(eta) / 2, 0.1, f_guess, phase, eta.mean()],
                maxfev=20000,
            )
        except RuntimeError:
            continue
        residual = np.sqrt(np.mean((model(times - t0, *p) - eta) ** 2))
        if best is None or residual < best[1]:
            best = (p, residual)
    p, residual = best
    return {
        "frequency": float(p[2]),
        "amplitude": float(abs(p[0])),
        "decay_per_s": float(p[1]),
        "damping_ratio": float(p[1] / (2 * np.pi * p[2])),
        "residual": float(residual),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacings", type=float, nargs="+", default=[0.02, 0.01, 0.005])
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument(
        "--scorr-k", type=float, nargs="+", default=[0.01, 0.0], help="physics.scorr_k values"
    )
    args = parser.parse_args()
    rows, curves = [], {}
    for scorr_k, spacing in [(k, s) for k in args.scorr_k for s in args.spacings]:
        t0 = time.perf_counter()
        overrides = {"physics.scorr_k": scorr_k}
        times, left, right, length, depth, end = elevations(spacing, args.iterations, overrides)
        f1 = theory(length, depth)
        free = times > end + 0.2
        row = {
            "spacing": spacing,
            "scorr_k": scorr_k,
            "theory_f1_hz": f1,
            "seconds": time.perf_counter() - t0,
        }
        for side, eta in (("left", left), ("right", right)):
            fit = fit_free(times[free], eta[free], f1)
            row[side] = {**fit, "ratio_to_theory": fit["frequency"] / f1}
        rows.append(row)
        curves[(scorr_k, spacing)] = (
            times,
            left - left[free].mean(),
            right - right[free].mean(),
            end,
        )
        print(json.dumps(row), flush=True)
    report = {
        "command": "python experiments/sloshing.py "
        + " ".join(
            f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in vars(args).items()
        ),
        "date": time.strftime("%Y-%m-%d"),
        "provenance": provenance(),
        "machine": platform.machine(),
        "rows": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "sloshing.json").write_text(json.dumps(report, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for (scorr_k, spacing), (times, left, right, end) in curves.items():
        ax.plot(
            times, 1000 * left, lw=1, label=f"left wall, spacing {spacing} m, s_corr k {scorr_k}"
        )
    f1 = rows[0]["theory_f1_hz"]
    ax.axvline(end, color="0.5", ls=":", lw=1)
    ax.set_xlabel("t, s")
    ax.set_ylabel("η at the wall, mm")
    ax.set_title(
        f"sloshing_tank: shaken at f1 = {f1:.3f} Hz (linear theory) until the dotted line",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    fig.text(
        0.01, 0.01, f"{report['command']}, {report['date']}, {platform.machine()} CPU", fontsize=6
    )
    fig.tight_layout()
    fig.savefig(RESULTS / "sloshing.png", dpi=120)
    print(f"wrote {RESULTS / 'sloshing.json'} and sloshing.png")


if __name__ == "__main__":
    main()
