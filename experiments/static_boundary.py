"""How static particles' masses should be set: fluid at rest on a static floor.

A 2D tank (static floor and side walls, `layers` particles thick) holds water 0.3 m deep.
After settling we measure, for each way of setting static masses:
  gap      – distance from the top static layer to the lowest fluid layer, in spacings
             (1.0 is the lattice continued: neither sinking nor floating);
  wall ρ   – mean ρ/ρ0 of fluid within one kernel radius of a static particle (a density
             hole at the wall shows as < 1);
  bulk ρ   – mean ρ/ρ0 of the other fluid particles;
  leaked   – fluid particles found below the floor's top or beyond the walls;
  v max    – the largest fluid speed at the end (water at rest should be still);
  seed     – the largest compression of the seeded lattice, before any step;
  kick     – the largest fluid speed after the first step at dt 0.004, 0.001 and 0.00025 s: a
             seed that is not at rest is corrected by a distance, a velocity Δx/dt.

    python experiments/static_boundary.py   # prints a table, writes results/static_boundary.json
"""

import json
import sys
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf

S = 0.01


KICK_DT = (0.004, 0.001, 0.00025)


def tank_scene(
    layers: int, static_mass: str, seconds: float, constraint: str, dt: float = 0.004
) -> dict:
    t = layers * S
    return {
        "dim": 2,
        "duration": seconds,
        "domain": {"min": [0.0, 0.0], "max": [0.3 + 2 * t, 0.5]},
        "particles": {"spacing": S, "static_mass": static_mass},
        "fluid": [{"min": [t, t], "max": [t + 0.3, t + 0.3]}],
        "static": [  # particle shells: their masses are what this measures
            {"min": lo, "max": hi, "boundary": "particles"}
            for lo, hi in (
                ([0.0, 0.0], [0.3 + 2 * t, t]),
                ([0.0, t], [t, 0.5]),
                ([0.3 + t, t], [0.3 + 2 * t, 0.5]),
            )
        ],
        "solver": {"dt": dt, "iterations": 4, "constraint": constraint},
        "output": {"save_every": 25},
    }


def first_step(layers: int, static_mass: str, constraint: str) -> tuple[float, list[float]]:
    """The seed's largest compression, and the largest speed after one step at each dt."""
    kicks = []
    for dt in KICK_DT:
        built = jpbf.build(jpbf.validate(tank_scene(layers, static_mass, 1.0, constraint, dt)))
        sim = jpbf.Simulator(built.config)
        neighbors = sim.allocate(built.state)
        if dt == KICK_DT[0]:
            seed = sim.frame_of(built.params, built.state, neighbors, 0)
        state, _ = sim.step(built.params, built.state, neighbors)
        fluid = ~np.asarray(state.static)
        kicks.append(float(np.linalg.norm(np.asarray(state.velocity)[fluid], axis=1).max()))
    return seed.density_error_max, kicks


def tank(
    layers: int, static_mass: str, seconds: float = 1.5, constraint: str = "unilateral"
) -> dict:
    t = layers * S
    scene = tank_scene(layers, static_mass, seconds, constraint)
    built = jpbf.build(jpbf.validate(scene))
    sim = jpbf.Simulator(built.config)
    frames = list(sim.frames(built.params, built.state, jpbf.validate(scene).steps, 25))
    last = frames[-1]
    x, v, rho = last.state.position, last.state.velocity, last.density / 1000.0
    static = last.state.static
    fluid = ~static
    from scipy.spatial import cKDTree

    near = cKDTree(x[static]).query(x[fluid])[0] < built.config.kernel_radius
    lowest = np.sort(x[fluid][:, 1])[: int(0.3 / S)].mean()
    top_static = t - S / 2
    leaked = np.sum(
        (x[fluid][:, 1] < t - 0.25 * S)
        | (x[fluid][:, 0] < t - 0.25 * S)
        | (x[fluid][:, 0] > 0.3 + t + 0.25 * S)
    )
    seed, kicks = first_step(layers, static_mass, constraint)
    return {
        "layers": layers,
        "static_mass": static_mass,
        "constraint": constraint,
        "seed_compression_max": seed,
        "first_step_speed": dict(zip(map(str, KICK_DT), kicks)),
        "gap_spacings": float((lowest - top_static) / S),
        "wall_density": float(rho[fluid][near].mean()),
        "bulk_density": float(rho[fluid][~near].mean()),
        "leaked": int(leaked),
        "v_max": float(np.linalg.norm(v[fluid], axis=1).max()),
        "error_mean_last": last.density_error_mean,
        "error_max_last": last.density_error_max,
    }


def main():
    rows = [
        tank(layers, mode, constraint=c)
        for c in ("unilateral", "bilateral")
        for layers in (1, 3)
        for mode in ("lattice", "akinci")
    ]
    print(
        f"{'constraint':>10} {'layers':>6} {'mass':>8} {'gap/s':>7} {'wall ρ':>7} {'bulk ρ':>7} "
        f"{'leaked':>6} "
        f"{'v max':>7} {'seed':>6}  kick at dt {' / '.join(map(str, KICK_DT))}"
    )
    for r in rows:
        kicks = " / ".join(f"{v:.3f}" for v in r["first_step_speed"].values())
        print(
            f"{r['constraint']:>10} {r['layers']:6d} {r['static_mass']:>8} "
            f"{r['gap_spacings']:7.3f} {r['wall_density']:7.3f} {r['bulk_density']:7.3f} "
            f"{r['leaked']:6d} {r['v_max']:7.3f} "
            f"{100 * r['seed_compression_max']:5.1f}%  {kicks}"
        )
    out = Path(__file__).parent / "results" / "static_boundary.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"provenance": provenance(), "rows": rows}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
