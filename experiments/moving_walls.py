"""How fast a moving wall may travel before fluid tunnels through it, at 1 and 2 layers, and
what `solver.substeps` buys.

    python experiments/moving_walls.py [--speeds 0.1 0.2 0.3 0.5 0.75 1.0] [--substeps 1 2 4]
                                       [--boundaries implicit particles]

2D, spacing 1 cm, dt 5 ms, 4 iterations: a static plate (1 or 2 lattice layers thick,
from the floor to the ceiling, so that no splash goes over it; an implicit body or a
particle shell) stands at the left of a pool 0.15 m deep and is driven right at a constant
speed v from the start (a motion with two keys) for 0.4 m of travel
(v = 0: 1 s at rest, what the pressure alone pushes through). Fluid is
only ahead of it, so every fluid particle found behind the plate (left of its back face)
came through it. v is given as the plate's travel per step in spacings, v·dt/s; each row
is one run, also beyond the speed a scene accepts (`scene.build.MAX_WALL_STEP` for particle
shells, `MAX_BODY_STEP` for implicit bodies, set from these rows). Writes
results/moving_walls.json and results/moving_walls.md.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import platform
import time
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf

# The module (jpbf.scene.build is also the name of its function).
build_module = importlib.import_module("jpbf.scene.build")

RESULTS = Path(__file__).parent / "results"
SPACING, DT, DEPTH, TRAVEL, X0, HEIGHT = 0.01, 0.005, 0.15, 0.4, 0.05, 0.6


def plate_scene(step_spacings: float, layers: int, substeps: int, boundary: str):
    speed = step_spacings * SPACING / DT
    duration = TRAVEL / speed if speed > 0 else 1.0  # at rest: the pressure's own leaks
    x0 = X0
    raw = {
        "dim": 2,
        "steps": int(round(duration / DT)),
        "domain": {"min": [0.0, 0.0], "max": [1.0, HEIGHT], "walls": "boundary"},
        "particles": {"spacing": SPACING},
        "fluid": [{"min": [x0 + layers * SPACING, 0.0], "max": [1.0, DEPTH]}],
        "static": [
            {
                "name": "plate",
                "min": [x0, 0.0],
                "max": [x0 + layers * SPACING, HEIGHT],  # to the ceiling: no splash goes over
                "boundary": boundary,
            }
        ],
        "motion": [
            {
                "group": "plate",
                "keys": [
                    {"t": 0.0},
                    {"t": duration, "translation": [speed * duration, 0.0]},
                ],
            }
        ],
        "solver": {"dt": DT, "iterations": 4, "substeps": substeps},
        "output": {"save_every": 10},
    }
    return jpbf.validate(raw)


def tunnelled(step_spacings: float, layers: int, substeps: int, boundary: str) -> dict:
    scene = plate_scene(step_spacings, layers, substeps, boundary)
    refused = None
    try:
        jpbf.build(scene)
    except jpbf.scene.SceneError as err:
        refused = str(err)
    # Measured beyond the scene's speed limit too: the limit is set from these rows.
    limits = build_module.MAX_WALL_STEP, build_module.MAX_BODY_STEP
    build_module.MAX_WALL_STEP = build_module.MAX_BODY_STEP = float("inf")
    try:
        built = jpbf.build(scene)
    finally:
        build_module.MAX_WALL_STEP, build_module.MAX_BODY_STEP = limits
    plate = built.groups.get("plate")
    fluid = ~np.asarray(built.state.static)
    speed = step_spacings * SPACING / DT
    start, end = scene.data["motion"][0]["keys"][0]["t"], scene.data["motion"][0]["keys"][1]["t"]
    sim = jpbf.simulator_for(built.config)
    most, t0 = 0, time.perf_counter()
    for frame in sim.frames(built.params, built.state, scene.steps, 10):
        x = frame.state.position
        if boundary == "particles":
            back = x[plate, 0].min()
        else:  # the body's own back face, where its motion has taken it
            back = X0 + speed * (min(max(frame.time, start), end) - start)
        most = max(most, int(np.count_nonzero(x[fluid, 0] < back)))
    return {
        "refused_by_scene_check": refused is not None,
        "tunnelled_max": most,
        "tunnelled_end": int(np.count_nonzero(x[fluid, 0] < back)),
        "fluid": int(fluid.sum()),
        "density_error_mean_end": frame.density_error_mean,
        "seconds": time.perf_counter() - t0,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--speeds", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 4.0]
    )
    parser.add_argument("--layers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--substeps", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument(
        "--boundaries",
        nargs="+",
        choices=("implicit", "particles"),
        default=["implicit", "particles"],
    )
    args = parser.parse_args()
    rows = []
    for boundary, layers, substeps, speed in itertools.product(
        args.boundaries, args.layers, args.substeps, args.speeds
    ):
        result = tunnelled(speed, layers, substeps, boundary)
        row = {
            "boundary": boundary,
            "layers": layers,
            "substeps": substeps,
            "step_spacings": speed,
            "speed_m_s": speed * SPACING / DT,
            **result,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    report = {
        "command": "python experiments/moving_walls.py",
        "date": time.strftime("%Y-%m-%d"),
        "provenance": provenance(),
        "machine": platform.machine(),
        "rows": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "moving_walls.json").write_text(json.dumps(report, indent=1))
    lines = [
        "| plate | layers | substeps | travel per step, spacings | speed, m/s "
        "| fluid through the plate (most, end) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        through = f"{r['tunnelled_max']}, {r['tunnelled_end']}"
        if r["refused_by_scene_check"]:
            through += " (a scene refuses it)"
        lines.append(
            f"| {r['boundary']} | {r['layers']} | {r['substeps']} | {r['step_spacings']:g} | "
            f"{r['speed_m_s']:.2f} | {through} |"
        )
    (RESULTS / "moving_walls.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
