"""Parameter identification from synthetic targets, loss landscapes and horizon behaviour.

    python experiments/identify.py [--quick]

A 2D dam break (≈ 200 particles, float64) is run with hidden values of relaxation ε,
s_corr k, vorticity ε and XSPH c; every 10 steps is observed. Then, for each loss
(positions, occupancy, height field, surge front), each parameter is fitted alone from a
wrong start (the others at their hidden values) with L-BFGS-B, and its relative error is
reported; then joint fits (vorticity and XSPH c together, and all four at once). Also: 1D
loss landscapes of each parameter, a 2D landscape (vorticity × XSPH c), and the gradient
norm against the horizon for the full rollout and for windowed
(multiple-shooting) losses that restart every window from the observed frame.
Writes results/identify.json and results/identify_*.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from provenance import provenance  # noqa: E402

import jpbf  # noqa: E402
from jpbf.inverse import fit, losses  # noqa: E402

RESULTS = Path(__file__).parent / "results"
HIDDEN = {"relaxation": 0.2, "scorr_k": 0.02, "vorticity": 0.05, "viscosity": 0.05}
START = {"relaxation": 0.08, "scorr_k": 0.006, "vorticity": 0.015, "viscosity": 0.015}
EVERY = 10


def scene(spacing):
    return jpbf.validate(
        {
            "dim": 2,
            "steps": 60,
            "domain": {"min": [0.0, 0.0], "max": [0.6, 0.4]},
            "particles": {"spacing": spacing},
            "fluid": [{"min": [0.0, 0.0], "max": [0.15, 0.3]}],
            "solver": {"dt": 0.004, "iterations": 4, "relaxation": HIDDEN["relaxation"]},
            "physics": {
                "scorr_k": HIDDEN["scorr_k"],
                "vorticity": HIDDEN["vorticity"],
                "viscosity": HIDDEN["viscosity"],
            },
        }
    )


def make_problem(spacing, frames):
    built = jpbf.build(scene(spacing), dtype="float64")
    sim = jpbf.Simulator(built.config)
    hidden = built.params.replace(**HIDDEN)
    neighbors = sim.allocate_for(hidden.replace(**START), built.state, frames * EVERY)
    bigger = sim.allocate_for(hidden, built.state, frames * EVERY)
    neighbors = sim.allocate(
        built.state,
        max(neighbors.idx.shape[1], bigger.idx.shape[1]) + 4,
        jpbf.physics.neighbors.cell_capacity(bigger) + 4,
    )
    observed, _ = jax.jit(lambda p: sim.trajectory(p, built.state, neighbors, frames, EVERY))(
        hidden
    )
    # Observed velocities too, for the windowed loss: finite differences of positions would do
    # for real data; here the simulator's own states are recorded.
    states = [built.state]
    state = built.state
    for _ in range(frames):
        state, _ = jax.jit(lambda p, s: sim.rollout(p, s, neighbors, EVERY))(hidden, state)
        states.append(state)
    return built, sim, neighbors, hidden, observed, states


def loss_fn(name, built, sim, neighbors, observed, frames, window=None, states=None):
    frame_loss = losses.frame_loss_for(name, built.config, built.state.static)

    if window is None:

        def loss(params):
            positions, _ = sim.trajectory(params, built.state, neighbors, frames, EVERY)
            return jnp.mean(jax.vmap(frame_loss)(positions, observed[:frames]))

        return loss

    # Multiple shooting: each window of `window` frames starts from the observed state.
    starts = list(range(0, frames, window))

    def loss(params):
        total = 0.0
        for k in starts:
            n = min(window, frames - k)
            positions, _ = sim.trajectory(params, states[k], neighbors, n, EVERY)
            total = total + jnp.sum(jax.vmap(frame_loss)(positions, observed[k : k + n]))
        return total / frames

    return loss


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="coarser and fewer runs")
    args = parser.parse_args()
    spacing, frames = (0.02, 4) if args.quick else (0.015, 6)
    RESULTS.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    built, sim, neighbors, hidden, observed, states = make_problem(spacing, frames)
    print(f"{built.state.n_particles} particles, {frames * EVERY} steps, observed every {EVERY}")
    report = {
        "particles": int(built.state.n_particles),
        "steps": frames * EVERY,
        "hidden": HIDDEN,
        "start": START,
        "recovery": {},
        "landscape_1d": {},
        "horizon": {},
    }

    # Recovery: each parameter alone, from each loss.
    print(f"{'loss':>10} " + " ".join(f"{p:>11}" for p in HIDDEN))
    for name in ("positions", "occupancy", "height", "front"):
        loss = loss_fn(name, built, sim, neighbors, observed, frames)
        row = {}
        for p in HIDDEN:
            result = fit.fit(loss, hidden.replace(**{p: START[p]}), [p], max_iterations=25)
            row[p] = {
                "value": result.values[p],
                "relative_error": abs(result.values[p] / HIDDEN[p] - 1),
                "iterations": len(result.loss_history),
                "final_loss": result.loss_history[-1] if result.loss_history else None,
            }
        report["recovery"][name] = row
        print(
            f"{name:>10} " + " ".join(f"{row[p]['relative_error']:11.2%}" for p in HIDDEN),
            flush=True,
        )

    # Joint fits: several parameters at once, all from wrong starts.
    report["joint"] = {}
    for name, group in (
        ("positions", ["vorticity", "viscosity"]),
        ("occupancy", ["vorticity", "viscosity"]),
        ("positions", list(HIDDEN)),
    ):
        loss = loss_fn(name, built, sim, neighbors, observed, frames)
        start = hidden.replace(**{p: START[p] for p in group})
        result = fit.fit(loss, start, group, max_iterations=40)
        errors = {p: abs(result.values[p] / HIDDEN[p] - 1) for p in group}
        label = f"{name}: {'+'.join(group)}"
        report["joint"][label] = {
            "values": result.values,
            "relative_error": errors,
            "iterations": len(result.loss_history),
        }
        print(f"joint {label}: " + ", ".join(f"{p} {e:.2%}" for p, e in errors.items()), flush=True)

    # 1D landscapes (positions and occupancy).
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    for name in ("positions", "occupancy"):
        f = jax.jit(loss_fn(name, built, sim, neighbors, observed, frames))
        report["landscape_1d"][name] = {}
        for ax, p in zip(axes, HIDDEN):
            grid = HIDDEN[p] * np.geomspace(0.25, 4.0, 13)
            values = [float(f(hidden.replace(**{p: v}))) for v in grid]
            report["landscape_1d"][name][p] = {"values": grid.tolist(), "loss": values}
            ax.loglog(grid, np.maximum(values, 1e-16), "o-", label=name)
            ax.axvline(HIDDEN[p], color="k", lw=0.8)
            ax.set_xlabel(p)
    axes[0].set_ylabel("loss")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "identify_landscape_1d.png", dpi=100)

    # 2D landscape: vorticity × viscosity (positions loss).
    f = jax.jit(loss_fn("positions", built, sim, neighbors, observed, frames))
    vs = HIDDEN["vorticity"] * np.geomspace(0.25, 4, 7)
    cs = HIDDEN["viscosity"] * np.geomspace(0.25, 4, 7)
    grid = np.array([[float(f(hidden.replace(vorticity=v, viscosity=c))) for c in cs] for v in vs])
    report["landscape_2d"] = {
        "vorticity": vs.tolist(),
        "viscosity": cs.tolist(),
        "loss": grid.tolist(),
    }
    fig, ax = plt.subplots(figsize=(5, 4))
    m = ax.pcolormesh(cs, vs, np.log10(np.maximum(grid, 1e-16)), shading="nearest")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.plot(HIDDEN["viscosity"], HIDDEN["vorticity"], "r*", ms=12)
    ax.set_xlabel("XSPH c")
    ax.set_ylabel("vorticity ε (m/s)")
    fig.colorbar(m, label="log10 loss (positions)")
    fig.tight_layout()
    fig.savefig(RESULTS / "identify_landscape_2d.png", dpi=100)

    # Gradient norm against the horizon, full rollout and windows of one frame, at the start.
    start = hidden.replace(viscosity=START["viscosity"])
    for label, window in (("full", None), ("window_1", 1)):
        norms = []
        for n in range(1, frames + 1):
            g = jax.jit(
                jax.grad(loss_fn("positions", built, sim, neighbors, observed, n, window, states))
            )(start)
            norms.append(float(abs(g.viscosity)))
        report["horizon"][label] = {
            "steps": [EVERY * n for n in range(1, frames + 1)],
            "grad_viscosity": norms,
        }
        print(f"|dL/dc| over horizons {label}: " + ", ".join(f"{v:.3g}" for v in norms), flush=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for label, data in report["horizon"].items():
        ax.semilogy(data["steps"], data["grad_viscosity"], "o-", label=label)
    ax.set_xlabel("horizon (steps)")
    ax.set_ylabel("|dL/d c|")
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "identify_horizon.png", dpi=100)

    report["seconds"] = time.perf_counter() - t0
    report["provenance"] = provenance(
        "python experiments/identify.py" + (" --quick" if args.quick else "")
    )
    (RESULTS / "identify.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {RESULTS / 'identify.json'} in {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
