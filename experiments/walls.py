"""The domain's walls as boundaries: what they fix, measured before (projection) and after
(boundary).

    python experiments/walls.py [--quick] [--only rest,floor,obstacle,front,cost,dt]

1. Water at rest held by the box alone (2D and 3D, shallow and deep, 4 and 8 iterations):
   the fluid's mean height against the filled column's, the number density of the layer
   touching a wall against the interior's, and the density error the run reports.
2. A static floor spanning a box: fluid found below the floor's top.
3. A static block standing on the domain floor in a 2D dam break: fluid under the block.
4. The 2D dam-break surge front against Martin & Moyce and Koshizuka & Oka.
5. The cost per step (10k-particle 3D dam break), both walls in one process, interleaved.
6. dt convergence at fixed duration: the front at t = 0.25 s and the rest height after 0.5 s,
   at dt from 0.008 s to 0.00025 s: boundary walls with s_corr and XSPH scaled with dt (now),
   projection walls with them applied per step (before).

Writes results/walls.json and docs/img/walls_*.png.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from provenance import provenance

import jpbf
from jpbf.inverse import observe
from jpbf.physics.state import REFERENCE_DT
from jpbf.studies import sweep

sys.path.insert(0, str(Path(__file__).parent))  # bench_step's scene, for the cost part

RESULTS = Path(__file__).parent / "results"
FIGURES = Path(__file__).parents[1] / "docs" / "img"  # shown on the docs page docs/walls.md
MODES = ("projection", "boundary")


def run_scene(raw, steps=None, save_every=None):
    """Frames of a raw scene dict (float32, the default pair and neighbour backends)."""
    built = jpbf.build(jpbf.validate(raw))
    sim = jpbf.simulator_for(built.config)
    total = steps or jpbf.validate(raw).steps
    return built, list(sim.frames(built.params, built.state, total, save_every or total))


def tank(dim, width, depth, spacing, iterations, walls, seconds, dt=0.005, overrides=()):
    """Water at rest in a box-only tank. Returns its rest figures."""
    lo = [0.0] * dim
    hi = [width, depth + 0.2] + ([0.2] if dim == 3 else [])
    raw = {
        "dim": dim,
        "duration": seconds,
        "domain": {"min": lo, "max": hi, "walls": walls},
        "particles": {"spacing": spacing},
        "fluid": [{"min": lo, "max": [width, depth] + ([0.2] if dim == 3 else [])}],
        "solver": {"dt": dt, "iterations": iterations},
        "output": {"save_every": 10**6},
    }
    for key, value in overrides:
        raw = jpbf.scene.apply_overrides(raw, {key: value})
    built, frames = run_scene(raw)
    x0 = np.asarray(built.state.position)
    x = frames[-1].state.position[~frames[-1].state.static]
    return {
        "dim": dim,
        "width": width,
        "depth": depth,
        "spacing": spacing,
        "iterations": iterations,
        "walls": walls,
        "particles": len(x),
        "seconds": seconds,
        "dt": dt,
        "mean_height": float(np.mean(x[:, 1])),
        "filled_mean_height": float(np.mean(x0[:, 1])),
        "height_change": float(np.mean(x[:, 1]) / np.mean(x0[:, 1]) - 1),
        "surface_height": surface_height(x, spacing),
        "filled_depth": depth,
        "surface_change": surface_height(x, spacing) / depth - 1,
        "wall_layer_ratio": wall_layer_ratio(x, spacing, width),
        "density_error_mean": frames[-1].density_error_mean,
        "density_error_max": frames[-1].density_error_max,
        "max_speed": float(np.max(np.linalg.norm(frames[-1].state.velocity, axis=1))),
        "mean_speed": float(np.mean(np.linalg.norm(frames[-1].state.velocity, axis=1))),
        "number_density": frames[-1].number_density,
        **implied_by_compression(x0, frames[-1], spacing, depth),
    }


def implied_by_compression(x0, frame, spacing, depth):
    """The height changes that the reported compression accounts for. Each fluid particle
    stands for a cell of its column; in a box the columns cannot widen, so a particle
    compressed by c = max(ρ/ρ0 − 1, 0) (what the density error counts) takes s/(1 + c) of
    its column's height. Stacking each column's cells bottom up, in the order the particles
    now lie, gives the mean particle height and the free surface that the compression
    implies; what the run lost beyond them, the reported compression does not explain."""
    fluid = ~frame.state.static
    x, rho = frame.state.position[fluid], frame.density[fluid]
    rest = 1000.0
    compression = np.maximum(rho / rest - 1.0, 0.0)
    keys = np.round(x0[:, 0] / spacing - 0.5).astype(int)
    if x0.shape[1] == 3:
        keys = keys * 100003 + np.round(x0[:, 2] / spacing - 0.5).astype(int)
    heights, tops = np.empty(len(x)), []
    for key in np.unique(keys):
        members = np.flatnonzero(keys == key)
        members = members[np.argsort(x[members, 1])]
        cell = spacing / (1.0 + compression[members])
        heights[members] = np.cumsum(cell) - cell / 2
        tops.append(cell.sum())
    return {
        "implied_height_change": float(np.mean(heights) / np.mean(x0[:, 1]) - 1),
        "implied_surface_change": float(np.mean(tops) / depth - 1),
    }


def wall_layer_ratio(x, spacing, width):
    """Particles per unit width in the slabs one spacing thick touching the x = 0 and
    x = width walls, over the same in the middle 40 % of the tank (both in the lower half of
    the fluid, away from the surface)."""
    below = x[:, 1] < np.mean(x[:, 1])
    count = lambda a, b: np.count_nonzero(below & (x[:, 0] >= a) & (x[:, 0] < b))  # noqa: E731
    # Each wall's slab reaches past its plane, where projection walls put fluid.
    wall = (count(-spacing, spacing) + count(width - spacing, width + spacing)) / 2 / spacing
    middle = count(0.3 * width, 0.7 * width) / (0.4 * width)
    return float(wall / middle) if middle else float("nan")


def surface_height(x, spacing):
    """The free surface: the mean over columns of the highest particle, plus half a spacing
    (a particle stands for a cell of its spacing)."""
    columns = np.round(x[:, 0] / spacing - 0.5).astype(int)
    if x.shape[1] == 3:
        columns = columns * 100003 + np.round(x[:, 2] / spacing - 0.5).astype(int)
    tops = [x[columns == c, 1].max() for c in np.unique(columns)]
    return float(np.mean(tops) + spacing / 2)


def leak_series(raw, steps_per_frame=5):
    """Leaks (`diagnostics.LeakMap`) in every frame of a raw scene, and the fluid count."""
    from jpbf.physics import diagnostics

    built, frames = run_scene(raw, save_every=steps_per_frame)
    leak_map = diagnostics.LeakMap.build(built.state.position, built.state.static, built.config)
    leaks = [leak_map.count(f.state.position) for f in frames]
    return built, frames, leaks


def static_floor(walls, seconds=0.5, dt=0.005, iterations=8):
    """A 3-layer static floor spanning a 3D box 0.1 m above the domain floor, water 0.3 m
    deep on it: fluid found below the floor's top."""
    spacing = 0.02
    raw = {
        "dim": 3,
        "duration": seconds,
        "domain": {"min": [0.0, 0.0, 0.0], "max": [0.4, 0.6, 0.2], "walls": walls},
        "particles": {"spacing": spacing},
        # A shell of static particles: what the domain's walls are measured against here
        # (implicit bodies: experiments/boundaries.py).
        "static": [
            {
                "min": [0.0, 0.1, 0.0],
                "max": [0.4, 0.16, 0.2],
                "name": "floor",
                "boundary": "particles",
            }
        ],
        "fluid": [{"min": [0.0, 0.16, 0.0], "max": [0.4, 0.46, 0.2]}],
        "solver": {"dt": dt, "iterations": iterations},
    }
    built, frames, leaks = leak_series(raw)
    fluid = ~np.asarray(built.state.static)
    below = [int(np.count_nonzero(f.state.position[fluid, 1] < 0.16 - spacing / 2)) for f in frames]
    return {
        "walls": walls,
        "fluid_particles": int(fluid.sum()),
        "seconds": seconds,
        "below_floor_max": max(below),
        "below_floor_final": below[-1],
        "leak_count_max": max(leaks),
        "lowest_fluid_y": float(frames[-1].state.position[fluid, 1].min()),
    }


