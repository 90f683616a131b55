"""Where jpbf stays stable: the largest stable dt against resolution and iterations, and how
many particles tunnel through a thin static wall against impact speed and dt.

    python experiments/stability.py [--quick] [--part dt|tunnel|both]

Part `dt`: the 2D dam break (column 0.25 × 0.5 m in a 1 × 0.6 m tank) in a tank of static
boxes (floor and both walls, 3 layers thick, implicit bodies: the default), float32, 0.3 s
simulated
for every dt of a ladder, climbed until the first unstable dt. A run is *stable* when
  * it finishes (no NaN/Inf, no neighbour overflow left unrepaired),
  * no fluid particle gets behind the floor or a wall,
  * the per-frame mean density error stays below 2 % (DENSITY_BOUND),
  * no particle is faster than 1.5 √(2 g · 0.5 m) (falling the column's height) and the
    mean kinetic energy per mass never exceeds g · (the column's initial mean height).
Part `tunnel`: a 0.1 × 0.1 m block (spacing 0.01, no gravity) fired at a static wall 1 or 2
layers thick in a channel of static floor and ceiling, the three as implicit bodies and as
particle shells (lattice and Akinci masses); counts the particles behind the wall.

Writes experiments/results/stability.{json,md,png} and tunnelling.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from provenance import provenance

RESULTS = Path(__file__).parent / "results"
G = 9.81
DENSITY_BOUND = 0.02
SPEED_BOUND = 1.5 * np.sqrt(2 * G * 0.5)
DURATION = 0.3
LADDER = [0.001, 0.002, 0.003, 0.004, 0.006, 0.008, 0.011, 0.016, 0.022, 0.032, 0.05]
LAYERS = 3


def dam_break(spacing: float, iterations: int) -> dict:
    t = LAYERS * spacing
    return {
        "dim": 2,
        "steps": 10,
        "domain": {"min": [0.0, 0.0], "max": [1.0 + 2 * t, 0.6 + t]},
        "particles": {"spacing": spacing},
        "fluid": [{"min": [t, t], "max": [t + 0.25, t + 0.5]}],
        # Static walls on both sides: a static floor meeting a bare box wall leaves a half-spacing
        # gap at the corner, and fluid pressed into it slips under the floor (measured).
        "static": [
            {"min": [0.0, 0.0], "max": [1.0 + 2 * t, t]},
            {"min": [0.0, t], "max": [t, 0.6 + t]},
            {"min": [1.0 + t, t], "max": [1.0 + 2 * t, 0.6 + t]},
        ],
        "solver": {"dt": 0.004, "iterations": iterations},
        "output": {"save_every": 10},
    }


def judge(frames, built, spacing) -> tuple[bool, str, float, float]:
    """(stable, why not, largest per-frame mean density error, largest max)."""
    t = LAYERS * spacing
    static = np.asarray(built.state.static)
    height0 = float(np.mean(np.asarray(built.state.position)[~static, 1]) - t)
    worst_mean = max(f.density_error_mean for f in frames)
    worst_max = max(f.density_error_max for f in frames)
    for f in frames:
        x, v = f.state.position[~static], f.state.velocity[~static]
        behind = (
            (x[:, 1] < t - spacing / 2)
            | (x[:, 0] < t - spacing / 2)
            | (x[:, 0] > 1.0 + t + spacing / 2)
        )
        if np.any(behind):
            return False, f"escaped at step {f.step}", worst_mean, worst_max
        speed = np.linalg.norm(v, axis=1)
        if speed.max() > SPEED_BOUND or np.mean(0.5 * speed**2) > G * height0:
            return False, f"speed {speed.max():.3g} m/s at step {f.step}", worst_mean, worst_max
    if worst_mean > DENSITY_BOUND:
        return False, f"density error {worst_mean:.2%}", worst_mean, worst_max
    return True, "", worst_mean, worst_max


def dt_ladder(spacing: float, iterations: int, ladder) -> dict:
    import jpbf

    built = jpbf.build(jpbf.validate(dam_break(spacing, iterations)), dtype="float32")
    sim = jpbf.simulator_for(built.config)
    rows = []
    for dt in ladder:
        steps = 10 * max(1, int(round(DURATION / dt / 10)))  # one chunk length: one compilation
        params = built.params.replace(dt=dt)
        try:
            frames = list(sim.frames(params, built.state, steps, 10))
            stable, why, mean, worst = judge(frames, built, spacing)
        except jpbf.SimulationError as err:
            stable, why, mean, worst = False, str(err), float("nan"), float("nan")
        rows.append(
            dict(dt=dt, stable=stable, why=why, density_error_mean=mean, density_error_max=worst)
        )
        print(
            f"  s={spacing} it={iterations} dt={dt}: {'stable' if stable else 'UNSTABLE ' + why}  "
            f"density error {mean:.2%} / {worst:.2%}",
            flush=True,
        )
        if not stable and not why.startswith("density"):
            break  # climbed until the first blow-up (escape, energy gain, NaN, overflow)
    stable_dts = [r["dt"] for r in rows if r["stable"]]
    intact = [r["dt"] for r in rows if r["stable"] or r["why"].startswith("density")]
    return dict(
        spacing=spacing,
        particles=int((~np.asarray(built.state.static)).sum()),
        iterations=iterations,
        largest_stable_dt=max(stable_dts) if stable_dts else None,
        largest_intact_dt=max(intact) if intact else None,
        runs=rows,
    )


def tunnelling(
    speeds, dts, layers=(1, 2), remedies=({},), boundary="implicit", static_mass="lattice"
) -> list:
    import jax.numpy as jnp

    import jpbf

    out = []
    for n_layers in layers:
        for remedy in remedies:
            raw = {
                "dim": 2,
                "steps": 10,
                "domain": {"min": [0.0, 0.0], "max": [0.6, 0.2]},
                "particles": {"spacing": 0.01, "static_mass": static_mass},
                "fluid": [{"min": [0.1, 0.05], "max": [0.2, 0.15]}],
                "static": [
                    {"min": lo, "max": hi, "boundary": boundary}
                    for lo, hi in (
                        ([0.4, 0.01], [0.4 + 0.01 * n_layers, 0.19]),
                        ([0.0, 0.0], [0.6, 0.01]),
                        ([0.0, 0.19], [0.6, 0.2]),
                    )
                ],
                "solver": {"dt": 0.005, **remedy},
                "physics": {"gravity": [0.0, 0.0]},
                "output": {"save_every": 10},
            }
            built = jpbf.build(jpbf.validate(raw), dtype="float32")
            sim = jpbf.simulator_for(built.config)
            fluid = ~np.asarray(built.state.static)
            for dt in dts:
                row = []
                for speed in speeds:
                    v = np.where(fluid[:, None], [speed, 0.0], 0.0)
                    state = dataclasses.replace(built.state, velocity=jnp.asarray(v, jnp.float32))
                    steps = 25 * int(
                        np.ceil((0.5 / (speed * dt) + 20) / 25)
                    )  # time to cross the box
                    *_, last = sim.frames(built.params.replace(dt=dt), state, steps, 25)
                    row.append(int(np.sum(last.state.position[fluid, 0] > 0.4 + 0.01 * n_layers)))
                out.append(
                    dict(
                        layers=n_layers,
                        boundary=boundary,
                        static_mass=static_mass if boundary == "particles" else None,
                        remedy=remedy,
                        dt=dt,
                        speeds=list(speeds),
                        passed=row,
                        fluid_particles=int(fluid.sum()),
                    )
                )
                print(
                    f"  {boundary} {static_mass if boundary == 'particles' else ''} "
                    f"layers={n_layers} {remedy} dt={dt}: passed {row} of "
                    f"{int(fluid.sum())}",
                    flush=True,
                )
    return out


def markdown(results) -> str:
    lines = [
        "| spacing (m) | fluid particles | iterations | largest stable dt (s) "
        "| density error mean / max there "
        "| first unstable dt: why | largest dt without blow-up (s) | first blow-up |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        best = next((x for x in r["runs"] if x["dt"] == r["largest_stable_dt"]), None)
        fail = next(
            (x for x in r["runs"] if not x["stable"] and x["dt"] > (r["largest_stable_dt"] or 0)),
            None,
        )
        unstable_below = [
            x["dt"]
            for x in r["runs"]
            if not x["stable"] and x["dt"] < (r["largest_stable_dt"] or 0)
        ]
        lines.append(
            f"| {r['spacing']} | {r['particles']} | {r['iterations']} | {r['largest_stable_dt']} "
            + ("" if not unstable_below else f"(unstable at {unstable_below}) ")
            + f"| {best['density_error_mean']:.2%} / {best['density_error_max']:.1%} |"
            if best
            else "| — |"
        )
        lines[-1] += f" {fail['dt']}: {fail['why']} |" if fail else " — |"
        blow = next(
            (x for x in r["runs"] if not x["stable"] and not x["why"].startswith("density")), None
        )
        lines[-1] += f" {r['largest_intact_dt']} | " + (
            f"{blow['dt']}: {blow['why']} |" if blow else "none up to 0.05 |"
        )
    return "\n".join(lines) + "\n"


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for it in sorted({r["iterations"] for r in results}):
        rows = [r for r in results if r["iterations"] == it and r["largest_stable_dt"]]
        a.plot(
            [r["spacing"] for r in rows],
            [r["largest_stable_dt"] for r in rows],
            "o-",
            label=f"{it} iterations",
        )
        finest = min(rows, key=lambda r: r["spacing"]) if rows else None
        if finest:
            runs = [x for x in finest["runs"] if np.isfinite(x["density_error_mean"])]
            b.semilogy(
                [x["dt"] for x in runs],
                [max(x["density_error_mean"], 1e-6) for x in runs],
                "o-",
                label=f"{it} iterations",
            )
    a.set(
        xlabel="spacing (m)", ylabel="largest stable dt (s)", title="2D dam break, 0.3 s, float32"
    )
    b.axhline(DENSITY_BOUND, color="k", ls="--", lw=0.8)
    b.set(
        xlabel="dt (s)",
        ylabel="largest per-frame mean density error",
        title=f"finest resolution ({min(r['spacing'] for r in results)} m)",
    )
    a.legend(), b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two resolutions, two iteration counts")
    p.add_argument("--part", choices=("dt", "tunnel", "both"), default="both")
    args = p.parse_args()
    RESULTS.mkdir(exist_ok=True)
    start = time.perf_counter()
    if args.part in ("dt", "both"):
        spacings = (0.02, 0.01) if args.quick else (0.02, 0.014, 0.01)
        iterations = (2, 8) if args.quick else (2, 4, 8, 16)
        results = [dt_ladder(s, it, LADDER) for s in spacings for it in iterations]
        document = dict(
            duration=DURATION,
            density_bound=DENSITY_BOUND,
            speed_bound=SPEED_BOUND,
            layers=LAYERS,
            precision="float32",
            results=results,
        )
        document["provenance"] = provenance()
        (RESULTS / "stability.json").write_text(json.dumps(document, indent=1))
        (RESULTS / "stability.md").write_text(markdown(results))
        plot(results, RESULTS / "stability.png")
        print(markdown(results))
    if args.part in ("tunnel", "both"):
        speeds, dts = (1.0, 2.0, 5.0, 10.0, 20.0), (0.001, 0.002, 0.005)
        remedies = ({"substeps": 4}, {"substeps": 16}, {"max_speed": 0.25})
        rows = []
        for boundary, static_mass in (
            ("implicit", None),
            ("particles", "lattice"),
            ("particles", "akinci"),
        ):
            kind = dict(boundary=boundary, static_mass=static_mass or "lattice")
            rows += tunnelling(speeds, dts, **kind)
            rows += tunnelling(speeds, (0.005,), layers=(1, 2), remedies=remedies, **kind)
        tunnel_rows = {"provenance": provenance(), "rows": rows}
        (RESULTS / "tunnelling.json").write_text(json.dumps(tunnel_rows, indent=1))
    print(f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
