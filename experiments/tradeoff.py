"""The speed–accuracy trade: iterations, dt, resolution and precision against three errors.

    python experiments/tradeoff.py [--quick]

The 2D dam break (column a = 0.25 m wide, 2a high, in a 2 m tank so the front runs free) is
simulated for --duration seconds by `jpbf.studies.sweep` over a grid of solver.iterations ×
solver.dt × particles.spacing, in float32, plus float64 at the middle settings. Accuracy,
three ways:
  * incompressibility: mean over frames of the mean compression max(ρ/ρ0 − 1, 0);
  * distance to a converged reference run (30 iterations, dt 0.001 s, same spacing): the
    relative L1 distance of the fluid occupancy grids (cells of h) at the end;
  * the surge front against Martin & Moyce (1952): RMS of Z over their points, T = t·sqrt(2g/a).
Cost: CPU seconds (process time, all threads) per simulated second, which a busy shared
machine disturbs far less than wall time; wall time is recorded beside it. Writes
results/tradeoff.json, results/tradeoff.md and results/tradeoff.png (cost against each error,
Pareto front marked), and prints the presets derived from it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
from provenance import provenance  # noqa: E402

from jpbf.studies import sweep  # noqa: E402

RESULTS = Path(__file__).parent / "results"
ERRORS = ("density_error_mean", "reference_distance", "front_error")


def pareto(costs, errors):
    """Indices of members no other member beats in both cost and error."""
    keep = []
    for i, (c, e) in enumerate(zip(costs, errors)):
        if not np.isfinite(e):
            continue
        if not any(
            (c2 <= c and e2 <= e and (c2 < c or e2 < e))
            for c2, e2 in zip(costs, errors)
            if np.isfinite(e2)
        ):
            keep.append(i)
    return keep


# What each preset must meet: mean compression (walls counted) and the distance to the
# converged reference run. Not the front against Martin & Moyce: with the box walls as
# boundaries every converged setting runs ahead of the experiment by the same 0.13–0.15 RMS,
# a property of the model, which no solver setting buys down.
TARGETS = {
    "fast": {"density_error_mean": 0.01, "reference_distance": 0.05},
    "balanced": {"density_error_mean": 0.005, "reference_distance": 0.04},
    "accurate": {"density_error_mean": 0.002, "reference_distance": 0.035},
}


def derive_presets(rows):
    """For each preset, the cheapest float32 member at the full grid's spacing that meets its
    targets (iterations and dt are what a preset sets; resolution stays the scene's)."""
    spacings = [r["particles.spacing"] for r in rows]
    full = max(set(spacings), key=spacings.count)  # the spacing the whole grid ran at
    ok = [
        r
        for r in rows
        if r["status"] == "ok" and r["precision"] == "float32" and r["particles.spacing"] == full
    ]
    presets = {}
    for name, targets in TARGETS.items():
        meeting = [r for r in ok if all(r[k] <= v for k, v in targets.items())]
        if not meeting:
            continue
        best = min(meeting, key=lambda r: r["cpu_seconds_per_simulated_second"])
        presets[name] = {
            "keys": {
                "solver.iterations": best["solver.iterations"],
                "solver.dt": best["solver.dt"],
            },
            "targets": targets,
            "measured": {
                k: best[k]
                for k in (
                    "density_error_mean",
                    "density_error_max",
                    "front_error",
                    "reference_distance",
                    "cpu_seconds_per_simulated_second",
                )
            },
        }
    return presets


def plot(rows, spacings):
    """Cost against each error, one panel per error, the Pareto front of the full grid in red."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    mappable = None
    for ax, err in zip(axes, ERRORS):
        for spacing, marker in zip(spacings, "osD"):
            for precision, fill in (("float32", None), ("float64", "none")):
                sel = [
                    r
                    for r in rows
                    if r["particles.spacing"] == spacing
                    and r["precision"] == precision
                    and r["status"] == "ok"
                ]
                if not sel:
                    continue
                sc = ax.scatter(
                    [r["cpu_seconds_per_simulated_second"] for r in sel],
                    [r[err] for r in sel],
                    c=[np.log2(r["solver.iterations"]) for r in sel] if fill is None else "none",
                    marker=marker,
                    edgecolors="k" if fill else None,
                    vmin=0,
                    vmax=3,
                    label=f"spacing {spacing} {precision}",
                    **({"cmap": "viridis"} if fill is None else {}),
                )
                mappable = mappable if fill is not None else sc
                for r in sel:
                    ax.annotate(
                        f"{r['solver.iterations']}it {r['solver.dt'] * 1e3:g}ms",
                        (r["cpu_seconds_per_simulated_second"], r[err]),
                        fontsize=6,
                    )
        ok = [
            r
            for r in rows
            if r["status"] == "ok"
            and r["precision"] == "float32"
            and r["particles.spacing"] == spacings[0]
        ]
        front = pareto([r["cpu_seconds_per_simulated_second"] for r in ok], [r[err] for r in ok])
        front = sorted(front, key=lambda i: ok[i]["cpu_seconds_per_simulated_second"])
        ax.plot(
            [ok[i]["cpu_seconds_per_simulated_second"] for i in front],
            [ok[i][err] for i in front],
            "r-",
            lw=1,
            label=f"Pareto front (spacing {spacings[0]})",
        )
        ax.set(xscale="log", yscale="log", xlabel="CPU s per simulated s", ylabel=err)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes[0].legend(fontsize=7)
    fig.colorbar(mappable, ax=axes[-1], label="log2 iterations")
    fig.tight_layout()
    fig.savefig(RESULTS / "tradeoff.png", dpi=110)


def write_presets(presets):
    import jpbf

    target = Path(jpbf.__file__).parent / "presets.json"
    target.write_text(json.dumps(presets, indent=1, default=float) + "\n")
    print(f"wrote {target}: " + ", ".join(f"{k} {v['keys']}" for k, v in presets.items()))


def run(grid, overrides, precision, reference):
    results = sweep.sweep(
        "dam_break_2d",
        grid,
        overrides,
        precision,
        reference,
        progress=lambda g, n, s, t: print(
            f"  {precision} group {g + 1}/{n} step {s}/{t}", end="\r", flush=True
        ),
    )
    keys = [k for k, _ in grid]
    rows = []
    for r in results:
        row = {k: r.values[k] for k in keys}
        row.update(
            precision=precision,
            status=r.status,
            particles=r.particles,
            steps=r.steps,
            wall_seconds_per_simulated_second=r.wall_seconds_per_simulated_second,
            cpu_seconds_per_simulated_second=r.cpu_seconds_per_simulated_second,
            compile_seconds=r.compile_seconds,
            density_error_mean=r.density_error_mean,
            density_error_max=r.density_error_max,
            reference_distance=r.reference_distance,
            front_error=r.front_error,
        )
        rows.append(row)
    print()
    return rows


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--duration", type=float, default=0.4)
    parser.add_argument("--write-presets", action="store_true", help="write jpbf/presets.json")
    parser.add_argument(
        "--presets-only",
        action="store_true",
        help="derive the presets again from results/tradeoff.json, running nothing",
    )
    args = parser.parse_args()
    if args.presets_only:
        document = json.loads((RESULTS / "tradeoff.json").read_text())
        document["presets"] = derive_presets(document["rows"])
        (RESULTS / "tradeoff.json").write_text(json.dumps(document, indent=1, default=float))
        write_presets(document["presets"])
        spacings = list(dict.fromkeys(r["particles.spacing"] for r in document["rows"]))
        plot(document["rows"], spacings)
        return
    iterations = [1, 2, 4, 8]
    dts = [0.002, 0.004, 0.008]
    # The full grid at 0.0125 m (800 particles: big enough that iterations cost, unlike 200);
    # resolution at the middle settings.
    spacings = [0.0125, 0.025, 0.00625] if not args.quick else [0.025]
    overrides = {"domain.max": [2.0, 0.6], "duration": args.duration, "output.save_every": 5}
    reference = {"solver.iterations": 30, "solver.dt": 0.001}
    # The full grid at the coarse spacing; resolution and precision at the middle settings
    # (each distinct iterations × step count is its own compilation on this 2-core machine).
    grid = [
        ("solver.iterations", iterations),
        ("solver.dt", dts),
        ("particles.spacing", spacings[:1]),
    ]
    rows = run(grid, overrides, "float32", reference)
    if len(spacings) > 1:
        rows += run(
            [
                ("solver.iterations", [4]),
                ("solver.dt", [0.004]),
                ("particles.spacing", spacings[1:]),
            ],
            overrides,
            "float32",
            reference,
        )
    rows += run(
        [("solver.iterations", [4]), ("solver.dt", [0.004]), ("particles.spacing", spacings[:1])],
        overrides,
        "float64",
        reference,
    )
    RESULTS.mkdir(exist_ok=True)
    presets = derive_presets(rows)
    (RESULTS / "tradeoff.json").write_text(
        json.dumps(
            {
                "provenance": provenance(),
                "rows": rows,
                "presets": presets,
                "overrides": overrides,
                "reference": reference,
            },
            indent=1,
            default=float,
        )
    )
    lines = [
        "| precision | spacing | iterations | dt | CPU s per sim. s | density err mean | max "
        "| ref. distance | front RMS (Z) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['precision']} | {r['particles.spacing']} | {r['solver.iterations']} | "
            f"{r['solver.dt']} | "
            f"{r['cpu_seconds_per_simulated_second']:.2f} | {r['density_error_mean']:.2%} | "
            f"{r['density_error_max']:.1%} | {r['reference_distance']:.3f} | "
            f"{r['front_error']:.3f} |" + ("" if r["status"] == "ok" else f" {r['status']}")
        )
    (RESULTS / "tradeoff.md").write_text("\n".join(lines) + f"\n\npresets: {presets}\n")
    if args.write_presets:
        write_presets(presets)
    print("\n".join(lines))
    print("presets:", presets)

    plot(rows, spacings)
    print(f"wrote {RESULTS / 'tradeoff.png'}")


if __name__ == "__main__":
    main()
