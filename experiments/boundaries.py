"""Implicit boundaries (`jpbf.physics.bodies`) against shells of static particles: leaks, speed,
rest height, the first step's kick, the distance maps' cost, and pictures.

For each scene of experiments/scenes/boundaries/ (and the built-in wine_bottle) the same
scene runs with its bodies as implicit boundaries (`boundary = "implicit"`) and as particle
shells (`boundary = "particles"`, `particles.static_mass` lattice and akinci), at 1 and 2
substeps. Leaks are counted the same way for both kinds: the scene is built once more with
implicit bodies, whose distance fields judge every run. An implicit run counts its own
(`State.leaks`: `bodies.leak_mask` at every substep, a fluid particle ending inside a body,
D < 0, or whose move passes through one); a particle-shell run is stepped in jitted chunks
that apply the same test (`move_leaks`, checked against `bodies.leak_mask`) to every step's
move, per body, and also with the bodies eroded by half a spacing ("deep": fluid resting
against a particle shell sits up to a tenth of a spacing inside the surface). Steps per
second come from a separate `Simulator.frames` loop over the whole run (the first frame,
which compiles, left out), the kinds one after the other in this process.

    python experiments/boundaries.py            # full: results/boundaries.json and pictures
    python experiments/boundaries.py --quick    # a few steps of everything (a smoke test)

The meshes (sphere.obj, drum.obj, open_tank.obj, tank_box.obj) are written into the scenes
folder where absent.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

from jpbf.physics import bodies, diagnostics
from jpbf.physics import neighbors as nbr
from jpbf.scene import build, load
from jpbf.scene import meshes as meshes_mod
from jpbf.simulate.rollout import simulator_for

HERE = Path(__file__).resolve().parent
SCENES = HERE / "scenes" / "boundaries"
RESULTS = HERE / "results"
G = 9.81
HARDWARE = "2-core x86_64 CPU, float32"


# ----------------------------------------------------------------------------- meshes


def write_obj(path: Path, vertices, faces) -> None:
    lines = [f"# {path.name}: written by experiments/boundaries.py, metres"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(vertices, float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces, int)]
    path.write_text("\n".join(lines) + "\n")


def open_tank_mesh(lo=(0.1, 0.05, 0.05), hi=(0.3, 0.2, 0.15)):
    """Five rectangles (floor and four walls, no lid), two triangles each, normals outward."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array(
        [
            [x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1],  # floor 0-3
            [x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1],  # rim 4-7
        ]
    )  # fmt: skip
    quads = [
        (0, 1, 2, 3),  # floor, normal −y
        (0, 4, 5, 1),  # z0 wall, normal −z
        (3, 2, 6, 7),  # z1 wall, normal +z
        (0, 3, 7, 4),  # x0 wall, normal −x
        (1, 5, 6, 2),  # x1 wall, normal +x
    ]
    faces = []
    for a, b, c, d in quads:
        faces += [(a, b, c), (a, c, d)]
    return v, np.array(faces)


def write_meshes(force: bool = False) -> None:
    import trimesh

    SCENES.mkdir(parents=True, exist_ok=True)
    made = {
        "sphere.obj": lambda: trimesh.creation.icosphere(
            subdivisions=3, radius=0.14
        ).apply_translation([0.2, 0.2, 0.2]),
        "drum.obj": lambda: trimesh.creation.cylinder(
            radius=0.1, height=0.1, sections=48
        ).apply_translation([0.2, 0.2, 0.1]),
        "tank_box.obj": lambda: trimesh.creation.box(extents=(0.1, 0.2, 0.1)).apply_translation(
            [0.1, 0.15, 0.1]
        ),
    }
    for name, make in made.items():
        path = SCENES / name
        if force or not path.is_file():
            mesh = make()
            write_obj(path, mesh.vertices, mesh.faces)
    path = SCENES / "open_tank.obj"
    if force or not path.is_file():
        write_obj(path, *open_tank_mesh())


# ----------------------------------------------------------------------------- scenes

# The override keys of each scene's bodies (the entries that become implicit or particles).
BODIES = {
    "bunny_container": ["mesh.0"],
    "wine_bottle": ["mesh.0", "static.0", "static.1"],
    "wine_bottle_slow": ["mesh.0", "static.0", "static.1"],
    "sphere_slosh": ["mesh.0"],
    "dam_block_2d": ["static.0"],
    "glass_2d": ["static.0", "static.1", "static.2"],
    "impact_2d": ["static.0"],
    "drum": ["mesh.0"],
    "open_tank": ["mesh.0"],
    "mesh_tank": ["mesh.0"],
    "box_seed": ["static.0"],
}
KINDS = ("implicit", "lattice", "akinci")


def scene_source(name: str) -> str:
    path = SCENES / f"{name}.toml"
    return str(path) if path.is_file() else name  # else a built-in


def kind_overrides(name: str, kind: str) -> dict:
    """The overrides that make a scene's bodies implicit or particle shells."""
    out = {}
    for entry in BODIES.get(name, []):
        if name == "open_tank":  # sheet, container (implicit) or container (particles)
            role, boundary = {
                "implicit": ("sheet", "implicit"),
                "sheet": ("sheet", "implicit"),
                "container": ("container", "implicit"),
            }.get(kind, ("container", "particles"))
            out[f"{entry}.role"] = role
            out[f"{entry}.boundary"] = boundary
        else:
            out[f"{entry}.boundary"] = (
                "implicit" if kind in ("implicit", "container") else "particles"
            )
    if kind in ("lattice", "akinci"):
        out["particles.static_mass"] = kind
    return out


def scene_of(name: str, kind: str, extra: dict | None = None, quick: bool = False):
    overrides = {**kind_overrides(name, kind), **(extra or {})}
    scene = load(scene_source(name), overrides)
    if quick:
        every = scene.save_every
        scene = scene.with_overrides({"steps": min(scene.steps, 2 * every)})
    return scene


# ----------------------------------------------------------------------------- leak counting


# Sphere-tracing steps of the crossing test (as `bodies.LEAK_TRACE_STEPS`).
LEAK_TRACE_STEPS = 8


def move_leaks(body, lparams, dim, t0, t1, before, after, dynamic, erode, tolerance):
    """[N] bool: `bodies.leak_mask`'s test for one body, with the body's distance taken as
    D + `erode` (0: the body itself; spacing/2: only what goes deeper than half a spacing
    into it, or through it, counts). The trace takes `bodies.trace`'s steps with the eroded
    distance."""
    dtype = before.dtype
    p0 = bodies.pose(body, lparams, t0, dim, dtype)
    p1 = bodies.pose(body, lparams, t1, dim, dtype)
    a = before if p0 is None else p0.to_body(before)
    b = after if p1 is None else p1.to_body(after)

    def field(x):
        return bodies.distance(body, x, gradient=False)[0] + erode

    d_before, d_after = field(a), field(b)
    delta = b - a
    length = jnp.sqrt(jnp.sum(delta * delta, axis=1))
    candidate = dynamic & (d_before + d_after <= length + tolerance)

    def reaches():
        inverse = 1.0 / jnp.maximum(length, 1e-30)

        def advance(_, s):
            return jnp.minimum(1.0, s + jnp.maximum(field(a + s[:, None] * delta), 0.0) * inverse)

        s = jax.lax.fori_loop(0, LEAK_TRACE_STEPS, advance, jnp.zeros(a.shape[0], dtype))
        return candidate & (field(a + s[:, None] * delta) <= tolerance)

    through = jax.lax.cond(jnp.any(candidate), reaches, lambda: jnp.zeros_like(candidate))
    return ((d_after < 0) | through) & dynamic