def obstacle_on_floor(walls, dt=0.004, substeps=1, seconds=1.0):
    """The 2D dam break with a static block 0.1 m square standing on the domain floor 0.25 m
    in front of the column: fluid found inside the block (slid under it)."""
    raw = jpbf.scene.parse(jpbf.scene.builtin_text("dam_break_2d"))
    raw.update(duration=seconds)
    raw["domain"]["walls"] = walls
    raw["static"] = [  # static particles, as above
        {"min": [0.5, 0.0], "max": [0.6, 0.1], "name": "block", "boundary": "particles"}
    ]
    raw["solver"].update(dt=dt, substeps=substeps)
    built, frames, leaks = leak_series(raw)
    fluid = ~np.asarray(built.state.static)
    inside = [
        int(
            np.count_nonzero(
                (f.state.position[fluid, 0] > 0.5)
                & (f.state.position[fluid, 0] < 0.6)
                & (f.state.position[fluid, 1] < 0.1 - 0.005)
            )
        )
        for f in frames
    ]
    return {
        "walls": walls,
        "dt": dt,
        "substeps": substeps,
        "fluid_particles": int(fluid.sum()),
        "inside_block_max": max(inside),
        "leak_count_max": max(leaks),
    }


def dam_front(walls, dt=0.004, duration=0.45, spacing=0.01, per_step=False, save_every=None):
    """The 2D dam-break column (a = 0.25 m) in a 2 m tank: front x (the fluid's edge) after
    each frame, and its RMS against both experiments. `per_step` gives s_corr and XSPH the
    strength per step they had before they were scaled with dt (the old behaviour)."""
    raw = jpbf.scene.parse(jpbf.scene.builtin_text("dam_break_2d"))
    raw.update(duration=duration)
    raw["domain"].update(max=[2.0, 0.6], walls=walls)
    raw["particles"]["spacing"] = spacing
    raw["solver"]["dt"] = dt
    if per_step:
        scene = jpbf.validate(raw)
        raw["physics"]["scorr_k"] = scene.data["physics"]["scorr_k"] * (REFERENCE_DT / dt) ** 2
        raw["physics"]["viscosity"] = scene.data["physics"]["viscosity"] * (REFERENCE_DT / dt)
    every = save_every or max(1, int(round(0.01 / dt)))
    built, frames = run_scene(raw, save_every=every)
    fluid = ~np.asarray(built.state.static)
    front = np.array(
        [[f.step, observe.front_edge(f.state.position[fluid, 0], spacing)] for f in frames]
    )
    a, g = 0.25, 9.81
    mm, ko = (
        sweep.load_front_data("martin_moyce_a1125.csv"),
        sweep.load_front_data("koshizuka_oka_1996.csv"),
    )
    x_end = 2.0 - 2 * spacing
    return {
        "walls": walls,
        "dt": dt,
        "per_step": per_step,
        "particles": int(fluid.sum()),
        "T": (front[:, 0] * dt * np.sqrt(2 * g / a)).tolist(),
        "Z": (front[:, 1] / a).tolist(),
        "rms_martin_moyce": sweep.front_error(front, dt, a, g, 0.0, mm, x_end),
        "rms_koshizuka_oka": sweep.front_error(front, dt, a, g, 0.0, ko, x_end),
        "density_error_mean": float(np.mean([f.density_error_mean for f in frames])),
    }


