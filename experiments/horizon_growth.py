"""How far ahead a gradient can see: d(mean x)/dc against the horizon in the 3D dam break.

    python experiments/horizon_growth.py [--particles 10000] [--steps 600] [--every 10]

Forward mode (`jax.jvp`, checkpoint off): one rollout carries the tangent of every particle
with respect to XSPH c, and mean x's tangent is read every `every` steps, in float32 and
float64. Beside it, central differences of two forward runs at c(1 ± 10⁻³) in float64: where
the flow is predictable the two agree; past the horizon where the tangent has grown by the
inverse of the perturbation, the difference saturates at the size of the flow while the
tangent goes on growing. The growth rate is fitted as `jpbf fit` fits it (log |tangent|
against steps over the later half of a horizon; `identify.growth`) over several horizons.
Writes results/horizon_growth.json and a PNG beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from provenance import provenance  # noqa: E402

import jpbf  # noqa: E402
from jpbf.inverse import identify  # noqa: E402
from jpbf.physics.neighbors import overflowed  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def mean_x_series(sim, state, neighbors, steps, every):
    """params -> ([steps / every] mean fluid x after each `every` steps, overflow flag)."""
    fluid = ~state.static

    def series(params):
        def frame(carry, _):
            s, nb = sim.rollout(params, *carry, every, checkpoint=None)
            x = jnp.sum(jnp.where(fluid, s.position[:, 0], 0.0)) / jnp.sum(fluid)
            return (s, nb), x

        (_, nb), xs = jax.lax.scan(frame, (state, neighbors), None, length=steps // every)
        return xs, jnp.any(overflowed(nb))

    return series


def measure(particles, steps, every, dtype):
    spacing = (0.4 * 0.8 * 0.6 / particles) ** (1 / 3)
    built = jpbf.build(jpbf.load("dam_break", {"particles.spacing": spacing}), dtype=dtype)
    # Forward mode: the compiled calls take the pure-JAX JVP.
    sim = jpbf.Simulator(dataclasses.replace(built.config, derivatives="forward"))
    params = built.params
    neighbors = sim.allocate_for(params, built.state, steps)
    series = mean_x_series(sim, built.state, neighbors, steps, every)

    def of_c(c):
        return series(params.replace(viscosity=c))

    c = params.viscosity
    t0 = time.perf_counter()
    (xs, flag), (tangent, _) = jax.jit(lambda c: jax.jvp(of_c, (c,), (jnp.ones_like(c),)))(c)
    tangent = np.asarray(tangent, float)
    seconds = time.perf_counter() - t0
    row = {
        "dtype": dtype,
        "particles": int(built.state.n_particles),
        "viscosity": float(c),
        "steps": list(range(every, steps + 1, every)),
        "tangent": tangent.tolist(),
        "overflowed": bool(flag),
        "seconds": seconds,
    }
    if dtype == "float64":
        run = jax.jit(lambda c: of_c(c)[0])
        delta = 1e-3 * float(c)
        row["central_difference"] = (
            (np.asarray(run(c + delta)) - np.asarray(run(c - delta))) / (2 * delta)
        ).tolist()
        row["delta"] = delta
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=10000)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--horizons", type=int, nargs="+", default=[40, 60, 100, 200, 400])
    args = parser.parse_args()
    report = {"date": time.strftime("%Y-%m-%d"), "rows": []}
    for dtype in ("float32", "float64"):
        row = measure(args.particles, args.steps, args.every, dtype)
        steps, tangent = np.array(row["steps"]), np.abs(np.array(row["tangent"]))
        row["growth"] = {
            h: identify.growth(steps[steps <= h], tangent[steps <= h])
            for h in args.horizons
            if h <= args.steps
        }
        report["rows"].append(row)
        print(
            f"{dtype}: {row['particles']} particles, {row['seconds']:.0f} s, overflowed "
            f"{row['overflowed']}; |dx/dc| at "
            + ", ".join(f"{s}: {t:.3g}" for s, t in zip(steps, tangent) if s in args.horizons)
            + "; growth per step over "
            + ", ".join(
                f"{h}: {g.get('growth_per_step', float('nan')):.3f}"
                for h, g in row["growth"].items()
            ),
            flush=True,
        )
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "horizon_growth.json"
    report["provenance"] = provenance()
    out.write_text(json.dumps(report, indent=1))
    plot(report, out.with_suffix(".png"))
    print(f"wrote {out}")


def plot(report, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for row in report["rows"]:
        ax.semilogy(row["steps"], np.abs(row["tangent"]), label=f"forward mode, {row['dtype']}")
        if "central_difference" in row:
            ax.semilogy(
                row["steps"],
                np.abs(row["central_difference"]),
                "k--",
                label=f"central difference (δc = {row['delta']:.1e}), float64",
            )
    ax.set_xlabel("horizon (steps)")
    ax.set_ylabel("|d mean x / d c| (m)")
    ax.set_title(
        f"3D dam break, {report['rows'][0]['particles']} particles "
        f"(experiments/horizon_growth.py, {report['date']}, 2-core x86_64 CPU)",
        fontsize=8,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