def body_flags(body_list, dim, spacing, lparams, k, before, after, dynamic):
    """[B, N] leak events of the k-th (full) step, before → after, per body of the
    reference: strict (`bodies.leak_mask`'s test) and deep (D + spacing/2)."""
    t0 = k.astype(lparams.dt.dtype) * lparams.dt
    t1 = t0 + lparams.dt
    tolerance = 1e-3 * spacing
    events, deep = [], []
    for body in body_list:
        args = (body, lparams, dim, t0, t1, before, after, dynamic)
        events.append(move_leaks(*args, 0.0, tolerance))
        deep.append(move_leaks(*args, 0.5 * spacing, tolerance))
    return jnp.stack(events), jnp.stack(deep)


def inside_flags(body_list, dim, spacing, lparams, t, position, dynamic):
    """[B, N] fluid inside each body (D < 0) and deeper than half a spacing, at time t."""
    dtype = position.dtype
    inside, deep = [], []
    for body in body_list:
        p = bodies.pose(body, lparams, t, dim, dtype)
        d = bodies.distance(body, position if p is None else p.to_body(position), gradient=False)[0]
        inside.append((d < 0) & dynamic)
        deep.append((d < -0.5 * spacing) & dynamic)
    return jnp.stack(inside), jnp.stack(deep)


class LeakCounter:
    """Runs a built scene step by step in jitted chunks and counts, per body of a reference
    (implicit) build, the leak events of every step (`body_flags`) and the fluid inside at
    the end of every chunk."""

    def __init__(self, built, reference):
        self.built, self.ref = built, reference
        self.sim = simulator_for(built.config)
        body_list = reference.config.bodies
        dim, spacing = reference.config.dim, reference.config.spacing
        lparams = reference.params
        sim = self.sim

        def chunk(params, state, neighbors, first, count):
            dt = params.dt

            def body(carry, k):
                state, neighbors, over, events, deep, ever, ever_deep = carry
                new, neighbors = sim.step(params, state, neighbors)
                over = over | nbr.overflowed(neighbors)
                e, d = body_flags(
                    body_list,
                    dim,
                    spacing,
                    lparams,
                    first + k,
                    state.position,
                    new.position,
                    state.dynamic,
                )
                events = events + jnp.sum(e, axis=1)
                deep = deep + jnp.sum(d, axis=1)
                return (new, neighbors, over, events, deep, ever | e, ever_deep | d), None

            b, n = len(body_list), state.position.shape[0]
            zeros = jnp.zeros(b, jnp.int32)
            none = jnp.zeros((b, n), bool)
            carry = (state, neighbors, jnp.asarray(False), zeros, zeros, none, none)
            (state, neighbors, over, events, deep, ever, ever_deep), _ = jax.lax.scan(
                body, carry, jnp.arange(count, dtype=jnp.int32)
            )
            t = (first + count).astype(dt.dtype) * dt
            inside, inside_deep = inside_flags(
                body_list, dim, spacing, lparams, t, state.position, state.dynamic
            )
            return (
                state, neighbors, over, events, deep, ever, ever_deep,
                jnp.sum(inside, axis=1), jnp.sum(inside_deep, axis=1),
            )  # fmt: skip

        self._chunk = jax.jit(chunk, static_argnames="count")

    def run(self, steps: int, every: int) -> dict:
        params, state = self.built.params, self.built.state
        neighbors = self.sim.allocate_run(state)
        b = len(self.ref.config.bodies)
        totals = dict(events=np.zeros(b, int), deep=np.zeros(b, int))
        ever = np.zeros((b, state.n_particles), bool)
        ever_deep = np.zeros_like(ever)
        inside_max = np.zeros(b, int)
        inside_deep_max = np.zeros(b, int)
        any_inside_max = 0
        step, regrown = 0, 0
        while step < steps:
            count = min(every, steps - step)
            while True:
                out = self._chunk(params, state, neighbors, jnp.int32(step), count)
                if not bool(out[2]):
                    break
                regrown += 1
                neighbors = self.sim.search.grow(out[1], state.position, failed=out[1])
            state, neighbors = out[0], out[1]
            totals["events"] += np.asarray(out[3])
            totals["deep"] += np.asarray(out[4])
            ever |= np.asarray(out[5])
            ever_deep |= np.asarray(out[6])
            inside_max = np.maximum(inside_max, np.asarray(out[7]))
            inside_deep_max = np.maximum(inside_deep_max, np.asarray(out[8]))
            any_inside_max = max(any_inside_max, int(np.max(np.asarray(out[7]))))
            step += count
        return dict(
            events=int(totals["events"].sum()),
            events_deep=int(totals["deep"].sum()),
            distinct=int(ever.any(axis=0).sum()),
            distinct_deep=int(ever_deep.any(axis=0).sum()),
            inside_max=int(inside_max.max()) if b else 0,
            inside_deep_max=int(inside_deep_max.max()) if b else 0,
            per_body=dict(
                names=[body.name for body in self.ref.config.bodies],
                events=totals["events"].tolist(),
                distinct=ever.sum(axis=1).tolist(),
                inside_max=inside_max.tolist(),
            ),
            regrown=regrown,
            final=state,
        )


# ----------------------------------------------------------------------------- timed runs


def fluid_count(built) -> int:
    return int((~np.asarray(built.state.static)).sum())


def timed_frames(built, steps: int, every: int, observe=None, reference=None, data=None) -> dict:
    """`Simulator.frames` over the whole run: steps/s after the first frame (which
    compiles), the frames' leak checks (`State.leaks`, `LeakMap` as `jpbf run` builds it,
    fluid inside the reference's bodies), and `observe(frame)` of each frame."""
    sim = simulator_for(built.config)
    params, state = built.params, built.state
    neighbors = sim.allocate_run(state)
    changing = None
    if data is not None:  # as `jpbf run` (diagnostics.changing_groups), implicit bodies skipped
        changing = np.zeros(state.n_particles, bool)
        for entry in (data.get("events") or []) + (data.get("motion") or []):
            if entry["group"] in built.groups:
                changing |= np.asarray(built.groups[entry["group"]])
    leak_map = diagnostics.LeakMap.build(
        np.asarray(state.position), np.asarray(state.static), built.config, changing
    )
    inside_fn = None
    if reference is not None and reference.config.bodies:
        cfg = reference.config
        inside_fn = jax.jit(
            lambda t, x, dyn: jnp.sum(
                jnp.any(
                    inside_flags(cfg.bodies, cfg.dim, cfg.spacing, reference.params, t, x, dyn)[0],
                    axis=0,
                )
            )
        )
    observations, leak_map_max, inside_max = [], 0, 0
    t_start = time.perf_counter()
    t_first = None
    first_step = None
    frames = []
    # Only the loop is timed: the frames' checks run after it.
    for frame in sim.frames(params, state, steps, every, 0, neighbors):
        if t_first is None:
            t_first, first_step = time.perf_counter(), frame.step
        frames.append(frame)
    t_end = time.perf_counter()
    reallocations = 0
    for frame in frames:
        reallocations += frame.reallocations
        leak_map_max = max(leak_map_max, leak_map.count(frame.state.position))
        if inside_fn is not None:
            inside_max = max(
                inside_max,
                int(
                    inside_fn(
                        jnp.asarray(frame.time, jnp.float32),
                        jnp.asarray(frame.state.position),
                        jnp.asarray(~frame.state.static),
                    )
                ),
            )
        if observe is not None:
            observations.append(observe(frame))
    last = frames[-1]
    timed = steps - first_step
    rate = timed / (t_end - t_first) if timed > 0 else float("nan")
    n_fluid = fluid_count(built)
    return dict(
        fluid=n_fluid,
        static=int(np.asarray(built.state.static).sum()),
        steps=steps,
        first_frame_s=round(t_first - t_start, 2),
        steps_per_s=round(rate, 2),
        fluid_steps_per_s=round(rate * n_fluid, 0),
        reallocations=reallocations,
        state_leaks=None if last.state.leaks is None else int(last.state.leaks),
        leak_map_max=int(leak_map_max),
        frame_inside_max=int(inside_max),
        observations=observations,
        last=last,
    )