def dt_convergence(dts, quick=False):
    """Front at t = 0.25 s (2D dam break) and mean height after 0.5 s at rest (2D tank 0.5 m
    wide, 0.3 m deep), at each dt: before (projection walls, s_corr and XSPH per step) and
    now (boundary walls, scaled with dt)."""
    rows = []
    for label, walls, per_step in (("before", "projection", True), ("now", "boundary", False)):
        for dt in dts:
            steps = int(round(0.25 / dt))
            front = dam_front(
                walls,
                dt,
                duration=steps * dt,
                spacing=0.02 if quick else 0.01,
                per_step=per_step,
                save_every=steps,
            )
            overrides = ()
            if per_step:
                overrides = (
                    ("physics.scorr_k", 0.01 * (REFERENCE_DT / dt) ** 2),
                    ("physics.viscosity", 0.01 * (REFERENCE_DT / dt)),
                )
            rest = tank(
                2, 0.5, 0.3, 0.02 if quick else 0.01, 4, walls, 0.5, dt=dt, overrides=overrides
            )
            rows.append(
                {
                    "label": label,
                    "dt": dt,
                    "front_x": front["Z"][-1] * 0.25,
                    "rest_height_change": rest["height_change"],
                    "rest_max_speed": rest["max_speed"],
                    "rest_mean_speed": rest["mean_speed"],
                }
            )
            print(
                f"dt {dt:<8} {label:6s}: front x at 0.25 s {rows[-1]['front_x']:.4f} m, "
                "rest height "
                f"{rest['height_change']:+.2%}, rest speed mean {rest['mean_speed']:.3f} max "
                f"{rest['max_speed']:.3f} m/s",
                flush=True,
            )
    return rows


