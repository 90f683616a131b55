"""Boundary friction (`physics.friction`, ν_b in m²/s) fitted to the 2D dam break's surge front.

    python experiments/friction.py [--quick] [--law viscous|drag|bulk|refine]

The friction is a boundary viscosity (`bodies.friction_change`): each wall takes
Δv_i = −min(1, ν_b dt/h² φ_b(d_i)) (v_i − v_b)_t, h the kernel radius (2 spacings) and φ_b the
wall's rest-lattice fraction at the particle (0.49 at contact, 0.21 half a spacing out, 0 from
1.5 spacings). The cap is per particle: a particle takes the whole of its tangential velocity
where ν_b dt/h² φ_b ≥ 1, so that no value of ν_b makes the whole layer alike (the rows record
ν_b dt/h² and the φ_b above which a particle is capped).

The `dam_break_2d` column (a = 0.25 m, 2a high) in a 2.5 m tank (at 2 m the finer fronts reach
the wall before Martin & Moyce's last point), at four resolutions with dt in proportion to the
spacing (0.004 s at 0.025 m: dt/h² = 1.6, 3.2, 6.4, 12.8 s/m² coarse to fine), over a scan of
ν_b (0, 0.01 … 1 m²/s, then halfway values either side of each best): the front Z = x/a
against T = t·sqrt(2g/a) beside Martin & Moyce (1952, a = 1.125 in) and Koshizuka & Oka
(1996), with the mean |ΔZ| and RMS over each series' points. Two fits, both against Martin &
Moyce's mean |ΔZ|: (a) at the finest resolution, (b) summed over the resolutions; each is
read against Koshizuka & Oka (held out) per resolution. Friction 0 and the fitted values are
rerun in a batch of their own (the front can move with the batch's rounding: the repeat
measures that noise), the fitted values again at ±1 % (how far the front moves for a change
the fit cannot resolve), and at validate.py's fixed dt = 0.004 s. Writes results/friction.json
and results/friction_front.png (--quick: results/friction_quick.*, two resolutions, two
values).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from provenance import provenance

from jpbf import scene as scene_mod
from jpbf.physics import bodies
from jpbf.studies import sweep

RESULTS = Path(__file__).parent / "results"
A, G, TANK = 0.25, 9.81, 2.5  # column width (m), gravity (m/s²), tank length (m)
COARSE, COARSE_DT = 0.025, 0.004  # dt ∝ spacing from here: a fixed Courant number
FRAME = 0.008  # s between the front's samples
SERIES = {
    "martin_moyce": sweep.load_front_data("martin_moyce_a1125.csv"),
    "koshizuka_oka": sweep.load_front_data("koshizuka_oka_1996.csv"),
}


def dt_for(spacing: float) -> float:
    return COARSE_DT * spacing / COARSE


def wall_layer(spacing: float) -> dict:
    """The kernel radius and the wall's φ_b at contact and half a spacing out, from the
    built scene (`bodies.planar_fraction`)."""
    built = scene_mod.build(scene_mod.load("dam_break_2d", {"particles.spacing": spacing}))
    config = built.config
    d = np.asarray([0.0, 0.5 * spacing], np.float32)
    phi, _ = bodies.planar_fraction(d, config)
    return {
        "kernel_radius": float(config.kernel_radius),
        "phi_contact": float(phi[0]),
        "phi_half_spacing": float(phi[1]),
    }


def errors(T: np.ndarray, Z: np.ndarray, free: np.ndarray, data: np.ndarray) -> dict:
    """Mean |ΔZ|, RMS and mean ΔZ (signed: > 0 ahead of the experiment) of the simulated
    front (interpolated at the experiment's T) against one series, over its points in the
    simulated range before the front reaches the far wall (`free`: as `sweep.front_error`,
    whose RMS this repeats)."""
    last = int(np.argmin(free)) if not free.all() else len(free)
    T, Z = T[:last], Z[:last]
    inside = (data[:, 0] >= T.min()) & (data[:, 0] <= T.max())
    if last < 2 or inside.sum() < 2:
        nan = float("nan")
        return {
            "mean_abs": nan,
            "rms": nan,
            "mean": nan,
            "points": int(inside.sum()),
            "of": len(data),
        }
    dZ = np.interp(data[inside, 0], T, Z) - data[inside, 1]
    return {
        "mean_abs": float(np.mean(np.abs(dZ))),
        "rms": float(np.sqrt(np.mean(dZ**2))),
        "mean": float(np.mean(dZ)),
        "points": int(inside.sum()),
        "of": len(data),
    }


def scan(
    spacing: float,
    frictions: list[float],
    duration: float,
    dt: float,
    law: str = "viscous",
    extra: dict | None = None,
) -> list[dict]:
    """One sweep over the friction at one resolution: a row per value (`extra`: more scene
    overrides, recorded in each row)."""
    save_every = max(1, int(round(FRAME / dt)))
    overrides = {
        "particles.spacing": spacing,
        "solver.dt": dt,
        "domain.max": [TANK, 0.6],
        "duration": duration,
        "output.save_every": save_every,
        "physics.friction_law": law,
        **(extra or {}),
    }
    results = sweep.sweep("dam_break_2d", [("physics.friction", frictions)], overrides, "float32")
    x_end = TANK - 2 * spacing  # a kernel radius from the far wall, as sweep.front_error
    layer = wall_layer(spacing)
    rows = []
    for r in results:
        front = np.vstack([[0.0, A], r.front])
        T = front[:, 0] * dt * np.sqrt(2 * G / A)
        Z = front[:, 1] / A
        free = front[:, 1] < x_end
        friction = float(r.values["physics.friction"])
        strength = friction * dt / layer["kernel_radius"] ** 2  # ν_b dt/h², per unit φ_b
        rows.append(
            {
                "spacing": spacing,
                "dt": dt,
                **(extra or {}),
                "friction": friction,
                "strength_per_unit_phi": strength,  # a particle's share: min(1, this × φ_b)
                "capped_above_phi": 1.0 / strength if strength > 0 else None,
                "capped_at_contact": strength * layer["phi_contact"] >= 1.0,
                "capped_at_half_spacing": strength * layer["phi_half_spacing"] >= 1.0,
                "particles": r.particles,
                "steps": r.steps,
                "status": r.status,
                "failed_step": r.failed_step,
                "density_error_mean": r.density_error_mean,
                "density_error_max": r.density_error_max,
                "wall_seconds": r.wall_seconds_per_simulated_second * r.simulated_seconds,
                "T_at_tank_end": None if free.all() else float(T[np.argmin(free)]),
                **{name: errors(T, Z, free, data) for name, data in SERIES.items()},
                "T": np.round(T, 4).tolist(),
                "Z": np.round(Z, 4).tolist(),
            }
        )
        print(
            f"spacing {spacing} dt {dt:g} friction {friction:g}: {r.status}, mean |dZ| "
            f"M&M {rows[-1]['martin_moyce']['mean_abs']:.3f} K&O "
            f"{rows[-1]['koshizuka_oka']['mean_abs']:.3f}, ρ error mean "
            f"{r.density_error_mean:.4f} max {r.density_error_max:.3f}",
            flush=True,
        )
    return rows


def pick(rows, spacing, friction):
    return next(r for r in rows if r["spacing"] == spacing and r["friction"] == friction)


def best(rows, spacing=None, series="martin_moyce"):
    """The friction of least mean |ΔZ| at one spacing, or summed over the spacings (None)."""
    frictions = sorted({r["friction"] for r in rows})
    spacings = [spacing] if spacing is not None else sorted({r["spacing"] for r in rows})
    cost = [sum(pick(rows, s, f)[series]["mean_abs"] for s in spacings) for f in frictions]
    return frictions[int(np.nanargmin(cost))]


def between(values: list[float], b: float) -> list[float]:
    """New values halfway (geometrically; arithmetically next to 0) between b and its
    neighbours in the scan; beyond the scan's largest value, twice it."""
    values = sorted(values)
    i = values.index(b)
    out = []
    for j in (i - 1, i + 1):
        if 0 <= j < len(values):
            n = values[j]
            out.append(round(0.5 * (b + n) if min(b, n) == 0 else float(np.sqrt(b * n)), 4))
        elif j == len(values) and b > 0:
            out.append(2 * b)
    return [v for v in out if v not in values]


def trend(rows, spacings, friction):
    """Mean |ΔZ| per spacing (coarse to fine) at one friction, and whether it falls."""
    out = {}
    for name in SERIES:
        e = [pick(rows, s, friction)[name]["mean_abs"] for s in spacings]
        out[name] = {"mean_abs": e, "decreasing": bool(np.all(np.diff(e) < 0))}
    return out


def effect(rows, spacings, friction):
    """Per spacing, the change in signed mean ΔZ from friction 0 to `friction` (what the
    friction does to the front, apart from where the frictionless front is)."""
    return {
        name: {
            str(s): pick(rows, s, friction)[name]["mean"] - pick(rows, s, 0.0)[name]["mean"]
            for s in spacings
        }
        for name in SERIES
    }


def plot(report: dict, path: Path):
    """Left: Z against T at each resolution, friction 0 and the fitted values, beside the two
    series. Right: mean |ΔZ| against the friction per resolution."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, spacings, frictions = report["rows"], report["spacings"], report["frictions"]
    fitted, duration = report["summary"]["fitted_friction"], report["duration"]
    summed = report["summary"]["fitted_friction_summed"]
    shown = [(0.0, "--"), (fitted, "-")] + ([(summed, ":")] if summed != fitted else [])
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8))
    mm, ko = SERIES["martin_moyce"], SERIES["koshizuka_oka"]
    left.plot(mm[:, 0], mm[:, 1], "ko", label="Martin & Moyce (1952), a = 1.125 in")
    left.plot(ko[:, 0], ko[:, 1], "k^", mfc="none", label="Koshizuka & Oka (1996)")
    colours = plt.cm.viridis(np.linspace(0, 0.85, len(spacings)))
    for s, colour in zip(spacings, colours):
        for f, style in shown:
            r = pick(rows, s, f)
            label = f"spacing {s} m ({r['particles']}), ν_b {f:g} m²/s"
            left.plot(r["T"], r["Z"], style, color=colour, lw=1.2, label=label)
    left.axhline(TANK / A, color="0.5", ls=":", lw=0.8)
    left.set(
        xlabel="T = t·sqrt(2g/a)",
        ylabel="Z = z/a",
        title="2D dam break surge front (dotted: tank end)",
        xlim=(0, duration * np.sqrt(2 * G / A)),
        ylim=(0.8, TANK / A + 0.3),
    )
    left.legend(fontsize=7)
    for s, colour in zip(spacings, colours):
        e_mm = [pick(rows, s, f)["martin_moyce"]["mean_abs"] for f in frictions]
        e_ko = [pick(rows, s, f)["koshizuka_oka"]["mean_abs"] for f in frictions]
        right.plot(frictions, e_mm, "o-", color=colour, label=f"spacing {s} m, M&M")
        right.plot(frictions, e_ko, "^--", color=colour, mfc="none", label=f"spacing {s} m, K&O")
    for s, colour in zip(spacings, colours):  # ±1 % about the fitted values: the noise
        nudged = [r for r in report["nudged_rows"] if r["spacing"] == s]
        for name, marker in (("martin_moyce", "x"), ("koshizuka_oka", "+")):
            f = [r["friction"] for r in nudged]
            e = [r[name]["mean_abs"] for r in nudged]
            right.plot(f, e, marker, color=colour, ms=7, ls="none")
    right.plot([], [], "kx", ls="none", label="±1 % of a fitted ν_b, M&M (+: K&O)")
    right.axvline(fitted, color="0.5", ls="-", lw=0.8)
    right.axvline(summed, color="0.5", ls=":", lw=0.8)
    right.set_xscale("symlog", linthresh=0.01)
    right.set_xlim(0, 1.3 * max(frictions))
    layers = report["wall_layer"]
    contact = ", ".join(  # ν_b above which a particle at contact takes all of v_t
        f"{layers[str(x)]['kernel_radius'] ** 2 / (dt_for(x) * layers[str(x)]['phi_contact']):.2g}"
        for x in spacings
    )
    right.set(
        xlabel=f"physics.friction ν_b (m²/s); capped at contact from {contact}",
        ylabel="mean |ΔZ| over the series' points",
        title=f"front error against ν_b (fitted: finest {fitted:g}, summed {summed:g}: dotted)",
    )
    right.set_ylim(0, 1.45 * right.get_ylim()[1])
    right.legend(fontsize=7, ncol=2, loc="upper center")
    fig.text(0.01, 0.01, f"{report['command']}, {report['date']}, {report['hardware']}", fontsize=6)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)


def _run_record(start: float, duration: float) -> dict:
    """What a scan's results file says of its run: command, provenance, time, scene."""
    return {
        "command": " ".join(["python experiments/friction.py", *sys.argv[1:]]),
        "provenance": provenance(),
        "runtime_seconds": time.perf_counter() - start,
        "scene": f"dam_break_2d, domain.max = [{TANK}, 0.6], float32",
        "duration": duration,
        "dt_rule": f"dt = {COARSE_DT} s × spacing / {COARSE} m",
    }


def drag_scan(start: float) -> None:
    """`--law drag`: the drag law's C_f over the four resolutions, the scan alone, and the
    frictionless front with the solver's resolution knobs changed (iterations ∝ 1/spacing,
    XSPH c ∝ 1/spacing², which keeps c h²/dt, and s_corr off): what moves the front as the
    spacing is refined. Writes results/friction_drag.json."""
    spacings = [0.025, 0.0125, 0.00625, 0.003125]
    values = [0.0, 0.003, 0.01, 0.03, 0.06, 0.12, 0.25, 0.5]
    duration = 0.65
    rows = []
    for s in spacings:
        rows += scan(s, values, duration, dt_for(s), law="drag")
    knobs = {
        "iterations proportional to 1/spacing": lambda s: {
            "solver.iterations": int(round(4 * COARSE / s))
        },
        "XSPH c proportional to 1/spacing^2": lambda s: {
            "physics.viscosity": 0.01 * (COARSE / s) ** 2
        },
        "s_corr off": lambda s: {"physics.scorr_k": 0.0},
    }
    base = []
    for label, change in knobs.items():
        for s in spacings:
            dt = dt_for(s)
            overrides = {
                "particles.spacing": s,
                "solver.dt": dt,
                "domain.max": [TANK, 0.6],
                "duration": duration,
                "output.save_every": max(1, int(round(FRAME / dt))),
                **change(s),
            }
            (r,) = sweep.sweep("dam_break_2d", [("physics.friction", [0.0])], overrides, "float32")
            front = np.vstack([[0.0, A], r.front])
            T = front[:, 0] * dt * np.sqrt(2 * G / A)
            free = front[:, 1] < TANK - 2 * s
            row = {"knob": label, "spacing": s, **change(s)}
            row.update({n: errors(T, front[:, 1] / A, free, d) for n, d in SERIES.items()})
            base.append(row)
            print(f"{label}, spacing {s}: M&M {row['martin_moyce']['mean_abs']:.3f}", flush=True)
    report = {
        **_run_record(start, duration),
        "friction_form": "drag: dv_i = -min(1, C_f dt |u| |phi_b'(d_i)| / Phi) u_t per wall, "
        "C_f = physics.friction, Phi = s sum_k |phi_b'((k + 1/2) s)|",
        "rows": rows,
        "frictionless_with_knobs": base,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "friction_drag.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {RESULTS / 'friction_drag.json'}")


def xsph_kinematic_viscosity(c: float, spacing: float) -> float:
    """The kinematic viscosity (m²/s) of XSPH at c on the 2D rest lattice: Δv_i =
    c' Σ_j V_j W_ij (v_j − v_i) with c' = c dt/REFERENCE_DT is, for a smooth v, the
    diffusion ∂v/∂t = ν ∇²v with ν = (c/REFERENCE_DT) M₂/(2·dim), M₂ = Σ_j V_j W_ij |x_ij|²."""
    from jpbf.physics import kernels
    from jpbf.physics.state import REFERENCE_DT

    h = 2.0 * spacing  # the scene's kernel radius
    k = np.arange(-3, 4)
    x = np.stack(np.meshgrid(k, k, indexing="ij"), -1).reshape(-1, 2) * spacing
    r2 = np.sum(x * x, axis=1)
    w = np.asarray(kernels.poly6(r2, h, 2))
    m2 = float(np.sum(spacing**2 * w * r2))
    return c / REFERENCE_DT * m2 / (2 * 2)


# The drag law with a bulk viscosity of fixed ν: XSPH c = BULK_C0 × (COARSE/spacing)² (c
# h²/dt at c' = c dt/REFERENCE_DT is then the same at every spacing).
BULK_C0 = (0.02, 0.04, 0.08)
BULK_CF = (0.0, 0.03, 0.06, 0.12, 0.25, 0.5)


def bulk_c(c0: float, spacing: float) -> float:
    return c0 * (COARSE / spacing) ** 2


def bulk_scan(start: float) -> None:
    """`--law bulk`: the drag law's C_f with XSPH at a fixed kinematic viscosity (an eddy
    viscosity that carries the wall's drag into the flow), over the four resolutions: the
    pair (ν, C_f) of least mean |ΔZ| against Martin & Moyce summed over the spacings, read
    against Koshizuka & Oka (held out) and by its trend with refinement. Writes
    results/friction_bulk.json and results/friction_bulk.png."""
    spacings = [0.025, 0.0125, 0.00625, 0.003125]
    duration = 0.65
    rows = []
    for c0 in BULK_C0:
        for s in spacings:
            extra = {"physics.viscosity": bulk_c(c0, s)}
            for r in scan(s, list(BULK_CF), duration, dt_for(s), law="drag", extra=extra):
                r["bulk_c0"] = c0
                r["kinematic_viscosity"] = xsph_kinematic_viscosity(bulk_c(c0, s), s)
                rows.append(r)

    def at(c0, cf, s):
        return next(
            r for r in rows if r["bulk_c0"] == c0 and r["friction"] == cf and r["spacing"] == s
        )

    def summed(c0, cf, series="martin_moyce"):
        return sum(at(c0, cf, s)[series]["mean_abs"] for s in spacings)

    pairs = [(c0, cf) for c0 in BULK_C0 for cf in BULK_CF]
    fitted = min(pairs, key=lambda p: summed(*p))
    finest = min(pairs, key=lambda p: at(*p, spacings[-1])["martin_moyce"]["mean_abs"])

    def reading(pair):
        out = {"bulk_c0": pair[0], "drag_cf": pair[1]}
        for name in SERIES:
            e = [at(*pair, s)[name]["mean_abs"] for s in spacings]
            out[name] = {
                "mean_abs": e,
                "signed_mean": [at(*pair, s)[name]["mean"] for s in spacings],
                "decreasing": bool(np.all(np.diff(e) < 0)),
                "within_0.15": [x <= 0.15 for x in e],
            }
        return out

    report = {
        **_run_record(start, duration),
        "bulk_rule": f"physics.viscosity = c0 × ({COARSE} m / spacing)², c0 in {list(BULK_C0)}",
        "kinematic_viscosity": {
            str(c0): xsph_kinematic_viscosity(bulk_c(c0, COARSE), COARSE) for c0 in BULK_C0
        },
        "fit": "least sum over the spacings of mean |dZ| against Martin & Moyce",
        "fitted": reading(fitted),
        "fitted_at_finest": reading(finest),
        "per_c0_best": {
            str(c0): reading((c0, min(BULK_CF, key=lambda cf: summed(c0, cf)))) for c0 in BULK_C0
        },
        "spacings": spacings,
        "rows": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "friction_bulk.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: report[k] for k in ("kinematic_viscosity", "fitted", "per_c0_best")}))
    plot_bulk(report, RESULTS / "friction_bulk.png")
    print(f"wrote {RESULTS / 'friction_bulk.json'} and {RESULTS / 'friction_bulk.png'}")


# The pairs of the bulk scan carried to a fifth, finer resolution: each ν's best C_f and its
# neighbours (c0 at 0.025 m, C_f), and the frictionless scene.
REFINE_PAIRS = {0.04: (0.06, 0.12, 0.25), 0.08: (0.03, 0.06)}
REFINE_SPACINGS = (0.025, 0.0125, 0.00625, 0.003125, 0.0015625)


def refine_scan(start: float) -> None:
    """`--law refine`: the bulk scan's best pairs over five resolutions, the finest 51 200
    particles: whether refinement carries each front toward the experiment, and the pair fitted
    at the finest spacing (the least discretisation error) read at every coarser one. Writes
    results/friction_refine.json and results/friction_refine.png."""
    duration, rows = 0.65, []
    for s in REFINE_SPACINGS:
        for r in scan(s, [0.0], duration, dt_for(s), law="drag"):
            rows.append(r | {"bulk_c0": None, "kinematic_viscosity": None})
        for c0, frictions in REFINE_PAIRS.items():
            extra = {"physics.viscosity": bulk_c(c0, s)}
            for r in scan(s, list(frictions), duration, dt_for(s), law="drag", extra=extra):
                nu = xsph_kinematic_viscosity(bulk_c(c0, s), s)
                rows.append(r | {"bulk_c0": c0, "kinematic_viscosity": nu})
        print(f"spacing {s}: done at {time.perf_counter() - start:.0f} s", flush=True)

    pairs = [(None, 0.0)] + [(c0, cf) for c0, cfs in REFINE_PAIRS.items() for cf in cfs]

    def reading(pair):
        c0, cf = pair
        out = {"bulk_c0": c0, "drag_cf": cf}
        for name in SERIES:
            at = [
                next(r for r in rows if (r["bulk_c0"], r["friction"], r["spacing"]) == (c0, cf, s))
                for s in REFINE_SPACINGS
            ]
            e = [r[name]["mean_abs"] for r in at]
            out[name] = {
                "mean_abs": e,
                "signed_mean": [r[name]["mean"] for r in at],
                "decreasing": bool(np.all(np.diff(e) < 0)),
                "within_0.15": [x <= 0.15 for x in e],
            }
        return out

    readings = [reading(p) for p in pairs]
    finest = min(readings[1:], key=lambda r: r["martin_moyce"]["mean_abs"][-1])
    report = {
        **_run_record(start, duration),
        "bulk_rule": f"physics.viscosity = c0 × ({COARSE} m / spacing)²; frictionless: the "
        "scene's c = 0.01",
        "kinematic_viscosity": {
            str(c0): xsph_kinematic_viscosity(bulk_c(c0, COARSE), COARSE) for c0 in REFINE_PAIRS
        },
        "fit": "least mean |dZ| against Martin & Moyce at the finest spacing",
        "fitted_at_finest": finest,
        "readings": readings,
        "spacings": list(REFINE_SPACINGS),
        "rows": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "friction_refine.json").write_text(json.dumps(report, indent=1))
    for r in readings:
        print(
            f"c0 {r['bulk_c0']}, C_f {r['drag_cf']}: M&M "
            + " ".join(f"{x:.3f}" for x in r["martin_moyce"]["mean_abs"])
            + " | K&O "
            + " ".join(f"{x:.3f}" for x in r["koshizuka_oka"]["mean_abs"]),
            flush=True,
        )
    plot_refine(report, RESULTS / "friction_refine.png")
    print(f"wrote {RESULTS / 'friction_refine.json'} and {RESULTS / 'friction_refine.png'}")


def _save_with_footer(fig, report: dict, path: Path) -> None:
    """The figure saved with its run's command, date, commit and machine along the bottom."""
    p = report["provenance"]
    fig.text(
        0.01, 0.01,
        f"{report['command']}, {p['date']}, commit {p['commit']}, {p['cores']}-core {p['cpu']}",
        fontsize=6,
    )  # fmt: skip
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)


def plot_refine(report: dict, path: Path) -> None:
    """Mean |ΔZ| against the spacing for every pair, against each series."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spacings = report["spacings"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    colours = plt.cm.viridis(np.linspace(0, 0.85, len(report["readings"]) - 1))
    titles = {"martin_moyce": "against Martin & Moyce (fitted)", "koshizuka_oka":
              "against Koshizuka & Oka (held out)"}  # fmt: skip
    for ax, (name, title) in zip(axes, titles.items()):
        for k, r in enumerate(report["readings"]):
            if r["bulk_c0"] is None:
                label, style, colour = "no wall friction, the scene's c = 0.01", "--", "k"
            else:
                nu = report["kinematic_viscosity"][str(r["bulk_c0"])]
                label, style = f"ν {nu:.2g} m²/s, C_f {r['drag_cf']:g}", "o-"
                colour = colours[k - 1]
            ax.plot(spacings, r[name]["mean_abs"], style, color=colour, label=label)
        ax.axhline(0.15, color="0.5", ls=":", lw=0.8, label="0.15")
        ax.set_xscale("log")
        ax.invert_xaxis()
        ax.minorticks_off()
        particles = [report["rows"][[r["spacing"] for r in report["rows"]].index(s)]["particles"]
                     for s in spacings]  # fmt: skip
        ax.set_xticks(spacings, [f"{s * 1000:g} mm\n{n}" for s, n in zip(spacings, particles)])
        ax.set(xlabel="spacing, and fluid particles (finer to the right)", title=title)
        ax.set_ylim(0, None)
    axes[0].set_ylabel("mean |ΔZ| over the series' points")
    axes[0].legend(fontsize=7)
    _save_with_footer(fig, report, path)


def plot_bulk(report: dict, path: Path) -> None:
    """Left: the front at the fitted (ν, C_f) and frictionless at each spacing, beside the
    two series. Right: mean |ΔZ| against the spacing, each ν at its best C_f."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, spacings = report["rows"], report["spacings"]
    fit = report["fitted"]

    def at(c0, cf, s):
        return next(
            r for r in rows if r["bulk_c0"] == c0 and r["friction"] == cf and r["spacing"] == s
        )

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8))
    mm, ko = SERIES["martin_moyce"], SERIES["koshizuka_oka"]
    left.plot(mm[:, 0], mm[:, 1], "ko", label="Martin & Moyce (1952), a = 1.125 in")
    left.plot(ko[:, 0], ko[:, 1], "k^", mfc="none", label="Koshizuka & Oka (1996)")
    colours = plt.cm.viridis(np.linspace(0, 0.85, len(spacings)))
    nu = report["kinematic_viscosity"][str(fit["bulk_c0"])]
    for s, colour in zip(spacings, colours):
        r = at(fit["bulk_c0"], fit["drag_cf"], s)
        label = f"spacing {s} m ({r['particles']}): ν {nu:.2g} m²/s, C_f {fit['drag_cf']:g}"
        left.plot(r["T"], r["Z"], "-", color=colour, lw=1.2, label=label)
        r0 = at(fit["bulk_c0"], 0.0, s)
        left.plot(r0["T"], r0["Z"], "--", color=colour, lw=0.9)
    left.plot([], [], "k--", lw=0.9, label="the same ν, no wall drag")
    left.set(
        xlabel="T = t·sqrt(2g/a)",
        ylabel="Z = z/a",
        title="2D dam break surge front",
        xlim=(0, 5.6),
        ylim=(0.8, 8.0),
    )
    left.legend(fontsize=7)
    styles = dict(zip(report["per_c0_best"], ("o-", "s-", "D-")))
    for key, best in report["per_c0_best"].items():
        nu = report["kinematic_viscosity"][key]
        label = f"ν {nu:.2g} m²/s, best C_f {best['drag_cf']:g}: Martin & Moyce"
        right.plot(spacings, best["martin_moyce"]["mean_abs"], styles[key], label=label)
    right.plot(
        spacings, fit["koshizuka_oka"]["mean_abs"], "k^--", mfc="none",
        label="fitted pair: Koshizuka & Oka (held out)",
    )  # fmt: skip
    right.axhline(0.15, color="0.5", ls=":", lw=0.8, label="0.15")
    right.set_xscale("log")
    right.invert_xaxis()
    right.set(
        xlabel="spacing (m), finer to the right",
        ylabel="mean |ΔZ| over the series' points",
        title="front error against resolution",
        ylim=(0, None),
    )
    right.legend(fontsize=7)
    _save_with_footer(fig, report, path)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument(
        "--law",
        default="viscous",
        choices=("viscous", "drag", "bulk", "refine"),
        help="drag: the drag scan; bulk: the drag law with a fixed bulk (XSPH) viscosity; "
        "refine: the bulk scan's best pairs over five resolutions",
    )
    parser.add_argument("--replot", action="store_true", help="--law refine: plot its file")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.law == "drag":
        return drag_scan(start)
    if args.law == "bulk":
        return bulk_scan(start)
    if args.law == "refine" and args.replot:  # the figure again from the results file
        report = json.loads((RESULTS / "friction_refine.json").read_text())
        return plot_refine(report, RESULTS / "friction_refine.png")
    if args.law == "refine":
        return refine_scan(start)
    if args.quick:
        spacings, frictions, duration = [0.025, 0.0125], [0.0, 0.1], 0.3
    else:
        spacings = [0.025, 0.0125, 0.00625, 0.003125]
        frictions = [0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0]
        # Martin & Moyce end at T = 5.32 (t = 0.60 s): 0.65 s is T = 5.76.
        duration = 0.65
    rows = []
    for s in spacings:
        rows += scan(s, frictions, duration, dt_for(s))
    finest = spacings[-1]
    if not args.quick:  # refine the scan around both fits' bests
        extra = sorted(set(between(frictions, best(rows, finest)) + between(frictions, best(rows))))
        if extra:
            for s in spacings:
                rows += scan(s, extra, duration, dt_for(s))
            frictions = sorted(frictions + extra)
    fitted, summed = best(rows, finest), best(rows)
    pair = sorted({0.0, fitted, summed})
    repeat = []  # the same members in a batch of two: what the batch's rounding moves
    for s in spacings:
        repeat += scan(s, pair, duration, dt_for(s))
    noise = {}  # repeat − scan, in mean |ΔZ|
    for r in repeat:
        scanned = pick(rows, r["spacing"], r["friction"])
        noise.setdefault(str(r["spacing"]), {})[str(r["friction"])] = {
            name: r[name]["mean_abs"] - scanned[name]["mean_abs"] for name in SERIES
        }
    nudged = sorted({round(f * k, 6) for f in pair if f > 0 for k in (0.99, 1.01)})
    jitter = []  # the fitted values moved by ±1 %: how much of the scan's wiggle is noise
    for s in spacings:
        jitter += scan(s, nudged, duration, dt_for(s))
    sensitivity = {}  # nudged − scanned, in mean |ΔZ|
    for r in jitter:
        f = next(f for f in pair if f > 0 and abs(r["friction"] / f - 1) < 0.02)
        scanned = pick(rows, r["spacing"], f)
        sensitivity.setdefault(str(r["spacing"]), {})[str(r["friction"])] = {
            name: r[name]["mean_abs"] - scanned[name]["mean_abs"] for name in SERIES
        }
    fixed_dt = []  # validate.py's dt = 0.004 s at every resolution
    for s in spacings[1:]:
        fixed_dt += scan(s, pair, duration, COARSE_DT)

    def held_out(f):  # both series' errors per spacing at one friction
        return {name: {str(s): pick(rows, s, f)[name] for s in spacings} for name in SERIES}

    summary = {
        "criterion": "(a) least mean |dZ| against Martin & Moyce at the finest spacing",
        "fitted_friction": fitted,
        "criterion_summed": "(b) least sum over the spacings of mean |dZ| against Martin & Moyce",
        "fitted_friction_summed": summed,
        "finest_spacing": finest,
        "best_per_spacing_martin_moyce": {str(s): best(rows, s) for s in spacings},
        "best_per_spacing_koshizuka_oka": {
            str(s): best(rows, s, "koshizuka_oka") for s in spacings
        },
        "best_summed_over_spacings_martin_moyce": summed,
        "best_summed_over_spacings_koshizuka_oka": best(rows, None, "koshizuka_oka"),
        "at_fitted": held_out(fitted),
        "at_fitted_summed": held_out(summed),
        "at_zero": held_out(0.0),
        "refinement_at_fitted": trend(rows, spacings, fitted),
        "refinement_at_fitted_summed": trend(rows, spacings, summed),
        "refinement_at_zero": trend(rows, spacings, 0.0),
        "effect_at_fitted_signed_mean": effect(rows, spacings, fitted),
        "effect_at_fitted_summed_signed_mean": effect(rows, spacings, summed),
        "batch_repeat_change_in_mean_abs": noise,
        "one_percent_nudge_change_in_mean_abs": sensitivity,
    }
    date = subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip()
    report = {
        "command": " ".join(["python experiments/friction.py", *sys.argv[1:]]),
        "date": date,
        "hardware": "2-core x86_64 CPU",
        "provenance": provenance(),
        "runtime_seconds": time.perf_counter() - start,
        "scene": f"dam_break_2d, domain.max = [{TANK}, 0.6], float32",
        "duration": duration,
        "dt_rule": f"dt = {COARSE_DT} s × spacing / {COARSE} m",
        "friction_form": "dv_i = -min(1, nu_b dt/h^2 phi_b(d_i)) (v_i - v_b)_t per wall, "
        "nu_b = physics.friction (m^2/s), h the kernel radius",
        "wall_layer": {str(s): wall_layer(s) for s in spacings},
        "spacings": spacings,
        "frictions": frictions,
        "summary": summary,
        "rows": rows,
        "batch_repeat_rows": repeat,
        "nudged_rows": jitter,
        "fixed_dt_rows": fixed_dt,
    }
    name = "friction_quick" if args.quick else "friction"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(report, indent=1))

    print("\nmean |dZ| / RMS against Martin & Moyce, Koshizuka & Oka (dt ∝ spacing):")
    print(
        f"{'spacing':>9} {'friction':>8} {'M&M':>22} {'K&O':>22}  points  T at tank end"
        "  (mean |dZ|/RMS/signed mean)"
    )
    for r in sorted(rows, key=lambda r: (-r["spacing"], r["friction"])):
        mm, ko = r["martin_moyce"], r["koshizuka_oka"]
        print(
            f"{r['spacing']:>9} {r['friction']:>8g} "
            f"{mm['mean_abs']:>8.3f}/{mm['rms']:.3f}/{mm['mean']:+.3f} "
            f"{ko['mean_abs']:>8.3f}/{ko['rms']:.3f}/{ko['mean']:+.3f}  "
            f"{mm['points']}+{ko['points']}  "
            f"{r['T_at_tank_end']}"
        )
    print(f"fitted friction {fitted} ({summary['criterion']})")
    print(f"fitted friction {summed} ({summary['criterion_summed']})")
    for key in (
        "best_per_spacing_martin_moyce",
        "best_per_spacing_koshizuka_oka",
        "refinement_at_zero",
        "refinement_at_fitted",
        "refinement_at_fitted_summed",
        "effect_at_fitted_signed_mean",
        "effect_at_fitted_summed_signed_mean",
        "batch_repeat_change_in_mean_abs",
        "one_percent_nudge_change_in_mean_abs",
    ):
        print(key, json.dumps(summary[key]))
    print(f"runtime {report['runtime_seconds']:.0f} s")

    plot(report, RESULTS / f"{name}_front.png")
    print(f"wrote {RESULTS / (name + '.json')} and {RESULTS / (name + '_front.png')}")


if __name__ == "__main__":
    main()