# ----------------------------------------------------------------------------- 1. leaks


def reference_of(name, substeps, extra, quick):
    """The implicit build of a scene (its bodies judge every kind's run)."""
    kind = "sheet" if name == "open_tank" else "implicit"
    return build(scene_of(name, kind, {"solver.substeps": substeps, **extra}, quick))


def leak_row(name, kind, substeps, extra=None, quick=False, observe=None):
    """One run of a scene: timed frames, then (particle shells) the step-by-step count
    against the implicit reference's bodies; an implicit run's count is its own
    (`State.leaks`, the same test at every substep)."""
    extra = dict(extra or {})
    scene = scene_of(name, kind, {"solver.substeps": substeps, **extra}, quick)
    t0 = time.perf_counter()
    built = build(scene)
    reference = reference_of(name, substeps, extra, quick)
    build_s = time.perf_counter() - t0
    timed = timed_frames(built, scene.steps, scene.save_every, observe, reference, scene.data)
    row = dict(
        scene=name,
        kind=kind,
        substeps=substeps,
        **{k: v for k, v in extra.items()},
        build_s=round(build_s, 1),
        **{k: v for k, v in timed.items() if k not in ("observations", "last")},
    )
    implicit = built.config.bodies != ()
    if implicit:  # the solver's own count (`bodies.leak_mask` each substep) and the frames'
        row.update(
            events=row["state_leaks"], inside_max=row["frame_inside_max"], counted_by="solver"
        )
    if not implicit:
        t0 = time.perf_counter()
        counted = LeakCounter(built, reference).run(scene.steps, scene.save_every)
        row.update({k: v for k, v in counted.items() if k != "final"})
        row.update(
            counted_by="step-by-step against the implicit bodies",
            count_s=round(time.perf_counter() - t0, 1),
        )
    print(
        f"{name:>17} {kind:>9} sub {substeps}: fluid {row['fluid']:5d} static {row['static']:5d} "
        f"{row['steps_per_s']:7.2f} steps/s  leaks: events {row.get('events')} (deep "
        f"{row.get('events_deep')}) inside max {row.get('inside_max')} state {row['state_leaks']} "
        f"leakmap {row['leak_map_max']}  [build {row['build_s']} s, first frame "
        f"{row['first_frame_s']} s, count {row.get('count_s')} s]",
        flush=True,
    )
    return row, timed


def check_leak_test(reference, spacing, seed=0) -> int:
    """Particles where `move_leaks` (erode 0) and `bodies.leak_mask` disagree, over random
    moves of up to two spacings from the reference's fluid (the script's own test against
    the library's)."""
    state = reference.state
    if state.step is None:
        state = dataclasses.replace(state, step=jnp.asarray(0, jnp.int32))
    else:
        state = dataclasses.replace(state, step=jnp.zeros_like(state.step))
    rng = np.random.default_rng(seed)
    move = rng.normal(size=state.position.shape) * spacing
    new = state.position + jnp.asarray(move, state.position.dtype)
    cfg = reference.config
    mine = jnp.zeros(state.n_particles, bool)
    for body in cfg.bodies:
        mine = mine | move_leaks(
            body, reference.params, cfg.dim, 0.0, reference.params.dt, state.position, new,
            state.dynamic, 0.0, 1e-3 * spacing,
        )  # fmt: skip
    theirs = bodies.leak_mask(reference.params, state, new, cfg)
    return int(jnp.sum(mine != theirs)), int(jnp.sum(theirs))


def plain_box(built):
    """The same fluid particles with the bodies taken away (domain walls only)."""
    config = dataclasses.replace(built.config, bodies=())
    state = dataclasses.replace(built.state, leaks=None)
    return dataclasses.replace(built, config=config, state=state)


def resting_box(built, scene):
    """The same number of fluid particles (to within a row) at rest in a plain box: a lattice
    block as deep as the scene's fluid at its seed on a square footprint, the rest in a part
    layer on top, the domain's walls around it (twice the block's depth high), under the
    scene's own gravity, solver and physics. Beside `plain_box`, whose fluid leaves its
    container's shape and spreads, this fluid holds its depth and its neighbourhoods, as
    the container's does."""
    from jpbf.scene.schema import unresolved, validate

    s = float(built.config.spacing)
    dim = built.config.dim
    x = np.asarray(built.state.position)[~np.asarray(built.state.static)]
    n = fluid_count(built)
    layers = max(1, round(float(x[:, 1].max() - x[:, 1].min()) / s) + 1)
    side = max(1, int((n / layers) ** (1.0 / (dim - 1))))
    per_layer = side ** (dim - 1)
    full = n // per_layer
    rows = round((n - full * per_layer) / (side if dim == 3 else 1))  # a part layer on top
    raw = unresolved(scene.data)
    for key in ("mesh", "static", "fluid", "motion", "events"):
        raw.pop(key, None)
    width, depth = side * s, full * s
    raw["name"] = f"{raw['name']}_resting_box"
    raw["domain"] = dict(min=[0.0] * dim, max=[width, 2 * depth, width][:dim])
    raw["fluid"] = [dict(name="water", min=[0.0] * dim, max=[width, depth, width][:dim])]
    if rows:
        top = [width, depth + s, rows * s] if dim == 3 else [rows * s, depth + s]
        raw["fluid"].append(dict(name="top", min=[0.0, depth, 0.0][:dim], max=top))
    return build(validate(raw))


# ----------------------------------------------------------------------------- observers


def drum_observer(centre=(0.2, 0.2), omega=np.pi):
    """Per frame: the fluid's angular momentum about the axis over that of rigid rotation at
    the drum's rate, its mean tangential speed over the wall's at that radius, and its
    centroid's angle from straight down (positive: carried the way the drum turns)."""

    def observe(frame):
        fluid = ~frame.state.static
        x = frame.state.position[fluid][:, :2] - np.asarray(centre)
        v = frame.state.velocity[fluid][:, :2]
        r2 = np.sum(x * x, axis=1)
        lz = np.sum(x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0])
        tangential = (x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0]) / np.sqrt(np.maximum(r2, 1e-12))
        c = x.mean(axis=0)
        return dict(
            t=round(frame.time, 4),
            momentum_ratio=float(lz / (omega * np.sum(r2))),
            tangential_ratio=float(np.mean(tangential) / (omega * np.mean(np.sqrt(r2)))),
            centroid_angle_deg=float(np.degrees(np.arctan2(c[0], -c[1]))),
        )

    return observe


def tank_exit_observer(lo=(0.1, 0.05, 0.05), hi=(0.3, 0.2, 0.15), spacing=0.01):
    """Per frame: fluid above the rim (y > rim + spacing/2) and fluid outside the tank's
    box by more than half a spacing (it left, over the rim or through a wall)."""
    lo, hi = np.asarray(lo), np.asarray(hi)

    def observe(frame):
        fluid = ~frame.state.static
        x = frame.state.position[fluid]
        outside = np.any((x < lo - 0.5 * spacing) | (x > hi + 0.5 * spacing), axis=1)
        return dict(
            t=round(frame.time, 4),
            above_rim=int(np.sum(x[:, 1] > hi[1] + 0.5 * spacing)),
            outside=int(np.sum(outside)),
        )

    return observe