def step_cost(spacing=0.05, steps=20, repeats=5, settle=50):
    """ms per step of the 10k-particle 3D dam break (bench_step's scene) for both walls, timed
    interleaved in one process on the same settled state (the compiled chunk `jpbf run` uses)."""
    import jax
    from bench_step import tank_scene

    sims, params = {}, None
    for walls in MODES:
        scene = tank_scene(spacing).with_overrides({"domain.walls": walls})
        built = jpbf.build(scene)
        sims[walls] = jpbf.Simulator(built.config)
        params, state = built.params, built.state
    sim = sims["boundary"]
    state = list(sim.frames(params, state, settle, settle))[-1].state
    state = jax.tree_util.tree_map(jax.numpy.asarray, state)
    lists = {w: s.allocate(state, capacity=64) for w, s in sims.items()}
    first = jax.numpy.asarray(0, jax.numpy.int32)
    best = {w: float("inf") for w in MODES}
    for walls, s in sims.items():  # compile and warm up
        jax.block_until_ready(s._chunk(params, state, lists[walls], first, steps=steps))
    for _ in range(repeats):
        for walls, s in sims.items():
            start = time.perf_counter()
            jax.block_until_ready(s._chunk(params, state, lists[walls], first, steps=steps))
            best[walls] = min(best[walls], (time.perf_counter() - start) / steps * 1e3)
    return {
        "particles": int(state.position.shape[0]),
        "steps": steps,
        "repeats": repeats,
        "ms_per_step": best,
        "ratio": best["boundary"] / best["projection"],
    }


def machine():
    return {
        "provenance": provenance(),
        "date": time.strftime("%Y-%m-%d"),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "jax": __import__("jax").__version__,
        "command": "python experiments/walls.py " + " ".join(sys.argv[1:]),
    }


def caption(report, parts):
    """The command, date and machine of the run that measured `parts` (a partial run's
    own, `report["runs"]`, where one reran them)."""
    runs = report.get("runs", {})
    own = [runs[p] for p in parts if p in runs]
    m = own[0] if own else report["machine"]
    command = m["command"] if own else "python experiments/walls.py"
    return f"{command}, {m['date']}, {m['cores']}-core {m['cpu']} CPU, jax {m['jax']}"


