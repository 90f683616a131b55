"""Validation against experiments and the hydrostatic state.

    python experiments/validate.py [--quick]

1. Dam break: the 2D column (a = 0.25 m, 2a high, a 2 m tank so the front runs free) at two
   resolutions; the surge front Z = x/a against T = t·sqrt(2g/a), beside Martin & Moyce
   (1952) and Koshizuka & Oka (1996), with the RMS difference in Z over their points.
2. Water at rest: a 2D tank of static walls (implicit boxes, and particles) filled 0.3 m
   deep, settled for 2 s; the density
   and λ profiles against depth (they should be flat: the constraint holds ρ = ρ0 at every
   depth, unlike weakly compressible SPH, whose density grows with pressure), and the
   free-surface height against the filled height.
Writes results/validate.json and results/validate_front.png, results/validate_rest.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from provenance import provenance  # noqa: E402

import jpbf  # noqa: E402
from jpbf.physics import bodies, solver, walls  # noqa: E402
from jpbf.physics.neighbors import neighbor_indices  # noqa: E402
from jpbf.studies import sweep  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def dam_break(spacings, duration):
    grid = [("particles.spacing", spacings)]
    overrides = {"domain.max": [2.0, 0.6], "duration": duration, "output.save_every": 5}
    results = sweep.sweep("dam_break_2d", grid, overrides, "float32")
    mm, ko = (
        sweep.load_front_data("martin_moyce_a1125.csv"),
        sweep.load_front_data("koshizuka_oka_1996.csv"),
    )
    a, g, dt = 0.25, 9.81, 0.004
    out = {}
    for r in results:
        spacing = r.values["particles.spacing"]
        front = np.vstack([[0.0, a], r.front])
        T = front[:, 0] * dt * np.sqrt(2 * g / a)
        out[str(spacing)] = {
            "particles": r.particles,
            "T": T.tolist(),
            "Z": (front[:, 1] / a).tolist(),
            "rms_martin_moyce": sweep.front_error(r.front, dt, a, g, 0.0, mm, 2.0 - 2 * spacing),
            "rms_koshizuka_oka": sweep.front_error(r.front, dt, a, g, 0.0, ko, 2.0 - 2 * spacing),
            "density_error_mean": r.density_error_mean,
        }
    return out, mm, ko


def water_at_rest(spacing, depth, seconds, iterations=4, boundary="implicit"):
    t = 3 * spacing
    width = 0.3
    raw = {
        "dim": 2,
        "duration": seconds,
        "domain": {"min": [0.0, 0.0], "max": [width + 2 * t, depth + 0.15 + t]},
        "particles": {"spacing": spacing},
        "fluid": [{"min": [t, t], "max": [t + width, t + depth]}],
        "static": [
            {"min": [0.0, 0.0], "max": [width + 2 * t, t], "boundary": boundary},
            {"min": [0.0, t], "max": [t, depth + 0.15 + t], "boundary": boundary},
            {"min": [width + t, t], "max": [width + 2 * t, depth + 0.15 + t], "boundary": boundary},
        ],
        "solver": {"dt": 0.004, "iterations": iterations},
        "output": {"save_every": 50},
    }
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    sim = jpbf.Simulator(built.config)
    frames = list(sim.frames(built.params, built.state, int(round(seconds / 0.004)), 50))
    state = frames[-1].state
    state = jax.tree_util.tree_map(jnp.asarray, state)
    neighbors = sim.allocate(state)
    geometry = solver.pair_geometry(state.position, neighbor_indices(neighbors), built.config)
    # The boundaries' ghost lattice counts in ρ and λ as in the step: the walls', the bodies'.
    wall = walls.wall_fraction(state.position, built.config)
    if built.config.bodies:
        planes = bodies.frame_planes(built.params, state, built.config)
        wall = bodies.boundary_terms(state.position, planes, built.config, wall)
    rho = solver.density(geometry, state.mass, built.config)
    lam = solver.constraint_multiplier(
        geometry, rho, state.mass, state.dynamic, built.params, built.config, wall
    )
    rho = rho + built.params.rest_density * wall[0]
    fluid = np.asarray(state.dynamic)
    y = np.asarray(state.position)[fluid, 1] - t
    # The free surface: the mean height of the top layer (highest particle per column).
    x = np.asarray(state.position)[fluid, 0]
    columns = np.round((x - t) / spacing).astype(int)
    top = np.array([y[columns == c].max() for c in np.unique(columns)])
    surface = float(np.mean(top) + spacing / 2)  # a particle stands for a cell of its spacing
    bins = np.linspace(0, depth, 11)
    centres = 0.5 * (bins[1:] + bins[:-1])
    which = np.digitize(y, bins) - 1
    rho_f, lam_f = np.asarray(rho)[fluid] / float(built.params.rest_density), np.asarray(lam)[fluid]
    profile_rho = [
        float(np.mean(rho_f[which == b])) if np.any(which == b) else float("nan") for b in range(10)
    ]
    profile_lam = [
        float(np.mean(lam_f[which == b])) if np.any(which == b) else float("nan") for b in range(10)
    ]
    speed = np.linalg.norm(np.asarray(state.velocity)[fluid], axis=1)
    return {
        "spacing": spacing,
        "iterations": iterations,
        "boundary": boundary,
        "filled_depth": depth,
        "surface_height": surface,
        "surface_error_relative": surface / depth - 1,
        "depth_centres": centres.tolist(),
        "density_profile": profile_rho,
        "lambda_profile": profile_lam,
        "max_speed": float(speed.max()),
        "density_error_mean": frames[-1].density_error_mean,
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    spacings = [0.025] if args.quick else [0.025, 0.0125]
    RESULTS.mkdir(exist_ok=True)
    front, mm, ko = dam_break(spacings, 0.3 if args.quick else 0.45)
    # The column is 30 (15 with --quick) particles deep: a fixed iteration count resolves less
    # of the deep hydrostatic load, so the profile is measured at two counts.
    rests = [
        water_at_rest(0.02 if args.quick else 0.01, 0.3, 1.0 if args.quick else 2.0, it, kind)
        for kind in ("implicit", "particles")
        for it in (4, 16)
    ]
    rest = rests[0]
    report = {"provenance": provenance(), "dam_break": front, "water_at_rest": rests}
    (RESULTS / "validate.json").write_text(json.dumps(report, indent=1))
    for s, f in front.items():
        print(
            f"dam break spacing {s} ({f['particles']} particles): RMS Z against Martin & Moyce "
            f"{f['rms_martin_moyce']:.3f}, Koshizuka & Oka {f['rms_koshizuka_oka']:.3f}"
        )
    for rest in rests:
        print(
            f"water at rest, {rest['boundary']} walls, {rest['iterations']} iterations: surface "
            f"{rest['surface_height']:.4f} m for {rest['filled_depth']} m filled "
            f"({rest['surface_error_relative']:+.2%}); ρ/ρ0 bottom to top "
            + " ".join(f"{v:.4f}" for v in rest["density_profile"])
            + f"; max speed {rest['max_speed']:.2g} m/s"
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(mm[:, 0], mm[:, 1], "ko", label="Martin & Moyce (1952)")
    ax.plot(ko[:, 0], ko[:, 1], "k^", mfc="none", label="Koshizuka & Oka (1996)")
    for s, f in front.items():
        ax.plot(f["T"], f["Z"], "-", label=f"jpbf, spacing {s} m ({f['particles']} particles)")
    ax.set(
        xlabel="T = t·sqrt(2g/a)", ylabel="Z = z/a", title="2D dam break surge front", xlim=(0, 4)
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "validate_front.png", dpi=110)

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 4))
    for rest, colour in zip(rests, ("tab:blue", "tab:red", "tab:cyan", "tab:orange")):
        label = f"{rest['boundary']} walls, {rest['iterations']} iterations"
        left.plot(rest["density_profile"], rest["depth_centres"], "o-", color=colour, label=label)
        right.plot(rest["lambda_profile"], rest["depth_centres"], "o-", color=colour, label=label)
        for ax in (left, right):
            ax.axhline(rest["surface_height"], color=colour, ls="--", lw=0.8)
    left.axvline(1.0, color="k", lw=0.8)
    left.set(
        xlabel="ρ/ρ0",
        ylabel="height above the floor (m)",
        title="density against depth (dashed: surface)",
    )
    right.set(xlabel="λ", title="λ against depth")
    for ax in (left, right):
        ax.axhline(rests[0]["filled_depth"], color="k", ls=":", lw=0.8, label="filled height")
    left.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "validate_rest.png", dpi=110)
    print(f"wrote {RESULTS / 'validate.json'} and the plots")


if __name__ == "__main__":
    main()