def snapshot_observer(times, every_dt):
    """Keeps fluid positions and speeds at the frames nearest `times`."""

    def observe(frame):
        if min(abs(frame.time - t) for t in times) < 0.5 * every_dt:
            fluid = ~frame.state.static
            return dict(
                t=frame.time,
                x=frame.state.position[fluid].copy(),
                speed=np.linalg.norm(frame.state.velocity[fluid], axis=1),
                static=frame.state.position[frame.state.static].copy(),
            )
        return None

    return observe


def combined(**observers):
    def observe(frame):
        return {k: f(frame) for k, f in observers.items()}

    return observe


# ----------------------------------------------------------------------------- speed


def speed_rows(quick: bool) -> list:
    """Steps per second of a scene's implicit run, its particle-shell run (lattice) and the
    same fluid particles with the bodies taken away (`plain_box`), each a `Simulator.frames`
    loop over the first `steps` steps after a compiling warm-up, in nine interleaved
    rounds (the median kept, the median of each round's own ratio, and the ratio of the
    fastest rounds beside it: the machine is shared, and a round's kinds run within a
    second of each other)."""
    steps, every, rounds = (10, 5, 2) if quick else (100, 10, 9)
    cases = [("bunny_container", 1), ("bunny_container", 2), ("sphere_slosh", 1), ("mesh_tank", 1)]
    rows = []
    for name, sub in cases:
        extra = {"solver.substeps": sub, "steps": steps, "output.save_every": every}
        implicit = build(scene_of(name, "implicit", extra))
        variants = {
            "implicit": implicit,
            "particles (lattice)": build(scene_of(name, "lattice", extra)),
            "plain box": plain_box(implicit),
            "resting box": resting_box(implicit, scene_of(name, "implicit", extra)),
        }
        if name == "mesh_tank":
            variants["wall tank"] = build(scene_of("wall_tank", "none", extra))
        for built in variants.values():  # compile
            sim = simulator_for(built.config)
            list(sim.frames(built.params, built.state, every, every))
        seconds = {k: [] for k in variants}
        last = {}
        for _ in range(rounds):
            for label, built in variants.items():
                sim = simulator_for(built.config)
                neighbors = sim.allocate_run(built.state)
                start = time.perf_counter()
                for frame in sim.frames(built.params, built.state, steps, every, 0, neighbors):
                    pass
                seconds[label].append(time.perf_counter() - start)
                last[label] = frame.state
        row = dict(scene=name, substeps=sub, steps=steps, rounds=rounds, variants={})
        for label, built in variants.items():
            median = float(np.median(seconds[label]))
            row["variants"][label] = dict(
                fluid=fluid_count(built),
                static=int(np.asarray(built.state.static).sum()),
                pairs_at_end=pair_count(last[label], built.config.kernel_radius),
                steps_per_s=round(steps / median, 2),
                ms_per_step=round(1e3 * median / steps, 2),
                seconds=[round(x, 3) for x in seconds[label]],
            )
        plain = row["variants"]["plain box"]["ms_per_step"]
        row["implicit_over_plain"] = round(row["variants"]["implicit"]["ms_per_step"] / plain, 2)
        row["particles_over_plain"] = round(
            row["variants"]["particles (lattice)"]["ms_per_step"] / plain, 2
        )
        row["implicit_over_plain_fastest"] = round(
            min(seconds["implicit"]) / min(seconds["plain box"]), 2
        )
        paired = np.asarray(seconds["implicit"]) / np.asarray(seconds["plain box"])
        row["implicit_over_plain_paired"] = round(float(np.median(paired)), 2)
        resting = np.asarray(seconds["implicit"]) / np.asarray(seconds["resting box"])
        row["implicit_over_resting_paired"] = round(float(np.median(resting)), 2)
        print(
            f"speed {name} sub {sub}: "
            + ", ".join(f"{k} {v['ms_per_step']} ms" for k, v in row["variants"].items())
            + f"; implicit/plain {row['implicit_over_plain']}",
            flush=True,
        )
        rows.append(row)
    return rows


def pair_count(state, h: float) -> int:
    """Fluid pairs within the kernel radius h of a state (what the passes' work goes by)."""
    from scipy.spatial import cKDTree

    x = np.asarray(state.position)[~np.asarray(state.static)]
    return len(cKDTree(x).query_pairs(h))


def same_state_rows(quick: bool) -> list:
    """The implicit run against the plain box from the same states: the implicit scene run
    for `steps`, and from its states every `every` steps (the seed first) `chunk` steps of
    each (`Simulator.frames`, one frame at the end), in interleaved rounds. From the seed the
    plain box's fluid spreads on its floor and holds half the implicit run's pairs by step
    75 (`speed_rows`' ratio weighs that flow as much as the bodies); over a short chunk from
    one state the two runs do the same pair work, and their ratio is the bodies' cost."""
    steps, every, chunk, rounds = (10, 5, 2, 2) if quick else (100, 25, 10, 15)
    cases = [("bunny_container", 1), ("bunny_container", 2), ("sphere_slosh", 1), ("mesh_tank", 1)]
    rows = []
    for name, sub in cases:
        extra = {"solver.substeps": sub, "steps": steps, "output.save_every": every}
        implicit = build(scene_of(name, "implicit", extra))
        plain = plain_box(implicit)
        sims = {
            "implicit": simulator_for(implicit.config),
            "plain box": simulator_for(plain.config),
        }
        frames = sims["implicit"].frames(implicit.params, implicit.state, steps, every)
        starts = [(0, implicit.state)] + [(f.step, f.state) for f in frames][:-1]
        h = implicit.config.kernel_radius
        row = dict(scene=name, substeps=sub, chunk=chunk, rounds=rounds, starts=[])
        for step, start in starts:
            states = {"implicit": start, "plain box": dataclasses.replace(start, leaks=None)}
            for label, sim in sims.items():  # compile (once per config) and count the pairs
                last = list(sim.frames(implicit.params, states[label], chunk, chunk))[-1]
                states[label + " end"] = last.state
            seconds = {k: [] for k in sims}
            for _ in range(rounds):
                for label, sim in sims.items():
                    neighbors = sim.allocate_run(states[label])
                    begin = time.perf_counter()
                    for _frame in sim.frames(
                        implicit.params, states[label], chunk, chunk, 0, neighbors
                    ):
                        pass
                    seconds[label].append(time.perf_counter() - begin)
            paired = np.asarray(seconds["implicit"]) / np.asarray(seconds["plain box"])
            row["starts"].append(
                dict(
                    step=int(step),
                    ms_per_step={
                        k: round(1e3 * float(np.median(v)) / chunk, 3) for k, v in seconds.items()
                    },
                    implicit_over_plain=round(float(np.median(paired)), 3),
                    pairs={k: pair_count(states[k + " end"], h) for k in sims},
                )
            )
        row["implicit_over_plain_mean"] = round(
            float(np.mean([r["implicit_over_plain"] for r in row["starts"]])), 3
        )
        print(
            f"same states {name} sub {sub}: implicit/plain "
            + ", ".join(f"step {r['step']} {r['implicit_over_plain']}" for r in row["starts"])
            + f"; mean {row['implicit_over_plain_mean']}; pairs "
            + ", ".join(
                f"{r['pairs']['implicit']}/{r['pairs']['plain box']}" for r in row["starts"]
            ),
            flush=True,
        )
        rows.append(row)
    return rows