def plot(report):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if "rest" in report:
        rows = report["rest"]
        fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4))
        labels = sorted({(r["dim"], r["depth"], r["iterations"]) for r in rows})
        xs = np.arange(len(labels))
        for k, (walls, colour) in enumerate(zip(MODES, ("tab:red", "tab:blue"))):
            pick = {(r["dim"], r["depth"], r["iterations"]): r for r in rows if r["walls"] == walls}
            left.bar(
                xs + (k - 0.5) * 0.4,
                [100 * pick[lab]["height_change"] for lab in labels],
                0.4,
                color=colour,
                label=walls,
            )
            right.bar(
                xs + (k - 0.5) * 0.4,
                [pick[lab]["wall_layer_ratio"] for lab in labels],
                0.4,
                color=colour,
                label=walls,
            )
        names = [f"{d}D {depth} m\n{it} it" for d, depth, it in labels]
        left.set(ylabel="mean height change (%)", title="water at rest in a box, after 2 s")
        right.set(ylabel="wall layer / interior number density", title="packing onto the walls")
        right.axhline(1.0, color="k", lw=0.8)
        for ax in (left, right):
            ax.set_xticks(xs, names, fontsize=7)
            ax.legend(fontsize=8)
        fig.suptitle(caption(report, ("rest",)), fontsize=8)
        fig.tight_layout()
        fig.savefig(FIGURES / "walls_rest.png", dpi=110)
    if "front" in report or "dt_convergence" in report:
        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
        if "front" in report:
            mm = sweep.load_front_data("martin_moyce_a1125.csv")
            ko = sweep.load_front_data("koshizuka_oka_1996.csv")
            left.plot(mm[:, 0], mm[:, 1], "ko", label="Martin & Moyce (1952)")
            left.plot(ko[:, 0], ko[:, 1], "k^", mfc="none", label="Koshizuka & Oka (1996)")
            for r, colour in zip(report["front"], ("tab:red", "tab:blue")):
                left.plot(
                    r["T"],
                    r["Z"],
                    "-",
                    color=colour,
                    label=f"{r['walls']} walls (RMS {r['rms_martin_moyce']:.3f} / "
                    f"{r['rms_koshizuka_oka']:.3f})",
                )
            left.set(
                xlabel="T = t·sqrt(2g/a)",
                ylabel="Z = z/a",
                xlim=(0, 4),
                title="2D dam-break surge front",
            )
            left.legend(fontsize=7)
        if "dt_convergence" in report:
            for label, colour in (("before", "tab:red"), ("now", "tab:blue")):
                rows = [r for r in report["dt_convergence"] if r["label"] == label]
                right.semilogx(
                    [r["dt"] for r in rows],
                    [r["front_x"] for r in rows],
                    "o-",
                    color=colour,
                    label=f"{label}: front x at 0.25 s (m)",
                )
                right.semilogx(
                    [r["dt"] for r in rows],
                    [1 + r["rest_height_change"] for r in rows],
                    "s--",
                    color=colour,
                    label=f"{label}: rest height / filled",
                )
            dts = sorted({r["dt"] for r in report["dt_convergence"]})
            right.set_xticks(dts, [f"{dt:g}" for dt in dts], fontsize=7)
            right.minorticks_off()
            right.set(xlabel="dt (s)", title="refining dt at a fixed duration")
            right.legend(fontsize=7)
        fig.suptitle(caption(report, ("front", "dt")), fontsize=8)
        fig.tight_layout()
        fig.savefig(FIGURES / "walls_front_dt.png", dpi=110)


