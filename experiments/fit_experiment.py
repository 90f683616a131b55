"""Fit the 2D dam break to Martin & Moyce's measured surge front (a real experiment).

    python experiments/fit_experiment.py [--keys solver.relaxation,physics.viscosity]

Martin & Moyce (1952), n² = 2, a = 1.125 in (jpbf/data/martin_moyce_a1125.csv, T = t·sqrt(2g/a),
Z = z/a) is written as a front observation for the built-in `dam_break_2d` (a = 0.25 m, so
t = T·sqrt(a/2g) and front = Z·a), the points before the far wall's kernel reach only. `jpbf
fit`'s default robust fit then fits the keys from the scene's values. Reported: the front's RMS
in Z against Martin & Moyce before and after, the fitted values with their standard errors
and checks, and the RMS against Koshizuka & Oka's curve, which was not fitted.
Writes results/fit_experiment_KEYS.json (the keys' names joined by _).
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
from jpbf.studies import sweep

RESULTS = Path(__file__).parent / "results"
A, G = 0.25, 9.81


def front_rms(scene, data, steps):
    """RMS in Z of the scene's front (the fluid's edge) against `data` [(T, Z)]."""
    built = jpbf.build(scene)
    sim = jpbf.simulator_for(built.config)
    spacing = built.config.spacing
    rows = []  # front_error puts the initial front (x = a at T = 0) first
    for frame in sim.frames(built.params, built.state, steps, 1):
        fluid = ~np.asarray(frame.state.static)
        rows.append((frame.step, observe.front_edge(frame.state.position[fluid, 0], spacing)))
    wall = built.config.domain_max[0] - built.config.kernel_radius
    return sweep.front_error(np.array(rows), float(built.params.dt), A, G, 0.0, data, wall)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keys", default="solver.relaxation,physics.viscosity")
    args = parser.parse_args()
    keys = args.keys.split(",")
    scene = jpbf.load("dam_break_2d")
    martin_moyce = sweep.load_front_data("martin_moyce_a1125.csv")
    koshizuka_oka = sweep.load_front_data("koshizuka_oka_1996.csv")
    config = jpbf.build(scene).config
    wall = (config.domain_max[0] - config.kernel_radius) / A  # the far wall's reach, in Z
    points = martin_moyce[martin_moyce[:, 1] < wall]
    time_s = points[:, 0] * np.sqrt(A / (2 * G))
    steps = int(np.ceil(time_s.max() / scene.data["solver"]["dt"])) + 1
    obs = observe.Observation(
        "front", np.concatenate([[0.0], time_s]), A * np.r_[1.0, points[:, 1]]
    )
    out = {"keys": keys, "points": int(len(points)), "steps": steps}
    before = {k: scene.data[k.split(".")[0]][k.split(".")[1]] for k in keys}
    out["before"] = {
        "values": before,
        "rms_martin_moyce": front_rms(scene, martin_moyce, steps),
        "rms_koshizuka_oka": front_rms(scene, koshizuka_oka, steps),
    }
    print("before:", out["before"], flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        path = observe.write(obs, Path(tmp) / "martin_moyce_front.csv")
        t0 = time.perf_counter()
        ident, described = identify.prepare(path, scene, keys)
        result = identify.identify(ident, report=lambda line: print(line, flush=True))
        seconds = time.perf_counter() - t0
    fitted = {k: float(np.ravel(v)[0]) for k, v in zip(keys, result.values.values())}
    scene_fitted = jpbf.load("dam_break_2d", fitted)
    out["after"] = {
        "values": fitted,
        "standard_errors": result.standard_errors,
        "rms_martin_moyce": front_rms(scene_fitted, martin_moyce, steps),
        "rms_koshizuka_oka": front_rms(scene_fitted, koshizuka_oka, steps),
        "success": result.success,
        "reason": result.reason,
        "fitted_steps": result.stages["fitted_steps"],
        "loss_rms_m": result.rms,
        "evaluations": result.evaluations,
        "seconds": seconds,
        "checks": result.checks,
    }
    print("after:", {k: v for k, v in out["after"].items() if k != "checks"})
    out["date"] = time.strftime("%Y-%m-%d")
    RESULTS.mkdir(exist_ok=True)
    name = "_".join(k.split(".")[1] for k in keys)
    out["provenance"] = provenance()
    (RESULTS / f"fit_experiment_{name}.json").write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