def drum_check_rows(quick: bool) -> list:
    """The implicit drum without friction, 1 substep, 1 s: as the scene turns it, turned
    the other way (the keys' angles negated), and not turned: the fluid's angular momentum
    over the rigid rotation's (`drum_observer`) every 0.1 s."""
    import copy

    from jpbf.scene.schema import unresolved, validate

    base = scene_of("drum", "implicit", {"duration": 1.0}, quick)
    raw = unresolved(base.data)
    reversed_raw = copy.deepcopy(raw)
    for key in reversed_raw["motion"][0]["keys"]:
        key["rotation"] = [0.0, 0.0, -key["rotation"][2]]
    still_raw = copy.deepcopy(raw)
    still_raw.pop("motion")
    variants = {
        "turned as the scene (counter-clockwise)": base,
        "turned the other way": validate(reversed_raw),
        "not turned": validate(still_raw),
    }
    observe = drum_observer()
    rows = []
    for label, scene in variants.items():
        built = build(scene)
        sim = simulator_for(built.config)
        every = 5 if quick else 25
        frames = list(sim.frames(built.params, built.state, scene.steps, every))
        series = [(round(f.time, 3), round(observe(f)["momentum_ratio"], 4)) for f in frames]
        rows.append(dict(variant=label, momentum_ratio=series))
        print(f"drum check, {label}: {series}", flush=True)
    return rows


def drum_resolution_rows(quick: bool) -> list:
    """The implicit drum, 1 substep, 1 s, without friction and at ν_b = 0.5, at three
    spacings (10, 7 and 5 a radius): the fluid's angular momentum over the rigid rotation's
    (`drum_observer`) at 0.5 and 1 s. What a frictionless field wall carries at coarse
    resolution."""
    observe = drum_observer()
    rows = []
    for spacing in (0.01, 0.0143, 0.02):
        for friction in (0.0, 0.5):
            extra = {"duration": 1.0, "particles.spacing": spacing, "physics.friction": friction}
            scene = scene_of("drum", "implicit", extra, quick)
            built = build(scene)
            sim = simulator_for(built.config)
            every = 5 if quick else 125
            frames = list(sim.frames(built.params, built.state, scene.steps, every))
            series = [(round(f.time, 3), round(observe(f)["momentum_ratio"], 4)) for f in frames]
            fluid = int(np.sum(~np.asarray(built.state.static)))
            rows.append(
                dict(spacing=spacing, friction=friction, fluid=fluid, momentum_ratio=series)
            )
            print(f"drum resolution {spacing} friction {friction}: {series}", flush=True)
    return rows


# ----------------------------------------------------------------------------- 2. rest height


# The mesh tank moved down onto the domain's floor: its inside from y = 0, the shell of its
# floor beyond the domain's (its density map leaves that lattice to the floor's wall).
TANK_ON_THE_FLOOR = {
    "mesh.0.translation": [0.0, -0.05, 0.0],
    "fluid.0.min": [0.05, 0.0, 0.05],
    "fluid.0.max": [0.15, 0.1, 0.15],
}


def rest_height(frames_positions, floor: float, spacing: float) -> dict:
    y = np.concatenate([x[:, 1] for x in frames_positions]) - floor
    heights_p95 = [
        float(np.percentile(x[:, 1] - floor, 95)) + 0.5 * spacing for x in frames_positions
    ]
    heights_mean = [2.0 * float(np.mean(x[:, 1] - floor)) for x in frames_positions]
    return dict(
        height_p95=float(np.mean(heights_p95)),
        height_mean2=float(np.mean(heights_mean)),
        y_min=float(y.min()),
    )


def rest_rows(quick: bool) -> list:
    rows = []
    for iterations in (8, 32):
        # The mesh's fields at the default cell (half a spacing) and at the spacing (the
        # trilinear field reads the concave edges' distance short by up to a quarter of its
        # cell), its density by its map (the default) and by its tangent plane.
        for name, kind, cell, density, *standing in (
            ("mesh_tank", "implicit", None, "map"),
            ("mesh_tank", "implicit", 1.0, "map"),
            ("mesh_tank", "implicit", None, "plane"),
            ("mesh_tank", "implicit", 1.0, "plane"),
            ("mesh_tank", "lattice", None, None),
            ("wall_tank", "walls", None, None),
            ("mesh_tank", "implicit", None, "map", "on the floor"),
        ):
            extra = {"solver.iterations": iterations}
            if standing:  # the tank moved down onto the domain's floor (`first_step_rows`)
                extra.update(TANK_ON_THE_FLOOR)
            if density is not None:
                extra["mesh.0.density"] = density
            if cell is not None:
                spacing = load(scene_source(name)).data["particles"]["spacing"]
                extra["mesh.0.map_cell"] = cell * spacing
            scene = scene_of(name, kind if kind != "walls" else "none", extra, quick)
            built = build(scene)
            keep_after = 0.5 * scene.steps * scene.dt  # average over the last half

            def observe(frame, keep_after=keep_after):
                if frame.time >= keep_after - 1e-9:
                    return frame.state.position[~frame.state.static].copy()
                return None

            timed = timed_frames(built, scene.steps, scene.save_every, observe)
            kept = [x for x in timed["observations"] if x is not None]
            floor = 0.0 if standing else 0.05
            spacing = scene.data["particles"]["spacing"]
            # The depth the seeded fluid fills on the lattice: N s³ over the tank's floor
            # (0.1 m with all ten layers; less where seeding dropped particles).
            filled = timed["fluid"] * spacing**3 / (0.1 * 0.1)
            measured = rest_height(kept, floor, spacing)
            row = dict(
                scene=name,
                kind=kind
                + ("" if density is None else f", density {density}")
                + ("" if cell is None else f", map cell {cell:g} s")
                + ("".join(f", {w}" for w in standing)),
                iterations=iterations,
                seconds=scene.steps * scene.dt,
                averaged_from_s=keep_after,
                fluid=timed["fluid"],
                filled_depth=filled,
                steps_per_s=timed["steps_per_s"],
                fluid_steps_per_s=timed["fluid_steps_per_s"],
                **measured,
                error_p95=measured["height_p95"] / filled - 1.0,
                error_mean2=measured["height_mean2"] / filled - 1.0,
            )
            print(
                f"rest {name:>10} {row['kind']:>32} it {iterations:2d}: fluid {row['fluid']} "
                f"height "
                f"p95 {row['height_p95']:.4f} ({row['error_p95']:+.2%}) 2·mean "
                f"{row['height_mean2']:.4f} ({row['error_mean2']:+.2%}) "
                f"{row['steps_per_s']:.1f} steps/s",
                flush=True,
            )
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------- 3. first step