ALL_PARTS = ("rest", "floor", "obstacle", "front", "cost", "dt")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", default=",".join(ALL_PARTS))
    parser.add_argument("--plot-only", action="store_true", help="plot results/walls.json again")
    args = parser.parse_args()
    if args.plot_only:
        plot(json.loads((RESULTS / "walls.json").read_text()))
        return
    parts = set(args.only.split(","))
    RESULTS.mkdir(exist_ok=True)
    stored = RESULTS / "walls.json"
    # A partial run (--only) updates its parts of the stored report.
    report = json.loads(stored.read_text()) if stored.exists() and not args.quick else {}
    if "rest" in parts:
        report["rest"] = []
        cases = [(2, 0.5, 0.3, 0.01), (2, 0.5, 0.1, 0.01), (3, 0.4, 0.3, 0.02), (3, 0.4, 0.1, 0.02)]
        for dim, width, depth, spacing in cases[: 1 if args.quick else None]:
            for iterations in (4, 8):
                for walls in MODES:
                    r = tank(
                        dim, width, depth, spacing, iterations, walls, 0.5 if args.quick else 2.0
                    )
                    report["rest"].append(r)
                    print(
                        f"rest {dim}D depth {depth} it {iterations} {walls:10s}: height "
                        f"{r['height_change']:+.2%} (implied {r['implied_height_change']:+.2%}), "
                        f"surface {r['surface_change']:+.2%} "
                        f"(implied {r['implied_surface_change']:+.2%}), "
                        f"wall layer ×{r['wall_layer_ratio']:.3f}, "
                        f"density error {r['density_error_mean']:.3%} "
                        f"(max {r['density_error_max']:.2%})",
                        flush=True,
                    )
    if "floor" in parts:
        report["static_floor"] = [static_floor(w, 0.25 if args.quick else 1.0) for w in MODES]
        for r in report["static_floor"]:
            print(
                f"static floor {r['walls']:10s}: {r['below_floor_max']} of {r['fluid_particles']} "
                f"fluid below the floor's top (leak count {r['leak_count_max']})",
                flush=True,
            )
    if "obstacle" in parts:
        report["obstacle"] = [obstacle_on_floor(w, dt) for w in MODES for dt in (0.004, 0.002)]
        report["obstacle"] += [obstacle_on_floor(w, 0.004, substeps=2) for w in MODES]
        for r in report["obstacle"]:
            print(
                f"obstacle on the floor {r['walls']:10s} dt {r['dt']} substeps {r['substeps']}: "
                f"{r['inside_block_max']} of "
                f"{r['fluid_particles']} fluid inside the block (leak count {r['leak_count_max']})",
                flush=True,
            )
    if "front" in parts:
        report["front"] = [dam_front(w, spacing=0.02 if args.quick else 0.01) for w in MODES]
        for r in report["front"]:
            print(
                f"front {r['walls']:10s}: RMS Z against Martin & Moyce "
                f"{r['rms_martin_moyce']:.3f}, "
                f"Koshizuka & Oka {r['rms_koshizuka_oka']:.3f}",
                flush=True,
            )
    if "dt" in parts:
        dts = (
            [0.008, 0.004, 0.002, 0.001]
            if args.quick
            else [0.008, 0.004, 0.002, 0.001, 0.0005, 0.00025]
        )
        report["dt_convergence"] = dt_convergence(dts, args.quick)
    if "cost" in parts:
        report["cost"] = step_cost(repeats=2 if args.quick else 5)
        c = report["cost"]
        print(
            f"cost per step at {c['particles']} particles: projection "
            f"{c['ms_per_step']['projection']:.1f} ms, "
            f"boundary {c['ms_per_step']['boundary']:.1f} ms (×{c['ratio']:.3f})",
            flush=True,
        )
    # Each part keeps the command and date that measured it; `machine` is the last full run's.
    for part in parts:
        report.setdefault("runs", {})[part] = machine()
    if parts == set(ALL_PARTS) or "machine" not in report:
        report["machine"] = machine()
    (RESULTS / "walls.json").write_text(json.dumps(report, indent=1))
    plot(report)


if __name__ == "__main__":
    main()