def first_step_rows(quick: bool) -> list:
    """max |v| / (g dt) of fluid seeded at rest beside a body, after one step."""
    # The box as seeded (its faces on the lattice's lines) and moved 0.37 spacings off them.
    off = {"static.0.min": [0.0637, 0.0, 0.0637], "static.0.max": [0.1037, 0.0637, 0.1037]}

    cases = [
        ("box_seed", "implicit", "box obstacle (implicit)"),
        ("box_seed", "lattice", "box obstacle (particles, lattice)"),
        ("box_seed", "implicit", "box obstacle off the lattice (implicit)", off),
        ("box_seed", "lattice", "box obstacle off the lattice (particles, lattice)", off),
        ("mesh_tank", "implicit", "mesh container (implicit)"),
        ("mesh_tank", "lattice", "mesh container (particles, lattice)"),
        ("mesh_tank", "implicit", "mesh container on the floor (implicit)", TANK_ON_THE_FLOOR),
        ("open_tank", "sheet", "open tank, sheet (implicit)"),
        ("open_tank", "container", "open tank, container (implicit)"),
        ("open_tank", "lattice", "open tank, container (particles, lattice)"),
        ("wall_tank", "none", "domain walls only"),
    ]
    rows = []
    for name, kind, label, *extra in cases:
        for dt in (4e-3, 2.5e-4):
            scene = scene_of(name, kind, {"solver.dt": dt, "steps": 1, **(extra or [{}])[0]})
            built = build(scene)
            sim = simulator_for(built.config)
            neighbors = sim.allocate_run(built.state)
            # The chunk `frames` compiled for this scene in the sections before (one step
            # of it: its step count is traced), so nothing compiles again.
            state, neighbors, *_, done = sim._held_chunk(
                built.params, built.state, neighbors, np.int32(0), np.int32(1),
                steps=scene.save_every,
            )  # fmt: skip
            assert int(done) == 1 and not bool(nbr.overflowed(neighbors))
            fluid = ~np.asarray(built.state.static)
            speed = np.linalg.norm(np.asarray(state.velocity)[fluid], axis=1)
            rows.append(
                dict(
                    scene=name,
                    kind=kind,
                    label=label,
                    dt=dt,
                    fluid=int(fluid.sum()),
                    max_speed_over_g_dt=float(speed.max() / (G * dt)),
                    p99_speed_over_g_dt=float(np.percentile(speed, 99) / (G * dt)),
                )
            )
            print(
                f"first step {label:>42} dt {dt:.2e}: max |v| = "
                f"{rows[-1]['max_speed_over_g_dt']:.2f} g dt "
                f"(p99 {rows[-1]['p99_speed_over_g_dt']:.2f})",
                flush=True,
            )
    return rows


# ----------------------------------------------------------------------------- 4. maps


def map_rows(quick: bool, scratch: str | None) -> list:
    entry = dict(file="bunny.ply", scale=2.0, translation=[0.25, -0.03, 0.25])
    path = meshes_mod.resolve_path(entry["file"], None)
    matrix = meshes_mod.transform_matrix(entry["scale"], (0, 0, 0), entry["translation"])
    members = [m for _, m in meshes_mod.load_meshes(path, matrix)]
    h = thickness = 0.02
    rows = []
    previous = os.environ.get("JPBF_CACHE")
    for cell in (0.04, 0.02) if quick else (0.02, 0.01, 0.005):
        with tempfile.TemporaryDirectory(dir=scratch) as cache:
            os.environ["JPBF_CACHE"] = cache
            meshes_mod._FIELD_CACHE.clear()
            start = time.perf_counter()
            field = meshes_mod.mesh_field(members, False, cell, thickness + h + 2 * cell, "bunny")
            seconds = time.perf_counter() - start
            start = time.perf_counter()
            density = meshes_mod.density_field(field, "container", thickness, 0.5 * h, h)
            density_seconds = time.perf_counter() - start
        rows.append(
            dict(
                map_cell=cell,
                shape=list(field.shape),
                nodes=int(np.prod(field.shape)),
                nbytes=field.nbytes,
                build_s=round(seconds, 2),
                density_nbytes=density.nbytes,
                density_build_s=round(density_seconds, 2),
            )
        )
        print(
            f"map cell {cell}: {field.shape} {field.nbytes / 2**20:.1f} MiB {seconds:.1f} s, "
            f"density map {density.nbytes / 2**20:.1f} MiB {density_seconds:.1f} s",
            flush=True,
        )
    meshes_mod._FIELD_CACHE.clear()
    if previous is None:
        os.environ.pop("JPBF_CACHE", None)
    else:
        os.environ["JPBF_CACHE"] = previous
    return rows


# ----------------------------------------------------------------------------- pictures


def picture_sphere(snaps: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = [k for k in snaps if snaps[k]]
    times = [s["t"] for s in snaps[kinds[0]]]
    vmax = max(float(s["speed"].max()) for k in kinds for s in snaps[k])
    fig, axes = plt.subplots(
        len(kinds),
        len(times),
        figsize=(2.4 * len(times) + 1.2, 2.5 * len(kinds) + 0.5),
        squeeze=False,
        layout="constrained",
    )
    theta = np.linspace(0, 2 * np.pi, 200)
    for r, kind in enumerate(kinds):
        for c, snap in enumerate(snaps[kind]):
            ax = axes[r, c]
            x = snap["x"]
            slab = np.abs(x[:, 2] - 0.2) < 0.03
            sc = ax.scatter(
                x[slab, 0],
                x[slab, 1],
                c=snap["speed"][slab],
                s=3,
                cmap="viridis",
                vmin=0,
                vmax=vmax,
            )
            ax.plot(0.2 + 0.14 * np.cos(theta), 0.2 + 0.14 * np.sin(theta), "k-", lw=0.8)
            ax.set_aspect("equal")
            ax.set_xlim(0.04, 0.36)
            ax.set_ylim(0.04, 0.36)
            ax.set_title(f"{kind}, t = {snap['t']:.2f} s", fontsize=8)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.colorbar(sc, ax=axes, label="speed (m/s)", shrink=0.8, aspect=30)
    fig.suptitle("Sphere slosh (slab |z − 0.2 m| < 3 cm; gravity turned 150° and back)", fontsize=9)
    fig.savefig(out, dpi=130)
    plt.close(fig)


def picture_drum(snaps: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = [k for k in snaps if snaps[k]]
    times = [s["t"] for s in snaps[kinds[0]]]
    vmax = max(float(s["speed"].max()) for k in kinds for s in snaps[k])
    fig, axes = plt.subplots(
        len(kinds),
        len(times),
        figsize=(2.4 * len(times) + 1.2, 2.5 * len(kinds) + 0.5),
        squeeze=False,
        layout="constrained",
    )
    theta = np.linspace(0, 2 * np.pi, 200)
    for r, kind in enumerate(kinds):
        for c, snap in enumerate(snaps[kind]):
            ax = axes[r, c]
            x = snap["x"]
            sc = ax.scatter(
                x[:, 0], x[:, 1], c=snap["speed"], s=3, cmap="viridis", vmin=0, vmax=vmax
            )
            ax.plot(0.2 + 0.1 * np.cos(theta), 0.2 + 0.1 * np.sin(theta), "k-", lw=0.8)
            angle = np.pi * snap["t"]  # 0.5 rev/s, counter-clockwise: a mark on the wall
            ax.plot(
                [0.2 + 0.085 * np.cos(angle - np.pi / 2), 0.2 + 0.115 * np.cos(angle - np.pi / 2)],
                [0.2 + 0.085 * np.sin(angle - np.pi / 2), 0.2 + 0.115 * np.sin(angle - np.pi / 2)],
                "r-",
                lw=2,
            )
            ax.set_aspect("equal")
            ax.set_xlim(0.08, 0.32)
            ax.set_ylim(0.08, 0.32)
            ax.set_title(f"{kind}, t = {snap['t']:.2f} s", fontsize=8)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.colorbar(sc, ax=axes, label="speed (m/s)", shrink=0.8, aspect=30)
    fig.suptitle(
        "Drum turning at 0.5 rev/s about z (all fluid projected on z; red: a mark on the wall)",
        fontsize=9,
    )
    fig.savefig(out, dpi=130)
    plt.close(fig)


# ----------------------------------------------------------------------------- tables


def _fmt(value, digits=2):
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def tables(result: dict) -> str:
    """Markdown tables of a boundaries.json (docs/boundaries.md quotes them)."""
    out = []
    label = {"implicit": "implicit", "lattice": "particles, lattice", "akinci": "particles, akinci"}
    if "leaks" in result:
        rows = []
        for r in result["leaks"]:
            rows.append(
                [
                    r["scene"] + (f" ({r['duration']:g} s)" if "duration" in r else ""),
                    label.get(r["kind"], r["kind"]),
                    r["substeps"],
                    r["fluid"],
                    r["static"],
                    r["steps_per_s"],
                    r.get("events"),
                    r.get("events_deep"),
                    r.get("distinct_deep"),
                    r.get("inside_max"),
                    r.get("inside_deep_max"),
                    r["leak_map_max"],
                ]
            )
        out.append(
            _table(
                [
                    "scene",
                    "boundary",
                    "substeps",
                    "fluid",
                    "static",
                    "steps/s",
                    "leak events",
                    "deep events",
                    "deep particles",
                    "max inside",
                    "max deep inside",
                    "LeakMap max",
                ],
                rows,
            )  # fmt: skip
        )
        glass = [
            [r["scene"], label.get(r["kind"]), r["substeps"]]
            + [f"{n}: {e}" for n, e in zip(r["per_body"]["names"], r["per_body"]["events"])]
            for r in result["leaks"]
            if r["scene"].startswith("wine") and "per_body" in r
        ]
        if glass:
            out.append(
                _table(["scene", "boundary", "substeps", "body 0", "body 1", "body 2"], glass)
            )
    if "plain_box" in result:
        out.append(
            _table(
                ["scene", "substeps", "fluid", "implicit steps/s", "plain box steps/s", "ratio"],
                [
                    [
                        r["scene"],
                        r["substeps"],
                        r["fluid"],
                        r["implicit_steps_per_s"],
                        r["plain_steps_per_s"],
                        r["time_ratio"],
                    ]
                    for r in result["plain_box"]
                ],  # fmt: skip
            )
        )
    if "speed" in result:
        rows = []
        for r in result["speed"]:
            for k, v in r["variants"].items():
                rows.append(
                    [r["scene"], r["substeps"], k, v["fluid"], v["static"], v["ms_per_step"]]
                )
            rows.append(
                [
                    r["scene"],
                    r["substeps"],
                    "implicit / plain box",
                    "",
                    "",
                    r["implicit_over_plain"],
                ]
            )
            if "implicit_over_plain_fastest" in r:
                rows.append(
                    [r["scene"], r["substeps"], "the same, fastest rounds", "", "",
                     r["implicit_over_plain_fastest"]]
                )  # fmt: skip
            if "implicit_over_plain_paired" in r:
                rows.append(
                    [r["scene"], r["substeps"], "the same, median of the rounds' ratios", "",
                     "", r["implicit_over_plain_paired"]]
                )  # fmt: skip
            if "implicit_over_resting_paired" in r:
                rows.append(
                    [r["scene"], r["substeps"], "implicit / resting box, the rounds' median", "",
                     "", r["implicit_over_resting_paired"]]
                )  # fmt: skip
        out.append(_table(["scene", "substeps", "run", "fluid", "static", "ms/step"], rows))
    if "drum" in result:
        rows = []
        for r in result["drum"]:
            for o in r["rotation"]:
                rows.append(
                    [
                        label.get(r["kind"]), r.get("physics.friction"), r["substeps"], o["t"],
                        o["momentum_ratio"], o["tangential_ratio"], o["centroid_angle_deg"],
                        r.get("events"),
                    ]
                )  # fmt: skip
        out.append(
            _table(
                [
                    "boundary",
                    "friction",
                    "substeps",
                    "t (s)",
                    "L / L_rigid",
                    "mean v_t / wall's",
                    "centroid angle (°)",
                    "leak events",
                ],
                rows,
            )  # fmt: skip
        )
    if "drum_check" in result:
        times = [t for t, _ in result["drum_check"][0]["momentum_ratio"]]
        out.append(
            _table(
                ["implicit drum, friction 0, 1 substep"]
                + [f"L / L_rigid at {t:g} s" for t in times],
                [
                    [r["variant"]] + [v for _, v in r["momentum_ratio"]]
                    for r in result["drum_check"]
                ],
            )
        )
    if "open_tank" in result:
        out.append(
            _table(
                [
                    "tank",
                    "substeps",
                    "fluid",
                    "static above rim",
                    "fluid out of the tank (max)",
                    "at the end",
                    "leak events",
                    "deep events",
                ],
                [
                    [
                        r["kind"],
                        r["substeps"],
                        r["fluid"],
                        r["static_above_rim"],
                        r["fluid_outside_max"],
                        r["fluid_outside_final"],
                        r.get("events"),
                        r.get("events_deep"),
                    ]
                    for r in result["open_tank"]
                ],
            )  # fmt: skip
        )
    if "rest_height" in result:
        out.append(
            _table(
                [
                    "tank",
                    "boundary",
                    "iterations",
                    "fluid",
                    "filled depth (m)",
                    "p95 + s/2 (m)",
                    "error",
                    "2 × mean y (m)",
                    "error",
                    "steps/s",
                ],
                [
                    [
                        r["scene"],
                        r["kind"],
                        r["iterations"],
                        r["fluid"],
                        f"{r['filled_depth']:.4f}",
                        f"{r['height_p95']:.4f}",
                        f"{r['error_p95']:+.2%}",
                        f"{r['height_mean2']:.4f}",
                        f"{r['error_mean2']:+.2%}",
                        r["steps_per_s"],
                    ]
                    for r in result["rest_height"]
                ],
            )  # fmt: skip
        )
    if "first_step" in result:
        out.append(
            _table(
                ["seed beside", "dt (s)", "fluid", "max speed / (g dt)", "99th percentile"],
                [
                    [
                        r["label"],
                        f"{r['dt']:g}",
                        r["fluid"],
                        r["max_speed_over_g_dt"],
                        r["p99_speed_over_g_dt"],
                    ]
                    for r in result["first_step"]
                ],
            )
        )
    if "maps" in result:
        out.append(
            _table(
                [
                    "map_cell (m)",
                    "grid",
                    "nodes",
                    "MiB",
                    "build (s)",
                    "density map MiB",
                    "build (s)",
                ],
                [
                    [
                        f"{r['map_cell']:g}",
                        "×".join(map(str, r["shape"])),
                        r["nodes"],
                        f"{r['nbytes'] / 2**20:.2f}",
                        r["build_s"],
                        f"{r.get('density_nbytes', 0) / 2**20:.2f}",
                        r.get("density_build_s", "–"),
                    ]
                    for r in result["maps"]
                ],
            )  # fmt: skip
        )
    return "\n\n".join(out) + "\n"


# ----------------------------------------------------------------------------- main


def leak_runs(quick: bool):
    """(scene, substeps, kinds, overrides) of the leak table. The full run shortens the
    built-in wine_bottle to 1.6 s (its tilt ends at 1.2 s) and leaves akinci out of the 3D
    scenes at 2 substeps but the bunny."""
    if quick:
        names = (
            "bunny_container", "sphere_slosh", "wine_bottle_slow", "dam_block_2d", "glass_2d",
            "impact_2d",
        )  # fmt: skip
        return [(name, 1, KINDS[:2], {}) for name in names]
    runs = []
    for name in ("bunny_container", "sphere_slosh", "wine_bottle_slow"):
        runs.append((name, 1, KINDS, {}))
        runs.append((name, 2, KINDS if name == "bunny_container" else KINDS[:2], {}))
    runs.append(("wine_bottle", 2, KINDS[:2], {"duration": 1.6}))
    for name in ("dam_block_2d", "glass_2d", "impact_2d"):
        runs += [(name, 1, KINDS, {}), (name, 2, KINDS, {})]
    return runs


def strip(observations):
    return [o for o in observations if o is not None]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few steps of everything")
    parser.add_argument(
        "--out", default=None, help="results folder (default results/, quick: a temp dir)"
    )
    parser.add_argument("--scratch", default=None, help="where temporary map caches go")
    parser.add_argument(
        "--only",
        default="",
        help="comma-separated sections: leaks,drum,drum_check,drum_resolution,tank,rest,first,"
        "maps,speed,same_states "
        "(merged into an existing boundaries.json; the reruns are listed in it)",
    )
    parser.add_argument(
        "--tables", action="store_true", help="print the tables of boundaries.json and stop"
    )
    parser.add_argument(
        "--scenes",
        default="",
        help="comma-separated scenes of the leak table to run (default all; rows merged)",
    )
    args = parser.parse_args(argv)
    if args.tables:
        path = Path(args.out or RESULTS) / "boundaries.json"
        print(tables(json.loads(path.read_text())))
        return 0
    quick = args.quick
    out = Path(args.out) if args.out else (Path(tempfile.mkdtemp()) if quick else RESULTS)
    out.mkdir(parents=True, exist_ok=True)
    only = set(filter(None, args.only.split(",")))
    want = lambda s: not only or s in only  # noqa: E731
    write_meshes()
    started = time.perf_counter()
    result = dict(
        command="python experiments/boundaries.py"
        + (" --quick" if quick else "")
        + (f" --only {args.only}" if only else "")
        + (f" --scenes {args.scenes}" if args.scenes else ""),
        date=subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip(),
        hardware=HARDWARE,
        provenance=provenance(),
        machine=platform.machine(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        quick=quick,
    )
    if want("leaks"):
        rows, plain, checks = [], [], []
        sphere_snaps = {}
        sphere_times = (0.4, 0.8, 1.2, 1.6) if not quick else (0.04, 0.08)
        chosen = set(filter(None, args.scenes.split(",")))
        for name, sub, run_kinds, extra in leak_runs(quick):
            if chosen and name not in chosen:
                continue
            for kind in run_kinds:
                observe = None
                if name == "sphere_slosh" and sub == 1:
                    observe = snapshot_observer(sphere_times, 0.04)
                row, timed = leak_row(name, kind, sub, extra, quick=quick, observe=observe)
                rows.append(row)
                if observe is not None:
                    sphere_snaps[kind] = strip(timed["observations"])
                if name in ("bunny_container", "sphere_slosh") and kind == "implicit":
                    scene = scene_of(name, kind, {"solver.substeps": sub, **extra}, quick)
                    base = timed_frames(plain_box(build(scene)), scene.steps, scene.save_every)
                    plain.append(
                        dict(
                            scene=name,
                            substeps=sub,
                            fluid=base["fluid"],
                            plain_steps_per_s=base["steps_per_s"],
                            implicit_steps_per_s=row["steps_per_s"],
                            time_ratio=base["steps_per_s"] / row["steps_per_s"],
                        )
                    )
                    print(f"plain box {name} sub {sub}: {base['steps_per_s']} steps/s", flush=True)
            if sub == 1:
                reference = reference_of(name, 1, extra, quick)
                wrong, flagged = check_leak_test(reference, reference.config.spacing)
                checks.append(dict(scene=name, disagreements=wrong, flagged=flagged))
        result["leaks"] = rows
        result["plain_box"] = plain
        result["leak_test_check"] = checks
        if sphere_snaps:
            picture_sphere(sphere_snaps, out / "boundaries_sphere.png")
    if want("drum"):
        drum_rows, snaps = [], {}
        times = (0.5, 1.0, 1.5, 2.0) if not quick else (0.04, 0.08)
        # physics.friction is ν_b in m²/s: 0.07 is experiments/friction.py's fit summed over
        # its spacings, 0.5 its fit at its finest spacing.
        drum_runs = [("implicit", 0.0, 1), ("implicit", 0.07, 1), ("implicit", 0.5, 1)]
        drum_runs += [("lattice", 0.0, 1)]
        if not quick:
            drum_runs += [("akinci", 0.0, 1), ("implicit", 0.0, 2), ("lattice", 0.0, 2)]
        for kind, friction, sub in drum_runs:
            observe = combined(
                drum=drum_observer(),
                snap=snapshot_observer(times, 0.02) if sub == 1 else (lambda f: None),
            )
            row, timed = leak_row("drum", kind, sub, {"physics.friction": friction}, quick, observe)
            obs = timed["observations"]
            row["rotation"] = [
                o["drum"] for o in obs if any(abs(o["drum"]["t"] - t) < 0.005 for t in times)
            ]
            drum_rows.append(row)
            if sub == 1:
                snaps[f"{kind}, friction {friction:g}"] = strip(o["snap"] for o in obs)
            print("   drum:", row["rotation"], flush=True)
        result["drum"] = drum_rows
        picture_drum(snaps, out / "boundaries_drum.png")
    if want("drum_check"):
        result["drum_check"] = drum_check_rows(quick)
    if want("drum_resolution"):
        result["drum_resolution"] = drum_resolution_rows(quick)
    if want("tank"):
        tank_rows = []
        tank_runs = [(k, 1) for k in ("sheet", "container", "lattice")]
        if not quick:
            tank_runs += [("akinci", 1)] + [(k, 2) for k in ("sheet", "container", "lattice")]
        for kind, sub in tank_runs:
            row, timed = leak_row("open_tank", kind, sub, quick=quick, observe=tank_exit_observer())
            obs = timed["observations"]
            row["fluid_above_rim_max"] = max(o["above_rim"] for o in obs)
            row["fluid_outside_max"] = max(o["outside"] for o in obs)
            row["fluid_outside_final"] = obs[-1]["outside"]
            built = build(scene_of("open_tank", kind, {"solver.substeps": sub}, quick))
            static = np.asarray(built.state.position)[np.asarray(built.state.static)]
            row["static_above_rim"] = int(np.sum(static[:, 1] > 0.2))
            tank_rows.append(row)
            print(
                f"   open tank {kind}: static above rim {row['static_above_rim']}, fluid outside "
                f"max {row['fluid_outside_max']} final {row['fluid_outside_final']}",
                flush=True,
            )
        result["open_tank"] = tank_rows
    if want("rest"):
        result["rest_height"] = rest_rows(quick)
    if want("first"):
        result["first_step"] = first_step_rows(quick)
    if want("maps"):
        result["maps"] = map_rows(quick, args.scratch)
    if want("speed"):
        result["speed"] = speed_rows(quick)
    if want("same_states"):
        result["speed_same_states"] = same_state_rows(quick)
    result["total_seconds"] = round(time.perf_counter() - started, 1)
    path = out / "boundaries.json"
    if only and path.is_file():  # a section rerun: merged into the full run's file
        merged = json.loads(path.read_text())
        runs = merged.setdefault("reruns", [])
        runs.append({k: result[k] for k in ("command", "date", "total_seconds", "provenance")})
        for key, value in result.items():
            if key in runs[-1]:
                continue
            if key in ROW_KEYS and isinstance(merged.get(key), list):
                # Rows of the scenes rerun replace theirs; the others are kept.
                fresh = {_row_key(key, r): r for r in value}
                rows = [fresh.pop(_row_key(key, r), r) for r in merged[key]]
                merged[key] = rows + list(fresh.values())
            else:
                merged[key] = value
        result = merged
    path.write_text(json.dumps(result, indent=1, default=_json_default) + "\n")
    print(f"wrote {path} in {time.perf_counter() - started:.1f} s", flush=True)
    return 0


# Sections whose rows a rerun of some scenes merges by key.
ROW_KEYS = {
    "leaks": ("scene", "kind", "substeps"),
    "plain_box": ("scene", "substeps"),
    "leak_test_check": ("scene",),
}


def _row_key(section, row):
    return tuple(row.get(k) for k in ROW_KEYS[section])


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value))


if __name__ == "__main__":
    sys.exit(main())
